"""The glTF 2.0 binary container: write a JSON chunk plus one BIN chunk, and a builder for buffer data.

Kept apart from the animation exporter because retargeting a user's avatar rewrites the same container. Reading
one is :func:`speechmesh.face.avatars.read_glb` (the one glTF avatar reader), re-exported here as ``read_glb``.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

# The container is read by the one glTF avatar reader (face.avatars); read_glb is importable from here too.
from ..face.avatars import BIN_CHUNK, JSON_CHUNK, MAGIC
from ..face.avatars import read_glb as read_glb

ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963
FLOAT, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5123, 5125
_COMPONENT = {np.dtype("<f4"): FLOAT, np.dtype("<u2"): UNSIGNED_SHORT, np.dtype("<u4"): UNSIGNED_INT}
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * (-len(data) % 4)


def write_glb(doc: dict[str, Any], binary: bytes | None) -> bytes:
    """Serialise a glTF document and its BIN chunk (buffers[0] without a uri) into one .glb."""
    js = _pad(json.dumps(doc, separators=(",", ":"), allow_nan=False).encode(), b" ")
    parts = [b"", struct.pack("<II", len(js), JSON_CHUNK), js]
    if binary is not None:
        pad = -len(binary) % 4
        parts += [struct.pack("<II", len(binary) + pad, BIN_CHUNK), binary, b"\0" * pad]
    parts[0] = struct.pack("<III", MAGIC, 2, 12 + sum(len(p) for p in parts))
    return b"".join(parts)  # one copy of the (possibly large) binary


class BufferBuilder:
    """Appends bufferViews and accessors to a document whose buffer 0 is the BIN chunk."""

    def __init__(self, doc: dict[str, Any], binary: bytes = b"") -> None:
        self.doc = doc
        self.parts: list[bytes] = [binary]
        self.length = len(binary)
        doc.setdefault("bufferViews", [])
        doc.setdefault("accessors", [])

    def binary(self) -> bytes:
        return b"".join(self.parts)

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = -self.length % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.length += pad
        bv: dict[str, Any] = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if target is not None:
            bv["target"] = target
        self.parts.append(data)
        self.length += len(data)
        self.doc["bufferViews"].append(bv)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array: np.ndarray, target: int | None = None, minmax: bool = False) -> int:
        """An accessor over a new tightly packed bufferView; rows are elements (N or N × c)."""
        a = np.ascontiguousarray(array)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        acc: dict[str, Any] = {
            "bufferView": self.view(a.tobytes(), target),
            "componentType": _COMPONENT[a.dtype],
            "count": int(a.shape[0]),
            "type": _TYPES[1 if a.ndim == 1 else a.shape[1]],
        }
        if minmax:
            acc.update(_minmax(a))
        return self._add(acc)

    def sparse_accessor(self, dense: np.ndarray, rows: np.ndarray, minmax: bool = False) -> int:
        """A float accessor of zeros with ``dense[rows]`` substituted; no bufferView, so zeros cost nothing."""
        idx_dtype = np.dtype("<u2") if dense.shape[0] <= 0xFFFF else np.dtype("<u4")
        idx = self.view(np.ascontiguousarray(rows, dtype=idx_dtype).tobytes())
        vals = self.view(np.ascontiguousarray(dense[rows], dtype="<f4").tobytes())
        acc: dict[str, Any] = {
            "componentType": FLOAT,
            "count": int(dense.shape[0]),
            "type": _TYPES[1 if dense.ndim == 1 else dense.shape[1]],
            "sparse": {
                "count": int(len(rows)),
                "indices": {"bufferView": idx, "componentType": _COMPONENT[idx_dtype]},
                "values": {"bufferView": vals},
            },
        }
        if minmax:
            acc.update(_minmax(dense.astype("<f4", copy=False)))
        return self._add(acc)

    def _add(self, acc: dict[str, Any]) -> int:
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1


def _minmax(a: np.ndarray) -> dict[str, list]:
    """Exact per-component bounds, as the validator recomputes them from the stored values."""
    cols = np.ascontiguousarray(a.reshape(a.shape[0], -1).T)  # reducing along contiguous rows is ~10× faster
    cast = float if a.dtype.kind == "f" else int
    return {"min": [cast(v) for v in cols.min(axis=1)], "max": [cast(v) for v in cols.max(axis=1)]}


def moving_rows(target: np.ndarray) -> np.ndarray:
    """Indices of the rows (vertices) of an N × 3 array that are not all zero."""
    return np.flatnonzero((target[:, 0] != 0) | (target[:, 1] != 0) | (target[:, 2] != 0))
