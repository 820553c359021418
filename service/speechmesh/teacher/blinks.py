"""Optional, seeded blinks added at output time (they are not predictable from speech, so not a training target).

Blink timing follows what is known of spontaneous blinking: about 15-20 a minute in conversation, with
irregular intervals (a gamma distribution, coefficient of variation about 0.6) and a refractory gap of at
least half a second. A blink closes fast (about 100 ms, accelerating), holds briefly, and opens more slowly
(about 200 ms, decelerating); both eyes move together. Blinks are postponed while the eyes are wide open
(surprise, emphasis), when people hold their eyes open, and each closed moment falls on a frame centre, so
that every blink shows fully closed whatever the frame rate.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

CLOSE_S, HOLD_S, OPEN_S = 0.10, 0.03, 0.20
MIN_INTERVAL_S = 0.5
INTERVAL_SHAPE = 2.8  # gamma shape: CV = 1 / sqrt(shape) ≈ 0.6
WIDE_EYES = 0.3  # eyeWide above this postpones a blink
MAX_POSTPONE_S = 1.0


def blink_times(duration: float, rate_per_min: float, rng: np.random.Generator) -> np.ndarray:
    """Times of the closed moments of blinks over ``duration`` seconds."""
    if rate_per_min <= 0 or duration <= 0:
        return np.zeros(0)
    mean = 60.0 / rate_per_min
    spread = max(mean - MIN_INTERVAL_S, 1e-3)
    times = []
    t = rng.uniform(0.2, max(0.2, mean))
    while t < duration:
        times.append(t)
        t += MIN_INTERVAL_S + rng.gamma(INTERVAL_SHAPE, spread / INTERVAL_SHAPE)
    return np.asarray(times)


def blink_shape(dt: np.ndarray, close_s: float, hold_s: float, open_s: float) -> np.ndarray:
    """Lid closure (0..1) at ``dt`` seconds from the start of the hold: accelerating close, decelerating open."""
    closing = np.clip((dt + close_s) / close_s, 0.0, 1.0) ** 2
    opening = 1.0 - np.clip((dt - hold_s) / open_s, 0.0, 1.0)
    opening = 1.0 - (1.0 - opening) ** 0.6  # slow tail: the lid lingers before it is fully open
    return np.where(dt < 0, closing, np.where(dt <= hold_s, 1.0, opening))


def add_blinks(
    weights: np.ndarray, names: Sequence[str], fps: float, seed: int = 0, rate_per_min: float = 17.0
) -> np.ndarray:
    """A copy of ``weights`` (T × K, columns named by ``names``) with seeded blinks on eyeBlinkLeft/Right.

    Only the two blink channels change, and only upward (a blink already in the weights is kept). The same
    seed gives the same blinks.
    """
    w = np.asarray(weights)
    names = list(names)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ValueError(f"weights must be T × {len(names)} (one column per name), got shape {w.shape}.")
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be a positive finite number, got {fps!r}.")
    if not rate_per_min >= 0:
        raise ValueError(f"rate_per_min must be >= 0, got {rate_per_min!r}.")
    missing = [n for n in ("eyeBlinkLeft", "eyeBlinkRight") if n not in names]
    if missing:
        raise ValueError(f"add_blinks needs the columns {', '.join(missing)}; names lacks them.")
    left, right = names.index("eyeBlinkLeft"), names.index("eyeBlinkRight")
    wide = [names.index(n) for n in ("eyeWideLeft", "eyeWideRight") if n in names]

    n = w.shape[0]
    times = (np.arange(n) + 0.5) / fps
    rng = np.random.default_rng(seed)
    wide_track = w[:, wide].max(axis=1) if wide else np.zeros(n)
    blink = np.zeros(n)
    last = -np.inf
    for t in blink_times(n / fps, rate_per_min, rng):
        close_s = CLOSE_S * rng.uniform(0.8, 1.2)
        open_s = OPEN_S * rng.uniform(0.75, 1.3)
        depth = rng.uniform(0.9, 1.0)
        frame = _postponed(min(int(t * fps), n - 1), wide_track, fps)
        if frame is None or times[frame] - last < MIN_INTERVAL_S:
            continue
        last = times[frame]
        blink = np.maximum(blink, depth * blink_shape(times - times[frame], close_s, HOLD_S, open_s))
    out = w.copy()
    out[:, left] = np.maximum(w[:, left], blink)
    out[:, right] = np.maximum(w[:, right], blink)
    return out


def _postponed(frame: int, wide: np.ndarray, fps: float) -> int | None:
    """The first frame from ``frame`` on where the eyes are not wide open, within MAX_POSTPONE_S; else None."""
    stop = min(len(wide), frame + int(MAX_POSTPONE_S * fps) + 1)
    ok = np.flatnonzero(wide[frame:stop] <= WIDE_EYES)
    return frame + int(ok[0]) if ok.size else None
