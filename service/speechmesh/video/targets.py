"""Tracked faces → ARKit weights on a template: the training targets of real face motion. Pure functions.

Two ways, measured against each other by ``benchmarks/human_motion.py``:

* ``blendshape``: MediaPipe's own 51 ARKit scores, with the channels that open and close the lips calibrated
  per subject from the landmarks (MediaPipe's ``jawOpen`` and ``mouthClose`` run small): non-negative gains
  that make the template's lip opening follow the tracked inner-lip opening (least squares over frames).
* ``landmarks`` (the default): a landmark solve. MediaPipe points around the lips, jaw, cheeks, brows and
  eyelids are put in correspondence with template vertices (a similarity fit on the template's named
  landmarks, then the nearest vertex of the right part: upper-lip points on vertices that ``jawOpen`` leaves
  in place, lower-lip points on those it moves), and every frame's displacement from the subject's rest face,
  head pose removed, is fitted with the template's bounded basis (``face.basis_fit``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from ..errors import TemplateError
from ..face.arkit import ARKIT_BLENDSHAPES
from ..face.basis_fit import BasisFitter
from ..face.template import Template
from ..lipsync_metrics import CLOSED_SHARE, lip_gap_direction
from .geometry import EYE_OUTER_LEFT, EYE_OUTER_RIGHT, similarity

TARGET_METHODS = ("landmarks", "blendshape")
DEFAULT_TARGET_METHOD = "landmarks"

# MediaPipe Face Mesh indices by part (subject's right first, then left).
LIP_OUTER_UPPER = (185, 40, 39, 37, 0, 267, 269, 270, 409)
LIP_OUTER_LOWER = (146, 91, 181, 84, 17, 314, 405, 321, 375)
LIP_INNER_UPPER = (191, 80, 81, 82, 13, 312, 311, 310, 415)
LIP_INNER_LOWER = (95, 88, 178, 87, 14, 317, 402, 318, 324)
LIP_CORNERS = (61, 291, 78, 308)
JAW = (172, 136, 150, 149, 176, 148, 152, 377, 400, 378, 379, 365, 397, 175, 199, 200, 18)
CHEEKS = (205, 425, 50, 280, 187, 411, 207, 427, 216, 436, 57, 287)
BROWS = (70, 63, 105, 66, 107, 336, 296, 334, 293, 300, 46, 53, 52, 65, 55, 285, 295, 282, 283, 276)
EYELIDS = (159, 158, 160, 145, 153, 144, 386, 385, 387, 374, 380, 373)
NOSE = (48, 278, 98, 327)

# Template landmark name → MediaPipe index, for the similarity between the two faces.
ANCHORS = {
    "upper_lip_mid": 13, "lower_lip_mid": 14, "mouth_corner_r": 61, "mouth_corner_l": 291,
    "brow_inner_r": 107, "brow_inner_l": 336, "upper_lid_r": 159, "lower_lid_r": 145,
    "upper_lid_l": 386, "lower_lid_l": 374,
}  # fmt: skip
_NOT_SKIN = ("mouth_inner", "teeth_upper", "teeth_lower", "tongue", "eyeballs")


@dataclass(frozen=True)
class Correspondence:
    """MediaPipe points and the template vertices they drive, and the scale from tracked units to template units."""

    points: np.ndarray  # N MediaPipe indices
    vertices: np.ndarray  # N template vertex indices
    scale: float  # template units per eye-corner distance
    rotation: np.ndarray  # 3 × 3, tracked face axes → template axes


def _lip_vertex_sets(template: Template) -> tuple[np.ndarray, np.ndarray]:
    """Lip vertices that ``jawOpen`` leaves in place (upper lip) and those it pulls down (lower lip)."""
    lips = template.region("lips")
    if "jawOpen" not in template.basis_names:
        raise TemplateError(f"template {template.name!r} has no jawOpen shape to tell its upper lip from its lower.")
    down = template.basis[template.basis_names.index("jawOpen"), lips, 1]
    reach = np.abs(down).max()
    return lips[down > -0.2 * reach], lips[down < -0.5 * reach]


def build_correspondence(rest: np.ndarray, template: Template) -> Correspondence:
    """Match a subject's rest face (478 × 3, face axes, from ``geometry.rest_face``) to ``template``."""
    missing = [k for k in ANCHORS if k not in template.landmarks]
    if missing:
        raise TemplateError(
            f"template {template.name!r} lacks the landmarks {', '.join(missing)} that the match needs."
        )
    mp_idx = list(ANCHORS.values())
    tpl = template.vertices[[template.landmarks[k] for k in ANCHORS]].astype(np.float64)
    scale, rot, trans = similarity(rest[mp_idx], tpl)
    placed = scale * rest @ rot.T + trans  # the rest face in template space

    skin = np.ones(template.n_vertices, dtype=bool)
    for region in _NOT_SKIN:
        if region in template.regions:
            skin[template.regions[region]] = False
    front = np.flatnonzero(skin & (template.vertices[:, 2] > np.median(template.vertices[:, 2])))
    upper_lip, lower_lip = _lip_vertex_sets(template)
    groups = [
        (LIP_OUTER_UPPER + LIP_INNER_UPPER, upper_lip),
        (LIP_OUTER_LOWER + LIP_INNER_LOWER, lower_lip),
        (LIP_CORNERS, template.region("lips")),
        (JAW + CHEEKS + BROWS + EYELIDS + NOSE, front),
    ]
    points, vertices = [], []
    for mp_points, candidates in groups:
        cand = template.vertices[candidates, :2].astype(np.float64)
        for p in mp_points:
            d = np.linalg.norm(cand - placed[p, :2], axis=1)
            vertices.append(int(candidates[np.argmin(d)]))
            points.append(p)
    return Correspondence(np.asarray(points), np.asarray(vertices), scale, rot)


