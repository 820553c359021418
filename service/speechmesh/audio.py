"""Audio front end: decode any common audio file to 16 kHz mono float32, and turn it into per-frame features.

Decoding (``decode_audio``, ``audio_from_array``) accepts WAV (16/24/32-bit integer or float), FLAC,
OGG/Vorbis (and Opus), MP3 and AIFF at any sample rate and channel count. Channels are averaged to
mono and the signal is resampled to 16 kHz with soxr's HQ filter (``resample_16k``). Decoding never changes
the loudness: the samples are the file's, only downmixed and resampled. The duration limit is
checked from the file header before the samples are decoded, so an overlong upload is refused
without decoding it; the read is also capped at the limit in case the header lies, and is
downmixed block by block so memory follows the mono signal, not the header's channel count.

Features (``mel_features``), as in Fan et al. 2022 §4.2.1: a 128-band mel power spectrogram in dB, one
vector per animation frame. Choices:

* Loudness: before the mel the waveform is scaled so that its *active* RMS is ``TARGET_RMS``
  (-26 dBFS, the conventional active speech level of ITU-T P.56). "Active" means the 50 ms blocks
  whose power is within ``ACTIVE_GATE_DB`` of the clip's mean block power, so pauses do not lower
  the estimate, and the gate is relative, so the gain exactly cancels a recording's gain. The
  measured level is floored at ``MIN_ACTIVE_RMS`` (-50 dBFS): near-silence is boosted by at most
  24 dB and stays near-silence, pure silence stays zero, and nothing divides by zero.
* Frame rate without drift: 16000 / fps is not an integer at 30 or 60 fps, so instead of an STFT
  hop of 16000 / fps the mel power is computed at a fixed fine hop of 10 ms with a 25 ms Hann
  window (``n_fft`` 1024 so that all 128 bands receive FFT bins). Fine frame *j* is centred at
  ``j * 10 ms`` and stands for the interval ``[(j - 0.5) * 10 ms, (j + 0.5) * 10 ms)``. Animation
  frame *i* covers ``[i / fps, (i + 1) / fps)`` and gets the time-weighted mean *power* of the fine
  intervals it overlaps (clipped to the audio), which is then converted to dB. Every frame boundary
  is computed from its index, so no error accumulates, and any fps works.
* dB with a fixed reference, ``10 log10(max(power, 1e-10))``, so a frame's value does not depend on the
  loudest moment of its clip. Digital silence maps to -100 dB.
* The STFT, the Slaney mel filterbank and the dB are plain numpy, written to give librosa's
  ``stft(center=True)``, ``filters.mel(htk=False, norm="slaney")`` and ``power_to_db`` (what the models were
  trained on) to within 1e-4 dB (tests/test_audio.py compares them): librosa's first call compiles numba
  kernels and imports scipy.signal, seconds a cold process would spend on every request path.
* The frame count is ``frame_count(duration, fps)``: Python's round(duration * fps) (ties to even), >= 1.

``loudness_envelope`` gives, per frame, the RMS of the same loudness-normalised waveform in a 40 ms
window centred on the frame's interval, for lip-sync metrics.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import soundfile as sf

from speechmesh.errors import AudioTooLongError, AudioTooShortError, InvalidAudioError

SAMPLE_RATE: int = 16000
N_MELS: int = 128
DEFAULT_MAX_SECONDS: float = 120.0
MIN_SECONDS: float = 0.1

TARGET_RMS: float = 10 ** (-26 / 20)
MIN_ACTIVE_RMS: float = 10 ** (-50 / 20)
ACTIVE_GATE_DB: float = 16.0
LOUDNESS_BLOCK_S: float = 0.05

FINE_HOP: int = 160  # 10 ms at 16 kHz
FINE_WIN: int = 400  # 25 ms at 16 kHz
N_FFT: int = 1024
DB_AMIN: float = 1e-10

ACCEPTED_FORMATS_TEXT = "WAV (16/24/32-bit integer or float), FLAC, OGG/Vorbis, MP3 (also AIFF and OGG/Opus)"
# libsndfile major formats we let through; anything else it can parse is refused to keep the surface small.
_ACCEPTED_SF_FORMATS = frozenset({"WAV", "WAVEX", "RF64", "W64", "FLAC", "OGG", "MP3", "AIFF"})
_MIN_RATE, _MAX_RATE = 1000, 768000
# libsndfile reports an unknown length as a huge count; such a header says nothing about the duration.
_UNKNOWN_FRAMES = 2**62
_READ_BLOCK = 1 << 16  # frames per read while decoding


@dataclass(frozen=True, eq=False)
class Audio:
    """Mono float32 audio, normally at SAMPLE_RATE, as decoded (loudness untouched)."""

    samples: np.ndarray
    sample_rate: int = SAMPLE_RATE

    def __post_init__(self) -> None:
        if not isinstance(self.samples, np.ndarray) or self.samples.ndim != 1 or self.samples.dtype != np.float32:
            raise ValueError("Audio.samples must be a 1-D float32 numpy array; use audio_from_array to convert")
        if int(self.sample_rate) != self.sample_rate or self.sample_rate <= 0:
            raise ValueError(f"Audio.sample_rate must be a positive integer, got {self.sample_rate!r}")

    @property
    def duration(self) -> float:
        """Length in seconds."""
        return len(self.samples) / self.sample_rate


# ---------------------------------------------------------------- decoding


def decode_audio(data: bytes | str | os.PathLike, *, max_seconds: float = DEFAULT_MAX_SECONDS) -> Audio:
    """Decode an audio file (its bytes, or a path) to 16 kHz mono float32 without changing its loudness.

    Raises InvalidAudioError (not audio, corrupt, unsupported, NaN/inf samples), AudioTooShortError
    (empty or under MIN_SECONDS) and AudioTooLongError (over ``max_seconds``, checked from the header first).
    """
    _check_limit(max_seconds)
    source, name = _open_source(data)
    try:
        with sf.SoundFile(source) as f:
            if f.format not in _ACCEPTED_SF_FORMATS:
                raise InvalidAudioError(
                    f"{name} is {f.format_info} audio, which is not accepted; convert it to one of: "
                    f"{ACCEPTED_FORMATS_TEXT}"
                )
            rate = int(f.samplerate)
            _check_rate(rate)
            if 0 < f.frames < _UNKNOWN_FRAMES:
                _check_not_too_long(f.frames / rate, max_seconds)
            mono = _read_mono(f, max_seconds)
    except (sf.SoundFileError, RuntimeError) as exc:
        raise InvalidAudioError(
            f"{name} is not readable audio or is corrupt ({_short_reason(exc)}); send a complete file in one of: "
            f"{ACCEPTED_FORMATS_TEXT}"
        ) from exc
    return _finish(mono, rate, max_seconds)


def audio_from_array(samples: np.ndarray, sample_rate: int, *, max_seconds: float = DEFAULT_MAX_SECONDS) -> Audio:
    """Build Audio from a (T,) or (T, C) array of int16/int32/int8/uint8 PCM or float samples.

    Integers are scaled to [-1, 1); floats are taken as is. The same checks as decode_audio apply.
    """
    _check_limit(max_seconds)
    arr = np.asarray(samples)
    if arr.ndim not in (1, 2):
        raise InvalidAudioError(f"audio array must have shape (T,) or (T, channels), got shape {arr.shape}")
    if arr.ndim == 2 and arr.shape[1] > 64 and arr.shape[0] <= 64:
        raise InvalidAudioError(
            f"audio array has shape {arr.shape}, which looks like (channels, T); pass it as (T, channels) (transpose)"
        )
    if isinstance(sample_rate, bool) or not isinstance(sample_rate, (int, np.integer)):
        raise InvalidAudioError(f"sample_rate must be an integer number of Hz, got {sample_rate!r}")
    rate = int(sample_rate)
    _check_rate(rate)
    if arr.size == 0:
        raise AudioTooShortError(f"the audio holds no samples; send at least {MIN_SECONDS:g} s of audio")
    _check_not_too_long(len(arr) / rate, max_seconds)
    frames = _pcm_to_float(arr)
    return _finish(_downmix(frames[:, None] if frames.ndim == 1 else frames), rate, max_seconds)


def _open_source(data: bytes | str | os.PathLike) -> tuple[io.BytesIO | str, str]:
    """Return something SoundFile can open and a name for messages; refuse missing and empty input."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        raw = bytes(data)
        if not raw:
            raise AudioTooShortError(f"the audio is empty (0 bytes); send at least {MIN_SECONDS:g} s of audio")
        return io.BytesIO(raw), "the uploaded data"
    if isinstance(data, (str, os.PathLike)):
        path = Path(data)
        if not path.is_file():
            raise InvalidAudioError(f"no audio file at {str(path)!r}; check the path")
        if path.stat().st_size == 0:
            raise AudioTooShortError(f"{str(path)!r} is empty (0 bytes); send at least {MIN_SECONDS:g} s of audio")
        return str(path), repr(str(path))
    raise InvalidAudioError(f"audio must be given as bytes or a file path, got {type(data).__name__}")


