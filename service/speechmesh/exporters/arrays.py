"""numpy and raw-float exports: npz (everything a reader needs), npy (one array), f32 (bare little-endian floats).

The decoders are the other half of the round trip, for tests and for clients written in Python.
"""

from __future__ import annotations

import io
import json
import zipfile
from typing import Any

import numpy as np

from ..animation import Animation
from .base import (
    MEDIA_TYPES,
    Encoded,
    UnsupportedContentError,
    base_metadata,
    content_arrays,
    weight_names,
    words_json,
)

CONTENT_KEYS = ("offsets", "vertices", "weights")


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(array, order="C"), allow_pickle=False)  # keeps 0-d scalars 0-d
    return buf.getvalue()


def _single(animation: Animation, content: str, fmt: str) -> tuple[str, np.ndarray]:
    if content == "all":
        raise UnsupportedContentError(
            f"{fmt} holds one array, so content 'all' is ambiguous; choose 'offsets', 'vertices' or 'weights', "
            "or ask for npz to get them all."
        )
    ((name, array),) = content_arrays(animation, content, fmt).items()
    return name, array


def encode_npz(animation: Animation, content: str = "all", compress_level: int | None = None) -> Encoded:
    """One zip of .npy members: the content's arrays plus fps, template, landmarks, names, words and model id.

    Strings are stored as numpy unicode arrays (JSON where the value is a mapping or a list of records), so
    ``np.load`` reads every member without ``allow_pickle``. Members are stored uncompressed by default: float
    vertex data barely deflates (about 30% smaller at level 1) and deflating a 10 s clip costs several times the
    whole request; pass ``compress_level`` (1-9) to deflate anyway.
    """
    arrays: dict[str, np.ndarray] = dict(content_arrays(animation, content, "npz"))
    tpl = animation.template
    names = weight_names(animation) if animation.weights is not None else []
    arrays.update(
        fps=np.asarray(animation.fps, dtype=np.float64),
        duration=np.asarray(animation.duration, dtype=np.float64),
        times=animation.times,
        template_vertices=np.asarray(tpl.vertices, dtype=np.float32),
        faces=np.asarray(tpl.faces, dtype=np.int32),
        landmarks=np.asarray(json.dumps({k: int(v) for k, v in tpl.landmarks.items()})),
        blendshape_names=np.asarray(names, dtype=str) if names else np.zeros(0, dtype="<U1"),
        words=np.asarray(words_json(animation)),
        model=np.asarray(animation.model_id),
    )
    buf = io.BytesIO()
    mode = zipfile.ZIP_STORED if compress_level is None else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(buf, "w", compression=mode, compresslevel=compress_level) as zf:
        for name, array in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=array.nbytes > 2**31) as member:
                np.lib.format.write_array(member, np.asarray(array, order="C"), allow_pickle=False)
    meta = base_metadata(animation)
    meta.update(content=content, arrays={k: list(v.shape) for k, v in arrays.items() if k in CONTENT_KEYS})
    if names:
        meta["blendshape_names"] = names
    return Encoded(buf.getvalue(), MEDIA_TYPES["npz"], "npz", meta)


def encode_npy(animation: Animation, content: str) -> Encoded:
    name, array = _single(animation, content, "npy")
    meta = base_metadata(animation)
    meta.update(content=name, shape=list(array.shape), dtype="float32")
    if name == "weights":
        meta["blendshape_names"] = weight_names(animation)
    return Encoded(_npy_bytes(array), MEDIA_TYPES["npy"], "npy", meta)


def encode_f32(animation: Animation, content: str) -> Encoded:
    """Bare float32 values, little-endian, C order; the shape and fps travel in the metadata only."""
    name, array = _single(animation, content, "f32")
    meta = base_metadata(animation)
    meta.update(content=name, shape=list(array.shape), dtype="float32", byte_order="little")
    if name == "weights":
        meta["blendshape_names"] = weight_names(animation)
    return Encoded(np.ascontiguousarray(array, dtype="<f4").tobytes(), MEDIA_TYPES["f32"], "f32", meta)


def decode_npz(data: bytes) -> dict[str, Any]:
    """Every member of an npz export; strings come back as ``str``, JSON members parsed."""
    out: dict[str, Any] = {}
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        for key in z.files:
            value = z[key]
            if value.dtype.kind == "U" and value.ndim == 0:
                text = str(value)
                out[key] = json.loads(text) if key in ("landmarks", "words") else text
            elif key == "blendshape_names":
                out[key] = [str(v) for v in value]
            else:
                out[key] = value
    return out


def decode_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def decode_f32(data: bytes, shape: list[int] | tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(data, dtype="<f4").reshape(tuple(shape))