def landmark_solve(
    aligned: np.ndarray,
    rest: np.ndarray,
    template: Template,
    correspondence: Correspondence | None = None,
    depth_weight: float = 0.1,
    inner_lip_weight: int = 5,
    ridge: float = 1e-3,
) -> np.ndarray:
    """T × K weights (the template's basis order) from pose-free landmarks (T × 478 × 3); NaN rows stay NaN.

    ``depth_weight`` scales the residual along the camera axis (a monocular tracker's weakest); the inner-lip
    points count ``inner_lip_weight`` times, so that the lips meet in the targets wherever they meet in the
    video (with equal weights the fit trades a little lip contact for the cheeks and chin, and far fewer
    bilabials shut in the targets than in the video).
    """
    corr = correspondence or build_correspondence(rest, template)
    inner = np.flatnonzero(np.isin(corr.points, LIP_INNER_UPPER + LIP_INNER_LOWER))
    rows = np.concatenate([np.arange(len(corr.points)), *([inner] * (inner_lip_weight - 1))])
    disp = (aligned[:, corr.points[rows]] - rest[corr.points[rows]]) * corr.scale  # T × N × 3, template units
    disp = disp @ corr.rotation.T
    fitter = BasisFitter(template, corr.vertices[rows], axis_weights=(1.0, 1.0, depth_weight), ridge=ridge)
    ok = np.isfinite(disp).all(axis=(1, 2))
    out = np.full((len(aligned), fitter.k), np.nan, dtype=np.float32)
    if ok.any():
        out[ok] = fitter.fit(disp[ok], solver="projected").weights
    return out


def reorder_columns(values: np.ndarray, names: Sequence[str], wanted: Sequence[str]) -> np.ndarray:
    """T × len(names) columns → T × len(wanted) by name (0 where ``names`` lacks one); a row with any NaN (a
    lost face) becomes all NaN."""
    column = {n: i for i, n in enumerate(names)}
    out = np.zeros((len(values), len(wanted)), dtype=np.float64)
    for k, name in enumerate(wanted):
        if name in column:
            out[:, k] = values[:, column[name]]
    out[~np.isfinite(values).all(axis=1)] = np.nan
    return out


def calibrate_lip_channels(
    weights: np.ndarray, opening: np.ndarray, template: Template, names: Sequence[str]
) -> np.ndarray:
    """Per-channel gains (len(names),) that make the template's lip opening follow the tracked one.

    ``opening`` is the tracked inner-lip opening already in template units. Only the channels that move the
    template's lips apart or together get a gain (non-negative least squares over the valid frames); the rest
    keep 1.
    """
    direction = lip_gap_direction(template, names)
    lip_channels = np.flatnonzero(np.abs(direction) > 1e-6)
    ok = np.isfinite(weights).all(axis=1) & np.isfinite(opening)
    gains = np.ones(len(names))
    if ok.sum() < len(lip_channels) + 1:
        return gains
    design = weights[ok][:, lip_channels] * direction[lip_channels]
    fitted, _ = nnls(design, opening[ok])
    gains[lip_channels] = fitted
    return gains


