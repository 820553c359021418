"""Weights as Audio2Face's blendshape JSON export, which Maya-ACE and several engine tools read.

``{"exportFps", "trackPath", "numPoses", "numFrames", "facsNames", "weightMat"}``: ``weightMat[i][k]`` is pose
``facsNames[k]`` at frame ``i`` (time ``i / exportFps``). ARKit names are written capitalised, as Audio2Face-3D
names them (``JawOpen``); an avatar's own names are kept as they are.
"""

from __future__ import annotations

import json

import numpy as np

from ..animation import Animation
from ..face.arkit import ARKIT_BLENDSHAPES, capitalised
from .base import (
    MEDIA_TYPES,
    Encoded,
    UnsupportedContentError,
    base_metadata,
    check_content,
    require_weights,
    weight_names,
)

_ARKIT = {n.lower() for n in ARKIT_BLENDSHAPES}
DECIMALS = 6


def encode_a2f_json(animation: Animation, content: str = "all") -> Encoded:
    check_content(content)
    if content in ("offsets", "vertices"):
        raise UnsupportedContentError(
            f"a2f.json carries blendshape weights only; for {content} choose npz, glb or USD."
        )
    weights = require_weights(animation, "a2f.json")
    names = [capitalised(n) if n.lower() in _ARKIT else n for n in weight_names(animation)]
    doc = {
        "exportFps": float(animation.fps),
        "trackPath": "",
        "numPoses": len(names),
        "numFrames": int(weights.shape[0]),
        "facsNames": names,
        "weightMat": np.round(weights.astype(np.float64), DECIMALS).tolist(),
    }
    meta = base_metadata(animation)
    meta.update(content="weights", shape=list(weights.shape), blendshape_names=weight_names(animation))
    data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    return Encoded(data, MEDIA_TYPES["a2f.json"], "a2f.json", meta)
