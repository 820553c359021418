"""Pure geometry on tracked faces: head pose removed, the lip opening, a subject's rest face, resampling.

Landmark indices are MediaPipe Face Mesh's (478 points, the last 10 the irises). The image's x grows to the
subject's left, its y downwards; ``to_face_axes`` turns both into a face frame whose x is the subject's left
and y is up, the convention of speechmesh's templates.
"""

from __future__ import annotations

import numpy as np

# Points that expressions barely move (nose bridge and tip, forehead, eye corners, the face's sides): the rigid
# head motion is what maps them from frame to frame.
STABLE_POINTS = (1, 4, 5, 6, 8, 9, 10, 151, 168, 195, 197, 33, 133, 263, 362, 234, 454, 127, 356, 21, 251)
INNER_LIP_UPPER, INNER_LIP_LOWER = 13, 14
EYE_OUTER_RIGHT, EYE_OUTER_LEFT = 33, 263  # the subject's right and left outer eye corners


def lip_opening(landmarks: np.ndarray) -> np.ndarray:
    """Inner-lip opening per frame, T: distance 13–14 over the outer eye-corner distance 33–263 (NaN if no face)."""
    lm = np.asarray(landmarks, dtype=np.float64)
    gap = np.linalg.norm(lm[:, INNER_LIP_UPPER] - lm[:, INNER_LIP_LOWER], axis=-1)
    eyes = np.linalg.norm(lm[:, EYE_OUTER_RIGHT] - lm[:, EYE_OUTER_LEFT], axis=-1)
    return gap / eyes


def to_face_axes(landmarks: np.ndarray) -> np.ndarray:
    """Image-space landmarks (x right, y down, z away from the camera) → face axes (x left of subject, y up, z
    towards the camera), still in pixels."""
    return np.asarray(landmarks, dtype=np.float64) * np.array([1.0, -1.0, -1.0])


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R and translation t minimising ‖s R src + t − dst‖ (Umeyama 1991); N × D points."""
    scale, rot, trans = similarities(src[None], dst)
    return float(scale[0]), rot[0], trans[0]


def similarities(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``similarity`` for T point sets at once: src T × N × D onto one dst N × D → (T,), T × D × D, T × D."""
    mu_s, mu_d = src.mean(axis=1), dst.mean(axis=0)
    a, b = src - mu_s[:, None], dst - mu_d
    u, sigma, vt = np.linalg.svd(np.einsum("nd,tne->tde", b, a))
    d = np.ones_like(sigma)
    d[:, -1] = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    rot = u @ (d[:, :, None] * vt)
    scale = (sigma * d).sum(axis=1) / np.maximum((a**2).sum(axis=(1, 2)), 1e-30)
    return scale, rot, mu_d - scale[:, None] * np.einsum("tde,te->td", rot, mu_s)


def remove_head_pose(landmarks: np.ndarray, valid: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Landmarks with the rigid head motion removed, T × 478 × 3 in face axes and units of the eye-corner distance.

    Each frame is aligned (rotation, translation and scale) on ``STABLE_POINTS`` to the clip's mean stable
    shape, refined ``iterations`` times; frames without a face stay NaN.
    """
    face = to_face_axes(landmarks)
    out = np.full_like(face, np.nan)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return out
    stable = list(STABLE_POINTS)
    ref = face[idx[0]]
    ref = (ref - ref[stable].mean(0)) / np.linalg.norm(ref[EYE_OUTER_RIGHT] - ref[EYE_OUTER_LEFT])
    for _ in range(iterations):
        s, rot, trans = similarities(face[idx][:, stable], ref[stable])
        out[idx] = s[:, None, None] * np.einsum("tnd,ted->tne", face[idx], rot) + trans[:, None]
        ref = np.nanmean(out[idx], axis=0)
        ref = (ref - ref[stable].mean(0)) / np.linalg.norm(ref[EYE_OUTER_RIGHT] - ref[EYE_OUTER_LEFT])
    return out


def rest_face(aligned: np.ndarray, opening: np.ndarray, share: float = 0.1) -> np.ndarray:
    """A subject's rest face, 478 × 3: the median of the frames in the smallest ``share`` of lip openings
    (lips together, jaw at rest) among all valid frames given (one clip or many, concatenated)."""
    ok = np.isfinite(opening) & np.isfinite(aligned).all(axis=(1, 2))
    if not ok.any():
        raise ValueError("no frame with a tracked face to take the rest face from.")
    cut = np.quantile(opening[ok], share)
    return np.median(aligned[ok & (opening <= cut)], axis=0)


def resample_to_frames(
    times: np.ndarray, values: np.ndarray, valid: np.ndarray, src_fps: float, fps: float, n_out: int
) -> tuple[np.ndarray, np.ndarray]:
    """Values at the model's frames (frame i covers [i/fps, (i+1)/fps)), by linear interpolation in time.

    A source frame shown at time t stands for [t, t + 1/src_fps); both sides are sampled at their intervals'
    centres, so 25 → 25 fps is the identity. An output frame is valid only when every source frame it blends
    is valid (a lost face is never interpolated over); outside the source's span, the end frames hold for
    half a source interval. Returns (n_out × …, n_out bool), NaN where invalid.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    src = times + 0.5 / src_fps
    dst = (np.arange(n_out) + 0.5) / fps
    hi = np.searchsorted(src, dst, side="left")
    lo = hi - 1
    out_valid = np.zeros(n_out, dtype=bool)
    out = np.full((n_out, *values.shape[1:]), np.nan)
    n = len(src)
    for i, t in enumerate(dst):
        a, b = lo[i], hi[i]
        if a < 0:  # before the first source frame
            if b < n and src[b] - t <= 0.5 / src_fps and valid[b]:
                out[i], out_valid[i] = values[b], True
            continue
        if b >= n:  # after the last one
            if t - src[a] <= 0.5 / src_fps and valid[a]:
                out[i], out_valid[i] = values[a], True
            continue
        w = (t - src[a]) / (src[b] - src[a])
        needed = [k for k, weight in ((a, 1 - w), (b, w)) if weight > 1e-9]
        if all(valid[k] for k in needed):
            out[i] = values[a] * (1 - w) + values[b] * w if len(needed) == 2 else values[needed[0]]
            out_valid[i] = True
    return out, out_valid
