"""speechmesh's one reader of users' glTF avatars, and of ARKit-named rigs as OBJ folders.

Every glTF avatar goes through here: ``speechmesh import-video`` reads one into a :class:`Template`
(:func:`load_gltf`), and ``speechmesh animate --avatar`` and REST uploads animate one in place (``exporters.encode``
→ ``exporters.avatar``, which takes :func:`read_glb` and :func:`morph_meshes` from here).

glTF is read by a small reader of our own (JSON + binary buffer + accessors, sparse accessors included), because
general mesh loaders drop morph targets. Target names come from ``mesh.extras.targetNames`` (the de-facto
convention) or the first primitive's ``extras.targetNames`` (:func:`target_names`). As a template, the mesh with
the most morph targets is used; its primitives are concatenated. Positions are taken in the mesh's own space
(node transforms are not applied); glTF is metres and Y up by specification.

Region masks and landmarks are taken from the caller when given, else estimated from the ARKit shapes themselves
(see :func:`estimate_metadata`).
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import TemplateError
from .template import LANDMARKS, REGIONS, Template

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# ---------------------------------------------------------------------------------------------------------------
# glTF


MAGIC = 0x46546C67  # "glTF"
JSON_CHUNK = 0x4E4F534A
BIN_CHUNK = 0x004E4942


def read_glb(data: bytes, what: str = "the avatar file") -> tuple[dict[str, Any], bytes | None]:
    """The JSON document and the BIN chunk (or None) of a .glb; a TemplateError says what is wrong with it.

    ``what`` names the file in the messages (an upload is "the avatar file").
    """
    if len(data) < 20:
        raise TemplateError(f"{what} is too short to be a .glb; upload a binary glTF 2.0 file.")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != MAGIC:
        raise TemplateError(f"{what} is not a binary glTF (.glb); export it from your tool as glTF Binary.")
    if version != 2:
        raise TemplateError(f"{what} is glTF version {version}; only glTF 2.0 is supported.")
    if length > len(data):
        raise TemplateError(f"{what} is truncated: its header says {length} bytes, it has {len(data)}.")
    doc: dict[str, Any] | None = None
    binary: bytes | None = None
    offset = 12
    while offset + 8 <= length:
        size, kind = struct.unpack_from("<II", data, offset)
        body = data[offset + 8 : offset + 8 + size]
        if len(body) < size:
            raise TemplateError(f"{what} is truncated inside a chunk; export it again.")
        if kind == JSON_CHUNK and doc is None:
            try:
                doc = json.loads(body.decode("utf-8"))
            except (UnicodeDecodeError, ValueError) as exc:
                raise TemplateError(f"{what}'s JSON chunk does not parse: {exc}") from None
        elif kind == BIN_CHUNK and binary is None:
            binary = bytes(body)
        offset += 8 + size
    if not isinstance(doc, dict):
        raise TemplateError(f"{what} has no JSON chunk; it is not a valid .glb.")
    return doc, binary


def _read_gltf(path: Path) -> tuple[dict, list[bytes]]:
    """A .glb or .gltf file's document and its buffers (the BIN chunk, data URIs, files beside it)."""
    raw = path.read_bytes()
    if raw[:4] == b"glTF":
        doc, bin_chunk = read_glb(raw, f"the avatar file {path}")
        buffers = []
        for i, buf in enumerate(doc.get("buffers", [])):
            inline = i == 0 and "uri" not in buf
            buffers.append((bin_chunk or b"") if inline else _load_uri(path, buf.get("uri", "")))
        return doc, buffers
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TemplateError(f"{path} is neither a GLB nor a glTF JSON file ({exc}).") from None
    return doc, [_load_uri(path, b.get("uri", "")) for b in doc.get("buffers", [])]


def target_names(mesh: dict[str, Any]) -> list[str] | None:
    """A glTF mesh's morph target names, from ``extras.targetNames`` on the mesh or else its first primitive;
    None when the mesh has no targets or the names are missing or do not count one per target."""
    prims = mesh.get("primitives") or []
    n = len(prims[0].get("targets", [])) if prims else 0
    names = (mesh.get("extras") or {}).get("targetNames")
    if not names and prims:
        names = (prims[0].get("extras") or {}).get("targetNames")
    if n == 0 or not isinstance(names, list) or len(names) != n:
        return None
    return [str(s) for s in names]


