"""glb (glTF 2.0 binary): the template mesh, its morph targets and one clip that plays the animation.

Weight space: one morph target per blendshape of the template's basis, named in ``mesh.extras.targetNames``, and
the clip animates their weights. Vertex space (a model that predicts offsets, or content offsets/vertices): the
morph targets are a basis of this sequence's own offsets — the smallest rank-K SVD (K ≤ 64) whose relative
reconstruction error ‖X − X̂‖/‖X‖ is at most ``tolerance`` — or, with ``lossless``, one target per frame holding
that frame's exact float32 offsets, keyed one-hot so that LINEAR playback interpolates frames exactly as vertex
animation would. Either way weights stay in [0, 1] (SVD coefficients are rescaled per component, and their
minima go into one constant "pca_offset" target at weight 1), because some importers clamp shape key values.

The clip's keys are the frames (i / fps) and one last key at exactly the audio's duration, holding the last frame
when the frames stop earlier, so the clip lasts the audio. Geometry stays in template units; the node's scale and
rotation bring it to glTF's metres and +Y up. UVs, when the template has them, are written as TEXCOORD_0 with v
flipped (templates use OpenGL/USD's bottom-left origin, glTF a top-left one).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..animation import Animation
from ..face.render import PALETTE, vertex_colors
from ..face.template import Template
from .base import (
    MEDIA_TYPES,
    ClipKeys,
    Encoded,
    UnsupportedContentError,
    base_metadata,
    check_content,
    clip_keys,
    require_weights,
    weight_names,
)
from .glb import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, BufferBuilder, moving_rows, write_glb

PCA_TOLERANCE = 1e-3
PCA_MAX_COMPONENTS = 64
SKIN = [0.80, 0.62, 0.52, 1.0]  # linear base colour of a plain skin material
_UP_TO_Y = {"Y": None, "Z": [-0.7071067811865476, 0.0, 0.0, 0.7071067811865476]}  # -90° about X takes +Z to +Y


@dataclass
class MorphSet:
    """Morph targets (K × V × 3) with names, their per-frame weights (T × K), and facts for the metadata."""

    names: list[str]
    targets: np.ndarray
    frame_weights: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth, area-weighted unit normals; a vertex on no (or only degenerate) faces gets +Y."""
    v = vertices.astype(np.float64)
    f = faces.astype(np.int64)
    n_face = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for i in range(3):
        np.add.at(n, f[:, i], n_face)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-20, n / np.maximum(length, 1e-300), [0.0, 1.0, 0.0])
    return n.astype(np.float32)


def _one_blas_thread():
    """One BLAS thread for the SVD: two threads gain at most 2× here, but on a busy server (model inference,
    other requests) oversubscribed OpenBLAS threads spin and make it 10× slower."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it BLAS keeps its own setting
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def pca_morphs(
    offsets: np.ndarray, tolerance: float = PCA_TOLERANCE, max_components: int = PCA_MAX_COMPONENTS
) -> MorphSet:
    """The smallest rank-K basis of the sequence's offsets (uncentred SVD, so the rest pose stays the template)."""
    t = offsets.shape[0]
    x = offsets.reshape(t, -1).astype(np.float64)
    with _one_blas_thread():
        gram = x @ x.T  # T × T: cheap for clip lengths, where T ≪ 3V
        lam, u = np.linalg.eigh(gram)
    lam, u = np.clip(lam[::-1], 0.0, None), u[:, ::-1]
    total = float(lam.sum())
    cap = max(1, min(max_components, t))
    if total == 0.0:
        k, errors = 1, np.zeros(1)
    else:
        tail = np.clip(total - np.cumsum(lam), 0.0, None)
        errors = np.sqrt(tail / total)  # errors[k-1]: relative error keeping k components
        reach = np.flatnonzero(errors[:cap] <= tolerance)
        k = int(reach[0]) + 1 if reach.size else cap
    s = np.sqrt(lam[:k])
    safe = np.where(s > 0, s, 1.0)
    with _one_blas_thread():
        comps = (u[:, :k].T @ x) / safe[:, None]  # unit rows (right singular vectors)
    coeffs = u[:, :k] * s  # T × K
    lo = coeffs.min(axis=0)
    span = coeffs.max(axis=0) - lo
    span = np.where(span > 0, span, 1.0)
    targets = comps * span[:, None]
    weights = (coeffs - lo) / span
    bias = (lo[:, None] * comps).sum(axis=0)
    names = [f"pca_{i:02d}" for i in range(k)]
    if np.any(bias != 0):
        targets = np.vstack([targets, bias[None]])
        weights = np.hstack([weights, np.ones((t, 1))])
        names.append("pca_offset")
    error = float(errors[k - 1])
    info = {"method": "pca", "components": k, "relative_error": error, "tolerance": tolerance,
            "tolerance_met": error <= tolerance, "max_components": max_components}  # fmt: skip
    return MorphSet(names, targets.reshape(len(names), -1, 3).astype(np.float32), weights.astype(np.float32), info)


