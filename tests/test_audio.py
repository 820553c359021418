"""Audio front end: decoding every accepted format, framing without drift, features and typed errors."""

from __future__ import annotations

import csv
import io
import math

import librosa
import numpy as np
import pytest
import soundfile as sf

from shared_data import SHARED
from speechmesh.audio import (
    DEFAULT_MAX_SECONDS,
    MIN_SECONDS,
    N_MELS,
    SAMPLE_RATE,
    TARGET_RMS,
    Audio,
    audio_from_array,
    decode_audio,
    frame_count,
    loudness_envelope,
    loudness_gain,
    mel_basis,
    mel_features,
    resample_16k,
)
from speechmesh.errors import AudioTooLongError, AudioTooShortError, InvalidAudioError

SPEECH = SHARED / "speech"

# (soundfile format, subtype, file suffix): every encoding the service promises to accept.
ENCODINGS = [
    ("WAV", "PCM_16", "wav"),
    ("WAV", "PCM_24", "wav"),
    ("WAV", "PCM_32", "wav"),
    ("WAV", "FLOAT", "wav"),
    ("FLAC", "PCM_16", "flac"),
    ("OGG", "VORBIS", "ogg"),
    ("MP3", "MPEG_LAYER_III", "mp3"),
]
RATES = [8000, 22050, 44100, 48000]


def tone(freq: float, seconds: float, rate: int, amp: float = 0.5) -> np.ndarray:
    t = np.arange(int(round(seconds * rate))) / rate
    return (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)


def encode(x: np.ndarray, rate: int, fmt: str = "WAV", subtype: str = "PCM_16") -> bytes:
    buf = io.BytesIO()
    sf.write(buf, x, rate, format=fmt, subtype=subtype)
    return buf.getvalue()


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2)))


def frame_energy(features: np.ndarray) -> np.ndarray:
    """Total mel power per frame, back from dB."""
    return (10.0 ** (features.astype(np.float64) / 10.0)).sum(axis=1)


def load_manifest() -> dict[str, float]:
    with open(SPEECH / "manifest.tsv", newline="") as fh:
        return {row["file"]: float(row["duration_s"]) for row in csv.DictReader(fh, delimiter="\t")}


# ---------------------------------------------------------------- decoding


@pytest.mark.parametrize("channels", [1, 2])
@pytest.mark.parametrize("rate", RATES)
@pytest.mark.parametrize(("fmt", "subtype", "suffix"), ENCODINGS)
def test_every_format_rate_and_layout_decodes_to_16k_mono(tmp_path, fmt, subtype, suffix, rate, channels):
    x = tone(440.0, 2.37, rate, amp=0.5)
    data = np.stack([x] * channels, axis=1) if channels > 1 else x
    path = tmp_path / f"clip.{suffix}"
    sf.write(path, data, rate, format=fmt, subtype=subtype)

    audio = decode_audio(path)

    assert audio.sample_rate == SAMPLE_RATE
    assert audio.samples.dtype == np.float32 and audio.samples.ndim == 1
    assert audio.duration == pytest.approx(2.37, abs=0.01)
    # The content survives: same level (decoding does not normalise) and the tone is still at 440 Hz.
    assert rms(audio.samples) == pytest.approx(0.5 / math.sqrt(2), rel=0.1)
    spectrum = np.abs(np.fft.rfft(audio.samples))
    peak_hz = np.argmax(spectrum) * SAMPLE_RATE / len(audio.samples)
    assert peak_hz == pytest.approx(440.0, abs=3.0)


def test_bytes_and_path_decode_identically(tmp_path):
    raw = encode(tone(300.0, 1.0, 44100), 44100, "FLAC", "PCM_24")
    path = tmp_path / "clip.flac"
    path.write_bytes(raw)
    from_bytes, from_path = decode_audio(raw), decode_audio(str(path))
    np.testing.assert_array_equal(from_bytes.samples, from_path.samples)
    assert decode_audio(bytearray(raw)).duration == pytest.approx(1.0, abs=1e-3)


def test_stereo_downmix_averages_channels_without_normalising():
    left = tone(500.0, 1.0, 48000, amp=0.5)
    stereo = np.stack([left, np.zeros_like(left)], axis=1)

    decoded = decode_audio(encode(stereo, 48000, "WAV", "FLOAT"))
    from_array = audio_from_array(stereo, 48000)

    for audio in (decoded, from_array):
        assert np.max(np.abs(audio.samples)) == pytest.approx(0.25, rel=0.02)
        assert rms(audio.samples) == pytest.approx(0.25 / math.sqrt(2), rel=0.01)
    # The features do normalise: the quiet downmix is brought up to the target level.
    assert loudness_gain(decoded.samples) == pytest.approx(TARGET_RMS / (0.25 / math.sqrt(2)), rel=0.02)