@dataclass
class MorphMesh:
    """A mesh of a glTF document with morph targets, and the nodes that show it."""

    index: int
    name: str
    target_names: list[str]
    nodes: list[int]
    defaults: list[float] = field(default_factory=list)


def morph_meshes(doc: dict[str, Any]) -> list[MorphMesh]:
    """Meshes that have morph targets and at least one node using them (to animate an avatar in place)."""
    found = []
    nodes = doc.get("nodes", [])
    for mi, mesh in enumerate(doc.get("meshes", [])):
        prims = mesh.get("primitives", [])
        n = len(prims[0].get("targets", [])) if prims else 0
        if n == 0:
            continue
        # unnamed targets get placeholder names: nothing will match them, and the metadata says so
        names = target_names(mesh) or [f"target_{i}" for i in range(n)]
        users = [ni for ni, node in enumerate(nodes) if node.get("mesh") == mi]
        defaults = mesh.get("weights") or [0.0] * n
        if users:
            found.append(MorphMesh(mi, mesh.get("name", f"mesh {mi}"), names, users, defaults))
    return found


def _load_uri(path: Path, uri: str) -> bytes:
    if uri.startswith("data:"):
        return base64.b64decode(uri.split(",", 1)[1])
    target = path.parent / uri
    if not uri or not target.exists():
        raise TemplateError(f"{path}: buffer file {uri!r} not found next to the glTF file.")
    return target.read_bytes()


def _accessor(doc: dict, buffers: list[bytes], index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    dtype = np.dtype(_COMPONENT[acc["componentType"]]).newbyteorder("<")
    width, count = _WIDTH[acc["type"]], acc["count"]
    if "bufferView" in acc:
        view = doc["bufferViews"][acc["bufferView"]]
        data = buffers[view.get("buffer", 0)]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        stride = view.get("byteStride", 0) or dtype.itemsize * width
        rows = np.ndarray((count, width), dtype=dtype, buffer=data, offset=start, strides=(stride, dtype.itemsize))
        out = rows.astype(np.float64 if dtype.kind == "f" else np.int64)
    else:
        out = np.zeros((count, width), dtype=np.float64)
    if acc.get("normalized") and dtype.kind in "iu":
        out = out / float(np.iinfo(dtype).max)
    sparse = acc.get("sparse")
    if sparse:
        idx_info, val_info = sparse["indices"], sparse["values"]
        n = sparse["count"]
        iview = doc["bufferViews"][idx_info["bufferView"]]
        idt = np.dtype(_COMPONENT[idx_info["componentType"]]).newbyteorder("<")
        ibuf = buffers[iview.get("buffer", 0)]
        idx = np.frombuffer(ibuf, idt, n, iview.get("byteOffset", 0) + idx_info.get("byteOffset", 0))
        vview = doc["bufferViews"][val_info["bufferView"]]
        vbuf = buffers[vview.get("buffer", 0)]
        vals = np.frombuffer(vbuf, dtype, n * width, vview.get("byteOffset", 0) + val_info.get("byteOffset", 0))
        out = out.copy()
        out[idx.astype(np.int64)] = vals.reshape(n, width)
    return out


def load_gltf(
    path: str | Path,
    mesh: str | int | None = None,
    regions: Mapping[str, Sequence[int]] | None = None,
    landmarks: Mapping[str, int] | None = None,
) -> Template:
    """Read a .glb/.gltf mesh with morph targets as a template (basis = the morph targets' position deltas)."""
    p = Path(path)
    if not p.exists():
        raise TemplateError(f"avatar file {p} does not exist.")
    doc, buffers = _read_gltf(p)
    meshes = doc.get("meshes", [])
    if not meshes:
        raise TemplateError(f"{p} has no meshes.")
    if mesh is None:
        chosen = max(range(len(meshes)), key=lambda i: len(meshes[i]["primitives"][0].get("targets", [])))
    elif isinstance(mesh, int):
        chosen = mesh
    else:
        names = [m.get("name") for m in meshes]
        if mesh not in names:
            raise TemplateError(f"{p} has no mesh named {mesh!r} (it has {names}).")
        chosen = names.index(mesh)
    m = meshes[chosen]
    prims = m["primitives"]
    n_targets = len(prims[0].get("targets", []))
    if n_targets == 0:
        raise TemplateError(f"mesh {m.get('name', chosen)!r} in {p} has no morph targets; export it with shape keys.")
    shape_names = target_names(m)
    if shape_names is None:
        raise TemplateError(
            f"mesh {m.get('name', chosen)!r} in {p} has {n_targets} morph targets but no matching "
            "extras.targetNames; re-export with target names (Blender: 'Export shape key names')."
        )
    verts, faces, deltas, uvs, offset = [], [], [], [], 0
    for prim in prims:
        if prim.get("mode", 4) != 4:
            raise TemplateError(f"{p}: only triangle primitives are supported (mode 4), got mode {prim['mode']}.")
        if len(prim.get("targets", [])) != n_targets:
            raise TemplateError(f"{p}: primitives of one mesh disagree on the number of morph targets.")
        v = _accessor(doc, buffers, prim["attributes"]["POSITION"])
        idx = (
            _accessor(doc, buffers, prim["indices"]).reshape(-1, 3)
            if "indices" in prim
            else np.arange(len(v)).reshape(-1, 3)
        )
        verts.append(v)
        faces.append(idx + offset)
        if "TEXCOORD_0" in prim["attributes"]:
            uvs.append(_accessor(doc, buffers, prim["attributes"]["TEXCOORD_0"]))
        deltas.append(
            np.stack(
                [
                    _accessor(doc, buffers, t["POSITION"]) if "POSITION" in t else np.zeros_like(v)
                    for t in prim["targets"]
                ]
            )
        )
        offset += len(v)
    return build_template(
        name=m.get("name") or p.stem,
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces),
        basis=np.concatenate(deltas, axis=1),
        names=shape_names,
        uvs=np.concatenate(uvs) if len(uvs) == len(prims) else None,
        regions=regions,
        landmarks=landmarks,
    )


