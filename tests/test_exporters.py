"""Exporters: every format read back by the tools that consume it (numpy, glTF-Validator, three.js, usd-core)."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from speechmesh.animation import Animation
from speechmesh.errors import SpeechmeshError, TemplateError
from speechmesh.exporters import (
    CONTENTS,
    FORMATS,
    MEDIA_TYPES,
    UnknownFormatError,
    UnsupportedContentError,
    encode,
    format_from_extension,
)
from speechmesh.exporters.arrays import decode_f32, decode_npy, decode_npz
from speechmesh.exporters.base import clip_keys
from speechmesh.exporters.glb import read_glb
from speechmesh.exporters.gltf import encode_glb
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.face.template import Template
from speechmesh.words import Word

REPO = Path(__file__).resolve().parents[1]
ICT = REPO.parent / "shared" / "assets" / "ict-facekit" / "face_f16.npz"
JS = REPO / "tests" / "js"
WORDS = [Word("hello", 0.10, 0.42), Word("there", 0.50, 0.95)]


# --- fixtures: a small procedural face and the ICT FaceKit rig ---------------------------------------------------


def procedural_template(up_axis: str = "Z") -> Template:
    """A 9 × 7 bumped grid, Z up, in centimetres, with UVs and three shapes that each move a part of it."""
    nx, ny = 9, 7
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    x, y = (u - 0.5) * 10.0, (v - 0.5) * 8.0
    z = 2.0 * np.exp(-(x**2 + y**2) / 20.0)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3).astype(np.float32)
    if up_axis == "Y":
        verts = verts[:, [0, 2, 1]] * [1, 1, -1]
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    basis = np.zeros((3, len(verts), 3), np.float32)
    low = verts[:, 1] < 0 if up_axis == "Z" else verts[:, 2] > 0
    basis[0, low, 2] = -0.5 * np.abs(verts[low, 0]) / 5.0  # jawOpen: lower half drops
    basis[1, verts[:, 0] > 2.0] = [0.3, 0.2, 0.0]  # mouthSmileLeft: one side
    basis[2, :4] = [0.0, 0.0, 0.4]  # browInnerUp: four vertices
    return Template(
        name="grid", vertices=verts, faces=faces.astype(np.int32), basis=basis,
        basis_names=["jawOpen", "mouthSmileLeft", "browInnerUp"],
        landmarks={"upper_lip_mid": 31, "lower_lip_mid": 22}, uvs=np.stack([u, v], -1).reshape(-1, 2).astype(np.float32),
        meters_per_unit=0.01, up_axis=up_axis,
    )  # fmt: skip


def smooth_weights(n_frames: int, n_channels: int, seed: int, active: int | None = None) -> np.ndarray:
    """Speech-like channel curves in [0, 1]: a few slow sinusoids per channel, some channels left at rest."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None] / 25.0
    w = np.zeros((n_frames, n_channels))
    for _ in range(3):
        w += rng.uniform(0.1, 0.4, n_channels) * np.sin(
            2 * np.pi * rng.uniform(0.5, 4.0, n_channels) * t + rng.uniform(0, 6, n_channels)
        )
    w = np.clip(w + 0.3, 0.0, 1.0)
    if active is not None:
        w[:, active:] = 0.0
    return w.astype(np.float32)


@pytest.fixture(scope="module")
def grid() -> Template:
    return procedural_template()


@pytest.fixture(scope="module")
def ict() -> Template:
    if not ICT.exists():
        pytest.skip(f"ICT FaceKit rig not found at {ICT} (shared assets sit beside the repo)")
    d = np.load(ICT)
    return Template(name="ict-facekit", vertices=d["neutral"].astype(np.float32), faces=d["triangles"].astype(np.int32),
                    basis=d["deltas"].astype(np.float32), basis_names=[str(n) for n in d["names"]],
                    meters_per_unit=0.01, up_axis="Y")  # fmt: skip


def weights_animation(tpl: Template, n_frames: int = 12, duration: float = 0.47, seed: int = 0) -> Animation:
    w = smooth_weights(n_frames, len(tpl.basis_names), seed)
    return Animation(fps=25.0, duration=duration, template=tpl, weights=w, weight_names=list(tpl.basis_names),
                     words=WORDS, model_id="test-weights")  # fmt: skip


def vertex_animation(tpl: Template, n_frames: int = 40, duration: float = 1.6, seed: int = 1) -> Animation:
    """A vertex-space model's output: offsets of a few shapes plus small per-vertex detail no basis has."""
    w = smooth_weights(n_frames, tpl.basis.shape[0], seed, active=8)
    offsets = np.tensordot(w, tpl.basis, axes=1)
    rng = np.random.default_rng(seed)
    offsets += 1e-4 * rng.standard_normal(offsets.shape) * (np.abs(offsets) > 0)
    return Animation(fps=25.0, duration=duration, template=tpl, offsets_=offsets.astype(np.float32), words=WORDS,
                     model_id="test-offsets")  # fmt: skip


# --- node: Khronos glTF-Validator and three.js ---------------------------------------------------------------------


