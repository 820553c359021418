"""The teacher's own YIN (speechmesh.teacher.pitch) against librosa.yin, which it replaces on the serving path.

librosa stays a development dependency so that this comparison can run. On float64 input the two compute the same
thing and must agree to float64 rounding. On float32 input (what Audio holds) both compute the difference function in
float32, so there they agree to its rounding: frames with any periodicity to within 0.01 Hz, and the rare frames
that differ more are ones without any (d' >= 1 at every lag), where rounding moves a shallow global minimum.
"""

from __future__ import annotations

import ast
import glob
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from shared_data import CORPUS, SPEECH
from speechmesh.teacher import pitch
from speechmesh.teacher.upper_face import F0_MAX, F0_MIN, PITCH_HOP_S

librosa = pytest.importorskip("librosa", reason="librosa (a development dependency) is the reference here")

RATES = (8000, 16000, 22050, 44100, 48000)


def _params(sr: int) -> dict:
    """The teacher's YIN settings (upper_face.pitch_semitones) at sample rate ``sr``."""
    return {
        "sr": sr,
        "fmin": F0_MIN,
        "fmax": F0_MAX,
        "frame_length": 1 << int(np.ceil(np.log2(2.5 * sr / F0_MIN))),
        "hop_length": max(1, round(PITCH_HOP_S * sr)),
    }


def _both(x: np.ndarray, sr: int, **kw) -> tuple[np.ndarray, np.ndarray]:
    p = _params(sr) | kw
    ours, ref = pitch.yin(x, **p), librosa.yin(x, **p)
    assert ours.shape == ref.shape and ours.dtype == np.float64
    return ours, ref


def _clips() -> list[Path]:
    files = sorted(SPEECH.glob("*.wav")) + sorted(Path(p) for p in glob.glob(str(CORPUS / "**" / "*.flac"), recursive=True))[::25]  # fmt: skip
    if len(files) < 10:
        pytest.skip(f"shared speech clips not found at {SPEECH} and {CORPUS}")
    return files


def _read(path: Path) -> tuple[np.ndarray, int]:
    x, sr = sf.read(path, dtype="float32")
    return (x.mean(axis=1).astype(np.float32) if x.ndim > 1 else x), int(sr)


