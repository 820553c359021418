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

from collections.abc import Mapping, Sequence

import numpy as np

from ..words import Phone
from .lower_face import bilabial_track, build_segments, frame_times
from .visemes import closes_lips

# Shapes that part the lips: scaled down by the closure so they cannot hold the lips open.
LIP_OPENERS = ("mouthFunnel", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
               "tongueOut")  # fmt: skip


def shut_lips(out: np.ndarray, index: Mapping[str, int], closure: np.ndarray | None) -> None:
    """In place: the lips of ``out`` (T × K ARKit weights, ``index`` their columns) shut by ``closure`` per frame.

    The one implementation of a closure, for the teacher rig (its bilabials and pauses) and for a network's
    output (``close_lips_at_bilabials``). mouthClose is first held to at most jawOpen (ARKit's mouthClose closes
    the lips of an open jaw; more than the jaw opens would push them through each other), then raised to
    ``closure × jawOpen``; the shapes that part the lips (``LIP_OPENERS``) are scaled by ``1 − closure``.
    ``closure`` None: only the mouthClose ≤ jawOpen bound.
    """
    jaw = out[:, index["jawOpen"]]
    close = np.minimum(out[:, index["mouthClose"]], jaw)
    if closure is None:
        out[:, index["mouthClose"]] = close
        return
    out[:, index["mouthClose"]] = np.maximum(close, closure * jaw)  # closure ≤ 1 and close ≤ jaw: never through
    for name in LIP_OPENERS:
        if name in index:
            out[:, index[name]] *= 1.0 - closure


def close_lips_at_bilabials(
    weights: np.ndarray,
    names: Sequence[str],
    phones: Sequence[Phone],
    duration: float,
    fps: float,
    count_span: tuple[float, float] | None = None,
) -> tuple[np.ndarray, int]:
    """``weights`` (T × K, ARKit-named columns) with the lips shut over every bilabial; and how many it closed.

    Everywhere, mouthClose is held to at most jawOpen (``shut_lips``). Weights without ``jawOpen`` and
    ``mouthClose`` columns (another rig) come back unchanged. ``count_span`` (seconds, in the weights' time):
    count only the bilabials whose middle lies in it, as a stream's window counts the frames it emits, so
    overlapping windows never count a closure twice.
    """
    index = {n: i for i, n in enumerate(names)}
    if "jawOpen" not in index or "mouthClose" not in index:
        return weights, 0
    out = weights.copy()
    segments = build_segments(phones, duration) if phones else []
    closure = bilabial_track(segments, frame_times(len(weights), fps), fps) if segments else None
    if closure is None or not closure.any():
        shut_lips(out, index, None)
        return out.astype(weights.dtype, copy=False), 0
    shut_lips(out, index, closure)
    lo, hi = count_span if count_span is not None else (-np.inf, np.inf)
    n_closed = sum(1 for s in segments if not s.rest and closes_lips(s.label) and lo <= (s.start + s.end) / 2 < hi)
    return out.astype(weights.dtype, copy=False), n_closed