@pytest.fixture(scope="session")
def node() -> str:
    exe = shutil.which("node")
    if exe is None:
        pytest.skip("node is not installed; the glb checks need Node.js 20 with npm (apt-get install nodejs npm)")
    if not (JS / "node_modules" / "gltf-validator").exists() or not (JS / "node_modules" / "three").exists():
        npm = shutil.which("npm")
        assert npm, "node is installed but npm is not; install npm to fetch gltf-validator and three"
        done = subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=JS, capture_output=True, text=True)
        assert done.returncode == 0, f"npm ci in tests/js failed:\n{done.stderr[-2000:]}"
    return exe


def check_glbs(node: str, tmp_path: Path, files: dict[str, bytes], times: list[float] = ()) -> dict[str, dict]:
    request = {"files": []}
    for name, data in files.items():
        path = tmp_path / f"{name}.glb"
        path.write_bytes(data)
        request["files"].append({"path": str(path), "times": list(times)})
    done = subprocess.run([node, str(JS / "validate.mjs")], input=json.dumps(request), capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    results = {Path(r["path"]).stem: r for r in json.loads(done.stdout)}
    for name, r in results.items():
        assert r["validator"]["numErrors"] == 0, (name, r["validator"]["messages"])
        assert "error" not in r["three"], (name, r["three"].get("error"))
    return results


def expected_at(values: np.ndarray, fps: float, duration: float, t: float) -> np.ndarray:
    """A per-frame array at time t, linear between frames, held after the last one, as a player should show it."""
    pos = min(t, duration) * fps
    i = min(int(np.floor(pos)), len(values) - 1)
    j = min(i + 1, len(values) - 1)
    a = pos - i if j > i else 0.0
    return (1 - a) * values[i] + a * values[j]


# --- a small independent glb reader for the tests: accessors, sparse included ---------------------------------------

_DTYPES = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    width = _WIDTH[acc["type"]]

    def view(bv_index: int, dtype: str, count: int, offset: int = 0) -> np.ndarray:
        bv = doc["bufferViews"][bv_index]
        start = bv.get("byteOffset", 0) + offset
        return np.frombuffer(binary, dtype=dtype, count=count, offset=start)

    if "bufferView" in acc:
        out = view(
            acc["bufferView"], _DTYPES[acc["componentType"]], acc["count"] * width, acc.get("byteOffset", 0)
        ).copy()
    else:
        out = np.zeros(acc["count"] * width, dtype=_DTYPES[acc["componentType"]])
    out = out.reshape(acc["count"], width)
    if "sparse" in acc:
        sp = acc["sparse"]
        rows = view(sp["indices"]["bufferView"], _DTYPES[sp["indices"]["componentType"]], sp["count"])
        out[rows] = view(sp["values"]["bufferView"], _DTYPES[acc["componentType"]], sp["count"] * width).reshape(
            -1, width
        )
    return out


def glb_morph_targets(data: bytes) -> tuple[dict, np.ndarray]:
    doc, binary = read_glb(data)
    prim = doc["meshes"][0]["primitives"][0]
    return doc, np.stack([read_accessor(doc, binary, t["POSITION"]) for t in prim["targets"]])


# --- formats, contents and errors ------------------------------------------------------------------------------------


def test_formats_contents_and_media_types_are_the_documented_ones():
    assert FORMATS == ("npz", "npy", "f32", "json", "glb", "usda", "usdc", "usdz", "csv", "a2f.json")
    assert CONTENTS == ("offsets", "vertices", "weights", "all")
    assert set(MEDIA_TYPES) == set(FORMATS)
    assert MEDIA_TYPES["glb"] == "model/gltf-binary" and MEDIA_TYPES["usdz"] == "model/vnd.usdz+zip"
    assert MEDIA_TYPES["json"] == "application/json" and MEDIA_TYPES["usda"] == "model/vnd.usda"
    assert MEDIA_TYPES["csv"] == "text/csv" and MEDIA_TYPES["a2f.json"] == "application/json"


def test_format_from_extension():
    assert format_from_extension("out/clip.GLB") == "glb"
    assert format_from_extension("a.b/face.usdz") == "usdz"
    assert format_from_extension("face.usd") == "usdc"
    with pytest.raises(UnknownFormatError, match=r"\.npz, \.npy"):
        format_from_extension("clip.fbx")


def test_unknown_format_and_content_are_typed_errors_listing_valid_values(grid):
    anim = weights_animation(grid)
    with pytest.raises(UnknownFormatError) as err:
        encode(anim, "fbx")
    assert isinstance(err.value, SpeechmeshError) and err.value.http_status == 400
    assert err.value.kind == "unknown-format" and "npz, npy, f32, json, glb, usda, usdc, usdz" in err.value.detail
    with pytest.raises(UnsupportedContentError, match="offsets, vertices, weights, all") as err:
        encode(anim, "npz", "normals")
    assert err.value.kind == "unsupported-content" and err.value.http_status == 400


def test_ambiguous_or_missing_content_says_what_to_ask_for(grid):
    with pytest.raises(UnsupportedContentError, match="'all' is ambiguous.*npz"):
        encode(weights_animation(grid), "npy")
    with pytest.raises(UnsupportedContentError, match="no blendshape weights.*'offsets'"):
        encode(vertex_animation(grid), "f32", "weights")
    with pytest.raises(UnsupportedContentError, match="weights only"):
        encode(weights_animation(grid), "json", "offsets")
    with pytest.raises(UnsupportedContentError, match="format glb"):
        encode(weights_animation(grid), "usdz", avatar_glb=b"glTF")


# --- every format, both spaces, both templates ---------------------------------------------------------------------


def test_every_format_on_both_spaces_and_templates(node, tmp_path, grid, ict):
    from pxr import UsdGeom

    glbs, expected = {}, {}
    for tpl in (grid, ict):
        for anim in (weights_animation(tpl), vertex_animation(tpl, n_frames=16, duration=0.7)):
            tag = f"{tpl.name}-{'weights' if anim.weights is not None else 'vertex'}"
            for fmt in FORMATS:
                content = "offsets" if fmt in ("npy", "f32") else "all"
                if fmt in ("json", "csv", "a2f.json") and anim.weights is None:  # weights-only formats
                    with pytest.raises(UnsupportedContentError):
                        encode(anim, fmt, content)
                    continue
                enc = encode(anim, fmt, content)
                assert enc.extension == fmt and enc.media_type == MEDIA_TYPES[fmt], tag
                assert enc.metadata["frame_count"] == anim.n_frames and enc.metadata["fps"] == 25.0
                json.dumps(enc.metadata)  # goes into response headers / a JSON envelope as is
                if fmt == "npz":
                    np.testing.assert_array_equal(decode_npz(enc.data)["offsets"], anim.offsets)
                elif fmt == "npy":
                    np.testing.assert_array_equal(decode_npy(enc.data), anim.offsets)
                elif fmt == "f32":
                    np.testing.assert_array_equal(decode_f32(enc.data, enc.metadata["shape"]), anim.offsets)
                elif fmt == "json":
                    assert json.loads(enc.data)["names"] == tpl.basis_names
                elif fmt == "a2f.json":
                    assert json.loads(enc.data)["numFrames"] == anim.n_frames
                elif fmt == "csv":
                    assert enc.data.decode().count("\n") == anim.n_frames + 1  # the header and a row per frame
                elif fmt == "glb":
                    glbs[tag] = enc.data
                    names = tpl.basis_names if anim.weights is not None else None
                    expected[tag] = (anim.duration, names, enc.metadata["morph_targets"])
                else:
                    stage = open_stage(tmp_path, enc)
                    points = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Mesh")).GetPointsAttr()
                    assert points.GetNumTimeSamples() == anim.n_frames, (tag, fmt)
                    assert usd_errors(stage) == [], (tag, fmt)
    results = check_glbs(node, tmp_path, glbs)
    for tag, (duration, names, n_targets) in expected.items():
        three = results[tag]["three"]
        assert len(three["clips"]) == 1 and abs(three["clips"][0]["duration"] - duration) < 1e-6, tag
        (mesh,) = three["meshes"]
        assert len(mesh["morphTargetNames"]) == n_targets
        if names is not None:
            assert mesh["morphTargetNames"] == names, tag


def test_default_head_exports_validate(node, tmp_path):
    from speechmesh.face.default import default_template

    head = default_template()
    anim = weights_animation(head, n_frames=20, duration=0.8)
    r = check_glbs(node, tmp_path, {"head": encode(anim, "glb").data})["head"]
    assert r["three"]["meshes"][0]["morphTargetNames"] == head.basis_names
    assert r["three"]["meshes"][0]["vertexCount"] == head.n_vertices
    stage = open_stage(tmp_path, encode(anim, "usdz"))
    assert usd_errors(stage) == []


# --- arrays: npz, npy, f32 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["weights", "vertex"])
def test_npz_round_trip_carries_arrays_and_metadata_exactly(grid, kind):
    anim = weights_animation(grid) if kind == "weights" else vertex_animation(grid)
    enc = encode(anim, "npz")
    assert enc.extension == "npz" and enc.media_type == MEDIA_TYPES["npz"]
    got = decode_npz(enc.data)
    np.testing.assert_array_equal(got["offsets"], anim.offsets)
    np.testing.assert_array_equal(got["vertices"], grid.vertices[None] + anim.offsets)
    np.testing.assert_array_equal(got["template_vertices"], grid.vertices)
    np.testing.assert_array_equal(got["faces"], grid.faces)
    np.testing.assert_array_equal(got["times"], np.arange(anim.n_frames) / 25.0)
    assert float(got["fps"]) == 25.0 and float(got["duration"]) == anim.duration
    assert got["landmarks"] == {"upper_lip_mid": 31, "lower_lip_mid": 22}
    assert got["words"] == [
        {"word": "hello", "start": 0.10, "end": 0.42},
        {"word": "there", "start": 0.50, "end": 0.95},
    ]
    assert got["model"] == anim.model_id
    if kind == "weights":
        np.testing.assert_array_equal(got["weights"], anim.weights)
        assert got["blendshape_names"] == ["jawOpen", "mouthSmileLeft", "browInnerUp"]
    else:
        assert "weights" not in got and got["blendshape_names"] == []
    # np.load reads it without pickles, as any numpy client would
    with np.load(__import__("io").BytesIO(enc.data), allow_pickle=False) as z:
        assert z["offsets"].shape == (anim.n_frames, grid.n_vertices, 3)


def test_npz_with_one_content_holds_only_that_array(grid):
    got = decode_npz(encode(weights_animation(grid), "npz", "weights").data)
    assert "weights" in got and "offsets" not in got and "vertices" not in got


def test_npz_can_be_deflated(grid):
    from speechmesh.exporters.arrays import encode_npz

    anim = vertex_animation(grid)
    stored, deflated = encode_npz(anim), encode_npz(anim, compress_level=6)
    assert len(deflated.data) < len(stored.data)
    np.testing.assert_array_equal(decode_npz(deflated.data)["offsets"], anim.offsets)


@pytest.mark.parametrize("content", ["offsets", "vertices", "weights"])
def test_npy_and_f32_round_trip(grid, content):
    anim = weights_animation(grid)
    want = {"offsets": anim.offsets, "vertices": anim.vertices, "weights": anim.weights}[content]
    npy = encode(anim, "npy", content)
    np.testing.assert_array_equal(decode_npy(npy.data), want)
    f32 = encode(anim, "f32", content)
    assert f32.metadata["shape"] == list(want.shape) and f32.metadata["fps"] == 25.0
    assert f32.metadata["frame_count"] == anim.n_frames and f32.metadata["byte_order"] == "little"
    assert len(f32.data) == want.size * 4
    np.testing.assert_array_equal(decode_f32(f32.data, f32.metadata["shape"]), want)
    if content == "weights":
        assert f32.metadata["blendshape_names"] == grid.basis_names


# --- json ----------------------------------------------------------------------------------------------------------


def test_json_weights_schema_and_numbers(grid):
    anim = weights_animation(grid)
    enc = encode(anim, "json")
    assert enc.media_type == "application/json"
    doc = json.loads(enc.data)
    assert set(doc) == {"schema", "fps", "duration", "frame_count", "model", "names", "times", "weights", "words"}
    assert doc["schema"] == "speechmesh.weights/1" and doc["fps"] == 25.0 and doc["duration"] == 0.47
    assert doc["names"] == grid.basis_names and doc["frame_count"] == 12 and doc["model"] == "test-weights"
    np.testing.assert_allclose(doc["times"], np.arange(12) / 25.0, atol=1e-9)
    np.testing.assert_allclose(np.array(doc["weights"]), anim.weights, atol=5e-7)
    assert doc["words"][1] == {"word": "there", "start": 0.5, "end": 0.95}


def test_json_needs_weights(grid):
    with pytest.raises(UnsupportedContentError, match="no blendshape weights"):
        encode(vertex_animation(grid), "json")


# --- glb -----------------------------------------------------------------------------------------------------------


def test_clip_keys_end_exactly_at_the_audio():
    k = clip_keys(250, 25.0, 10.0)  # frames cover the audio: one held key at 10 s
    assert len(k.times) == 251 and k.times[-1] == np.float32(10.0) and k.lo[-1] == k.hi[-1] == 249
    k = clip_keys(10, 25.0, 0.5)  # frames stop at 0.36 s: the last one is held to 0.5 s
    assert k.times[-1] == np.float32(0.5) and k.lo[-1] == 9 and k.alpha[-1] == 0
    k = clip_keys(30, 25.0, 0.52)  # frames run past the audio: cut, the end on frame 13
    assert k.times[-1] == np.float32(0.52) and len(k.times) == 14 and k.lo[-1] == k.hi[-1] == 13
    k = clip_keys(30, 25.0, 0.51)  # ... or between frames 12 and 13
    assert len(k.times) == 14 and (k.lo[-1], k.hi[-1]) == (12, 13) and k.alpha[-1] == pytest.approx(0.75)
    assert np.all(np.diff(k.times) > 0)


@pytest.mark.parametrize("which", ["grid", "ict"])
def test_glb_weight_space_plays_the_weights_in_three_js(node, tmp_path, request, which):
    tpl = request.getfixturevalue(which)
    anim = weights_animation(tpl, n_frames=25, duration=1.13, seed=3)  # frames stop at 0.96 s; audio 1.13 s
    enc = encode(anim, "glb", "weights")
    assert enc.media_type == "model/gltf-binary" and enc.metadata["space"] == "weights"
    times = [0.0, 0.3, 0.52, 0.96, 1.05, 1.13]
    r = check_glbs(node, tmp_path, {which: enc.data}, times)[which]
    assert r["validator"]["numWarnings"] == 0, r["validator"]["messages"]
    three = r["three"]
    assert len(three["clips"]) == 1
    assert abs(three["clips"][0]["duration"] - anim.duration) <= 1.0 / anim.fps
    assert three["clips"][0]["duration"] == pytest.approx(anim.duration, abs=1e-6)
    (mesh,) = three["meshes"]
    assert mesh["morphTargetNames"] == list(tpl.basis_names) and mesh["vertexCount"] == tpl.n_vertices
    for sample in three["samples"]:
        want = expected_at(anim.weights.astype(np.float64), anim.fps, anim.duration, sample["time"])
        np.testing.assert_allclose(sample["influences"][mesh["name"]], want, atol=1e-6, err_msg=str(sample["time"]))
    # the targets are the template's blendshapes, at full float32 precision
    doc, targets = glb_morph_targets(enc.data)
    np.testing.assert_array_equal(targets, tpl.basis)
    node0 = doc["nodes"][0]
    assert node0["scale"] == [0.01] * 3  # centimetre template, metre scene
    assert ("rotation" in node0) == (tpl.up_axis == "Z")


def test_glb_morph_targets_are_sparse_where_that_is_smaller(ict):
    enc = encode(weights_animation(ict), "glb", "weights")
    doc, _ = read_glb(enc.data)
    prim = doc["meshes"][0]["primitives"][0]
    moving = [int(np.any(b != 0, axis=1).sum()) for b in ict.basis]
    for target, n in zip(prim["targets"], moving, strict=True):
        acc = doc["accessors"][target["POSITION"]]
        if n * (2 + 12) < ict.n_vertices * 12:
            assert "bufferView" not in acc and acc["sparse"]["count"] == n
    dense_size = ict.basis.size * 4
    assert len(enc.data) < 0.9 * dense_size + ict.vertices.nbytes * 3


@pytest.mark.parametrize("which", ["grid", "ict"])
def test_glb_vertex_space_pca_meets_its_stated_error(node, tmp_path, request, which):
    tpl = request.getfixturevalue(which)
    anim = vertex_animation(tpl)
    enc = encode(anim, "glb")
    basis = enc.metadata["basis"]
    assert enc.metadata["space"] == "vertex" and basis["method"] == "pca" and basis["tolerance"] == 1e-3
    assert basis["tolerance_met"] and basis["relative_error"] <= 1e-3
    assert 1 <= basis["components"] < anim.n_frames and basis["components"] <= 64
    doc, _ = read_glb(enc.data)
    assert doc["asset"]["extras"]["speechmesh"]["basis"]["components"] == basis["components"]
    frame_times = list(np.arange(anim.n_frames) / anim.fps)
    r = check_glbs(node, tmp_path, {which: enc.data}, frame_times)[which]
    assert len(r["three"]["clips"]) == 1
    assert r["three"]["clips"][0]["duration"] == pytest.approx(anim.duration, abs=1e-6)
    (mesh,) = r["three"]["meshes"]
    w = np.array([s["influences"][mesh["name"]] for s in r["three"]["samples"]])
    assert w.min() >= -1e-6 and w.max() <= 1 + 1e-6  # importers that clamp shape keys to [0, 1] play it right
    _, targets = glb_morph_targets(enc.data)
    recon = np.tensordot(w, targets.astype(np.float64), axes=1)
    x = anim.offsets.astype(np.float64)
    err = np.linalg.norm(recon - x) / np.linalg.norm(x)
    assert err <= 1e-3 and err == pytest.approx(basis["relative_error"], rel=0.05, abs=1e-6)


def test_glb_pca_reports_when_the_component_cap_stops_it(grid):
    enc = encode_glb(vertex_animation(grid), "offsets", tolerance=1e-9, max_components=2)
    basis = enc.metadata["basis"]
    assert basis["components"] == 2 and not basis["tolerance_met"] and basis["relative_error"] > 1e-9


def test_glb_lossless_option_is_exact(node, tmp_path, ict):
    anim = vertex_animation(ict, n_frames=12, duration=0.5)
    enc = encode(anim, "glb", "vertices", lossless=True)
    assert enc.metadata["basis"]["method"] == "per-frame" and enc.metadata["morph_targets"] == 12
    times = [float(t) for t in np.float32(np.arange(12) / 25.0)] + [0.5]  # the key times exactly, as stored
    r = check_glbs(node, tmp_path, {"lossless": enc.data}, times)["lossless"]
    assert r["three"]["clips"][0]["duration"] == pytest.approx(0.5, abs=1e-6)
    (mesh,) = r["three"]["meshes"]
    w = np.array([s["influences"][mesh["name"]] for s in r["three"]["samples"]], dtype=np.float32)
    _, targets = glb_morph_targets(enc.data)
    recon = np.einsum("tk,kvc->tvc", w, targets)
    np.testing.assert_array_equal(recon[:12], anim.offsets)
    np.testing.assert_array_equal(recon[12], anim.offsets[-1])  # held to the end of the audio


def test_glb_all_prefers_weights_and_offsets_forces_vertex_space(grid):
    anim = weights_animation(grid)
    assert encode(anim, "glb").metadata["space"] == "weights"
    assert encode(anim, "glb", "offsets").metadata["space"] == "vertex"
    with pytest.raises(UnsupportedContentError, match="no blendshape weights"):
        encode(vertex_animation(grid), "glb", "weights")


# --- USD -------------------------------------------------------------------------------------------------------------


def usd_errors(stage) -> list[str]:
    from pxr import UsdValidation

    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    return [f"{e.GetName()}: {e.GetMessage()}" for e in ctx.Validate(stage)]


def open_stage(tmp_path: Path, enc):
    from pxr import Usd

    path = tmp_path / f"face.{enc.extension}"
    path.write_bytes(enc.data)
    stage = Usd.Stage.Open(str(path))
    assert stage is not None, f"usd-core cannot open the {enc.extension}"
    return stage


def check_points(stage, mesh_path: str, anim: Animation) -> None:
    from pxr import UsdGeom

    points = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path)).GetPointsAttr()
    assert points.GetTimeSamples() == [float(i) for i in range(anim.n_frames)]
    for i in (0, anim.n_frames // 2, anim.n_frames - 1):
        np.testing.assert_allclose(np.asarray(points.Get(i)), anim.template.vertices + anim.offsets[i], atol=1e-5)


@pytest.mark.parametrize("fmt", ["usda", "usdc", "usdz"])
def test_usd_vertex_space_time_samples_metadata_and_validation(tmp_path, ict, fmt):
    from pxr import UsdGeom

    anim = vertex_animation(ict, n_frames=20, duration=0.8)
    enc = encode(anim, fmt)
    assert enc.extension == fmt and enc.media_type == MEDIA_TYPES[fmt] and enc.metadata["space"] == "vertex"
    stage = open_stage(tmp_path, enc)
    assert stage.GetTimeCodesPerSecond() == 25.0 and stage.GetFramesPerSecond() == 25.0
    assert stage.GetStartTimeCode() == 0.0 and stage.GetEndTimeCode() == pytest.approx(19.0)
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert stage.GetDefaultPrim().GetPath() == "/Face"
    check_points(stage, "/Face/Mesh", anim)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Face/Mesh"))
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()), ict.faces.reshape(-1))
    assert usd_errors(stage) == []