def _pcm_to_float(arr: np.ndarray) -> np.ndarray:
    """Integer PCM to float32 in [-1, 1); float arrays to float32."""
    kind, size = arr.dtype.kind, arr.dtype.itemsize
    if kind == "f":
        return arr.astype(np.float32, copy=False)
    if kind == "i" and size in (1, 2, 4):
        return (arr.astype(np.float64) / float(2 ** (8 * size - 1))).astype(np.float32)
    if kind == "u" and size == 1:
        return ((arr.astype(np.float64) - 128.0) / 128.0).astype(np.float32)
    raise InvalidAudioError(
        f"audio samples of dtype {arr.dtype} are not accepted; use int16, int32, int8, uint8, float32 or float64"
    )


def _read_mono(f: sf.SoundFile, max_seconds: float) -> np.ndarray:
    """Read and downmix block by block, stopping just past the limit.

    Memory stays proportional to the mono signal actually present, whatever the header claims about
    length or channel count (a FLAC of many-channel silence compresses to almost nothing).
    """
    cap = math.inf if math.isinf(max_seconds) else _limit_frames(max_seconds, int(f.samplerate)) + 1
    parts, total = [], 0
    while total < cap:
        want = int(min(_READ_BLOCK, cap - total))
        block = f.read(frames=want, dtype="float32", always_2d=True)
        if len(block) == 0:
            break
        parts.append(_downmix(block))
        total += len(block)
    if total >= cap:  # the header understated the length (or had none)
        raise AudioTooLongError(
            f"the audio is longer than the limit of {max_seconds:g} s; "
            f"trim it or split it into parts of at most {max_seconds:g} s"
        )
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.float32)