def lossless_morphs(offsets: np.ndarray) -> MorphSet:
    """One target per frame with that frame's exact offsets, weighted one-hot."""
    t = offsets.shape[0]
    names = [f"frame_{i:05d}" for i in range(t)]
    info = {"method": "per-frame", "components": t, "relative_error": 0.0}
    return MorphSet(names, offsets.astype(np.float32), np.eye(t, dtype=np.float32), info)


def weight_morphs(animation: Animation) -> MorphSet:
    weights = require_weights(animation, "glb")
    basis = animation.template.basis
    if basis is None or basis.shape[0] != weights.shape[1]:
        have = "no blendshape basis" if basis is None else f"{basis.shape[0]} blendshapes"
        raise UnsupportedContentError(
            f"the template {animation.template.name!r} has {have} but the animation has {weights.shape[1]} weight "
            "channels, so glb weights cannot become morph targets; ask for content 'offsets' instead."
        )
    return MorphSet(weight_names(animation), basis.astype(np.float32), weights, {"method": "blendshapes"})


def morph_set(
    animation: Animation, content: str, lossless: bool, tolerance: float, max_components: int
) -> tuple[str, MorphSet]:
    check_content(content)
    has_basis = animation.template.basis is not None
    if content == "weights" or (content == "all" and animation.weights is not None and has_basis):
        return "weights", weight_morphs(animation)
    offsets = np.asarray(animation.offsets, dtype=np.float32)
    if lossless:
        return "vertex", lossless_morphs(offsets)
    return "vertex", pca_morphs(offsets, tolerance, max_components)


def _mesh_primitive(builder: BufferBuilder, tpl: Template, morphs: MorphSet) -> dict[str, Any]:
    verts = np.asarray(tpl.vertices, dtype=np.float32)
    n = verts.shape[0]
    attributes = {
        "POSITION": builder.accessor(verts, ARRAY_BUFFER, minmax=True),
        "NORMAL": builder.accessor(vertex_normals(verts, tpl.faces), ARRAY_BUFFER),
    }
    if painted(tpl):  # eyes, teeth, lips and the dark inner mouth in their own colours, for any glTF viewer
        attributes["COLOR_0"] = builder.accessor(vertex_colors(tpl).astype(np.float32), ARRAY_BUFFER)
    if tpl.uvs is not None:
        uv = np.asarray(tpl.uvs, dtype=np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]
        attributes["TEXCOORD_0"] = builder.accessor(uv, ARRAY_BUFFER)
    idx_dtype = np.uint16 if n < 0xFFFF else np.uint32  # 65535 would read as primitive restart
    indices = builder.accessor(np.asarray(tpl.faces, dtype=idx_dtype).reshape(-1), ELEMENT_ARRAY_BUFFER, minmax=False)
    targets = [{"POSITION": morph_accessor(builder, target)} for target in morphs.targets]
    return {"attributes": attributes, "indices": indices, "material": 0, "mode": 4, "targets": targets}