@pytest.mark.parametrize("fmt", ["usda", "usdc", "usdz"])
def test_usd_weight_space_adds_a_blendshape_rig_that_usdskel_plays(tmp_path, grid, fmt):
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    anim = weights_animation(grid, n_frames=12, duration=0.6)  # frames end at 0.44 s: end time code 14
    enc = encode(anim, fmt)
    assert enc.metadata["space"] == "weights" and enc.metadata["default_variant"] == "points"
    stage = open_stage(tmp_path, enc)
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and stage.GetEndTimeCode() == pytest.approx(14.0)
    check_points(stage, "/Face/Mesh", anim)
    assert usd_errors(stage) == []
    stage.GetDefaultPrim().GetVariantSet("deformation").SetVariantSelection("blendShapes")
    assert not stage.GetPrimAtPath("/Face/Mesh")  # one deformation at a time: never points and blendshapes both
    assert usd_errors(stage) == []
    mesh = stage.GetPrimAtPath("/Face/Rig/Mesh")
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/Face/Rig")), Usd.PrimDefaultPredicate)
    anim_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Face/Rig/Skeleton"))).GetAnimQuery()
    assert list(anim_query.GetBlendShapeOrder()) == grid.basis_names
    weights_attr = UsdSkel.Animation(stage.GetPrimAtPath("/Face/Rig/Skeleton/Animation")).GetBlendShapeWeightsAttr()
    assert len(weights_attr.GetTimeSamples()) == anim.n_frames
    shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh))
    mapper = cache.GetSkinningQuery(mesh).GetBlendShapeMapper()
    for i in (0, 5, 11):
        w = anim_query.ComputeBlendShapeWeights(i)
        np.testing.assert_allclose(np.asarray(w), anim.weights[i], atol=1e-7)
        sub_weights, shape_idx, sub_idx = shapes.ComputeSubShapeWeights(mapper.Remap(w))
        points = Vt.Vec3fArray.FromNumpy(grid.vertices.copy())
        assert shapes.ComputeDeformedPoints(sub_weights, shape_idx, sub_idx, shapes.ComputeBlendShapePointIndices(),
                                            shapes.ComputeSubShapePointOffsets(), points)  # fmt: skip
        np.testing.assert_allclose(np.asarray(points), anim.vertices[i], atol=1e-5)


