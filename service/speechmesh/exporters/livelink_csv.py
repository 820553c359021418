"""Weights as a Live Link Face CSV: the take file Epic's Live Link Face app records, which MetaHuman Animator,
Unreal's importers and Blender add-ons read (and ``speechmesh import-livelink`` reads back).

One row per frame: ``Timecode`` (``HH:MM:SS:FF.fff``, frame FF within the second at the animation's rate, from
00:00:00:00), ``BlendShapeCount`` (61), the 52 ARKit shapes capitalised in the app's order, then the head and eye
rotations (0: speechmesh does not move the head yet). Values are written with 9 significant digits, which
float32 survives exactly.
"""

from __future__ import annotations

import io
import math

import numpy as np

from ..animation import Animation
from ..face.arkit import ARKIT_BLENDSHAPES, LIVE_LINK_HEAD_AND_EYES, arkit_columns, capitalised
from .base import MEDIA_TYPES, Encoded, UnsupportedContentError, base_metadata, weight_names, weights_only

HEADER = ["Timecode", "BlendShapeCount", *(capitalised(n) for n in ARKIT_BLENDSHAPES), *LIVE_LINK_HEAD_AND_EYES]
VALUE_COUNT = len(ARKIT_BLENDSHAPES) + len(LIVE_LINK_HEAD_AND_EYES)  # 61, as the app's UDP packet has too


def arkit_weights(animation: Animation, content: str, fmt: str) -> np.ndarray:
    """T × 52 weights in ARKit order (0 for a shape the animation lacks); refused when it names none of them."""
    given = weights_only(animation, content, fmt)
    columns = arkit_columns(weight_names(animation))
    if all(c is None for c in columns):
        raise UnsupportedContentError(
            f"{fmt} carries the 52 ARKit blendshapes, and this animation's channels ({', '.join(weight_names(animation)[:4])}"
            " …) include none of them; animate an ARKit-named avatar or ask for json or npz."
        )
    out = np.zeros((given.shape[0], len(ARKIT_BLENDSHAPES)), dtype=np.float32)
    for k, c in enumerate(columns):
        if c is not None:
            out[:, k] = given[:, c]
    return out


def timecode(seconds: float, fps: float) -> str:
    """``HH:MM:SS:FF.fff`` of a time from midnight, FF counted at ``fps``."""
    whole = math.floor(seconds + 1e-9)
    frame = max((seconds - whole) * fps, 0.0)
    h, rest = divmod(whole, 3600)
    m, s = divmod(rest, 60)
    return f"{h % 24:02d}:{m:02d}:{s:02d}:{frame:06.3f}"


def encode_csv(animation: Animation, content: str = "all") -> Encoded:
    weights = arkit_weights(animation, content, "csv")
    fps = float(animation.fps)
    buf = io.StringIO()
    buf.write(",".join(HEADER) + "\n")
    pad = ",0" * len(LIVE_LINK_HEAD_AND_EYES)
    for i, row in enumerate(weights):
        values = ",".join(f"{v:.9g}" for v in row.tolist())
        buf.write(f"{timecode(i / fps, fps)},{VALUE_COUNT},{values}{pad}\n")
    meta = base_metadata(animation)
    meta.update(content="weights", shape=list(weights.shape), blendshape_names=list(ARKIT_BLENDSHAPES))
    return Encoded(buf.getvalue().encode(), MEDIA_TYPES["csv"], "csv", meta)
