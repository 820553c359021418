"""Windowed streaming inference: audio (and words) arrive in pieces, frames leave as soon as they are final.

The network is bidirectional (its decoder is two BiLSTMs), so a frame depends on audio after it. A stream runs
the model on a window that covers ``[first frame not yet sent − left context, newest complete frame]`` and keeps
only the frames that have at least ``lookahead`` seconds of audio after them; those are sent and never change.
At the end of the stream the rest are computed with the whole tail. So the latency of a frame is the lookahead
plus the compute, and a streamed frame differs from the offline result only through what the window cannot see:
audio more than ``lookahead`` ahead (the backward LSTMs), audio more than the left context behind (the forward
LSTMs start from zero state), the loudness gain (offline: measured over the whole clip; streamed: over the audio so
far) and word vectors (contextual: embedded with the words known so far). docs/streaming.md gives the numbers.

The front end is incremental and exact: the 10 ms STFT frames, their mel power and the per-frame pooling are those
of ``audio.mel_features`` (tests compare them), each computed once, when the first window that reads it runs (one
FFT call per window rather than per chunk), so a window costs little beyond the model.
Word vectors are computed once per list of known words, not per window.

Everything here is single-threaded state without I/O; the gRPC server drives it and runs the model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .audio import (
    ACTIVE_GATE_DB,
    FINE_HOP,
    LOUDNESS_BLOCK_S,
    MIN_ACTIVE_RMS,
    MIN_SECONDS,
    N_FFT,
    N_MELS,
    SAMPLE_RATE,
    TARGET_RMS,
    Audio,
    frame_count,
    frames_mel_power,
    mel_basis,
    pool_fine_frames,
    power_to_db,
)
from .errors import AudioTooLongError, AudioTooShortError, InvalidAudioError, SpeechmeshError
from .words import Phone, Word, parse_words

ENCODINGS = ("pcm16", "float32")
MIN_RATE, MAX_RATE = 8000, 192000
HOP_S = FINE_HOP / SAMPLE_RATE
BLOCK = int(round(LOUDNESS_BLOCK_S * SAMPLE_RATE))
SMOOTH_BEFORE, SMOOTH_AFTER = 8, 7  # text_features.smooth_frames' window


class StreamConfigError(SpeechmeshError):
    """The first message of a stream is missing or holds values the server cannot use."""

    kind = "invalid-stream-config"


@dataclass(frozen=True)
class StreamFormat:
    sample_rate: int
    encoding: str  # "pcm16" or "float32"
    channels: int


def check_format(sample_rate: int, encoding: str, channels: int) -> StreamFormat:
    """The audio format of a stream's config, or StreamConfigError saying what to send instead."""
    if not MIN_RATE <= sample_rate <= MAX_RATE:
        raise StreamConfigError(f"sample_rate {sample_rate} Hz is not supported; send audio at {MIN_RATE} to "
                                f"{MAX_RATE} Hz (e.g. 16000) and say so in StreamConfig.sample_rate.")  # fmt: skip
    if encoding not in ENCODINGS:
        raise StreamConfigError(f"encoding {encoding!r} is not supported; send PCM16 or FLOAT32.")
    if not 1 <= channels <= 2:
        raise StreamConfigError(f"{channels} channels are not supported; send mono or stereo (1 or 2) "
                                "interleaved audio.")  # fmt: skip
    return StreamFormat(int(sample_rate), encoding, int(channels))


class PcmDecoder:
    """Raw interleaved chunks of any size → 16 kHz mono float32, resampled as a stream (soxr, as decode_audio)."""

    def __init__(self, fmt: StreamFormat) -> None:
        self.fmt = fmt
        self._width = (2 if fmt.encoding == "pcm16" else 4) * fmt.channels
        self._rest = b""
        self._resampler = None
        if fmt.sample_rate != SAMPLE_RATE:
            import soxr

            self._resampler = soxr.ResampleStream(fmt.sample_rate, SAMPLE_RATE, 1, dtype="float32", quality="HQ")

    def decode(self, data: bytes, last: bool = False) -> np.ndarray:
        data = self._rest + data
        usable = len(data) - len(data) % self._width
        self._rest = data[usable:]
        if last and self._rest:
            raise InvalidAudioError(f"the stream ended inside a sample frame ({len(self._rest)} stray bytes); send "
                                    f"whole frames of {self._width} bytes ({self.fmt.encoding}, "
                                    f"{self.fmt.channels} channel(s)).")  # fmt: skip
        body = data[:usable]
        if self.fmt.encoding == "pcm16":
            x = np.frombuffer(body, "<i2").astype(np.float32) / np.float32(32768.0)
        else:
            x = np.frombuffer(body, "<f4").astype(np.float32)
            if not np.isfinite(x).all():
                raise InvalidAudioError("the audio holds NaN or infinite samples; send finite float32 values in "
                                        "[-1, 1].")  # fmt: skip
        if self.fmt.channels > 1:
            x = x.reshape(-1, self.fmt.channels).mean(axis=1, dtype=np.float32)
        if self._resampler is not None:
            x = self._resampler.resample_chunk(x, last=last)
        return np.ascontiguousarray(x, dtype=np.float32)


