"""YIN fundamental-frequency tracker (de Cheveigné & Kawahara 2002) in numpy and scipy.fft.

It replaces ``librosa.yin`` for the procedural teacher, so the serving image does not need librosa (nor numba,
llvmlite and scikit-learn behind it). The steps are the paper's; the conventions where the paper leaves a choice
are the ones of librosa 0.11's ``yin`` (found from its documentation and by comparing outputs), so the two give
the same f0 track: on float64 input they agree to ~1e-9 Hz. On float32 input (what Audio holds) both compute the
difference function in float32 (half the FFT cost), so they agree to float32 rounding: within 0.01 Hz on every frame
with any periodicity; see tests/test_teacher_pitch.py. Frames where d' is the same at every lag (digital silence of
one least-significant bit) are exact ties, settled by rounding either way.

1. Framing: with ``center`` the signal is zero-padded by ``frame_length // 2`` on both sides, so frame ``t`` is
   centred on sample ``t * hop_length`` and there are ``1 + len(x) // hop_length`` frames.
2. Difference function over the whole frame, the shifted copy zero past the frame's end:
   d(τ) = Σ_{n<N} (x[n] − x[n+τ])² = r(0) + e(τ) − 2 r(τ), with r the frame's autocorrelation (one real FFT
   per frame, long enough that no lag wraps around) and e(τ) the energy of x[τ:].
3. Cumulative mean normalised difference d'(τ) = d(τ) / ((1/τ) Σ_{j≤τ} d(j)): it removes the dip at τ = 0 and
   makes one absolute threshold work at any signal level.
4. Period choice (the paper's "absolute threshold"): the first trough of d' below ``trough_threshold`` in the
   period range [floor(sr / fmax), ceil(sr / fmin)], else the range's global minimum.
5. Parabolic interpolation of d' around that lag refines the period to a fraction of a sample; f0 = sr / period.
"""

from __future__ import annotations

import numpy as np

# Frames per FFT batch: bounds the working memory for long clips (1024 frames of 1024 samples: ~50 MB in all).
BATCH_FRAMES = 1024