def _downmix(frames: np.ndarray) -> np.ndarray:
    """(T, C) float32 to (T,) float32 by averaging channels; refuses NaN and infinity."""
    if not np.isfinite(frames).all():
        bad = int(np.count_nonzero(~np.isfinite(frames)))
        raise InvalidAudioError(f"the audio holds {bad} NaN or infinite samples; send finite sample values only")
    if frames.shape[1] == 1:
        return frames[:, 0]
    return frames.mean(axis=1, dtype=np.float32)


def _finish(mono: np.ndarray, rate: int, max_seconds: float) -> Audio:
    """Duration checks shared by both entry points, then resampling to SAMPLE_RATE."""
    if len(mono) == 0:
        raise AudioTooShortError(f"the audio holds no samples; send at least {MIN_SECONDS:g} s of audio")
    duration = len(mono) / rate
    _check_not_too_long(duration, max_seconds)
    if duration < MIN_SECONDS:
        raise AudioTooShortError(
            f"the audio is {duration:.3f} s long; send at least {MIN_SECONDS:g} s of audio (pad it with silence if needed)"
        )
    return Audio(_resample(np.ascontiguousarray(mono, dtype=np.float32), rate), SAMPLE_RATE)


def _resample(samples: np.ndarray, rate: int) -> np.ndarray:
    return np.ascontiguousarray(resample_16k(samples, rate), dtype=np.float32)


