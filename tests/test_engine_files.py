"""Files the engines import: the Live Link Face CSV (Unreal, MetaHuman Animator, Blender add-ons) and
Audio2Face's blendshape JSON (Maya-ACE), written by `speechmesh animate` from a real clip."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import soundfile as sf

from shared_data import SPEECH
from speechmesh.cli import main
from speechmesh.datasets import load_dataset, load_target
from speechmesh.datasets.livelink import livelink_to_weights
from speechmesh.exporters import UnsupportedContentError, encode, format_from_extension
from speechmesh.face.arkit import ARKIT_BLENDSHAPES

CLIP = SPEECH / "cmusphinx_goforward.wav"
TEXT = "go forward ten meters"

# The header of a take recorded by Epic's Live Link Face app (its column names and order, as Unreal's
# ELiveLinkFaceBlendshape enum lists them), written out here as the reference the file must match.
LIVE_LINK_FACE_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,"
    "EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,"
    "EyeSquintRight,EyeWideRight,JawForward,JawLeft,JawRight,JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthLeft,"
    "MouthRight,MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,MouthShrugUpper,"
    "MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,MouthUpperUpRight,"
    "BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,CheekSquintLeft,"
    "CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,"
    "LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll"
)


@pytest.fixture(scope="module")
def animated(tmp_path_factory):
    """The clip animated once into npz (the reference), csv and a2f.json by the CLI."""
    out = tmp_path_factory.mktemp("engine-files")
    for name in ("clip.npz", "clip.csv", "clip.a2f.json"):
        assert main(["animate", str(CLIP), "--text", TEXT, "--backend", "procedural", "--content", "weights",
                     "-o", str(out / name)]) == 0  # fmt: skip
    return out, np.load(out / "clip.npz")["weights"]


def test_csv_is_a_live_link_face_take(animated):
    out, weights = animated
    rows = list(csv.reader((out / "clip.csv").open(newline="")))
    assert ",".join(rows[0]) == LIVE_LINK_FACE_HEADER
    assert len(rows) - 1 == len(weights) == round(sf.info(str(CLIP)).duration * 25)
    assert [r[0] for r in rows[1:4]] == ["00:00:00:00.000", "00:00:00:01.000", "00:00:00:02.000"]
    assert rows[26][0] == "00:00:01:00.000"  # frame 25 at 25 fps: the next second
    assert {r[1] for r in rows[1:]} == {"61"}
    assert all(len(r) == 63 and r[-9:] == ["0"] * 9 for r in rows[1:])  # no head or eye motion yet
    jaw = rows[0].index("JawOpen")
    np.testing.assert_array_equal(np.array([float(r[jaw]) for r in rows[1:]], np.float32),
                                  weights[:, ARKIT_BLENDSHAPES.index("jawOpen")])  # fmt: skip


def test_csv_reads_back_exactly_through_import_livelink(animated, tmp_path):
    out, weights = animated
    back, fps = livelink_to_weights(out / "clip.csv")  # the capture rate inferred, as for the app's own takes
    assert fps == 25.0
    np.testing.assert_array_equal(back, weights)
    assert main(["import-livelink", "--csv", str(out / "clip.csv"), "--wav", str(CLIP), "--out", str(tmp_path),
                 "--subject", "me"]) == 0  # fmt: skip
    dataset = load_dataset(f"manifest:{tmp_path}")
    np.testing.assert_array_equal(load_target(dataset.examples[0], dataset, 25.0), weights)


def test_a2f_json_is_audio2face_s_blendshape_export(animated):
    out, weights = animated
    doc = json.loads((out / "clip.a2f.json").read_text())
    assert set(doc) == {"exportFps", "trackPath", "numPoses", "numFrames", "facsNames", "weightMat"}
    assert doc["exportFps"] == 25.0 and doc["numPoses"] == 52 and doc["numFrames"] == len(weights)
    assert doc["facsNames"][:2] == ["EyeBlinkLeft", "EyeLookDownLeft"] and "JawOpen" in doc["facsNames"]
    mat = np.array(doc["weightMat"])
    assert mat.shape == (doc["numFrames"], doc["numPoses"])
    np.testing.assert_allclose(mat, weights, atol=5e-7)


def test_format_names_and_what_they_refuse():
    assert format_from_extension("take.csv") == "csv"
    assert format_from_extension("/x/take.A2F.json") == "a2f.json"
    assert format_from_extension("take.json") == "json"


def test_weights_only_formats_refuse_vertices_with_a_way_out():
    from speechmesh.face.default import default_template
    from test_exporters import vertex_animation  # a vertex-space model's output: no weights at all

    anim = vertex_animation(default_template())
    for fmt in ("csv", "a2f.json"):
        with pytest.raises(UnsupportedContentError, match="weights"):
            encode(anim, fmt, "vertices")
        with pytest.raises(UnsupportedContentError, match="offsets"):
            encode(anim, fmt, "weights")
