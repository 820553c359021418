"""The default head: mesh, 52 ARKit shapes that behave as speech needs, metadata, renders, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.face.default import DEFAULT_HEAD_PATH, default_template
from speechmesh.face.template import LANDMARKS, REGIONS, Template

SPEECH_SHAPES = (
    "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthPressLeft", "mouthPressRight", "mouthRollLower",
    "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthUpperUpLeft", "mouthUpperUpRight",
    "mouthLowerDownLeft", "mouthLowerDownRight", "mouthStretchLeft", "mouthStretchRight", "mouthSmileLeft",
    "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "cheekSquintLeft",
    "cheekSquintRight", "cheekPuff", "noseSneerLeft", "noseSneerRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "browDownLeft", "browDownRight", "eyeBlinkLeft", "eyeBlinkRight", "eyeWideLeft",
    "eyeWideRight", "eyeSquintLeft", "eyeSquintRight", "mouthLeft", "mouthRight", "jawLeft", "jawRight",
    "jawForward", "tongueOut",
)  # fmt: skip


@pytest.fixture(scope="module")
def head() -> Template:
    return default_template()


def pose(t: Template, **weights: float) -> np.ndarray:
    w = np.zeros((1, len(t.basis_names)), dtype=np.float32)
    for name, value in weights.items():
        w[0, t.basis_names.index(name)] = value
    return t.vertices.astype(np.float64) + t.offsets_from_weights(w)[0]


def dist(t: Template, p: np.ndarray, a: str, b: str) -> float:
    return float(np.linalg.norm(p[t.landmarks[a]] - p[t.landmarks[b]]))


def test_mesh_size_units_and_attributes(head: Template) -> None:
    assert 5_000 <= head.n_vertices <= 15_000
    assert head.vertices.dtype == np.float32 and head.faces.dtype == np.int32
    assert head.faces.min() >= 0 and head.faces.max() < head.n_vertices
    height = np.ptp(head.vertices[:, 1][head.region("lower_face")].tolist() + head.vertices[:, 1].tolist())
    assert 0.2 <= height <= 0.32  # head plus a neck stub, in metres
    assert head.meters_per_unit == 1.0 and head.up_axis == "Y"
    assert head.uvs is not None and head.uvs.shape == (head.n_vertices, 2)
    assert np.all((head.uvs >= 0) & (head.uvs <= 1))
    # smooth normals exist everywhere: no vertex without an incident triangle of nonzero area
    v = head.vertices.astype(np.float64)
    fn = np.cross(v[head.faces[:, 1]] - v[head.faces[:, 0]], v[head.faces[:, 2]] - v[head.faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, head.faces[:, k], fn)
    assert np.linalg.norm(n, axis=1).min() > 0
    # the face looks along +Z: the nose tip is the front-most point of the skin
    assert v[np.argmax(v[:, 2])][1] < v[head.landmarks["brow_inner_l"]][1]


def test_closed_surfaces(head: Template) -> None:
    """Every edge is shared by exactly two triangles: skin, eyeballs and mouth are closed, nothing is torn."""
    f = head.faces.astype(np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * head.n_vertices + e[:, 1], return_counts=True)
    assert np.all(counts == 2)


def test_all_52_arkit_shapes_present_and_nonzero(head: Template) -> None:
    assert head.basis_names == list(ARKIT_BLENDSHAPES)
    peak = np.linalg.norm(head.basis, axis=2).max(axis=1)
    assert head.basis.shape == (52, head.n_vertices, 3)
    assert peak.min() > 0.002, dict(
        zip(head.basis_names, peak.round(4), strict=True)
    )  # every shape moves something ≥ 2 mm


def test_speech_shapes_are_pairwise_distinct(head: Template) -> None:
    f = np.stack([head.basis[head.basis_names.index(n)].ravel() for n in SPEECH_SHAPES]).astype(np.float64)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    cos = f @ f.T
    np.fill_diagonal(cos, -1.0)
    i, j = np.unravel_index(np.argmax(cos), cos.shape)
    assert cos[i, j] < 0.9, (SPEECH_SHAPES[i], SPEECH_SHAPES[j], cos[i, j])


def test_jaw_opens_and_mouth_close_closes_on_top(head: Template) -> None:
    neutral = dist(head, head.vertices, "upper_lip_mid", "lower_lip_mid")
    opened = dist(head, pose(head, jawOpen=1.0), "upper_lip_mid", "lower_lip_mid")
    closed = dist(head, pose(head, jawOpen=1.0, mouthClose=1.0), "upper_lip_mid", "lower_lip_mid")
    assert neutral < 0.002  # lips meet in the neutral pose
    assert opened > 0.02  # jawOpen at full weight: a ~2.5 cm opening
    assert closed < 0.002  # the ARKit convention: mouthClose re-closes the lips over the open jaw
    # the jaw rotates: the chin goes down and back, the forehead stays
    p = pose(head, jawOpen=1.0)
    chin = np.argmin(head.vertices[:, 1] - 0.5 * head.vertices[:, 2] + 10 * (head.vertices[:, 2] < 0.05))
    assert p[chin, 1] < head.vertices[chin, 1] - 0.015
    assert np.abs(p[head.landmarks["brow_inner_l"]] - head.vertices[head.landmarks["brow_inner_l"]]).max() < 1e-6


@pytest.mark.parametrize("side", ["l", "r"])
def test_blink_closes_the_lids_of_its_own_side(head: Template, side: str) -> None:
    name = "eyeBlinkLeft" if side == "l" else "eyeBlinkRight"
    other = "r" if side == "l" else "l"
    open_gap = dist(head, head.vertices, f"upper_lid_{side}", f"lower_lid_{side}")
    p = pose(head, **{name: 1.0})
    assert open_gap > 0.006
    assert dist(head, p, f"upper_lid_{side}", f"lower_lid_{side}") < 0.002
    assert dist(head, p, f"upper_lid_{other}", f"lower_lid_{other}") == pytest.approx(
        dist(head, head.vertices, f"upper_lid_{other}", f"lower_lid_{other}")
    )
    # ARKit's Left is the avatar's own left, +X when the face looks along +Z
    sign = 1 if side == "l" else -1
    assert sign * head.vertices[head.landmarks[f"upper_lid_{side}"], 0] > 0.02


def test_linear_combinations_do_not_tear(head: Template) -> None:
    """A busy but plausible speech frame inverts or crushes almost no triangles."""
    f = head.faces
    v0 = head.vertices.astype(np.float64)
    v1 = pose(
        head, jawOpen=0.7, mouthFunnel=0.6, mouthSmileLeft=0.8, mouthUpperUpRight=0.5, mouthClose=0.3,
        eyeBlinkLeft=1.0, browInnerUp=1.0, cheekSquintRight=0.7, noseSneerRight=0.5, mouthRollLower=0.4,
    )  # fmt: skip

    def normals(p: np.ndarray) -> np.ndarray:
        return np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])

    n0, n1 = normals(v0), normals(v1)
    a0, a1 = np.linalg.norm(n0, axis=1), np.linalg.norm(n1, axis=1)
    flipped = ((n0 * n1).sum(1) < 0).mean()
    ratio = a1 / np.maximum(a0, 1e-20)
    assert flipped < 0.003
    assert ((ratio < 0.05) | (ratio > 20)).mean() < 0.003


def test_regions_and_landmarks_are_sane(head: Template) -> None:
    for name in REGIONS:
        assert len(head.region(name)) > 50, name
    lips, lower, upper, eyes = (set(head.region(n).tolist()) for n in ("lips", "lower_face", "upper_face", "eyes"))
    assert lips <= lower
    assert eyes <= upper
    assert not (upper & lower)
    assert set(LANDMARKS) <= set(head.landmarks)
    v = head.vertices
    lm = {k: v[i] for k, i in head.landmarks.items()}
    assert lm["mouth_corner_l"][0] > 0.015 > -0.015 > lm["mouth_corner_r"][0]
    assert lm["brow_inner_l"][1] > lm["upper_lid_l"][1] > lm["lower_lid_l"][1] > lm["upper_lip_mid"][1]
    assert abs(lm["upper_lip_mid"][0]) < 0.003 and abs(lm["lower_lip_mid"][0]) < 0.003
    assert head.landmarks["upper_lip_mid"] in lips and head.landmarks["lower_lip_mid"] in lips


def test_jaw_open_render_shows_a_dark_mouth(head: Template) -> None:
    from speechmesh.face.render import Camera, project, render_template

    cam = Camera(target=(0.0, -0.07, 0.09), distance=0.3, yaw_deg=0.0)
    size = (128, 128)
    p = pose(head, jawOpen=1.0)
    lm = head.landmarks
    up, lo, cl, cr = project(
        p[[lm["upper_lip_mid"], lm["lower_lip_mid"], lm["mouth_corner_l"], lm["mouth_corner_r"]]], cam, size
    )
    # the inner half of the opening, between the parted lips
    box = (slice(int(up[1]), int(lo[1])), slice(int((cr[0] + up[0]) / 2), int((cl[0] + up[0]) / 2)))
    opened = render_template(head, {"jawOpen": 1.0}, cam, size, supersample=1).mean(axis=2)[box]
    closed = render_template(head, None, cam, size, supersample=1).mean(axis=2)[box]
    assert lo[1] - up[1] > 15  # the lips part by many pixels
    assert (opened < 70).mean() > 0.2  # a dark inner mouth shows between them (the rest is teeth and tongue)
    assert (closed < 70).mean() < 0.08  # where the closed mouth shows lips and chin


@pytest.mark.slow
def test_generation_is_deterministic_and_matches_committed_file(tmp_path) -> None:
    """Regenerating gives the committed arrays (bit-identical on the machine that wrote them; float noise elsewhere)."""
    from speechmesh.face.default import generate_default_template

    fresh = generate_default_template()
    fresh.save(tmp_path / "head.npz")
    again = Template.load(tmp_path / "head.npz")
    committed = np.load(DEFAULT_HEAD_PATH)
    assert np.array_equal(again.faces, committed["faces"])
    np.testing.assert_allclose(again.vertices, committed["vertices"], atol=1e-6)
    np.testing.assert_allclose(again.basis, committed["basis"].astype(np.float32), atol=1e-5)
    assert again.landmarks == default_template().landmarks
    for name, idx in default_template().regions.items():
        assert np.array_equal(again.regions[name], idx), name


def test_regeneration_command_lives_in_default(tmp_path, monkeypatch, capsys) -> None:
    """``python -m speechmesh.face.default --out PATH`` writes the head (head.py no longer imports default.py)."""
    import speechmesh.face.default as default

    monkeypatch.setattr(default, "generate_default_template", default_template)  # the real build takes ~30 s
    assert default.main(["--out", str(tmp_path / "head.npz")]) == 0
    assert Template.load(tmp_path / "head.npz").basis_names == default_template().basis_names
    assert "head.npz" in capsys.readouterr().out
