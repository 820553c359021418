"""Speaking styles: a one-hot over the training speakers, or a convex mix of them (§3.3)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence

import numpy as np

from .errors import UnknownStyleError

StyleSpec = str | Mapping[str, float] | None


def style_vector(styles: Sequence[str], spec: StyleSpec = None) -> np.ndarray:
    """The style input for one request.

    ``None`` or ``""`` gives the even mix of every training style (a neutral default that favours no speaker);
    a name gives its one-hot; a mapping, or JSON text of one, gives a convex mix whose weights must be
    non-negative and sum to 1.
    """
    n = len(styles)
    if n == 0:
        raise UnknownStyleError("the model has no speaking styles")
    if spec is None or (isinstance(spec, str) and not spec.strip()):
        return np.full(n, 1.0 / n, dtype=np.float32)
    if isinstance(spec, str):
        text = spec.strip()
        if text.startswith("{"):
            try:
                spec = json.loads(text)
            except (ValueError, RecursionError) as exc:  # also nested too deep, an integer of 4300+ digits
                raise UnknownStyleError(
                    f'style mix is not valid JSON ({exc}); send e.g. {{"{styles[0]}": 1.0}}.'
                ) from None
        else:
            return _one_hot(styles, text)
    if not isinstance(spec, Mapping) or not spec:
        raise UnknownStyleError("a style mix must be a non-empty JSON object of style name → weight.")
    vec = np.zeros(n, dtype=np.float32)
    for name, weight in spec.items():
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(_as_float(weight)):
            raise UnknownStyleError(f"style weight for {name!r} must be a finite number, got {weight!r:.40}.")
        if weight < 0:
            raise UnknownStyleError(f"style weight for {name!r} is negative ({weight}); mix weights must be ≥ 0.")
        vec += float(weight) * _one_hot(styles, str(name))
    total = float(vec.sum())
    if abs(total - 1.0) > 1e-3:
        raise UnknownStyleError(f"style mix weights sum to {total:.4f}; they must sum to 1.")
    return vec / total


def _as_float(weight: float) -> float:
    try:
        return float(weight)
    except OverflowError:  # an integer too large for a float
        return math.inf


def _one_hot(styles: Sequence[str], name: str) -> np.ndarray:
    lookup = {s.lower(): i for i, s in enumerate(styles)}
    i = lookup.get(name.strip().lower())
    if i is None:
        raise UnknownStyleError(f"unknown style {name!r}; valid styles are: {', '.join(styles)}.")
    vec = np.zeros(len(styles), dtype=np.float32)
    vec[i] = 1.0
    return vec
