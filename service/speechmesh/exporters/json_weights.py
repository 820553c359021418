"""Weights as JSON for light clients: names, per-frame times and values, the aligned words."""

from __future__ import annotations

import json

import numpy as np

from ..animation import Animation
from ..words import words_to_json
from .base import MEDIA_TYPES, Encoded, base_metadata, weight_names, weights_only

SCHEMA = "speechmesh.weights/1"
DECIMALS = 6  # weights live in [0, 1]: 1e-6 is far below anything visible and keeps the text short


def encode_json(animation: Animation, content: str = "all") -> Encoded:
    """``{"schema", "fps", "duration", "frame_count", "model", "names", "times", "weights", "words"}``.

    ``weights[i][k]`` is channel ``names[k]`` at ``times[i] = i / fps`` seconds, rounded to 6 decimals.
    """
    weights = weights_only(animation, content, "json")
    names = weight_names(animation)
    doc = {
        "schema": SCHEMA,
        "fps": float(animation.fps),
        "duration": float(animation.duration),
        "frame_count": animation.n_frames,
        "model": animation.model_id,
        "names": names,
        "times": np.round(animation.times, 6).tolist(),
        "weights": np.round(weights.astype(np.float64), DECIMALS).tolist(),
        "words": words_to_json(animation.words),
    }
    meta = base_metadata(animation)
    meta.update(content="weights", shape=list(weights.shape), blendshape_names=names)
    data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    return Encoded(data, MEDIA_TYPES["json"], "json", meta)
