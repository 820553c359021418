"""Articulation constraints applied to a network's ARKit weights, from the aligned phones.

A regression network trained with MSE smooths short events: a bilabial closure lasts two or three frames, and
in the audio it is mostly silence, so the network's lips come together only part of the way (see the model
card: bilabial closure 0.33 on real speech without this step). Production lip-sync systems close the lips
explicitly where the phones say they must meet; this does the same with the teacher's own timing
(``lower_face.bilabial_track``): over the middle of every P, B and M the lips shut over whatever jaw opening
the network chose (ARKit's mouthClose = jawOpen), and the shapes that part the lips are withheld. Everything
else the network predicted (jaw, rounding, smile, the upper face) is kept.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..words import Phone
from .lower_face import bilabial_track, build_segments, frame_times
from .visemes import closes_lips

# Shapes that part the lips: scaled down by the closure so they cannot hold the lips open.
LIP_OPENERS = ("mouthFunnel", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
               "tongueOut")  # fmt: skip


def close_lips_at_bilabials(
    weights: np.ndarray, names: Sequence[str], phones: Sequence[Phone], duration: float, fps: float
) -> tuple[np.ndarray, int]:
    """``weights`` (T × K, ARKit-named columns) with the lips shut over every bilabial; and how many it closed.

    Everywhere, mouthClose is held to at most jawOpen: ARKit's mouthClose closes the lips of an open jaw, and
    more than the jaw opens would push them through each other (a network trained on tracked faces can ask for
    it). Weights without ``jawOpen`` and ``mouthClose`` columns (another rig) come back unchanged.
    """
    index = {n: i for i, n in enumerate(names)}
    if "jawOpen" not in index or "mouthClose" not in index:
        return weights, 0
    out = weights.copy()
    out[:, index["mouthClose"]] = np.minimum(out[:, index["mouthClose"]], out[:, index["jawOpen"]])
    segments = build_segments(phones, duration) if phones else []
    closure = bilabial_track(segments, frame_times(len(weights), fps), fps) if segments else None
    if closure is None or not closure.any():
        return out.astype(weights.dtype, copy=False), 0
    jaw = out[:, index["jawOpen"]]
    close = out[:, index["mouthClose"]]
    out[:, index["mouthClose"]] = np.maximum(close, closure * jaw)  # closure ≤ 1 and close ≤ jaw: never through
    for name in LIP_OPENERS:
        if name in index:
            out[:, index[name]] *= 1.0 - closure
    n_closed = sum(1 for s in segments if not s.rest and closes_lips(s.label))
    return out.astype(weights.dtype, copy=False), n_closed