# ---------------------------------------------------------------------------------------------------------------
# OBJ folders


def read_obj(path: str | Path, vertices_only: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices, triangles (polygons fanned) and per-vertex UVs (first use wins) of an OBJ file.

    ``vertices_only`` skips faces and UVs (the shapes of a folder share the neutral's topology).
    """
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except OSError as exc:
        raise TemplateError(f"cannot read OBJ file {path}: {exc}") from None
    vlines = [ln[2:] for ln in lines if ln.startswith("v ")]
    if not vlines:
        raise TemplateError(f"OBJ file {path} has no vertices.")
    flat = np.array(" ".join(vlines).split(), dtype=np.float64)
    if flat.size == 3 * len(vlines):
        v = flat.reshape(-1, 3)
    else:  # w components or vertex colours: take the first three numbers of each line
        v = np.array([[float(c) for c in ln.split()[:3]] for ln in vlines])
    if vertices_only:
        return v, np.zeros((0, 3), dtype=np.int64), None
    tex, faces, uv_of = [], [], {}
    n = len(v)
    for line in lines:
        if line.startswith("vt "):
            tex.append([float(c) for c in line.split()[1:3]])
        elif line.startswith("f "):
            corners = []
            for token in line.split()[1:]:
                fields = token.split("/")
                vi = int(fields[0])
                vi = vi - 1 if vi > 0 else n + vi
                corners.append(vi)
                if len(fields) > 1 and fields[1]:
                    ti = int(fields[1])
                    uv_of.setdefault(vi, ti - 1 if ti > 0 else len(tex) + ti)
            faces += [(corners[0], corners[i], corners[i + 1]) for i in range(1, len(corners) - 1)]
    uvs = None
    if tex and len(uv_of) == n:
        t = np.asarray(tex)
        uvs = t[[uv_of[i] for i in range(n)]]
    return v, np.asarray(faces, dtype=np.int64).reshape(-1, 3), uvs


def load_obj_folder(
    folder: str | Path,
    neutral: str = "neutral",
    regions: Mapping[str, Sequence[int]] | None = None,
    landmarks: Mapping[str, int] | None = None,
    meters_per_unit: float = 1.0,
) -> Template:
    """A folder with ``<neutral>.obj`` and one OBJ per shape (file stem = shape name), all with the same vertices.

    OBJ carries no units: pass ``meters_per_unit`` (0.01 for a rig modelled in centimetres).
    """
    d = Path(folder)
    base = d / f"{neutral}.obj"
    if not base.exists():
        raise TemplateError(f"{d} has no {neutral}.obj; name the neutral mesh {neutral}.obj or pass neutral=.")
    v0, faces, uvs = read_obj(base)
    names, deltas = [], []
    for f in sorted(d.glob("*.obj")):
        if f == base:
            continue
        v, _, _ = read_obj(f, vertices_only=True)
        if v.shape != v0.shape:
            raise TemplateError(
                f"{f.name} has {len(v)} vertices but {base.name} has {len(v0)}; shapes must share the mesh."
            )
        names.append(f.stem)
        deltas.append(v - v0)
    if not names:
        raise TemplateError(f"{d} holds only the neutral mesh; add one OBJ per blendshape.")
    tpl = build_template(d.name, v0, faces, np.stack(deltas), names, uvs, regions, landmarks)
    tpl.meters_per_unit = float(meters_per_unit)
    return tpl


# ---------------------------------------------------------------------------------------------------------------
# metadata


def build_template(
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    basis: np.ndarray,
    names: list[str],
    uvs: np.ndarray | None = None,
    regions: Mapping[str, Sequence[int]] | None = None,
    landmarks: Mapping[str, int] | None = None,
) -> Template:
    """Validate arrays, take supplied metadata or estimate what is missing, and return the template."""
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise TemplateError(f"avatar {name!r}: faces index vertices outside 0..{len(v) - 1}.")
    est_regions, est_marks = estimate_metadata(v, np.asarray(basis, dtype=np.float32), names)
    reg = {k: np.asarray(x, dtype=np.int32) for k, x in est_regions.items()}
    marks = dict(est_marks)
    for k, x in (regions or {}).items():
        idx = np.asarray(x, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(v)):
            raise TemplateError(f"region {k!r} indexes vertices outside 0..{len(v) - 1}.")
        reg[k] = idx.astype(np.int32)
    for k, i in (landmarks or {}).items():
        if not 0 <= int(i) < len(v):
            raise TemplateError(f"landmark {k!r} = {i} is outside 0..{len(v) - 1}.")
        marks[k] = int(i)
    return Template(
        name=name, vertices=v, faces=f.astype(np.int32), basis=np.asarray(basis, dtype=np.float32), basis_names=list(names),
        regions=reg, landmarks=marks, uvs=None if uvs is None else np.asarray(uvs, dtype=np.float32),
    )  # fmt: skip


def _motion(basis: np.ndarray, names: Sequence[str], wanted: Sequence[str]) -> np.ndarray | None:
    """Per-vertex max displacement over the shapes whose parsed base names are in ``wanted`` (any side)."""
    from .names import parse_name

    picked = [i for i, n in enumerate(names) if parse_name(n)[0] in wanted]
    if not picked:
        return None
    return np.linalg.norm(basis[picked], axis=2).max(axis=0)


def _sided(basis: np.ndarray, names: Sequence[str], base: str, side: str) -> np.ndarray | None:
    from .names import parse_name

    picked = [i for i, n in enumerate(names) if parse_name(n) == (base, side)]
    return None if not picked else np.linalg.norm(basis[picked], axis=2).max(axis=0)


def estimate_metadata(vertices: np.ndarray, basis: np.ndarray, names: Sequence[str]) -> tuple[dict, dict]:
    """Regions and landmarks estimated from the ARKit shapes of a rig (documented heuristics).

    - lips: vertices that mouthFunnel/mouthPucker/mouthRoll* (or else mouthClose) move by > 35 % of their peak;
    - upper_face / lower_face: vertices moved by > 5 % of the peak by brow/eye/cheekSquint/noseSneer shapes vs
      jaw/mouth/cheekPuff/tongue shapes, each vertex given to the group that moves it more;
    - eyes: vertices eyeBlink* or eyeLook* move by > 20 % of their peak;
    - upper_lip_mid / lower_lip_mid: the closest pair of (upper lip, lower lip) vertices near the lips' mid-plane,
      the lower lip being the lip vertices jawOpen moves by more than half its peak over the lips;
    - mouth_corner_l / _r: lip vertices furthest to the avatar's left / right (the left side is the one that
      eyeBlinkLeft moves, so mirrored rigs come out right);
    - brow_inner_*: the vertex browInnerUp (or its split sides) moves most on each side;
    - upper_lid_*: the vertex eyeBlink<side> moves most; lower_lid_*: the nearly still vertex closest to where
      that upper-lid vertex lands.
    Landmarks or regions that the rig's shapes cannot support are left out (the caller can supply them).
    """
    regions: dict[str, np.ndarray] = {}
    marks: dict[str, int] = {}
    v = np.asarray(vertices, dtype=np.float64)
    if basis.size == 0:
        return regions, marks
    lip_m = _motion(basis, names, ("mouthfunnel", "mouthpucker", "mouthrollupper", "mouthrolllower"))
    if lip_m is None:
        lip_m = _motion(basis, names, ("mouthclose",))
    upper_m = _motion(
        basis,
        names,
        ("browdown", "browinnerup", "browouterup", "eyeblink", "eyesquint", "eyewide", "cheeksquint", "nosesneer"),
    )
    lower_m = _motion(
        basis, names, ("jawopen", "jawforward", "jaw", "mouthclose", "mouthfunnel", "mouthpucker", "mouthsmile",
                       "mouthfrown", "mouthstretch", "mouthlowerdown", "mouthupperup", "mouthpress", "cheekpuff", "mouth")
    )  # fmt: skip
    eye_m = _motion(basis, names, ("eyeblink", "eyelookup", "eyelookdown", "eyelookin", "eyelookout"))
    if lip_m is not None and lip_m.max() > 0:
        regions["lips"] = np.flatnonzero(lip_m > 0.35 * lip_m.max())
    if upper_m is not None and lower_m is not None:
        um = upper_m / max(upper_m.max(), 1e-12)
        lm = lower_m / max(lower_m.max(), 1e-12)
        regions["upper_face"] = np.flatnonzero((um > 0.05) & (um >= lm))
        lower = (lm > 0.05) & (lm > um)
        if "lips" in regions:
            lower[regions["lips"]] = True
        regions["lower_face"] = np.flatnonzero(lower)
        regions["upper_face"] = np.setdiff1d(regions["upper_face"], regions["lower_face"])
    if eye_m is not None and eye_m.max() > 0:
        regions["eyes"] = np.flatnonzero(eye_m > 0.2 * eye_m.max())

    blink_l = _sided(basis, names, "eyeblink", "L")
    centre_x = float(np.median(v[regions["lips"], 0])) if "lips" in regions else float(np.median(v[:, 0]))
    left_sign = 1.0
    if blink_l is not None and blink_l.max() > 0:
        left_sign = 1.0 if v[blink_l > 0.5 * blink_l.max(), 0].mean() >= centre_x else -1.0

    jaw = _motion(basis, names, ("jawopen",))
    if "lips" in regions and jaw is not None:
        lips = regions["lips"]
        jm = jaw[lips]
        lower_lip, upper_lip = lips[jm > 0.5 * jm.max()], lips[jm <= 0.5 * jm.max()]
        width = np.ptp(v[lips, 0])
        near = lambda idx: idx[np.abs(v[idx, 0] - centre_x) < 0.08 * width]  # noqa: E731
        up, lo = near(upper_lip), near(lower_lip)
        if len(up) and len(lo):
            d = np.linalg.norm(v[up][:, None] - v[lo][None], axis=2)
            i, j = np.unravel_index(np.argmin(d), d.shape)
            marks["upper_lip_mid"], marks["lower_lip_mid"] = int(up[i]), int(lo[j])
        x = (v[lips, 0] - centre_x) * left_sign
        marks["mouth_corner_l"], marks["mouth_corner_r"] = int(lips[np.argmax(x)]), int(lips[np.argmin(x)])
    brow = _motion(basis, names, ("browinnerup",))
    if brow is not None and brow.max() > 0:
        for tag, sign in (("l", left_sign), ("r", -left_sign)):
            side = (v[:, 0] - centre_x) * sign > 0
            if side.any():
                marks[f"brow_inner_{tag}"] = int(np.flatnonzero(side)[np.argmax(brow[side])])
    for tag, side in (("l", "L"), ("r", "R")):
        picked = [i for i, n in enumerate(names) if _parse(n) == ("eyeblink", side)]
        if not picked:
            continue
        delta = basis[picked[0]]
        mag = np.linalg.norm(delta, axis=1)
        top = int(np.argmax(mag))
        landing = v[top] + delta[top]
        still = np.flatnonzero(mag < 0.3 * mag[top])
        if len(still):
            marks[f"upper_lid_{tag}"] = top
            marks[f"lower_lid_{tag}"] = int(still[np.argmin(np.linalg.norm(v[still] - landing, axis=1))])
    return regions, marks


def _parse(name: str) -> tuple[str, str | None]:
    from .names import parse_name

    return parse_name(name)


def missing_metadata(template: Template) -> list[str]:
    """Required regions and landmarks a template still lacks (empty when metrics can run on it)."""
    out = [f"region {r}" for r in REGIONS if r not in template.regions or len(template.regions[r]) == 0]
    return out + [f"landmark {k}" for k in LANDMARKS if k not in template.landmarks]