def yin(
    x: np.ndarray,
    *,
    sr: float,
    fmin: float,
    fmax: float,
    frame_length: int,
    hop_length: int,
    trough_threshold: float = 0.1,
    center: bool = True,
) -> np.ndarray:
    """f0 in Hz of each frame of the mono signal ``x`` (float64; never NaN: YIN has no voicing decision)."""
    x = _checked(x, sr, fmin, fmax, frame_length, hop_length, trough_threshold)
    min_period = max(int(np.floor(sr / fmax)), 1)
    max_period = int(np.ceil(sr / fmin))
    if center:
        x = np.pad(x, frame_length // 2)
    if len(x) < frame_length:
        raise ValueError(f"the signal holds {len(x)} samples, fewer than frame_length {frame_length}; pad it or "
                         "use center=True")  # fmt: skip
    frames = np.lib.stride_tricks.sliding_window_view(x, frame_length)[::hop_length]
    out = np.empty(len(frames))
    for start in range(0, len(frames), BATCH_FRAMES):
        batch = frames[start : start + BATCH_FRAMES]
        cmnd = cumulative_mean_normalised_difference(batch, min_period, max_period)
        out[start : start + len(batch)] = sr / (min_period + refined_lag(cmnd, trough_threshold))
    return out


def fast_length(n: int) -> int:
    """The smallest 2^a·3^b·5^c ≥ n: an FFT size pocketfft runs fast (numpy's FFT, so that pitch needs no scipy,
    whose import is a third of a second on the request path of auto emotion)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            size = p35
            while size < n:
                size *= 2
            best = min(best, size)
            p35 *= 3
        p5 *= 5
    return best


def difference(frames: np.ndarray, max_lag: int) -> np.ndarray:
    """d(τ) for τ = 0..max_lag of each frame (rows): Σ_n (x[n] − x[n+τ])², x zero past the frame's end."""
    n = frames.shape[-1]
    size = fast_length(n + max_lag)  # long enough that no lag up to max_lag wraps around
    spectrum = np.fft.rfft(frames, size, axis=-1)
    acf = np.fft.irfft(spectrum.real**2 + spectrum.imag**2, size, axis=-1)[..., : max_lag + 1].astype(frames.dtype)
    # e(τ): energy of x[τ:], the part of the frame that its shifted copy still overlaps.
    tail = np.cumsum((frames**2)[..., ::-1], axis=-1)[..., ::-1][..., : max_lag + 1]
    return acf[..., :1] + tail - 2 * acf


def cumulative_mean_normalised_difference(frames: np.ndarray, min_period: int, max_period: int) -> np.ndarray:
    """d'(τ) for τ = min_period..max_period (columns) of each frame (rows)."""
    d = difference(frames, max_period).astype(np.float64)
    # The running sum starts from x[0]² rather than 0: librosa 0.11's d' carries that term (found by comparing the
    # two; without it d' differs by up to 0.05 on speech), and keeping it keeps the tracks equal. It only damps
    # d' slightly at the shortest lags.
    running = np.cumsum(d[..., 1:], axis=-1) + frames[..., :1].astype(np.float64) ** 2
    lags = np.arange(1, max_period + 1)
    cmnd = d[..., 1:] * lags / (running + np.finfo(d.dtype).tiny)  # tiny: silence gives 0, not 0/0
    return cmnd[..., min_period - 1 :]


def refined_lag(cmnd: np.ndarray, threshold: float) -> np.ndarray:
    """Steps 4 and 5: the chosen lag of each row of d' (as an offset from its first column), interpolated."""
    # A trough is lower than the lag before it and not above the one after it; at either end of the range the
    # missing neighbour does not count against it (a period right at fmax or fmin is still a candidate).
    trough = np.ones(cmnd.shape, dtype=bool)
    trough[:, 1:] = cmnd[:, 1:] < cmnd[:, :-1]
    trough[:, :-1] &= cmnd[:, :-1] <= cmnd[:, 1:]
    below = trough & (cmnd < threshold)
    best = np.where(below.any(axis=-1), np.argmax(below, axis=-1), np.argmin(cmnd, axis=-1))
    return best + parabolic_shift(cmnd, best)


def parabolic_shift(y: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Offset of the vertex of the parabola through y[r, i-1], y[r, i], y[r, i+1] for i = idx[r].

    0 at the range's ends (no neighbour on one side), on a straight line, and where the vertex lies a whole
    sample or more away (the three points do not bracket a minimum there, so the vertex means nothing).
    """
    rows = np.arange(len(y))
    i = np.clip(idx, 1, y.shape[-1] - 2)
    left, mid, right = y[rows, i - 1], y[rows, i], y[rows, i + 1]
    curvature = left - 2 * mid + right
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = 0.5 * (left - right) / curvature
    inside = (idx == i) & (curvature != 0) & (np.abs(shift) < 1)
    return np.where(inside, shift, 0.0)


def _checked(
    x: np.ndarray, sr: float, fmin: float, fmax: float, frame_length: int, hop_length: int, threshold: float
) -> np.ndarray:
    """``x`` as float32 if it is, else float64, after checking every argument (an error names the one to fix)."""
    x = np.asarray(x)
    if x.ndim != 1 or not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"yin needs a 1-D float signal, got shape {x.shape} of dtype {x.dtype}")
    if not np.isfinite(x).all():
        raise ValueError("yin needs finite samples; the signal holds NaN or infinite values")
    if not sr > 0:
        raise ValueError(f"sr must be a positive sample rate in Hz, got {sr!r}")
    if not 0 < fmin < fmax <= sr / 2:
        raise ValueError(f"need 0 < fmin < fmax <= sr/2 ({sr / 2:g} Hz), got fmin={fmin!r}, fmax={fmax!r}")
    if isinstance(frame_length, bool) or int(frame_length) != frame_length or frame_length < 1:
        raise ValueError(f"frame_length must be a positive integer number of samples, got {frame_length!r}")
    if sr / fmin >= frame_length - 1:
        raise ValueError(f"frame_length {frame_length} cannot hold the longest period (sr/fmin = {sr / fmin:g} "
                         "samples) with a lag to spare; raise frame_length or fmin")  # fmt: skip
    if isinstance(hop_length, bool) or int(hop_length) != hop_length or hop_length < 1:
        raise ValueError(f"hop_length must be a positive integer number of samples, got {hop_length!r}")
    if not threshold > 0:
        raise ValueError(f"trough_threshold must be > 0, got {threshold!r}")
    # float32 audio stays float32 up to d (FFTs at half the cost, as librosa computes it); the rest is float64.
    return x if x.dtype == np.float32 else x.astype(np.float64)
