"""Importing users' ARKit rigs: the ICT FaceKit face written to OBJs and to a GLB inside the test."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from shared_data import ICT_FACEKIT as ICT
from speechmesh.errors import TemplateError
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.face.avatars import load_gltf, load_obj_folder, missing_metadata
from speechmesh.face.basis_fit import fit_weights
from speechmesh.face.names import match_blendshapes
from speechmesh.face.template import LANDMARKS, REGIONS, Template

pytestmark = pytest.mark.skipif(not ICT.exists(), reason="the ICT FaceKit rig is not in ../shared")


@pytest.fixture(scope="module")
def ict() -> dict[str, np.ndarray]:
    d = np.load(ICT)
    return {
        "neutral": d["neutral"].astype(np.float32),
        "deltas": d["deltas"].astype(np.float32),
        "names": [str(n) for n in d["names"]],
        "faces": d["triangles"].astype(np.int64),
    }


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """A plain OBJ as exporters write one mesh per shape: every file carries its faces."""
    text = ("v %.6f %.6f %.6f\n" * len(verts)) % tuple(verts.ravel().tolist())
    text += ("f %d %d %d\n" * len(faces)) % tuple((faces + 1).ravel().tolist())
    path.write_text(text)


def write_glb(path: Path, verts: np.ndarray, faces: np.ndarray, deltas: np.ndarray, names: list[str]) -> None:
    """A minimal glTF 2.0 binary: one mesh, morph targets (every other one as a sparse accessor), targetNames."""
    blobs: list[bytes] = []
    views: list[dict] = []
    accessors: list[dict] = []

    def add(data: np.ndarray) -> int:
        offset = sum(len(b) for b in blobs)
        raw = data.tobytes()
        blobs.append(raw + b"\0" * (-len(raw) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw)})
        return len(views) - 1

    def dense(a: np.ndarray) -> int:
        accessors.append({"bufferView": add(a.astype("<f4")), "componentType": 5126, "count": len(a), "type": "VEC3",
                          "min": a.min(0).tolist(), "max": a.max(0).tolist()})  # fmt: skip
        return len(accessors) - 1

    def sparse(a: np.ndarray) -> int:
        idx = np.flatnonzero(np.abs(a).max(axis=1) > 0).astype("<u4")
        accessors.append({"componentType": 5126, "count": len(a), "type": "VEC3", "min": a.min(0).tolist(),
                          "max": a.max(0).tolist(), "sparse": {"count": len(idx),
                          "indices": {"bufferView": add(idx), "componentType": 5125},
                          "values": {"bufferView": add(a[idx].astype("<f4"))}}})  # fmt: skip
        return len(accessors) - 1

    position = dense(verts)
    accessors.append({"bufferView": add(faces.astype("<u4").ravel()), "componentType": 5125, "count": faces.size,
                      "type": "SCALAR"})  # fmt: skip
    indices = len(accessors) - 1
    targets = [{"POSITION": (sparse if k % 2 else dense)(d)} for k, d in enumerate(deltas)]
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": sum(len(b) for b in blobs)}],
        "bufferViews": views,
        "accessors": accessors,
        "meshes": [{"name": "ict_face", "primitives": [{"attributes": {"POSITION": position}, "indices": indices,
                    "targets": targets}], "extras": {"targetNames": names}, "weights": [0.0] * len(names)}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
    }  # fmt: skip
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(blobs)
    total = 12 + 8 + len(js) + 8 + len(binary)
    path.write_bytes(
        struct.pack("<4sII", b"glTF", 2, total)
        + struct.pack("<II", len(js), 0x4E4F534A) + js
        + struct.pack("<II", len(binary), 0x004E4942) + binary
    )  # fmt: skip


@pytest.fixture(scope="module")
def obj_template(ict, tmp_path_factory) -> Template:
    folder = tmp_path_factory.mktemp("ict_objs")
    write_obj(folder / "neutral.obj", ict["neutral"], ict["faces"])
    for name, delta in zip(ict["names"], ict["deltas"], strict=True):
        write_obj(folder / f"{name}.obj", ict["neutral"] + delta, ict["faces"])
    return load_obj_folder(folder, meters_per_unit=0.01)


@pytest.fixture(scope="module")
def glb_template(ict, tmp_path_factory) -> Template:
    path = tmp_path_factory.mktemp("ict_glb") / "ict.glb"
    write_glb(path, ict["neutral"] * 0.01, ict["faces"], ict["deltas"] * 0.01, ict["names"])  # glTF is metres
    return load_gltf(path)


@pytest.mark.parametrize("which", ["obj", "glb"])
def test_import_keeps_mesh_and_all_53_shapes(which, ict, obj_template, glb_template) -> None:
    t = obj_template if which == "obj" else glb_template
    scale = 1.0 if which == "obj" else 0.01
    assert t.n_vertices == len(ict["neutral"]) and len(t.faces) == len(ict["faces"])
    assert t.basis_names == ict["names"] and t.basis.shape == (53, t.n_vertices, 3)
    np.testing.assert_allclose(t.vertices, ict["neutral"] * scale, atol=1e-5 * scale)
    np.testing.assert_allclose(t.basis, ict["deltas"] * scale, atol=2e-6 * scale * 100)
    assert np.array_equal(t.faces, ict["faces"])


def test_ict_names_match_the_arkit_channels(glb_template) -> None:
    m = match_blendshapes(ARKIT_BLENDSHAPES, glb_template.basis_names)
    assert len(m.mapping) == 53 and m.unmatched == []
    assert m.mapping["browInnerUp_L"] == m.mapping["browInnerUp_R"] == ("browInnerUp",)
    assert m.mapping["cheekPuff_L"] == m.mapping["cheekPuff_R"] == ("cheekPuff",)
    assert m.mapping["eyeBlink_L"] == ("eyeBlinkLeft",) and m.mapping["mouthSmile_R"] == ("mouthSmileRight",)
    assert m.missing == ["tongueOut"]


def test_estimated_metadata_is_complete_and_sane(glb_template) -> None:
    t = glb_template
    assert missing_metadata(t) == []
    for r in REGIONS:
        assert len(t.region(r)) > 30, r
    assert set(t.region("lips")) <= set(t.region("lower_face"))
    assert not set(t.region("upper_face")) & set(t.region("lower_face"))
    v = t.vertices
    lm = {k: v[t.landmarks[k]] for k in LANDMARKS}
    assert lm["mouth_corner_l"][0] > 0.01 and lm["mouth_corner_r"][0] < -0.01  # ICT's _L side is +X
    assert lm["brow_inner_l"][1] > lm["upper_lid_l"][1] > lm["lower_lid_l"][1] > lm["upper_lip_mid"][1]
    assert lm["upper_lip_mid"][1] >= lm["lower_lip_mid"][1] - 0.002

    def gap(pose: np.ndarray, a: str, b: str) -> float:
        return float(np.linalg.norm(pose[t.landmarks[a]] - pose[t.landmarks[b]]))

    jaw = v + t.basis[t.basis_names.index("jawOpen")]
    blink = v + t.basis[t.basis_names.index("eyeBlink_L")]
    assert gap(jaw, "upper_lip_mid", "lower_lip_mid") > gap(v, "upper_lip_mid", "lower_lip_mid") + 0.01
    assert gap(blink, "upper_lid_l", "lower_lid_l") < 0.5 * gap(v, "upper_lid_l", "lower_lid_l")


def test_supplied_metadata_wins_and_is_checked(tmp_path, ict) -> None:
    folder = tmp_path / "rig"
    folder.mkdir()
    write_obj(folder / "neutral.obj", ict["neutral"], ict["faces"])
    write_obj(folder / "jawOpen.obj", ict["neutral"] + ict["deltas"][ict["names"].index("jawOpen")], ict["faces"])
    t = load_obj_folder(folder, regions={"lips": [1, 2, 3]}, landmarks={"upper_lip_mid": 7})
    assert t.regions["lips"].tolist() == [1, 2, 3] and t.landmarks["upper_lip_mid"] == 7
    with pytest.raises(TemplateError, match="outside 0..9408"):
        load_obj_folder(folder, landmarks={"upper_lip_mid": 10**6})


def test_fit_recovers_known_weights_on_ict(glb_template) -> None:
    rng = np.random.default_rng(7)
    w = rng.uniform(0.0, 1.0, (60, 53)).astype(np.float32) * (rng.uniform(size=(60, 53)) < 0.3)
    result = fit_weights(glb_template.offsets_from_weights(w), glb_template)
    assert np.abs(result.weights - w).max() < 1e-3
    assert result.rms < 1e-6


def test_bad_inputs_say_what_to_fix(tmp_path, ict) -> None:
    with pytest.raises(TemplateError, match="no neutral.obj"):
        load_obj_folder(tmp_path)
    write_obj(tmp_path / "neutral.obj", ict["neutral"], ict["faces"])
    write_obj(tmp_path / "jawOpen.obj", ict["neutral"][:100], ict["faces"][:10])
    with pytest.raises(TemplateError, match="jawOpen.obj has 100 vertices"):
        load_obj_folder(tmp_path)
    glb = tmp_path / "nonames.glb"
    write_glb(glb, ict["neutral"], ict["faces"], ict["deltas"][:2], ["a", "b"])
    data = glb.read_bytes().replace(b'"extras": {"targetNames": ["a", "b"]}', b'"extras": {"x": [12, 345678]}        ')
    glb.write_bytes(data)
    with pytest.raises(TemplateError, match="targetNames"):
        load_gltf(glb)
    (tmp_path / "junk.glb").write_bytes(b"not a model")
    with pytest.raises(TemplateError, match="neither a GLB nor a glTF"):
        load_gltf(tmp_path / "junk.glb")