def test_four_channel_file_downmixes():
    x = tone(700.0, 0.5, 16000, amp=0.8)
    quad = np.stack([x, x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    audio = decode_audio(encode(quad, 16000, "WAV", "PCM_24"))
    assert np.max(np.abs(audio.samples)) == pytest.approx(0.4, rel=0.01)


def test_resampling_keeps_the_band_and_rejects_aliases():
    kept = decode_audio(encode(tone(7000.0, 1.0, 48000, amp=0.5), 48000, "WAV", "FLOAT"))
    # 10 kHz is above the 8 kHz Nyquist of the output; a poor resampler would fold it down to 6 kHz.
    alias = decode_audio(encode(tone(10000.0, 1.0, 48000, amp=0.5), 48000, "WAV", "FLOAT"))
    inner = slice(1600, -1600)  # ignore the filter's edge transients
    assert rms(kept.samples[inner]) == pytest.approx(0.5 / math.sqrt(2), rel=0.02)
    assert rms(alias.samples[inner]) < 0.5 / math.sqrt(2) * 1e-3


@pytest.mark.parametrize(
    ("dtype", "full_scale"),
    [(np.int16, 32767), (np.int32, 2**31 - 1), (np.int8, 127), (np.float64, 0.9), (np.float32, 0.9)],
)
def test_audio_from_array_scales_integer_pcm(dtype, full_scale):
    x = (tone(200.0, 0.5, 16000, amp=1.0).astype(np.float64) * full_scale).astype(dtype)
    audio = audio_from_array(x, 16000)
    info = np.dtype(dtype)
    expected = 0.9 if info.kind == "f" else full_scale / 2 ** (8 * info.itemsize - 1)
    assert np.max(np.abs(audio.samples)) == pytest.approx(expected, rel=1e-3)
    assert audio.samples.dtype == np.float32


def test_audio_from_array_uint8_is_offset_binary():
    x = np.full(1600, 128, dtype=np.uint8)
    x[::2] = 255
    audio = audio_from_array(x, 8000)
    assert audio.duration == pytest.approx(0.2)
    assert 0.45 < float(np.mean(audio.samples)) < 0.55  # half the samples at +1, half at 0


def test_audio_dataclass():
    audio = Audio(np.zeros(8000, dtype=np.float32))
    assert audio.sample_rate == SAMPLE_RATE and audio.duration == 0.5
    with pytest.raises(ValueError, match="float32"):
        Audio(np.zeros(8000, dtype=np.float64))
    # Features of audio kept at another rate are those of its 16 kHz version.
    x = tone(900.0, 1.3, 8000, amp=0.3)
    np.testing.assert_allclose(mel_features(Audio(x, 8000), 30), mel_features(audio_from_array(x, 8000), 30))


# ---------------------------------------------------------------- errors


def test_random_bytes_are_refused_with_the_accepted_formats():
    rng = np.random.default_rng(7)
    for size in (16, 1000, 50_000):
        with pytest.raises(InvalidAudioError) as info:
            decode_audio(rng.bytes(size))
        for name in ("WAV", "FLAC", "OGG", "MP3"):
            assert name in info.value.detail


def test_corrupt_and_truncated_headers_are_refused():
    raw = encode(tone(440.0, 1.0, 16000), 16000)
    with pytest.raises(InvalidAudioError, match="not readable audio or is corrupt"):
        decode_audio(b"XXXX" + raw[4:])  # RIFF magic destroyed
    with pytest.raises(InvalidAudioError, match="corrupt"):
        decode_audio(raw[:30])  # header cut before the data chunk


def test_truncated_flac_stream_is_refused():
    raw = encode(np.random.default_rng(0).uniform(-0.5, 0.5, 16000 * 3).astype(np.float32), 16000, "FLAC", "PCM_16")
    with pytest.raises(InvalidAudioError, match="corrupt"):
        decode_audio(raw[: len(raw) // 2])


def test_unsupported_container_is_refused():
    raw = encode(tone(440.0, 1.0, 16000), 16000, "AU", "PCM_16")
    with pytest.raises(InvalidAudioError, match="not accepted") as info:
        decode_audio(raw)
    assert "FLAC" in info.value.detail


def test_missing_path_is_refused(tmp_path):
    with pytest.raises(InvalidAudioError, match="no audio file"):
        decode_audio(tmp_path / "nope.wav")


def test_empty_inputs_are_too_short(tmp_path):
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    for data in (b"", empty, encode(np.zeros(0, dtype=np.float32), 16000)):
        with pytest.raises(AudioTooShortError, match="at least 0.1 s"):
            decode_audio(data)
    with pytest.raises(AudioTooShortError):
        audio_from_array(np.zeros(0, dtype=np.float32), 16000)


def test_clip_under_the_minimum_is_too_short():
    with pytest.raises(AudioTooShortError) as info:
        decode_audio(encode(tone(440.0, 0.05, 44100), 44100))
    assert "0.050 s" in info.value.detail and f"{MIN_SECONDS:g} s" in info.value.detail
    assert audio_from_array(tone(440.0, MIN_SECONDS, 16000), 16000).duration == pytest.approx(MIN_SECONDS)


def test_clip_over_the_limit_is_too_long():
    raw = encode(np.zeros(121 * 8000, dtype=np.int16), 8000)
    with pytest.raises(AudioTooLongError) as info:
        decode_audio(raw)
    assert "121.00 s" in info.value.detail and f"{DEFAULT_MAX_SECONDS:g} s" in info.value.detail
    assert decode_audio(raw, max_seconds=130).duration == pytest.approx(121.0)

    short = encode(np.zeros(11 * 8000, dtype=np.int16), 8000)
    with pytest.raises(AudioTooLongError, match=r"11.00 s long, over the limit of 10 s"):
        decode_audio(short, max_seconds=10)
    with pytest.raises(AudioTooLongError, match="limit of 10 s"):
        audio_from_array(np.zeros(11 * 8000, dtype=np.int16), 8000, max_seconds=10)


def test_duration_limit_is_checked_from_the_header_before_decoding():
    # The header says 121 s but half the stream is missing: decoding would fail, the header check does not decode.
    raw = encode(np.zeros(121 * 16000, dtype=np.float32), 16000, "FLAC", "PCM_16")
    with pytest.raises(AudioTooLongError, match="121.00 s"):
        decode_audio(raw[: len(raw) // 2])


def test_non_finite_samples_are_refused():
    x = tone(440.0, 1.0, 16000)
    x[100] = np.nan
    with pytest.raises(InvalidAudioError, match="NaN or infinite"):
        decode_audio(encode(x, 16000, "WAV", "FLOAT"))
    x[100] = np.inf
    with pytest.raises(InvalidAudioError, match="finite"):
        audio_from_array(x, 16000)


@pytest.mark.parametrize(
    ("samples", "rate", "message"),
    [
        (np.zeros((2, 16000), dtype=np.float32), 16000, "transpose"),
        (np.zeros((100, 2, 2), dtype=np.float32), 16000, "shape"),
        (np.zeros(16000, dtype=np.int64), 16000, "dtype int64"),
        (np.zeros(16000, dtype=np.float32), 0, "sample rate 0 Hz"),
        (np.zeros(16000, dtype=np.float32), 16000.5, "integer"),
    ],
)
def test_audio_from_array_refuses_bad_arrays(samples, rate, message):
    with pytest.raises(InvalidAudioError, match=message):
        audio_from_array(samples, rate)


# ---------------------------------------------------------------- framing


@pytest.mark.parametrize("fps", [25.0, 30.0, 60.0])
@pytest.mark.parametrize("seconds", [0.1, 1.0, 2.37, 7.1])
def test_one_vector_per_frame(fps, seconds):
    audio = audio_from_array(tone(440.0, seconds, 16000), 16000)
    expected = round(seconds * fps)
    assert frame_count(audio.duration, fps) == expected
    features = mel_features(audio, fps)
    assert features.shape == (expected, N_MELS) and features.dtype == np.float32
    assert loudness_envelope(audio, fps).shape == (expected,)


def test_frame_count_rounds_and_is_at_least_one():
    assert frame_count(2.37, 30) == 71
    assert frame_count(7.1, 60) == 426
    assert frame_count(0.0, 25) == 1
    assert frame_count(0.01, 25) == 1
    assert frame_count(0.1, 25) == 2  # Python's round: ties to even, like round(duration * fps) anywhere else
    assert frame_count(0.14, 25) == 4
    with pytest.raises(ValueError):
        frame_count(1.0, 0)


@pytest.mark.parametrize("fps", [25.0, 30.0, 60.0])
def test_click_lands_in_its_frame_without_drift(fps):
    def peak_frame(click_s: float) -> int:
        x = np.zeros(int(7.1 * SAMPLE_RATE), dtype=np.float32)
        x[int(round(click_s * SAMPLE_RATE))] = 0.9
        return int(np.argmax(frame_energy(mel_features(audio_from_array(x, SAMPLE_RATE), fps))))

    assert abs(peak_frame(5.0) - round(5.0 * fps)) <= 1
    # A click in the middle of frame k must land in k exactly, early and late in the clip (a truncated
    # hop of 266 samples at 60 fps would be ~1.5 frames late by 7 s).
    n = frame_count(7.1, fps)
    for k in (3, n // 2, n - 3):
        assert peak_frame((k + 0.5) / fps) == k


@pytest.mark.parametrize("freq", [250.0, 1000.0, 3000.0])
def test_sine_energy_is_in_its_mel_band(freq):
    features = mel_features(audio_from_array(tone(freq, 1.0, 16000, amp=0.3), 16000)).mean(axis=0)
    centres = librosa.mel_frequencies(n_mels=N_MELS + 2, fmin=0.0, fmax=SAMPLE_RATE / 2)[1:-1]
    band = int(np.argmin(np.abs(centres - freq)))
    assert abs(int(np.argmax(features)) - band) <= 1
    far = np.abs(np.arange(N_MELS) - band) > 20
    assert features[band] - features[far].max() > 40.0


def librosa_mel_features(audio: Audio, fps: float) -> np.ndarray:
    """mel_features as it was computed with librosa before the numpy front end: the reference the models know."""
    from speechmesh.audio import DB_AMIN, FINE_HOP, FINE_WIN, N_FFT, pool_fine_frames

    x = audio.samples * np.float32(loudness_gain(audio.samples))
    duration = audio.duration
    if len(x) < N_FFT:
        x = np.pad(x, (0, N_FFT - len(x)))
    spec = np.abs(librosa.stft(x, n_fft=N_FFT, hop_length=FINE_HOP, win_length=FINE_WIN, window="hann", center=True))
    basis = librosa.filters.mel(sr=SAMPLE_RATE, n_fft=N_FFT, n_mels=N_MELS, fmin=0.0, fmax=SAMPLE_RATE / 2)
    fine = (basis.astype(np.float64) @ (spec.astype(np.float64) ** 2)).T
    pooled = pool_fine_frames(fine, duration, fps)
    return librosa.power_to_db(pooled, ref=1.0, amin=DB_AMIN, top_db=None).astype(np.float32)


def _reference_clips() -> list[tuple[str, Audio]]:
    rng = np.random.default_rng(7)
    clips = [(path.name, decode_audio(path)) for path in sorted(SPEECH.glob("*.wav"))]
    assert len(clips) >= 8, f"the real clips are missing from {SPEECH}"
    for name, n, scale in [("noise", 16000, 0.3), ("loud noise", 8000, 1.0), ("quiet noise", 24000, 1e-4),
                           ("short", 1601, 0.5), ("under one fft", 900, 0.5), ("odd length", 16001, 0.1)]:  # fmt: skip
        clips.append((name, Audio((rng.standard_normal(n) * scale).astype(np.float32))))
    clips.append(("silence", Audio(np.zeros(16000, np.float32))))
    clips.append(("tone", audio_from_array(tone(440.0, 1.3, 16000), 16000)))
    return clips


@pytest.mark.parametrize("fps", [25.0, 30.0, 60.0])
def test_numpy_mel_matches_librosa_on_real_speech_noise_silence_and_short_clips(fps):
    """The numpy STFT, filterbank and dB give what librosa gave (the features the bundled models learnt from)."""
    for name, audio in _reference_clips():
        ours, ref = mel_features(audio, fps), librosa_mel_features(audio, fps)
        assert ours.shape == ref.shape, name
        assert np.abs(ours - ref).max() <= 1e-4, (name, float(np.abs(ours - ref).max()))


def test_mel_basis_matches_librosa_slaney_filterbank():
    for n_mels in (1, 40, 80, N_MELS):
        ref = librosa.filters.mel(sr=SAMPLE_RATE, n_fft=1024, n_mels=n_mels, fmin=0.0, fmax=SAMPLE_RATE / 2)
        np.testing.assert_allclose(mel_basis(n_mels), ref, rtol=1e-6, atol=1e-9)
        assert mel_basis(n_mels).shape == (n_mels, 513)


@pytest.mark.parametrize("rate", [8000, 11025, 22050, 44100, 48000, 96000, 16001, 7999])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_resampling_is_bit_equal_to_librosa_soxr_hq(rate, dtype):
    rng = np.random.default_rng(rate)
    for n in (100, 4410, rate + 7):
        x = rng.standard_normal(n).astype(dtype)
        ours = resample_16k(x, rate)
        ref = librosa.resample(x, orig_sr=rate, target_sr=SAMPLE_RATE, res_type="soxr_hq")
        assert ours.dtype == ref.dtype and ours.shape == ref.shape
        assert np.array_equal(ours, ref), (rate, n)


def test_silence_is_valid_and_finite():
    audio = decode_audio(encode(np.zeros(16000, dtype=np.int16), 16000))
    features = mel_features(audio, 30)
    assert features.shape == (30, N_MELS)
    assert np.all(features == -100.0)  # fixed floor: 10 log10(amin)
    assert np.all(loudness_envelope(audio, 30) == 0.0)

    # Near-silence (dither at -90 dBFS) is boosted by at most 24 dB and stays far below speech.
    dither = np.random.default_rng(1).standard_normal(16000).astype(np.float32) * 10 ** (-90 / 20)
    quiet = mel_features(audio_from_array(dither, 16000))
    assert np.isfinite(quiet).all() and quiet.max() < -40.0


def test_features_do_not_depend_on_recording_gain():
    speech = decode_audio(SPEECH / "librivox_sense_sensibility_0880.wav")
    reference = mel_features(speech, 25)

    quieter = audio_from_array(speech.samples * np.float32(10 ** (-20 / 20)), SAMPLE_RATE)
    np.testing.assert_allclose(mel_features(quieter, 25), reference, atol=0.01)

    # Re-recorded at -20 dB in 16-bit PCM: quantisation noise only touches the quietest bins.
    pcm = np.round(speech.samples * 10 ** (-20 / 20) * 32767).astype(np.int16)
    requantised = mel_features(decode_audio(encode(pcm, SAMPLE_RATE)), 25)
    diff = np.abs(requantised - reference)
    assert diff.mean() < 1.0
    assert diff[reference > -40.0].max() < 1.0


def test_fixed_reference_keeps_a_frame_independent_of_the_rest_of_the_clip():
    # The same quiet tone, alone or next to a loud burst: the loudness gain differs, but only by that gain,
    # because the dB reference is fixed rather than the clip's maximum.
    quiet = tone(600.0, 1.0, 16000, amp=0.05)
    loud = tone(600.0, 1.0, 16000, amp=0.5)
    alone = mel_features(audio_from_array(quiet, 16000))
    both_audio = audio_from_array(np.concatenate([quiet, loud]), 16000)
    both = mel_features(both_audio)[:25]
    gain_db = 20 * np.log10(loudness_gain(both_audio.samples) / loudness_gain(quiet))
    band = int(np.argmax(alone.mean(axis=0)))
    np.testing.assert_allclose(both[2:-2, band] - alone[2:-2, band], gain_db, atol=0.05)


def test_loudness_envelope_follows_a_tone_burst():
    x = np.zeros(2 * 16000, dtype=np.float32)
    x[8000:24000] = tone(400.0, 1.0, 16000, amp=0.2)  # 0.5 s to 1.5 s
    audio = audio_from_array(x, 16000)
    env = loudness_envelope(audio, 25)
    centres = (np.arange(50) + 0.5) / 25
    inside = (centres > 0.52) & (centres < 1.48)
    outside = (centres < 0.48) | (centres > 1.52)
    # Only the burst is active, so normalisation brings it to the target RMS.
    np.testing.assert_allclose(env[inside], TARGET_RMS, rtol=0.02)
    assert np.all(env[outside] == 0.0)
    np.testing.assert_allclose(loudness_envelope(audio_from_array(x * 0.1, 16000), 25), env, rtol=1e-4)


def test_real_clips_decode_to_their_manifest_durations():
    manifest = load_manifest()
    assert len(manifest) == 8
    for name, duration in manifest.items():
        audio = decode_audio(SPEECH / name)
        assert audio.sample_rate == SAMPLE_RATE
        assert audio.duration == pytest.approx(duration, abs=0.01), name
        features = mel_features(audio, 30)
        assert features.shape == (frame_count(audio.duration, 30), N_MELS)
        assert np.isfinite(features).all()
        assert np.percentile(features.max(axis=1), 90) > -20.0, name  # speech, not silence
