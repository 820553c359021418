"""Animate a user's own avatar: their .glb back, unchanged, plus one clip that drives its morph targets.

The file is read by the one glTF avatar reader, :mod:`speechmesh.face.avatars` (container, meshes, target names;
``MorphMesh`` and ``morph_meshes`` stay importable from here). Targets are matched to the animation's weight
channels by the Face templates rules (:func:`speechmesh.face.names.match_blendshapes`: case, separators and
namespaces ignored, ``_L``/``Left`` alike, split shapes driven by one channel, merged shapes by the mean of a pair). Unmatched targets keep the mesh's
default weight; they and the channels that drive nothing are listed in the metadata.

Everything already in the file (buffers, materials, skins, other animations, extensions, extras) stays as it
was: new data is appended to the end of the BIN chunk, new accessors and bufferViews after the existing ones.
"""

from __future__ import annotations

from typing import Any

from ..animation import Animation
from ..errors import TemplateError
from ..face.avatars import MorphMesh as MorphMesh  # importable from here, as before the reader was one
from ..face.avatars import morph_meshes, read_glb
from ..face.names import match_blendshapes, retarget
from .base import MEDIA_TYPES, Encoded, base_metadata, clip_keys, require_weights, weight_names
from .glb import BufferBuilder, write_glb

ANIMATION_NAME = "speechmesh"


def _binary_buffer(doc: dict[str, Any], binary: bytes | None) -> bytes:
    """The BIN chunk to append to; when the file has none, a new buffer 0 is inserted and the others renumbered."""
    buffers = doc.setdefault("buffers", [])
    if binary is not None and buffers and "uri" not in buffers[0]:
        return binary
    if binary is not None:
        raise TemplateError("the avatar file has a BIN chunk but its first buffer has a uri; export it again.")
    buffers.insert(0, {"byteLength": 0})
    for view in doc.get("bufferViews", []):
        view["buffer"] += 1
        meshopt = (view.get("extensions") or {}).get("EXT_meshopt_compression")
        if meshopt is not None:
            meshopt["buffer"] += 1
    return b""


def animate_avatar(animation: Animation, avatar_glb: bytes) -> Encoded:
    """The avatar's glb with an added clip "speechmesh" of its morph target weights."""
    weights = require_weights(animation, "an avatar animation")
    channels = weight_names(animation)
    doc, binary = read_glb(avatar_glb)
    meshes = morph_meshes(doc)
    if not meshes:
        raise TemplateError(
            "the avatar has no mesh with morph targets in its scene; export it with its blendshapes "
            "(shape keys) as glTF morph targets."
        )
    builder = BufferBuilder(doc, _binary_buffer(doc, binary))
    keys = clip_keys(animation.n_frames, animation.fps, animation.duration)
    key_weights = keys.mix(weights)
    samplers, anim_channels = [], []
    times = builder.accessor(keys.times, minmax=True)
    used: set[str] = set()
    unmatched: list[str] = []
    report = []
    for mesh in meshes:
        match = match_blendshapes(channels, mesh.target_names)
        values = retarget(key_weights, channels, mesh.target_names, match)
        for k, target in enumerate(mesh.target_names):
            if target in match.unmatched:
                values[:, k] = float(mesh.defaults[k])  # rest where nothing drives it, as the file had it
        used.update(c for chans in match.mapping.values() for c in chans)
        unmatched += match.unmatched
        samplers.append({"input": times, "output": builder.accessor(values.reshape(-1)), "interpolation": "LINEAR"})
        for node in mesh.nodes:
            anim_channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "weights"}})
        targets = {t: list(match.mapping.get(t, ())) for t in mesh.target_names}
        report.append({"mesh": mesh.name, "nodes": mesh.nodes, "targets": targets, "summary": match.report()})
    doc.setdefault("animations", []).append({"name": ANIMATION_NAME, "samplers": samplers, "channels": anim_channels})
    new_binary = builder.binary()
    doc["buffers"][0]["byteLength"] = len(new_binary)
    meta = base_metadata(animation)
    meta.update(
        space="avatar",
        animation_name=ANIMATION_NAME,
        clip_duration=float(keys.times[-1]),
        meshes=report,
        unmatched_targets=sorted(set(unmatched)),
        missing_channels=[c for c in channels if c not in used],
    )
    return Encoded(write_glb(doc, new_binary), MEDIA_TYPES["glb"], "glb", meta)