def painted(tpl: Template) -> bool:
    """Whether the template names regions that have colours of their own (the default head does)."""
    return any(len(tpl.regions.get(name, ())) for name in PALETTE) or "teeth_upper" in tpl.regions


def morph_accessor(builder: BufferBuilder, target: np.ndarray) -> int:
    """Sparse (moving vertices only) when that is smaller than the dense array, which it is for most shapes."""
    rows = moving_rows(target)
    n = target.shape[0]
    idx_bytes = 2 if n <= 0xFFFF else 4
    if rows.size == 0:  # an accessor without a bufferView reads as zeros
        acc = {"componentType": 5126, "count": n, "type": "VEC3", "min": [0.0] * 3, "max": [0.0] * 3}
        builder.doc["accessors"].append(acc)
        return len(builder.doc["accessors"]) - 1
    if rows.size * (idx_bytes + 12) < n * 12:
        return builder.sparse_accessor(target, rows, minmax=True)
    return builder.accessor(target, ARRAY_BUFFER, minmax=True)


def build_document(
    tpl: Template, morphs: MorphSet, keys: ClipKeys, extras: dict[str, Any]
) -> tuple[dict[str, Any], bytes]:
    doc: dict[str, Any] = {"asset": {"version": "2.0", "generator": "speechmesh", "extras": {"speechmesh": extras}}}
    builder = BufferBuilder(doc)
    primitive = _mesh_primitive(builder, tpl, morphs)
    node: dict[str, Any] = {"name": "Face", "mesh": 0}
    if tpl.meters_per_unit != 1.0:
        node["scale"] = [float(tpl.meters_per_unit)] * 3
    rotation = _UP_TO_Y.get(tpl.up_axis.upper())
    if rotation is not None:
        node["rotation"] = rotation
    key_weights = keys.mix(morphs.frame_weights)
    times = builder.accessor(keys.times, minmax=True)
    values = builder.accessor(key_weights.reshape(-1))
    mesh = {"name": tpl.name or "face", "primitives": [primitive], "weights": [0.0] * len(morphs.names)}
    mesh["extras"] = {"targetNames": morphs.names}
    # COLOR_0 multiplies the base colour, so a painted head carries its skin tone in the vertex colours instead
    base = [1.0, 1.0, 1.0, 1.0] if "COLOR_0" in primitive["attributes"] else SKIN
    pbr = {"baseColorFactor": base, "metallicFactor": 0.0, "roughnessFactor": 0.6}
    material = {"name": "skin", "pbrMetallicRoughness": pbr}
    sampler = {"input": times, "output": values, "interpolation": "LINEAR"}
    channel = {"sampler": 0, "target": {"node": 0, "path": "weights"}}
    animation = {"name": "speech", "samplers": [sampler], "channels": [channel]}
    doc.update(
        scene=0,
        scenes=[{"name": "Scene", "nodes": [0]}],
        nodes=[node],
        meshes=[mesh],
        materials=[material],
        animations=[animation],
    )
    binary = builder.binary()
    doc["buffers"] = [{"byteLength": len(binary)}]
    return doc, binary


def encode_glb(
    animation: Animation,
    content: str = "all",
    *,
    lossless: bool = False,
    tolerance: float = PCA_TOLERANCE,
    max_components: int = PCA_MAX_COMPONENTS,
) -> Encoded:
    space, morphs = morph_set(animation, content, lossless, tolerance, max_components)
    keys = clip_keys(animation.n_frames, animation.fps, animation.duration)
    meta = base_metadata(animation)
    meta.update(space=space, content=content, morph_targets=len(morphs.names), clip_duration=float(keys.times[-1]))
    if space == "weights":
        meta["blendshape_names"] = morphs.names
    else:
        meta["basis"] = morphs.info
    doc, binary = build_document(animation.template, morphs, keys, {**meta, "model": animation.model_id})
    targets = doc["meshes"][0]["primitives"][0]["targets"]
    meta["sparse_targets"] = sum("sparse" in doc["accessors"][t["POSITION"]] for t in targets)
    return Encoded(write_glb(doc, binary), MEDIA_TYPES["glb"], "glb", meta)