def gain_from_block_powers(powers: np.ndarray) -> float:
    """``audio.loudness_gain`` from the powers of its 50 ms blocks (so a stream need not keep rescanning)."""
    powers = powers[powers > 1e-12]
    if powers.size == 0:
        return 1.0
    active = powers[powers >= powers.mean() * 10 ** (-ACTIVE_GATE_DB / 10)]
    return TARGET_RMS / max(math.sqrt(float(active.mean())), MIN_ACTIVE_RMS)


class _Growing:
    """An append-only array with amortised growth."""

    def __init__(self, width: tuple[int, ...], dtype) -> None:
        self.data = np.zeros((1024, *width), dtype)
        self.n = 0

    def extend(self, rows: np.ndarray) -> None:
        need = self.n + len(rows)
        if need > len(self.data):
            grown = np.zeros((max(need, 2 * len(self.data)), *self.data.shape[1:]), self.data.dtype)
            grown[: self.n] = self.data[: self.n]
            self.data = grown
        self.data[self.n : need] = rows
        self.n = need

    @property
    def view(self) -> np.ndarray:
        return self.data[: self.n]


class StreamingMel:
    """The mel features of ``audio.mel_features``, computed as samples arrive.

    Fine frame j (10 ms hop, 25 ms Hann window in a 1024-point FFT, centred at sample 160 j) is computed once its
    samples have all arrived; animation frames pool those fine frames exactly as offline; the loudness gain (a
    constant offset in dB) is the one of the audio so far.
    """

    def __init__(self, n_mels: int = N_MELS) -> None:
        self.samples = _Growing((), np.float32)
        self.fine = _Growing((n_mels,), np.float64)  # mel power at gain 1
        self._basis = mel_basis(n_mels)
        self._blocks = _Growing((), np.float64)
        self.ended = False

    @property
    def duration(self) -> float:
        return self.samples.n / SAMPLE_RATE

    def push(self, samples: np.ndarray, last: bool = False) -> None:
        """Take samples; their STFT waits until a window reads the mel (``frames``), so a window's worth of fine
        frames costs one FFT call rather than one per 20 ms chunk."""
        self.samples.extend(samples)
        self.ended = self.ended or last

    def _fine_target(self) -> int:
        """The fine frames whose samples have all arrived (all of them once ended)."""
        n = self.samples.n
        # frame j reads padded[160 j : 160 j + 1024], padded = 512 zeros + samples (+ 512 zeros once ended)
        if self.ended:
            return 1 + n // FINE_HOP
        return max(0, (n - N_FFT // 2) // FINE_HOP + 1) if n >= N_FFT // 2 else 0

    def update(self) -> None:
        """Compute the fine frames and loudness blocks that arrived since the last window (``gain`` and ``frames``
        call it; a caller may call it first on another thread, for a large chunk)."""
        n_blocks = self.samples.n // BLOCK
        if n_blocks > self._blocks.n:
            x = self.samples.view[self._blocks.n * BLOCK : n_blocks * BLOCK].astype(np.float64)
            self._blocks.extend((x.reshape(-1, BLOCK) ** 2).mean(axis=1))
        total = self._fine_target()
        if total > self.fine.n:
            self._compute(self.fine.n, total)

    def _compute(self, j0: int, j1: int) -> None:
        half = N_FFT // 2
        lo, hi = j0 * FINE_HOP - half, (j1 - 1) * FINE_HOP + half
        x = self.samples.view
        seg = np.zeros(hi - lo, np.float32)
        a, b = max(lo, 0), min(hi, len(x))
        if b > a:
            seg[a - lo : b - lo] = x[a:b]
        frames = np.lib.stride_tricks.sliding_window_view(seg, N_FFT)[::FINE_HOP]
        self.fine.extend(frames_mel_power(frames, self._basis))

    def gain(self) -> float:
        self.update()
        if self._blocks.n:
            return gain_from_block_powers(self._blocks.view)
        x = self.samples.view.astype(np.float64)
        return gain_from_block_powers(np.array([(x**2).mean()])) if len(x) else 1.0

    def complete_frames(self, fps: float) -> int:
        """Frames whose pooled mel will not change as more audio arrives (all of them once ended); arithmetic on
        the sample count, so calling it on every chunk costs no FFT."""
        if self.ended:
            return frame_count(self.duration, fps) if self.samples.n else 0
        n_fine = self._fine_target()
        if n_fine == 0:
            return 0
        edge = min((n_fine - 0.5) * HOP_S, self.duration)  # the fine frames cover up to here
        return max(0, int(math.floor(edge * fps + 1e-9)))

    # pooled mel power (gain 1) of the complete frames so far: a window re-reads its left context, and a complete
    # frame's pooling never changes, so each frame is pooled once (created on first use, keyed by the fps)
    _pool: tuple[float, _Growing] | None = None

    def _pooled(self, a: int, b: int, fps: float) -> np.ndarray:
        self.update()
        complete = self.complete_frames(fps)
        if not 0 <= a <= b <= complete:
            raise ValueError(f"frames [{a}, {b}) asked for; only [0, {complete}) are complete")
        if self._pool is None or self._pool[0] != fps:
            self._pool = (fps, _Growing((self.fine.data.shape[1],), np.float64))
        cache = self._pool[1]
        if b > cache.n:
            cache.extend(pool_fine_frames(self.fine.view, self.duration, fps, cache.n, complete))
        return cache.view[a:b]

    def frames(self, a: int, b: int, fps: float, gain: float | None = None) -> np.ndarray:
        """dB mel of complete animation frames [a, b), as mel_features' (b − a) rows, with ``gain`` (default: the
        audio's so far)."""
        gain = self.gain() if gain is None else gain
        pooled = self._pooled(a, b, fps)
        return power_to_db(pooled * (gain * gain)).astype(np.float32)


# --- words -----------------------------------------------------------------------------------------------------


def check_words(items: Sequence[dict]) -> list[Word]:
    """Words of a config or a word event, validated as REST's ``words`` (no duration: the audio is still coming)."""
    return parse_words(list(items))


class WordTrack:
    """The words known so far, their contextual vectors (one text-model run per list of words) and phones."""

    def __init__(
        self, fps: float, text_model: str | None, dim: int, vectors: bool = True, phone_features: bool = False
    ) -> None:
        """``dim``: the word vectors' width; ``phone_features`` appends the phone shares that such models take."""
        self.fps, self.text_model, self.dim, self.want_vectors = fps, text_model, dim, vectors
        self.phone_features = phone_features
        self.words: list[Word] = []
        self._vectors: tuple[tuple[Word, ...], np.ndarray] | None = None
        self._phones: tuple[tuple[Word, ...], list[Phone]] | None = None
        self.text_runs = 0

    def add(self, words: Sequence[Word]) -> None:
        """Merge words (a TTS engine may repeat or refine some): kept sorted by start, exact repeats dropped."""
        known = set(self.words)
        merged = self.words + [w for w in words if w not in known]
        self.words = sorted(merged, key=lambda w: (w.start, w.end))

    def stale(self) -> bool:
        """Whether the known words changed since their vectors were computed."""
        return self._vectors is None or self._vectors[0] != tuple(self.words)

    def embed(self, key: tuple[Word, ...]) -> np.ndarray:
        """The vectors of a word list (pure: callable on another thread)."""
        from .text_features import word_embeddings

        return word_embeddings([w.word for w in key], model=self.text_model)

    def set_vectors(self, key: tuple[Word, ...], vectors: np.ndarray) -> None:
        self._vectors = (key, vectors)
        self.text_runs += 1

    def vectors(self) -> np.ndarray:
        if self.stale():
            key = tuple(self.words)
            self.set_vectors(key, self.embed(key))
        assert self._vectors is not None
        return self._vectors[1]

    def phones(self) -> list[Phone]:
        """Each word's dictionary (or guessed) phones shared over its span; no audio alignment, so no latency."""
        key = tuple(self.words)
        if not key:  # no words, no phones (and no pronunciation dictionary to load)
            return []
        if self._phones is None or self._phones[0] != key:
            self._phones = (key, dictionary_phones(list(key)))
        return self._phones[1]

    def frames(self, a: int, b: int, n_total: int | None) -> np.ndarray:
        """``text_frame_features`` rows [a, b) from the known words (then the phone shares, for models that take
        them); ``n_total``: the clip's frames, once known."""
        words = self._word_frames(a, b, n_total)
        if not (self.phone_features and self.want_vectors):
            return words
        from .text_features import PHONES, phone_frame_features

        if not self.words:
            return np.zeros((b - a, self.dim + len(PHONES)), np.float32)
        shifted = [Phone(p.phone, p.start - a / self.fps, p.end - a / self.fps) for p in self.phones()
                   if p.end * self.fps > a and p.start * self.fps < b]  # fmt: skip
        return np.concatenate([words, phone_frame_features(shifted, b - a, self.fps)], axis=1)

    def _word_frames(self, a: int, b: int, n_total: int | None) -> np.ndarray:
        from .text_features import frames_from_words

        out_len = b - a
        if not self.words or not self.want_vectors:
            return np.zeros((out_len, self.dim if self.want_vectors else 0), np.float32)
        lo = max(0, a - SMOOTH_BEFORE)
        hi = b + SMOOTH_AFTER
        if n_total is not None:
            hi = min(hi, n_total)
        vectors = self.vectors()
        chosen = [i for i, w in enumerate(self.words) if w.end * self.fps >= lo - 1 and w.start * self.fps < hi + 1]
        raw = np.zeros((max(hi - lo, 0), self.dim), np.float32)
        if chosen and hi > lo:
            offset = min(lo, int(math.floor(min(self.words[i].start for i in chosen) * self.fps)))
            shift = offset / self.fps
            shifted = [Word(self.words[i].word, max(0.0, self.words[i].start - shift), max(0.0, self.words[i].end - shift))
                       for i in chosen]  # fmt: skip
            raw = frames_from_words(shifted, vectors[chosen], hi - offset, self.fps)[lo - offset :]
        # smooth_frames over the whole clip, for rows [a, b): zeros outside [0, n_total)
        padded = np.zeros((out_len + SMOOTH_BEFORE + SMOOTH_AFTER, self.dim), np.float64)
        start = lo - (a - SMOOTH_BEFORE)
        padded[start : start + len(raw)] = raw
        csum = np.concatenate([np.zeros((1, self.dim)), np.cumsum(padded, axis=0)])
        width = SMOOTH_BEFORE + 1 + SMOOTH_AFTER
        return ((csum[width:] - csum[:-width]) / width).astype(np.float32)


def dictionary_phones(words: Sequence[Word]) -> list[Phone]:
    """Phones for timed words without aligning audio: each word's pronunciation spread over its span."""
    from .alignment import _spread
    from .pronunciations import pronounce
    from .text import normalise_transcript

    return [
        p
        for i, w in enumerate(words)
        for p in _spread([x for t in normalise_transcript(w.word) for x in pronounce(t)], w, i)
    ]


# --- the stream ------------------------------------------------------------------------------------------------


@dataclass
class Window:
    """One inference window: the model sees frames [start, stop) and frames [emit_from, emit_to) are kept."""

    start: int
    emit_from: int
    emit_to: int
    stop: int
    mel: np.ndarray | None = None  # model backend: (stop − start) × n_mels
    text: np.ndarray | None = None  # model backend: (stop − start) × D
    text_present: bool = False
    audio: Audio | None = None  # procedural backend: the window's samples
    words: list[Word] = field(default_factory=list)  # procedural: shifted to the window's start
    phones: list[Phone] = field(default_factory=list)


@dataclass
class StreamParams:
    fps: float
    lookahead: float  # seconds of audio a frame needs after it before it is final
    # seconds before the first new frame that a window re-reads: the model's convolutions reach 15 frames (0.6 s
    # at 25 fps) each way, so from 0.6 s on the first new frame's audio features are exact and only the forward
    # LSTMs' zero start differs; a longer context changed the streamed-vs-offline mean by < 0.001 (docs/streaming.md)
    left_context: float = 0.6
    # seconds of new final frames before another window runs (the first runs at once); a window costs its left
    # context and lookahead again whatever it emits, so this sets the model cost: 0.16 s at 25 fps is 4 frames
    # per window, about 6 windows a second instead of 12 at 0.08 s, for up to 0.12 s more frame latency
    min_hop: float = 0.16
    max_seconds: float = 120.0


class StreamState:
    """One stream's audio, words and progress; ``next_window`` says what to compute, ``emitted`` what was sent."""

    def __init__(self, params: StreamParams, words: WordTrack, backend: str) -> None:
        self.p = params
        self.words = words
        self.backend = backend
        self.mel = StreamingMel()
        self.emitted = 0
        self.windows = 0

    def push_audio(self, samples: np.ndarray, last: bool = False) -> None:
        if self.mel.duration + len(samples) / SAMPLE_RATE > self.p.max_seconds + 1e-9:
            raise AudioTooLongError(f"the stream is longer than the limit of {self.p.max_seconds:g} s of audio; "
                                    "end it and start a new stream for the rest.")  # fmt: skip
        self.mel.push(samples, last)

    def end(self, tail: np.ndarray) -> None:
        self.push_audio(tail, last=True)
        if self.mel.duration < MIN_SECONDS:
            raise AudioTooShortError(f"the stream held {self.mel.duration:.3f} s of audio; send at least "
                                     f"{MIN_SECONDS:g} s before EndOfStream.")  # fmt: skip

    @property
    def total_frames(self) -> int | None:
        return frame_count(self.mel.duration, self.p.fps) if self.mel.ended else None

    def final_frames(self) -> int:
        """Frames that may be sent now: every one once ended, else those with ``lookahead`` of audio after them."""
        complete = self.mel.complete_frames(self.p.fps)
        if self.mel.ended:
            return complete
        by_lookahead = int(math.floor((self.mel.duration - self.p.lookahead) * self.p.fps + 1e-9))
        return max(0, min(complete, by_lookahead))

    def due(self) -> bool:
        """Whether a window would run now: enough new final frames (see ``min_hop``), or the first, or the end.
        Cheap (no FFT), so the server asks it on every chunk and wakes the stream only when it says yes."""
        new = self.final_frames() - self.emitted
        return new > 0 and (self.emitted == 0 or self.mel.ended or new >= self.p.min_hop * self.p.fps - 1e-9)

    def next_window(self) -> Window | None:
        """The next window to run, or None when too few new frames are final (see ``due``)."""
        fps = self.p.fps
        if not self.due():
            return None
        ready = self.final_frames()
        start = max(0, self.emitted - int(round(self.p.left_context * fps)))
        stop = self.mel.complete_frames(fps)
        win = Window(start, self.emitted, ready, stop)
        if self.backend == "model":
            win.mel = self.mel.frames(start, stop, fps)
            win.text = self.words.frames(start, stop, self.total_frames)
            win.text_present = bool(self.words.words)
            win.phones = self._window_phones(start / fps, stop / fps)  # for the lip-closure constraint
        else:
            win.audio, win.words, win.phones = self._procedural_inputs(start, stop)
        self.windows += 1
        return win

    def _procedural_inputs(self, start: int, stop: int) -> tuple[Audio, list[Word], list[Phone]]:
        fps = self.p.fps
        a = int(round(start * SAMPLE_RATE / fps))
        b = self.mel.samples.n if self.mel.ended else int(round(stop * SAMPLE_RATE / fps))
        audio = Audio(np.ascontiguousarray(self.mel.samples.view[a:b]))
        t0, t1 = start / fps, b / SAMPLE_RATE
        words = [
            Word(w.word, max(0.0, w.start - t0), w.end - t0)
            for w in self.words.words
            if w.end > t0 and w.start < t1 + 1
        ]
        return audio, words, self._window_phones(t0, t1)

    def _window_phones(self, t0: float, t1: float) -> list[Phone]:
        """The known words' phones near [t0, t1), in the window's time (0 at t0)."""
        return [Phone(p.phone, max(0.0, p.start - t0), p.end - t0, p.word_index) for p in self.words.phones()
                if p.end > t0 and p.start < t1 + 1]  # fmt: skip

    def accept(self, win: Window, output: np.ndarray) -> np.ndarray:
        """The final frames of a window's output (its rows for [emit_from, emit_to)); marks them sent."""
        if win.emit_from != self.emitted:
            raise RuntimeError("windows must be accepted in order")
        rows = output[win.emit_from - win.start : win.emit_to - win.start]
        if len(rows) != win.emit_to - win.emit_from:
            raise RuntimeError(f"window output has {len(output)} rows; expected at least {win.emit_to - win.start}")
        self.emitted = win.emit_to
        return rows

    def audio(self) -> Audio:
        return Audio(np.ascontiguousarray(self.mel.samples.view))