def resample_16k(samples: np.ndarray, rate: int) -> np.ndarray:
    """``samples`` (1-D, float32 or float64) at ``rate`` Hz resampled to SAMPLE_RATE, in the same dtype.

    soxr's HQ filter, cut or zero-padded to ceil(n * 16000 / rate) samples: the same samples, bit for bit, as
    ``librosa.resample(..., res_type="soxr_hq")``, which the models' training data went through.
    """
    import soxr  # a small C extension; imported here so that only resampling requests load it

    x = np.asarray(samples)
    if int(rate) == SAMPLE_RATE:
        return x
    n_out = int(math.ceil(len(x) * (SAMPLE_RATE / float(rate))))
    y = soxr.resample(x, int(rate), SAMPLE_RATE, quality="HQ")
    if len(y) > n_out:
        y = y[:n_out]
    elif len(y) < n_out:
        y = np.pad(y, (0, n_out - len(y)))
    return y.astype(x.dtype, copy=False)


def _check_limit(max_seconds: float) -> None:
    if not (max_seconds > 0):  # also refuses NaN
        raise ValueError(f"max_seconds must be positive, got {max_seconds!r}")


def _check_rate(rate: int) -> None:
    if not _MIN_RATE <= rate <= _MAX_RATE:
        raise InvalidAudioError(
            f"sample rate {rate} Hz is not supported; use a rate between {_MIN_RATE} and {_MAX_RATE} Hz"
        )


def _limit_frames(max_seconds: float, rate: int) -> int:
    return int(math.floor(max_seconds * rate + 1e-6))


def _check_not_too_long(duration: float, max_seconds: float) -> None:
    if duration > max_seconds + 1e-9:
        raise AudioTooLongError(
            f"the audio is {duration:.2f} s long, over the limit of {max_seconds:g} s; "
            f"trim it or split it into parts of at most {max_seconds:g} s"
        )


def _short_reason(exc: Exception) -> str:
    # libsndfile messages start with "Error opening <_io.BytesIO object at 0x...>: "; keep the reason only.
    text = str(exc)
    return text.split(": ", 1)[1] if text.startswith("Error opening") and ": " in text else text


# ---------------------------------------------------------------- framing and features


def frame_count(duration_s: float, fps: float) -> int:
    """Number of animation frames for ``duration_s`` seconds at ``fps``: round(duration * fps), at least 1."""
    _check_fps(fps)
    if not (duration_s >= 0) or math.isinf(duration_s):
        raise ValueError(f"duration_s must be a finite number >= 0, got {duration_s!r}")
    return max(1, round(duration_s * fps))