def _cmnd_range(x: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest d' of each frame of ``x`` (float64) at the teacher's settings."""
    p = _params(sr)
    padded = np.pad(x.astype(np.float64), p["frame_length"] // 2)
    frames = np.lib.stride_tricks.sliding_window_view(padded, p["frame_length"])[:: p["hop_length"]]
    cmnd = pitch.cumulative_mean_normalised_difference(frames, int(sr // F0_MAX), int(np.ceil(sr / F0_MIN)))
    return cmnd.min(axis=-1), cmnd.max(axis=-1)


def test_real_speech_in_float64_is_librosa_to_rounding():
    frames = 0
    for path in _clips():
        x, sr = _read(path)
        ours, ref = _both(x.astype(np.float64), sr)
        lowest, highest = _cmnd_range(x, sr)
        # A frame whose d' is the same at every lag (digital near-silence: one least-significant bit) is an exact
        # tie, which rounding settles either way; a few corpus clips hold such frames.
        tie = highest - lowest < 1e-9
        frames += int((~tie).sum())
        assert np.max(np.abs(ours - ref)[~tie], initial=0.0) < 1e-6, path.name
    assert frames > 5000


def test_real_speech_in_float32_agrees_to_librosas_float32_rounding():
    frames = differing = 0
    for path in _clips():
        x, sr = _read(path)
        ours, ref = _both(x, sr)
        lowest, _ = _cmnd_range(x, sr)
        off = np.abs(ours - ref) > 0.01
        frames, differing = frames + len(ref), differing + int(off.sum())
        assert np.all(lowest[off] >= 0.999), f"{path.name}: a frame with a pitch candidate differs by > 0.01 Hz"
        assert np.max(np.abs(ours - ref)[lowest < 0.999], initial=0.0) < 0.01, path.name
    assert differing <= 0.001 * frames


@pytest.mark.parametrize("sr", RATES)
def test_noise_silence_and_tones_are_librosa(sr):
    rng = np.random.default_rng(sr)
    t = np.arange(sr) / sr
    signals = {
        "noise": 0.1 * rng.standard_normal(sr),
        "faint noise": 1e-5 * rng.standard_normal(sr),
        "silence": np.zeros(sr),
        # 390 Hz at 8 kHz has its period (20.5 samples) at the range's first lag, floor(sr / fmax) = 20.
        **{f"tone {f0}": 0.5 * np.sin(2 * np.pi * f0 * t + 0.3) for f0 in (66.0, 110.0, 220.5, 390.0)},
        "two tones": 0.3 * np.sin(2 * np.pi * 150 * t) + 0.2 * np.sin(2 * np.pi * 450 * t),
    }
    for name, x in signals.items():
        ours, ref = _both(x, sr)
        assert np.max(np.abs(ours - ref)) < 1e-6, name
        ours32, ref32 = _both(x.astype(np.float32), sr)
        assert np.max(np.abs(ours32 - ref32)) < 0.01, name


@pytest.mark.parametrize("sr", (8000, 16000, 44100))
def test_short_inputs_are_librosa(sr):
    rng = np.random.default_rng(1)
    hop, n = _params(sr)["hop_length"], _params(sr)["frame_length"]
    for size in [0, 2, 3, 7, 50, hop - 1, hop, hop + 1, n - 1, n, n + 1]:
        x = 0.1 * rng.standard_normal(size)
        ours, ref = _both(x, sr)
        assert len(ours) == 1 + size // hop
        assert np.max(np.abs(ours - ref)) < 1e-6, size


def test_a_lone_sample_is_a_tie_at_every_lag():
    # One nonzero sample: d(τ) = 2 x² at every lag, so d' = 1 everywhere and every lag is "the minimum"; librosa
    # and this tracker settle the tie by rounding, so only the tie itself is checked, and that the pick is a lag
    # of the allowed range.
    p = _params(16000)
    frame = np.zeros(p["frame_length"])
    frame[p["frame_length"] // 2] = 1e-3
    cmnd = pitch.cumulative_mean_normalised_difference(frame[None], 40, 247)
    np.testing.assert_allclose(cmnd, 1.0, atol=1e-12)
    f0 = pitch.yin(np.array([1e-3]), **p)
    assert F0_MIN <= f0[0] <= F0_MAX


def test_pure_tones_are_found_to_a_fifth_of_a_semitone():
    # The whole-frame difference function overlaps less at long lags, which biases f0 up a little (0.14 semitone
    # at 70 Hz, 0.02 at 392 Hz, as librosa 0.11's): far below the 10-semitone octave-error cut of the teacher.
    sr = 16000
    t = np.arange(sr) / sr
    for f0 in (70.0, 98.0, 147.3, 220.0, 311.1, 392.0):
        track = pitch.yin(np.sin(2 * np.pi * f0 * t), **_params(sr))[10:-10]  # frames that see only the tone
        assert np.max(np.abs(12 * np.log2(track / f0))) < 0.2, f0


def test_uncentred_frames_are_librosa():
    x = 0.3 * np.sin(2 * np.pi * 130 * np.arange(8000) / 16000) + 0.01 * np.random.default_rng(2).standard_normal(8000)
    ours, ref = _both(x, 16000, center=False)
    assert len(ours) == 1 + (8000 - 1024) // 160
    assert np.max(np.abs(ours - ref)) < 1e-6


def test_batches_do_not_change_the_track(monkeypatch):
    x, sr = np.random.default_rng(3).standard_normal(40000), 16000
    whole = pitch.yin(x, **_params(sr))
    monkeypatch.setattr(pitch, "BATCH_FRAMES", 7)
    np.testing.assert_array_equal(pitch.yin(x, **_params(sr)), whole)


@pytest.mark.parametrize(
    ("change", "names"),
    [
        ({"x": np.zeros((2, 100))}, "1-D float"),
        ({"x": np.zeros(100, dtype=np.int16)}, "1-D float"),
        ({"x": np.array([0.0, np.nan])}, "finite"),
        ({"sr": 0}, "sr"),
        ({"fmax": 9000.0}, "fmax"),
        ({"fmin": 500.0}, "fmin"),
        ({"frame_length": 200}, "frame_length"),
        ({"frame_length": 1024.5}, "frame_length"),
        ({"hop_length": 0}, "hop_length"),
        ({"trough_threshold": 0.0}, "trough_threshold"),
        ({"x": np.zeros(10), "center": False}, "frame_length"),
    ],
)
def test_bad_arguments_name_what_to_fix(change, names):
    args = {"x": np.zeros(1000)} | _params(16000) | change
    with pytest.raises(ValueError, match=names):
        pitch.yin(**args)


def test_the_teacher_does_not_import_librosa():
    teacher = Path(pitch.__file__).parent
    for path in teacher.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                assert not any(n.split(".")[0] == "librosa" for n in names), path.name
