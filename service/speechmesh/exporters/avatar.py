"""Animate a user's own avatar: their .glb back, unchanged, plus one clip that drives its morph targets.

Targets are matched to the animation's weight channels by name, forgivingly: case and separators do not matter,
nor a namespace prefix (``blendShape1.jawOpen``); the sides ``_L``/``.L``/``Left``/``_left`` are the same; a
sided target with no sided channel follows the unsided channel (``browInnerUp_L`` and ``browInnerUp_R`` both
follow ``browInnerUp``), and an unsided target whose channels come in two sides follows their mean. Unmatched
targets keep the mesh's default weight; they and the channels that drive nothing are listed in the metadata.

Everything already in the file (buffers, materials, skins, other animations, extensions, extras) stays as it
was: new data is appended to the end of the BIN chunk, new accessors and bufferViews after the existing ones.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..animation import Animation
from ..errors import TemplateError
from .base import MEDIA_TYPES, Encoded, base_metadata, clip_keys, require_weights, weight_names
from .glb import BufferBuilder, read_glb, write_glb

ANIMATION_NAME = "speechmesh"
_SEPARATED_SIDE = re.compile(r"[_\-. ](l|left|r|right)$", re.IGNORECASE)
_CAMEL_SIDE = re.compile(r"(?<=[a-z0-9])(L|R|Left|Right)$")
_WORD_SIDE = re.compile(r"(left|right)$", re.IGNORECASE)


def name_key(name: str) -> tuple[str, str | None]:
    """(stem, side) of a blendshape name: ``eyeBlink_L``, ``EyeBlinkLeft`` and ``eyeblink.l`` → ("eyeblink", "left")."""
    rest = name.strip()
    side = None
    for pattern in (_SEPARATED_SIDE, _CAMEL_SIDE, _WORD_SIDE):
        m = pattern.search(rest)
        if m and m.start() > 0:
            side = "left" if m.group(1).lower().startswith("l") else "right"
            rest = rest[: m.start()]
            break
    rest = re.split(r"[.:|]", rest)[-1]  # namespace or blendShape-node prefix
    return re.sub(r"[^a-z0-9]", "", rest.lower()), side


@dataclass
class TargetMatch:
    """How each of a mesh's targets is driven: by channel indices (averaged), or not at all (empty)."""

    sources: list[list[int]]
    how: list[str]  # "exact", "split", "merged" or "unmatched"


def match_targets(channels: list[str], targets: list[str]) -> TargetMatch:
    by_key: dict[tuple[str, str | None], int] = {}
    for i, name in enumerate(channels):
        by_key.setdefault(name_key(name), i)
    sources: list[list[int]] = []
    how: list[str] = []
    for name in targets:
        stem, side = name_key(name)
        if (stem, side) in by_key:
            sources.append([by_key[stem, side]])
            how.append("exact")
        elif side is not None and (stem, None) in by_key:
            sources.append([by_key[stem, None]])
            how.append("split")
        elif side is None and (stem, "left") in by_key and (stem, "right") in by_key:
            sources.append([by_key[stem, "left"], by_key[stem, "right"]])
            how.append("merged")
        else:
            sources.append([])
            how.append("unmatched")
    return TargetMatch(sources, how)


@dataclass
class MorphMesh:
    index: int
    name: str
    target_names: list[str]
    nodes: list[int]
    defaults: list[float] = field(default_factory=list)


def morph_meshes(doc: dict[str, Any]) -> list[MorphMesh]:
    """Meshes that have morph targets and at least one node using them."""
    found = []
    nodes = doc.get("nodes", [])
    for mi, mesh in enumerate(doc.get("meshes", [])):
        prims = mesh.get("primitives", [])
        n = len(prims[0].get("targets", [])) if prims else 0
        if n == 0:
            continue
        names = (mesh.get("extras") or {}).get("targetNames") or (prims[0].get("extras") or {}).get("targetNames")
        if not isinstance(names, list) or len(names) != n:
            names = [f"target_{i}" for i in range(n)]  # unnamed: nothing will match, and the metadata says so
        users = [ni for ni, node in enumerate(nodes) if node.get("mesh") == mi]
        defaults = mesh.get("weights") or [0.0] * n
        if users:
            found.append(MorphMesh(mi, mesh.get("name", f"mesh {mi}"), [str(s) for s in names], users, defaults))
    return found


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
    used: set[int] = set()
    unmatched: list[str] = []
    report = []
    for mesh in meshes:
        match = match_targets(channels, mesh.target_names)
        columns = []
        for k, src in enumerate(match.sources):
            if src:
                columns.append(key_weights[:, src].mean(axis=1))
                used.update(src)
            else:
                columns.append(np.full(len(keys.times), float(mesh.defaults[k]), dtype=np.float32))
                unmatched.append(mesh.target_names[k])
        values = builder.accessor(np.stack(columns, axis=1).astype(np.float32).reshape(-1))
        samplers.append({"input": times, "output": values, "interpolation": "LINEAR"})
        for node in mesh.nodes:
            anim_channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "weights"}})
        drive = zip(mesh.target_names, match.sources, match.how, strict=True)
        report.append(
            {"mesh": mesh.name, "nodes": mesh.nodes, "targets": {t: ([channels[i] for i in s], h) for t, s, h in drive}}
        )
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
        missing_channels=[c for i, c in enumerate(channels) if i not in used],
    )
    return Encoded(write_glb(doc, new_binary), MEDIA_TYPES["glb"], "glb", meta)