def loudness_gain(samples: np.ndarray) -> float:
    """Gain that brings the active RMS of ``samples`` (16 kHz mono) to TARGET_RMS; see the module docstring."""
    x = np.asarray(samples, dtype=np.float64)
    block = int(round(LOUDNESS_BLOCK_S * SAMPLE_RATE))
    n_blocks = max(1, len(x) // block)
    usable = x[: n_blocks * block] if len(x) >= block else x
    powers = (usable.reshape(n_blocks, -1) ** 2).mean(axis=1)
    powers = powers[powers > 1e-12]  # blocks of digital zero (below -120 dBFS) are not activity
    if powers.size == 0:
        return 1.0
    active = powers[powers >= powers.mean() * 10 ** (-ACTIVE_GATE_DB / 10)]
    level = math.sqrt(float(active.mean()))
    return TARGET_RMS / max(level, MIN_ACTIVE_RMS)


def mel_features(audio: Audio, fps: float = 25.0, n_mels: int = N_MELS) -> np.ndarray:
    """Loudness-normalised mel power spectrogram in dB, shape (frame_count(duration, fps), n_mels), float32."""
    _check_fps(fps)
    if isinstance(n_mels, bool) or not isinstance(n_mels, (int, np.integer)) or n_mels <= 0:
        raise ValueError(f"n_mels must be a positive integer, got {n_mels!r}")
    x = _model_rate_samples(audio)
    duration = len(x) / SAMPLE_RATE
    x = x * np.float32(loudness_gain(x))
    if len(x) < N_FFT:  # only for hand-built Audio under 64 ms; trailing zeros lie outside every frame's interval
        x = np.pad(x, (0, N_FFT - len(x)))
    fine = fine_mel_power(x, mel_basis(int(n_mels)))
    pooled = pool_fine_frames(fine, duration, fps)
    return power_to_db(pooled).astype(np.float32)


def loudness_envelope(audio: Audio, fps: float = 25.0, window_s: float = 0.04) -> np.ndarray:
    """RMS of the loudness-normalised waveform in a ``window_s`` window centred on each frame, shape (frame_count,).

    Frame i is centred at (i + 0.5) / fps, the middle of the interval its mel vector pools. The same gain as
    mel_features is applied, so thresholds on the envelope do not depend on the recording level. Windows that
    reach past either end average only the samples that exist.
    """
    _check_fps(fps)
    if not (window_s > 0) or math.isinf(window_s):
        raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
    x = _model_rate_samples(audio).astype(np.float64)
    x *= loudness_gain(x)
    n_frames = frame_count(len(x) / SAMPLE_RATE, fps)
    width = max(1, int(round(window_s * SAMPLE_RATE)))
    centres = np.floor((np.arange(n_frames) + 0.5) / fps * SAMPLE_RATE + 0.5).astype(np.int64)
    starts = np.clip(centres - width // 2, 0, len(x))
    ends = np.clip(centres - width // 2 + width, 0, len(x))
    sq = np.concatenate([x**2, np.zeros(width)])  # padding lets every window be gathered with one shape
    windows = np.lib.stride_tricks.sliding_window_view(sq, width)[starts]
    valid = np.arange(width)[None, :] < (ends - starts)[:, None]
    counts = np.maximum(ends - starts, 1)
    return np.sqrt((windows * valid).sum(axis=1) / counts).astype(np.float32)


def _check_fps(fps: float) -> None:
    if not (fps > 0) or math.isinf(fps):
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")


def _model_rate_samples(audio: Audio) -> np.ndarray:
    if audio.sample_rate == SAMPLE_RATE:
        return audio.samples
    return _resample(audio.samples, int(audio.sample_rate))


_STFT_BLOCK = 2048  # fine frames per FFT call: bounds the temporary complex spectrum to ~16 MB for any clip


def fine_mel_power(x: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Mel power of every fine frame, (1 + len(x) // FINE_HOP, n_mels) float64.

    Frame j is the ``fine_window()`` applied to ``x[160 j - 512 : 160 j + 512]`` with zeros outside the signal
    (librosa's ``stft(center=True, pad_mode="constant")``), its power spectrum taken in float64.
    """
    half = N_FFT // 2
    padded = np.pad(np.asarray(x, dtype=np.float32), (half, half))
    frames = np.lib.stride_tricks.sliding_window_view(padded, N_FFT)[::FINE_HOP]
    out = np.empty((len(frames), basis.shape[0]), np.float64)
    for a in range(0, len(frames), _STFT_BLOCK):
        out[a : a + _STFT_BLOCK] = frames_mel_power(frames[a : a + _STFT_BLOCK], basis)
    return out


def frames_mel_power(frames: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Mel power (F, n_mels) float64 of F sample frames (F, N_FFT) under ``fine_window()``: the one formula that
    ``fine_mel_power`` and the streaming front end share, so streamed and offline mels are the same numbers."""
    spec = np.fft.rfft(frames * fine_window(), axis=1)
    return (spec.real**2 + spec.imag**2) @ basis.T


def power_to_db(power: np.ndarray) -> np.ndarray:
    """Power in dB against a fixed reference of 1, floored at DB_AMIN (-100 dB)."""
    return 10.0 * np.log10(np.maximum(DB_AMIN, power))


@lru_cache(maxsize=1)
def fine_window() -> np.ndarray:
    """The fine STFT's window: a periodic Hann of FINE_WIN samples centred in N_FFT zeros (float64, read-only)."""
    n = np.arange(FINE_WIN)
    hann = 0.5 - 0.5 * np.cos(2.0 * np.pi * n / FINE_WIN)
    left = (N_FFT - FINE_WIN) // 2
    window = np.zeros(N_FFT)
    window[left : left + FINE_WIN] = hann
    window.setflags(write=False)
    return window


def _hz_to_mel(hz: np.ndarray) -> np.ndarray:
    """Slaney's mel scale (Auditory Toolbox): linear, 200/3 Hz per mel, up to 1 kHz (mel 15), logarithmic above."""
    hz = np.asarray(hz, dtype=np.float64)
    log_step = math.log(6.4) / 27.0
    linear = hz / (200.0 / 3.0)
    return np.where(hz >= 1000.0, 15.0 + np.log(np.maximum(hz, 1e-10) / 1000.0) / log_step, linear)


def _mel_to_hz(mel: np.ndarray) -> np.ndarray:
    mel = np.asarray(mel, dtype=np.float64)
    log_step = math.log(6.4) / 27.0
    return np.where(mel >= 15.0, 1000.0 * np.exp(log_step * (mel - 15.0)), mel * (200.0 / 3.0))


def _mel_edges(n_mels: int) -> np.ndarray:
    """The n_mels + 2 band edges in Hz of ``mel_basis``: evenly spaced on Slaney's mel scale, 0 Hz to Nyquist."""
    return _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(SAMPLE_RATE / 2), n_mels + 2))


def mel_centres(n_mels: int = N_MELS) -> np.ndarray:
    """Centre frequency in Hz of each band of ``mel_basis(n_mels)``."""
    return _mel_edges(n_mels)[1:-1]


@lru_cache(maxsize=8)
def mel_basis(n_mels: int) -> np.ndarray:
    """The mel filterbank (n_mels × N_FFT/2+1) that mel_features uses, float64 (read-only).

    Triangles on Slaney's mel scale from 0 Hz to Nyquist, each of unit area (Slaney normalisation: height
    2 / its width in Hz), over the FFT bins' frequencies. The weights are rounded to float32, as the filterbank
    the models were trained with was (librosa's default dtype).
    """
    edges = _mel_edges(n_mels)
    freqs = np.arange(N_FFT // 2 + 1) * (SAMPLE_RATE / N_FFT)
    lo, centre, hi = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    rising = (freqs[None, :] - lo) / (centre - lo)
    falling = (hi - freqs[None, :]) / (hi - centre)
    weights = np.maximum(0.0, np.minimum(rising, falling)) * (2.0 / (hi - lo))
    basis = weights.astype(np.float32).astype(np.float64)
    basis.setflags(write=False)
    return basis


def pool_fine_frames(fine: np.ndarray, duration: float, fps: float, first: int = 0,
                     stop: int | None = None) -> np.ndarray:  # fmt: skip
    """Time-weighted mean of fine-hop power over each animation frame's interval [i/fps, (i+1)/fps), for frames
    [first, stop) (default: all of the clip's; streaming pools the frames that have just become final).

    Fine frame j stands for [(j - 0.5) h, (j + 0.5) h). Weights are exact overlaps, computed per frame
    from its index, so there is no accumulated drift; intervals are clipped to the audio's extent.
    """
    hop_s = FINE_HOP / SAMPLE_RATE
    n_fine = fine.shape[0]
    end = min(duration, (n_fine - 0.5) * hop_s)
    idx = np.arange(first, frame_count(duration, fps) if stop is None else stop)
    lo = np.minimum(idx / fps, end)
    hi = np.minimum((idx + 1) / fps, end)
    first = np.clip(np.floor(lo / hop_s + 0.5).astype(np.int64), 0, n_fine - 1)
    span = int(math.ceil(1.0 / (fps * hop_s))) + 2
    cells = first[:, None] + np.arange(span)[None, :]
    cell_lo = (cells - 0.5) * hop_s
    weights = np.clip(np.minimum(hi[:, None], cell_lo + hop_s) - np.maximum(lo[:, None], cell_lo), 0.0, None)
    weights[cells >= n_fine] = 0.0
    total = weights.sum(axis=1)
    # A frame that starts at or past the end of the audio (possible only above 100 fps) takes its nearest fine frame.
    empty = total <= 0
    weights[empty, 0] = 1.0
    total[empty] = 1.0
    cells = np.minimum(cells, n_fine - 1)
    return np.einsum("ij,ijk->ik", weights / total[:, None], fine[cells])
