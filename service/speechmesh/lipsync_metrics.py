"""Lip-sync and expressiveness metrics on real speech, without ground-truth motion.

They check what any plausible talking face must do, given only the audio and its alignment:

* ``bilabial_closure``: share of P/B/M phones whose lip gap at the phone's centre is at most 20 % of the
  clip's median gap while speaking (lips must meet for a bilabial);
* ``pause_closure``: share of frames inside pauses longer than 200 ms with the gap at most 20 % of that median;
* ``opening_correlation``: Pearson correlation of the lip gap with the loudness envelope (RMS, 40 ms window);
* ``upper_face_activity``: mean standard deviation over time of the brow and eye (squint, wide) weights.

The lip gap is measured on a face mesh through its blendshape basis (``lip_gap``). Frame i covers
[i / fps, (i + 1) / fps); a time belongs to the frame whose interval holds it, and a frame is "inside" an
interval when its centre is. All functions are pure and take plain arrays, so the model's evaluation and the
teacher's benchmark share them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import TemplateError
from .face.arkit import ARKIT_BLENDSHAPES
from .face.template import Template
from .words import BILABIALS, Phone, Word

CLOSED_SHARE = 0.2  # "closed" = gap at most this share of the median gap while speaking
# Upper-face channels that speech can drive; blinks (not predictable from speech) and gaze are left out.
UPPER_FACE_ACTIVITY_CHANNELS: tuple[str, ...] = (
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight",
)  # fmt: skip
_UP = {"X": 0, "Y": 1, "Z": 2}


def lip_gap(weights: np.ndarray, template: Template, names: Sequence[str] = ARKIT_BLENDSHAPES) -> np.ndarray:
    """Opening between the ``upper_lip_mid`` and ``lower_lip_mid`` landmarks per frame, (T,), in mesh units.

    The weights (T × len(names)) are applied through the template's basis (matched by name; names the
    template lacks are ignored). The gap is the landmarks' separation along the template's up axis minus
    their separation on the neutral face (whose lips touch, so a mesh whose two landmark vertices sit a
    little apart still reads 0 at rest), floored at 0: lips pressed together, or rolled past each other,
    are closed, where a plain distance would call them open again.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ValueError(f"weights must be T × {len(names)} (one column per name), got shape {w.shape}.")
    return np.maximum(w @ lip_gap_direction(template, names), 0.0)


def lip_gap_direction(template: Template, names: Sequence[str] = ARKIT_BLENDSHAPES) -> np.ndarray:
    """The (len(names),) vector whose dot product with a frame's weights is its lip opening before flooring.

    The gap is linear in the weights, so training can put a loss on it (see ``training.TrainSettings``).
    """
    if template.basis is None:
        raise TemplateError(f"template {template.name!r} has no blendshape basis, so weights cannot move its lips.")
    missing = [k for k in ("upper_lip_mid", "lower_lip_mid") if k not in template.landmarks]
    if missing:
        raise TemplateError(
            f"template {template.name!r} lacks the landmark(s) {', '.join(missing)} that lip_gap needs."
        )
    axis = _UP.get(template.up_axis.upper())
    if axis is None:
        raise TemplateError(f"template {template.name!r} has up axis {template.up_axis!r}; expected X, Y or Z.")
    upper, lower = template.landmarks["upper_lip_mid"], template.landmarks["lower_lip_mid"]
    column = {n: i for i, n in enumerate(names)}
    pairs = [(column[n], k) for k, n in enumerate(template.basis_names) if n in column]
    if not pairs:
        raise TemplateError(f"template {template.name!r} shares no blendshape names with the weights.")
    cols, shapes = (list(x) for x in zip(*pairs, strict=True))
    # Only the two landmark vertices matter: displacement along the up axis, upper minus lower.
    basis = template.basis[shapes][:, [upper, lower], axis].astype(np.float64)
    direction = np.zeros(len(names))
    direction[cols] = basis[:, 0] - basis[:, 1]
    return direction


def speaking_mask(words: Sequence[Word], n_frames: int, fps: float) -> np.ndarray:
    """Frames whose centre lies inside a word, (T,) bool."""
    return inside_words(words, (np.arange(n_frames) + 0.5) / fps)


def inside_words(words: Sequence[Word], times: np.ndarray) -> np.ndarray:
    """Which of ``times`` (seconds) fall inside a word, bool of the same shape."""
    times = np.asarray(times, dtype=np.float64)
    mask = np.zeros(times.shape, dtype=bool)
    for w in words:
        mask |= (times >= w.start) & (times < w.end)
    return mask


def pauses(words: Sequence[Word], duration: float, min_pause: float = 0.2) -> list[tuple[float, float]]:
    """Silent intervals longer than ``min_pause``: between words, and before the first and after the last one."""
    spans = sorted((w.start, w.end) for w in words)
    if not spans:
        return [(0.0, duration)] if duration > min_pause else []
    out = []
    cursor = 0.0
    for start, end in spans:
        if start - cursor > min_pause:
            out.append((cursor, start))
        cursor = max(cursor, end)
    if duration - cursor > min_pause:
        out.append((cursor, duration))
    return out


def _closed_threshold(gap: np.ndarray, mask: np.ndarray) -> float:
    speaking = gap[mask] if mask.any() else gap
    return CLOSED_SHARE * float(np.median(speaking))


