"""Lower-face articulation from timed phones: Cohen–Massaro dominance blending, lip closures and rest.

Each phone becomes a segment with targets and dominances (``visemes``). The dominance of segment *i* on
channel *c* at time *t* is ``α_ic · exp(-θ_i · τ)``, where τ is the distance from *t* to the segment's core
(its middle part; the whole span for silences), and θ is smaller before the segment than after it
(anticipation). A channel's value is the dominance-weighted mean of the targets of all segments
(Cohen & Massaro 1993), so neighbouring phones blend and phones that do not care about a channel take it
from their neighbours.

Silences (gaps between phones, SIL labels, the time before the first and after the last phone) are rest
segments with target 0 everywhere and a flat, high dominance, so the mouth relaxes in pauses. Two things
are not left to blending, because a blend is never fully closed next to an open vowel:

* bilabials (P, B, M) get a lip-closure track that is 1 over their middle, so the rig closes the lips over
  whatever jaw opening the blend gives (ARKit's mouthClose = jawOpen);
* pauses of at least ``PAUSE_CLOSE_S`` get the same closure, ramped at their edges.

Everything is evaluated at frame centres ``(i + 0.5) / fps``; closures are widened by half a frame so that a
closure anywhere inside a frame's interval shows in that frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..audio import frame_count
from ..words import Phone
from .visemes import CHANNELS, DIPHTHONGS, REST, Viseme, closes_lips, is_silence, normalise_phone, viseme_for

# Gaps between phones shorter than this are alignment jitter, not silence.
MIN_REST_S = 0.03
# A rest this long relaxes the mouth fully; shorter gaps pull it only part of the way (dominance scales up to it).
FULL_REST_S = 0.15
# Silences at least this long close the lips.
PAUSE_CLOSE_S = 0.15
# Closure ramps (seconds): lips close quickly when speech stops and open just before it resumes.
PAUSE_CLOSE_RAMP = (0.03, 0.03)
PAUSE_OPEN_RAMP = 0.06
BILABIAL_RAMP_S = 0.04
# Share of a phone's half-duration over which its dominance is flat, and of a bilabial's over which lips stay shut.
CORE_SHARE = 0.4
BILABIAL_HOLD_SHARE = 0.35
# Beyond this distance from its core a segment's dominance is negligible (exp(-θ·0.45) < 1e-4 for θ ≥ 20/s).
_REACH_S = 0.45


@dataclass(frozen=True)
class Segment:
    """A stretch of time with one viseme. ``core`` is the half-width of its flat-dominance middle."""

    start: float
    end: float
    viseme: Viseme
    core: float
    alpha_scale: float = 1.0
    label: str = ""
    rest: bool = False

    @property
    def centre(self) -> float:
        return 0.5 * (self.start + self.end)


@dataclass(frozen=True)
class LowerFace:
    """Blended articulation channels (``CHANNELS``, each T), the lip-closure track and the rest mask."""

    channels: dict[str, np.ndarray]
    closure: np.ndarray  # 1 where the lips must be shut (bilabial or pause), T
    bilabial: np.ndarray  # the bilabial part of ``closure``, T (drives mouthPress)
    rest: np.ndarray  # 1 inside pauses of at least PAUSE_CLOSE_S, ramped like the closure, T


def frame_times(n_frames: int, fps: float) -> np.ndarray:
    """Centre time of each animation frame: frame i covers [i / fps, (i + 1) / fps)."""
    return (np.arange(n_frames, dtype=np.float64) + 0.5) / fps


def clean_phones(phones: Sequence[Phone], duration: float) -> list[Phone]:
    """Phones sorted by start, clipped to the audio, without empty ones; overlaps are cut at the later start."""
    items = sorted((p for p in phones if np.isfinite(p.start) and np.isfinite(p.end)), key=lambda p: p.start)
    out: list[Phone] = []
    for i, p in enumerate(items):
        start = max(0.0, p.start)
        end = min(p.end, duration)
        if i + 1 < len(items):
            end = min(end, max(items[i + 1].start, start))
        if end - start > 1e-4:
            out.append(Phone(p.phone, start, end, p.word_index))
    return out


def build_segments(phones: Sequence[Phone], duration: float) -> list[Segment]:
    """Phones and the silences between them as segments covering [0, duration]; diphthongs become two halves."""
    segments: list[Segment] = []
    cursor = 0.0
    for p in clean_phones(phones, duration):
        if p.start - cursor >= MIN_REST_S:
            segments.append(_rest(cursor, p.start))
        cursor = max(cursor, p.end)
        label = normalise_phone(p.phone)
        if is_silence(label):
            segments.append(_rest(p.start, p.end))
        elif label in DIPHTHONGS:
            first, second, share = DIPHTHONGS[label]
            mid = p.start + share * (p.end - p.start)
            segments.append(Segment(p.start, mid, first, CORE_SHARE * (mid - p.start) / 2, label=label))
            segments.append(Segment(mid, p.end, second, CORE_SHARE * (p.end - mid) / 2, label=label))
        else:
            segments.append(Segment(p.start, p.end, viseme_for(label), CORE_SHARE * (p.end - p.start) / 2, label=label))
    if duration - cursor >= MIN_REST_S or not segments:
        segments.append(_rest(cursor, max(duration, cursor + MIN_REST_S)))
    return segments


def _rest(start: float, end: float) -> Segment:
    d = end - start
    return Segment(start, end, REST, d / 2, alpha_scale=float(np.clip(d / FULL_REST_S, 0.15, 1.0)), label="", rest=True)


def blend(segments: Sequence[Segment], times: np.ndarray, coarticulation: float = 1.0) -> dict[str, np.ndarray]:
    """Cohen–Massaro blend of the segments' targets at ``times``; ``coarticulation`` > 1 widens every influence."""
    n_ch = len(CHANNELS)
    num = np.zeros((len(times), n_ch))
    den = np.full((len(times), n_ch), 1e-6)  # a faint pull to rest where no segment reaches
    for seg in segments:
        v = seg.viseme
        rate = v.rate / max(coarticulation, 1e-3)
        lo = np.searchsorted(times, seg.start - seg.core - _REACH_S * max(coarticulation, 1.0) / v.anticipation)
        hi = np.searchsorted(times, seg.end + _REACH_S * max(coarticulation, 1.0))
        if hi <= lo:
            continue
        t = times[lo:hi]
        offset = t - seg.centre
        tau = np.maximum(np.abs(offset) - seg.core, 0.0)
        theta = np.where(offset < 0, rate * v.anticipation, rate)
        w = np.exp(-theta * tau)
        alpha = np.array([v.alpha(c) for c in CHANNELS]) * seg.alpha_scale
        target = np.array([v.targets.get(c, 0.0) for c in CHANNELS])
        num[lo:hi] += w[:, None] * (alpha * target)[None, :]
        den[lo:hi] += w[:, None] * alpha[None, :]
    values = num / den
    return {c: values[:, k] for k, c in enumerate(CHANNELS)}


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    u = np.clip((x - a) / max(b - a, 1e-9), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def bilabial_track(segments: Sequence[Segment], times: np.ndarray, fps: float) -> np.ndarray:
    """1 over the middle of every bilabial (widened by half a frame), ramping to 0 over BILABIAL_RAMP_S."""
    track = np.zeros(len(times))
    half_frame = 0.5 / fps
    for seg in segments:
        if seg.rest or not closes_lips(seg.label):
            continue
        hold = BILABIAL_HOLD_SHARE * (seg.end - seg.start) + half_frame
        dist = np.abs(times - seg.centre)
        track = np.maximum(track, 1.0 - _smoothstep(hold, hold + BILABIAL_RAMP_S, dist))
    return track


def pause_track(segments: Sequence[Segment], times: np.ndarray, duration: float) -> np.ndarray:
    """1 inside silences of at least PAUSE_CLOSE_S: closes as speech stops, opens just before it resumes."""
    track = np.zeros(len(times))
    before, after = PAUSE_CLOSE_RAMP
    for seg in segments:
        if not seg.rest or seg.end - seg.start < PAUSE_CLOSE_S:
            continue
        # At the clip's edges there is no speech to ramp from or to.
        closing = np.ones(len(times)) if seg.start <= 0 else _smoothstep(seg.start - before, seg.start + after, times)
        ends_clip = seg.end >= duration - 1e-6
        opening = np.ones(len(times)) if ends_clip else 1.0 - _smoothstep(seg.end - PAUSE_OPEN_RAMP, seg.end, times)
        track = np.maximum(track, closing * opening)
    return track


def lower_face(phones: Sequence[Phone], duration: float, fps: float, coarticulation: float = 1.0) -> LowerFace:
    """Blended articulation channels, closure and rest tracks for ``frame_count`` frames of ``duration``."""
    n_frames = frame_count(duration, fps)
    times = frame_times(n_frames, fps)
    segments = build_segments(phones, duration)
    channels = blend(segments, times, coarticulation)
    bilabial = bilabial_track(segments, times, fps)
    rest = pause_track(segments, times, duration)
    return LowerFace(channels, np.maximum(bilabial, rest), bilabial, rest)