def test_usd_weights_content_selects_the_rig_and_needs_weights(grid):
    enc = encode(weights_animation(grid), "usda", "weights")
    assert enc.metadata["default_variant"] == "blendShapes"
    assert b"SkelAnimation" in enc.data and b'variants = {\n        string deformation = "blendShapes"' in enc.data
    with pytest.raises(UnsupportedContentError, match="no blendshape weights"):
        encode(vertex_animation(grid), "usdc", "weights")


def test_usd_leaves_no_temporary_files(grid, tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    encode(weights_animation(grid), "usdz")
    encode(weights_animation(grid), "usdc")
    assert list(tmp_path.iterdir()) == []


# --- avatars -----------------------------------------------------------------------------------------------------


def ict_avatar(ict: Template) -> bytes:
    """An ICT FaceKit avatar as a user might upload it: its own shapes, an idle clip, a camera, a prop, extras."""
    tpl = copy.copy(ict)
    extra = np.zeros((1, ict.n_vertices, 3), np.float32)
    extra[0, :50, 2] = 0.1
    tpl.basis = np.concatenate([ict.basis, extra])
    tpl.basis_names = list(ict.basis_names) + ["wrinkleForehead"]
    idle = Animation(
        fps=10.0, duration=1.0, template=tpl, weights=smooth_weights(10, 54, 9), weight_names=tpl.basis_names
    )
    doc, binary = read_glb(encode(idle, "glb", "weights").data)
    doc["animations"][0]["name"] = "idle"
    doc["asset"]["copyright"] = "ICT FaceKit, MIT licence"
    doc["cameras"] = [{"type": "perspective", "perspective": {"yfov": 0.6, "znear": 0.01}}]
    doc["nodes"].append({"name": "Camera", "camera": 0, "translation": [0.0, 0.0, 0.5]})
    doc["scenes"][0]["nodes"].append(1)
    doc["materials"][0]["extras"] = {"author": "someone"}
    from speechmesh.exporters.glb import write_glb

    return write_glb(doc, binary)


def test_avatar_gets_an_added_clip_of_its_own_morph_targets(node, tmp_path, ict):
    avatar = ict_avatar(ict)
    w = smooth_weights(25, 52, seed=5)
    anim = Animation(fps=25.0, duration=1.1, template=ict, weights=w, weight_names=list(ARKIT_BLENDSHAPES),
                     model_id="arkit")  # fmt: skip
    enc = encode(anim, "glb", avatar_glb=avatar)
    assert enc.metadata["missing_channels"] == ["tongueOut"]
    assert enc.metadata["unmatched_targets"] == ["wrinkleForehead"]
    targets = enc.metadata["meshes"][0]["targets"]
    assert targets["browInnerUp_L"] == targets["browInnerUp_R"] == ["browInnerUp"]  # a split shape, one channel
    assert targets["eyeBlink_L"] == ["eyeBlinkLeft"] and targets["cheekPuff_R"] == ["cheekPuff"]
    assert targets["wrinkleForehead"] == []

    # everything the file had is still there, byte for byte where it is data
    before, bin_before = read_glb(avatar)
    after, bin_after = read_glb(enc.data)
    assert bin_after[: len(bin_before)] == bin_before
    for key in ("asset", "scene", "scenes", "nodes", "meshes", "materials", "cameras"):
        assert after[key] == before[key], key
    assert after["accessors"][: len(before["accessors"])] == before["accessors"]
    assert after["bufferViews"][: len(before["bufferViews"])] == before["bufferViews"]
    assert [a["name"] for a in after["animations"]] == ["idle", "speechmesh"]
    assert after["animations"][0] == before["animations"][0]

    times = [0.0, 0.5, 0.98, 1.1]
    r = check_glbs(node, tmp_path, {"avatar": enc.data}, [])["avatar"]
    assert [c["name"] for c in r["three"]["clips"]] == ["idle", "speechmesh"]
    assert r["three"]["clips"][1]["duration"] == pytest.approx(1.1, abs=1e-6)
    assert r["three"]["meshes"][0]["morphTargetNames"] == list(ict.basis_names) + ["wrinkleForehead"]
    # play the added clip (three plays the first clip in a file, so check a copy that has only ours)
    after["animations"] = after["animations"][1:]
    from speechmesh.exporters.glb import write_glb

    r = check_glbs(node, tmp_path, {"ours": write_glb(after, bin_after)}, times)["ours"]
    names = r["three"]["meshes"][0]["morphTargetNames"]
    col = {n: i for i, n in enumerate(ARKIT_BLENDSHAPES)}
    for sample in r["three"]["samples"]:
        got = dict(zip(names, sample["influences"]["Face"], strict=True))
        want = expected_at(w.astype(np.float64), 25.0, 1.1, sample["time"])
        assert got["browInnerUp_L"] == pytest.approx(want[col["browInnerUp"]], abs=1e-6)
        assert got["browInnerUp_R"] == pytest.approx(want[col["browInnerUp"]], abs=1e-6)
        assert got["eyeBlink_R"] == pytest.approx(want[col["eyeBlinkRight"]], abs=1e-6)
        assert got["jawOpen"] == pytest.approx(want[col["jawOpen"]], abs=1e-6)
        assert got["wrinkleForehead"] == 0.0


def test_avatar_without_a_bin_chunk_and_with_two_instances(node, tmp_path, grid):
    import base64

    from speechmesh.exporters.glb import write_glb

    doc, binary = read_glb(encode(weights_animation(grid), "glb").data)
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(binary).decode()
    doc["nodes"].append({"name": "Twin", "mesh": 0, "translation": [0.2, 0.0, 0.0]})
    doc["scenes"][0]["nodes"].append(1)
    avatar = write_glb(doc, None)  # buffer embedded as a data URI: the glb has no BIN chunk
    w = smooth_weights(10, 2, seed=2)
    anim = Animation(fps=25.0, duration=0.4, template=grid, weights=w, weight_names=["JawOpen", "mouth_smile_L"])
    enc = encode(anim, "glb", avatar_glb=avatar)
    assert enc.metadata["missing_channels"] == [] and enc.metadata["unmatched_targets"] == ["browInnerUp"]
    after, _ = read_glb(enc.data)
    assert after["buffers"][1] == doc["buffers"][0]  # the embedded buffer kept, now second
    assert {c["target"]["node"] for c in after["animations"][1]["channels"]} == {0, 1}
    r = check_glbs(node, tmp_path, {"twins": enc.data})["twins"]
    assert [round(c["duration"], 6) for c in r["three"]["clips"]] == [0.47, 0.4]


def test_avatar_errors_say_what_to_fix(grid, ict):
    with pytest.raises(TemplateError, match="not a binary glTF"):
        encode(weights_animation(grid), "glb", avatar_glb=b"PK\x03\x04" + b"\0" * 40)
    with pytest.raises(UnsupportedContentError, match="no blendshape weights"):
        encode(vertex_animation(grid), "glb", avatar_glb=ict_avatar(ict))
    no_morphs = Animation(fps=25.0, duration=0.2, template=Template("plain", grid.vertices, grid.faces),
                          offsets_=np.zeros((5, grid.n_vertices, 3), np.float32))  # fmt: skip
    plain = encode(no_morphs, "glb", lossless=True).data
    doc, binary = read_glb(plain)
    del doc["meshes"][0]["primitives"][0]["targets"], doc["animations"], doc["meshes"][0]["weights"]
    from speechmesh.exporters.glb import write_glb

    with pytest.raises(TemplateError, match="no mesh with morph targets"):
        encode(weights_animation(grid), "glb", avatar_glb=write_glb(doc, binary))


def test_one_glb_reader_gives_the_importer_and_the_avatar_exporter_the_same_targets(grid, tmp_path):
    """Names on the first primitive's extras, or none: load_gltf and animate_avatar read them the same way."""
    from speechmesh.exporters import avatar as avatar_exporter
    from speechmesh.exporters import glb
    from speechmesh.exporters.glb import write_glb
    from speechmesh.face import avatars

    assert glb.read_glb is avatars.read_glb and avatar_exporter.morph_meshes is avatars.morph_meshes
    doc, binary = read_glb(encode(weights_animation(grid), "glb").data)
    names = doc["meshes"][0].pop("extras")["targetNames"]
    doc["meshes"][0]["primitives"][0]["extras"] = {"targetNames": names}
    (tmp_path / "prim.glb").write_bytes(write_glb(doc, binary))
    anim = weights_animation(grid)
    enc = encode(anim, "glb", avatar_glb=(tmp_path / "prim.glb").read_bytes())
    assert list(enc.metadata["meshes"][0]["targets"]) == names == avatars.load_gltf(tmp_path / "prim.glb").basis_names

    del doc["meshes"][0]["primitives"][0]["extras"]
    (tmp_path / "unnamed.glb").write_bytes(write_glb(doc, binary))
    enc = encode(anim, "glb", avatar_glb=(tmp_path / "unnamed.glb").read_bytes())
    assert enc.metadata["unmatched_targets"] == ["target_0", "target_1", "target_2"]  # animated, nothing matched
    with pytest.raises(TemplateError, match="no matching extras.targetNames"):  # a template needs the names
        avatars.load_gltf(tmp_path / "unnamed.glb")
    (tmp_path / "cut.glb").write_bytes((tmp_path / "prim.glb").read_bytes()[:-8])
    with pytest.raises(TemplateError, match=r"the avatar file .*cut\.glb is truncated"):
        avatars.load_gltf(tmp_path / "cut.glb")


def test_default_head_glb_carries_its_own_colours(node, tmp_path):
    """Eyes, teeth and the dark inner mouth in COLOR_0, so any glTF viewer shows them; plain rigs get none."""
    from speechmesh.face.default import default_template

    head = default_template()
    anim = weights_animation(head, n_frames=5, duration=0.2)
    data = encode(anim, "glb", "weights").data
    check_glbs(node, tmp_path, {"head": data})
    doc, binary = read_glb(data)
    prim = doc["meshes"][0]["primitives"][0]
    colours = read_accessor(doc, binary, prim["attributes"]["COLOR_0"])
    assert colours.shape == (head.n_vertices, 3)
    assert doc["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
    inner = colours[head.regions["mouth_inner"]].mean(0)
    skin = np.median(colours, axis=0)
    assert inner.sum() < 0.5 * skin.sum()  # the inside of the mouth is dark, not skin
    plain, _ = read_glb(encode(weights_animation(procedural_template()), "glb", "weights").data)
    assert "COLOR_0" not in plain["meshes"][0]["primitives"][0]["attributes"]
