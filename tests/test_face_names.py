"""Forgiving, explicit name matching between model channels and avatar morph targets."""

from __future__ import annotations

import numpy as np
import pytest

from speechmesh.errors import TemplateError
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.face.names import match_blendshapes, parse_name, retarget


@pytest.mark.parametrize(
    "name",
    ["eyeBlinkLeft", "eyeBlink_L", "EyeBlinkLeft", "eye_blink_left", "eyeBlinkL", "eyeBlink.L", "EYEBLINK_LEFT",
     "blendShape1.eyeBlinkLeft", "Face:eyeBlink_L", "Armature|eyeBlinkLeft", "Left_eyeBlink", "eyeBlink-l"],
)  # fmt: skip
def test_spellings_of_one_sided_name_agree(name: str) -> None:
    assert parse_name(name) == ("eyeblink", "L")


def test_names_ending_in_r_or_l_letters_are_not_sides() -> None:
    assert parse_name("mouthRollLower") == ("mouthrolllower", None)
    assert parse_name("mouthRollUpper") == ("mouthrollupper", None)
    assert parse_name("mouthFunnel") == ("mouthfunnel", None)
    assert parse_name("browInnerUp_R") == ("browinnerup", "R")


def test_identity_on_arkit_names() -> None:
    m = match_blendshapes(ARKIT_BLENDSHAPES, ARKIT_BLENDSHAPES)
    assert m.mapping == {n: (n,) for n in ARKIT_BLENDSHAPES}
    assert m.missing == [] and m.unmatched == []


def test_ict_style_names_split_shapes_and_missing_tongue() -> None:
    avatar = [n.replace("Left", "_L").replace("Right", "_R") for n in ARKIT_BLENDSHAPES if n != "tongueOut"]
    avatar = [n for n in avatar if n not in ("browInnerUp", "cheekPuff")]
    avatar += ["browInnerUp_L", "browInnerUp_R", "cheekPuff_L", "cheekPuff_R", "Hair_Wind"]
    m = match_blendshapes(ARKIT_BLENDSHAPES, avatar)
    assert m.mapping["browInnerUp_L"] == ("browInnerUp",) == m.mapping["browInnerUp_R"]
    assert m.mapping["cheekPuff_L"] == ("cheekPuff",) == m.mapping["cheekPuff_R"]
    assert m.mapping["eyeBlink_L"] == ("eyeBlinkLeft",)
    assert m.mapping["mouth_R"] == ("mouthRight",) and m.mapping["jaw_L"] == ("jawLeft",)
    assert m.missing == ["tongueOut"]  # reported by name, never silently dropped
    assert m.unmatched == ["Hair_Wind"]
    assert "tongueOut" in m.report() and "Hair_Wind" in m.report()


def test_merged_shape_reads_the_mean_of_a_pair() -> None:
    m = match_blendshapes(["eyeBlinkLeft", "eyeBlinkRight", "jawOpen"], ["EyeBlink", "JawOpen"])
    assert m.mapping == {"EyeBlink": ("eyeBlinkLeft", "eyeBlinkRight"), "JawOpen": ("jawOpen",)}
    w = np.array([[1.0, 0.0, 0.5], [0.4, 0.6, 1.0]], dtype=np.float32)
    out = retarget(w, ["eyeBlinkLeft", "eyeBlinkRight", "jawOpen"], ["EyeBlink", "JawOpen"], m)
    np.testing.assert_allclose(out, [[0.5, 0.5], [0.5, 1.0]])


def test_split_retarget_copies_the_channel_to_both_sides() -> None:
    out = retarget(np.array([[0.7]], np.float32), ["browInnerUp"], ["browInnerUp_R", "browInnerUp_L", "other"])
    np.testing.assert_allclose(out, [[0.7, 0.7, 0.0]])


def test_ambiguous_avatar_names_are_an_error_that_names_both() -> None:
    with pytest.raises(TemplateError, match="eyeBlink_L.*eyeBlinkLeft|eyeBlinkLeft.*eyeBlink_L"):
        match_blendshapes(ARKIT_BLENDSHAPES, ["eyeBlinkLeft", "eyeBlink_L"])


def test_retarget_checks_channel_count() -> None:
    with pytest.raises(TemplateError, match="3 channels but 2 model names"):
        retarget(np.zeros((1, 3), np.float32), ["a", "b"], ["a"])