def bilabial_closure(gap: np.ndarray, phones: Sequence[Phone], fps: float, speaking_mask: np.ndarray) -> float:
    """Share of P/B/M phones whose gap at the phone's centre frame is ≤ 20 % of the median speaking gap (NaN if none)."""
    gap = np.asarray(gap, dtype=np.float64)
    threshold = _closed_threshold(gap, np.asarray(speaking_mask, dtype=bool))
    frames = [
        min(len(gap) - 1, max(0, int(np.floor(0.5 * (p.start + p.end) * fps))))
        for p in phones
        if p.phone.upper().rstrip("012") in BILABIALS
    ]
    if not frames:
        return float("nan")
    return float(np.mean(gap[frames] <= threshold))


def pause_closure(gap: np.ndarray, words: Sequence[Word], fps: float, min_pause: float = 0.2) -> float:
    """Share of frames inside pauses longer than ``min_pause`` with gap ≤ 20 % of the median speaking gap (NaN if none)."""
    gap = np.asarray(gap, dtype=np.float64)
    n = len(gap)
    threshold = _closed_threshold(gap, speaking_mask(words, n, fps))
    centres = (np.arange(n) + 0.5) / fps
    inside = np.zeros(n, dtype=bool)
    for a, b in pauses(words, n / fps, min_pause):
        inside |= (centres > a) & (centres < b)
    if not inside.any():
        return float("nan")
    return float(np.mean(gap[inside] <= threshold))


def opening_correlation(gap: np.ndarray, loudness: np.ndarray) -> float:
    """Pearson correlation between lip gap and loudness envelope (NaN when either is constant)."""
    g, lo = np.asarray(gap, dtype=np.float64), np.asarray(loudness, dtype=np.float64)
    if g.shape != lo.shape:
        raise ValueError(f"gap and loudness must have the same length, got {g.shape} and {lo.shape}.")
    if g.size < 2 or g.std() < 1e-12 or lo.std() < 1e-12:
        return float("nan")
    return float(np.corrcoef(g, lo)[0, 1])


def upper_face_activity(weights: np.ndarray, names: Sequence[str] = ARKIT_BLENDSHAPES) -> float:
    """Mean over the brow and eye (squint, wide) channels of each one's standard deviation over time."""
    w = np.asarray(weights, dtype=np.float64)
    idx = [i for i, n in enumerate(names) if n in UPPER_FACE_ACTIVITY_CHANNELS]
    if not idx:
        raise ValueError("names hold none of the brow and eye channels that upper_face_activity measures.")
    return float(w[:, idx].std(axis=0).mean())


def clip_metrics(
    weights: np.ndarray,
    template: Template,
    words: Sequence[Word],
    phones: Sequence[Phone],
    loudness: np.ndarray,
    fps: float,
    names: Sequence[str] = ARKIT_BLENDSHAPES,
) -> dict[str, float]:
    """The four metrics for one clip."""
    gap = lip_gap(weights, template, names)
    return {
        "bilabial_closure": bilabial_closure(gap, phones, fps, speaking_mask(words, len(gap), fps)),
        "pause_closure": pause_closure(gap, words, fps),
        "opening_correlation": opening_correlation(gap, loudness),
        "upper_face_activity": upper_face_activity(weights, names),
    }


# --- against a real face: the tracked lip opening of a human speaker -------------------------------------------


def lagged_correlation(system: np.ndarray, human: np.ndarray, mask: np.ndarray, lag: int) -> float:
    """Pearson r of ``system[t + lag]`` with ``human[t]`` over the frames t where ``mask`` holds and both exist.

    A positive best lag means the system moves later than the human, a negative one earlier. NaN (a lost
    face) and frames shifted past either end are left out; NaN when fewer than 3 frames remain or either side
    is constant.
    """
    s, h = np.asarray(system, dtype=np.float64), np.asarray(human, dtype=np.float64)
    n = len(h)
    t = np.arange(n)
    keep = np.asarray(mask, dtype=bool) & (t + lag >= 0) & (t + lag < n)
    t = t[keep]
    a, b = s[t + lag], h[t]
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size < 3 or a.std() < 1e-12 or b.std() < 1e-12:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def phone_frames(phone: Phone, fps: float, n_frames: int) -> np.ndarray:
    """Frames a phone touches, its span widened by half a frame each side (alignment is good to about that)."""
    first = max(0, int(np.floor((phone.start - 0.5 / fps) * fps)))
    last = min(n_frames, max(first + 1, int(np.ceil((phone.end + 0.5 / fps) * fps))))
    return np.arange(first, last)


def shut_at_bilabials(gap: np.ndarray, phones: Sequence[Phone], fps: float, speaking: np.ndarray) -> np.ndarray:
    """Per P/B/M phone, whether the lips shut somewhere over it: the smallest gap over ``phone_frames`` is at
    most 20 % of the median gap while speaking. NaN gaps (a lost face) never count as shut."""
    gap = np.asarray(gap, dtype=np.float64)
    speaking = np.asarray(speaking, dtype=bool) & np.isfinite(gap)
    threshold = _closed_threshold(np.nan_to_num(gap, nan=np.inf), speaking)
    out = []
    for p in phones:
        if p.phone.upper().rstrip("012") not in BILABIALS:
            continue
        frames = phone_frames(p, fps, len(gap))
        values = gap[frames]
        out.append(bool(np.isfinite(values).any() and np.nanmin(values) <= threshold))
    return np.asarray(out, dtype=bool)


def bilabial_agreement(system_shut: np.ndarray, human_shut: np.ndarray) -> tuple[float, int]:
    """(share of the bilabials where the human's lips shut at which the system's shut too, how many those are)."""
    human_shut = np.asarray(human_shut, dtype=bool)
    n = int(human_shut.sum())
    return (float(np.asarray(system_shut, dtype=bool)[human_shut].mean()) if n else float("nan")), n