def blendshape_targets(
    scores: np.ndarray,
    score_names: Sequence[str],
    opening: np.ndarray,
    template: Template,
    scale: float,
    rest_frames: np.ndarray | None = None,
) -> np.ndarray:
    """Method ``blendshape``: T × K calibrated MediaPipe scores.

    ``opening`` is in eye-corner units and ``scale`` the template units per eye-corner distance
    (``Correspondence.scale``). Each channel first loses the subject's resting value (its median over
    ``rest_frames``, the frames with the lips together; MediaPipe reads a squint or a dimple into many rest
    faces) and is stretched back to [0, 1]; then the lip channels get their landmark-calibrated gains.
    """
    w = reorder_columns(scores, score_names, template.basis_names)  # MediaPipe's names are ARKit's
    if rest_frames is not None and rest_frames.any():
        baseline = np.nanmedian(w[rest_frames], axis=0)
        baseline = np.where(np.isfinite(baseline), np.clip(baseline, 0.0, 0.9), 0.0)
        w = np.clip((w - baseline) / (1.0 - baseline), 0.0, 1.0)
    gains = calibrate_lip_channels(w, opening * scale, template, template.basis_names)
    return np.clip(w * gains, 0.0, 1.0).astype(np.float32)


def close_at_contact(
    weights: np.ndarray,
    opening: np.ndarray,
    rest_opening: float,
    template: Template,
    names: Sequence[str],
    speaking: np.ndarray | None = None,
) -> np.ndarray:
    """Where the tracked lips touch, make the targets' lips touch too: T × K weights (``names`` order).

    Neither method closes the template's lips exactly where the video's close (a fit trades a little lip contact
    for the cheeks and chin; MediaPipe's ``mouthClose`` runs small), and a target that leaves the lips a hair
    apart teaches a network to leave them apart. Contact frames are those whose tracked opening is at most
    ``CLOSED_SHARE`` of the clip's median opening while speaking (the benchmarks' own reading of "shut";
    ``speaking`` is a T mask, and without one every frame with the lips apart counts), where openings up to
    ``rest_opening`` (the subject's rest range) count as touching. On those
    frames the template's gap is brought down to the tracked one, scaled by the clip's own ratio of template
    gap to tracked opening: first by ``mouthClose`` (up to ``jawOpen``, so the jaw stays where the solve put
    it), then by scaling the lips' own opening channels down, and last the jaw, ``mouthClose`` with it so that
    it never exceeds ``jawOpen``. Every other frame is left as it is.
    """
    w = np.array(weights, dtype=np.float64)
    direction = lip_gap_direction(template, names)
    apart = np.maximum(np.asarray(opening, dtype=np.float64) - rest_opening, 0.0)
    ok = np.isfinite(w).all(axis=1) & np.isfinite(apart)
    if (ok & (apart > 0)).sum() < 2:
        return w.astype(np.float32)
    gap = np.where(ok, np.nan_to_num(w) @ direction, 0.0)
    ratio = max(float(gap[ok] @ apart[ok]) / float(apart[ok] @ apart[ok]), 0.0)  # template gap per unit opening
    over = ok & (apart > 0) if speaking is None or not (ok & speaking).any() else ok & np.asarray(speaking, bool)
    contact = ok & (np.nan_to_num(opening, nan=np.inf) <= CLOSED_SHARE * np.median(opening[over]))
    # a residue below 1 % of the speaking gap is shut enough (mouthClose never cancels jawOpen to the last bit)
    tolerance = 0.01 * max(float(np.median(gap[over])), 0.0)
    excess = np.where(contact, np.maximum(gap - ratio * apart - tolerance, 0.0), 0.0)
    column = {n: i for i, n in enumerate(names)}
    close, jaw = column.get("mouthClose"), column.get("jawOpen")
    if close is not None and jaw is not None and direction[close] < 0:
        add = np.minimum(excess / -direction[close], np.maximum(w[:, jaw] - w[:, close], 0.0))
        add = np.where(contact, add, 0.0)
        w[:, close] += add
        excess -= add * -direction[close]
    lips = direction > 0  # the lips' own opening channels first, then the jaw with mouthClose
    jaw_pair = np.zeros_like(lips)
    for c in (jaw, close):
        if c is not None:
            lips[c], jaw_pair[c] = False, True
    for scaled in (lips, jaw_pair):
        share = np.where(ok, np.nan_to_num(w[:, scaled]) @ direction[scaled], 0.0)  # what these channels open
        factor = np.ones(len(w))
        todo = (excess > 1e-12) & (share > 1e-12)
        factor[todo] = np.clip(1.0 - excess[todo] / share[todo], 0.0, 1.0)
        w[:, scaled] *= factor[:, None]
        excess = np.maximum(excess - (1.0 - factor) * share, 0.0)
    return w.astype(np.float32)


def eye_corner_distance(rest: np.ndarray) -> float:
    return float(np.linalg.norm(rest[EYE_OUTER_RIGHT] - rest[EYE_OUTER_LEFT]))


def to_arkit(weights: np.ndarray, basis_names: Sequence[str]) -> np.ndarray:
    """Template-order weights → the 52 ARKit columns speechmesh's datasets use (0 where the template lacks one)."""
    return reorder_columns(weights, basis_names, ARKIT_BLENDSHAPES).astype(np.float32)
