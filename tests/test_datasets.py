"""Dataset loading: FaceFormer layouts (BIWI, VOCASET), manifests, the Live Link Face importer, resampling."""

from __future__ import annotations

import json
import os
import pickle
import re
import zlib
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from speechmesh.datasets import (
    Dataset,
    import_livelink,
    load_dataset,
    load_target,
    resample_frames,
    write_manifest,
)
from speechmesh.datasets.manifest import example_to_dict
from speechmesh.errors import DatasetError
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.words import Phone, Word

V = 7  # vertices of the toy meshes


def write_wav(path: Path, seconds: float = 0.2, sr: int = 16000) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    t = np.arange(int(seconds * sr)) / sr
    sf.write(path, 0.1 * np.sin(2 * np.pi * 220 * t), sr)


def make_faceformer(
    root: Path, stems: dict[str, int], fps: float, seed: int = 0, subjects: list[str] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A FaceFormer folder: stems -> frame counts; returns (templates, vertices by stem)."""
    rng = np.random.default_rng(seed)
    subjects = subjects or sorted({s.rsplit("_", 1)[0] for s in stems})
    templates = {s: rng.normal(size=(V, 3)) for s in subjects}
    vertices = {}
    for stem, n in stems.items():
        write_wav(root / "wav" / f"{stem}.wav", seconds=n / fps)
        subject = stem.rsplit("_", 1)[0]
        verts = templates[subject].reshape(1, -1) + 0.01 * rng.normal(size=(n, 3 * V))
        (root / "vertices_npy").mkdir(parents=True, exist_ok=True)
        np.save(root / "vertices_npy" / f"{stem}.npy", verts)
        vertices[stem] = verts
    with (root / "templates.pkl").open("wb") as f:
        pickle.dump(templates, f, protocol=2)
    return templates, vertices


# --- FaceFormer layout ----------------------------------------------------------------------------------------


def test_biwi_layout_gets_paper_splits_and_offsets(tmp_path: Path) -> None:
    stems = {"F2_e01": 6, "F2_e33": 5, "F2_e37": 4, "M3_05": 5, "F1_e37": 6, "F1_e01": 3}
    templates, vertices = make_faceformer(tmp_path, stems, fps=25)
    # Real BIWI/VOCASET pickles come from numpy 1.x (or Python 2), which name numpy.core rather than numpy._core.
    legacy = pickle.dumps(templates, protocol=2).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    (tmp_path / "templates.pkl").write_bytes(legacy)
    (tmp_path / "text").mkdir()
    (tmp_path / "text" / "F2_e01.txt").write_text("  What an excellent\nroom you have, sir.\n")
    (tmp_path / "regions").mkdir()
    (tmp_path / "regions" / "lve.txt").write_text("0, 1, 2, 6")
    (tmp_path / "regions" / "fdd.txt").write_text("3\n4 5\n")

    ds = load_dataset(f"faceformer:{tmp_path}")

    assert ds.kind == "faceformer" and ds.layout == "biwi" and ds.output_space == "offsets"
    assert ds.output_dim == 3 * V and ds.basis_names == []
    splits = {e.id: e.split for e in ds.examples}
    assert splits == {
        "F2_e01": "train",
        "F2_e33": "val",
        "F2_e37": "test_a",
        "M3_05": "train",
        "F1_e37": "test_b",
        "F1_e01": "test_b_extra",
    }
    assert ds.subjects("train") == ["F2", "M3"] and ds.subjects("test_b") == ["F1"]
    assert [e.id for e in ds.split("train")] == ["F2_e01", "M3_05"]
    assert all(e.target_fps == 25 for e in ds.examples)
    assert ds.example("F2_e01").transcript == "What an excellent room you have, sir."
    assert ds.example("F2_e33").transcript is None
    np.testing.assert_array_equal(ds.regions["lips"], [0, 1, 2, 6])
    np.testing.assert_array_equal(ds.regions["upper_face"], [3, 4, 5])
    np.testing.assert_allclose(ds.templates["F1"], templates["F1"], rtol=1e-6)

    for stem, verts in vertices.items():
        ex = ds.example(stem)
        y = load_target(ex, ds, fps=25)
        assert y.dtype == np.float32 and y.shape == verts.shape
        np.testing.assert_allclose(y, verts - templates[ex.subject].reshape(1, -1), atol=1e-6)


def test_vocaset_layout_loads_at_60fps_and_resamples(tmp_path: Path) -> None:
    stems = {
        "FaceTalk_170725_00137_TA_sentence01": 120,
        "FaceTalk_170811_03275_TA_sentence21": 120,
        "FaceTalk_170811_03275_TA_sentence02": 60,
        "FaceTalk_170809_00138_TA_sentence22": 90,
    }
    templates, _ = make_faceformer(tmp_path, stems, fps=60)
    # Replace one sequence by a ramp in time so resampled values are known exactly.
    stem = "FaceTalk_170725_00137_TA_sentence01"
    subject = "FaceTalk_170725_00137_TA"
    slope = np.linspace(-1, 1, 3 * V)
    ramp = templates[subject].reshape(1, -1) + (np.arange(120) / 60)[:, None] * slope
    np.save(tmp_path / "vertices_npy" / f"{stem}.npy", ramp.reshape(120, V, 3))  # T × V × 3 is accepted too

    ds = load_dataset(f"faceformer:{tmp_path}")

    assert ds.layout == "vocaset"
    assert {e.id: e.split for e in ds.examples} == {
        "FaceTalk_170725_00137_TA_sentence01": "train",
        "FaceTalk_170811_03275_TA_sentence21": "val",
        "FaceTalk_170811_03275_TA_sentence02": "val_extra",
        "FaceTalk_170809_00138_TA_sentence22": "test_b",
    }
    ex = ds.example(stem)
    assert ex.target_fps == 60
    for fps, n in ((25, 50), (30, 60), (60, 120)):
        y = load_target(ex, ds, fps=fps)
        assert y.shape == (n, 3 * V)
        np.testing.assert_allclose(y, (np.arange(n) / fps)[:, None] * slope, atol=1e-5)
    assert load_target(ds.example("FaceTalk_170809_00138_TA_sentence22"), ds, fps=25).shape == (38, 3 * V)  # 1.5 s


def test_fps_override_from_spec_and_dataset_json(tmp_path: Path) -> None:
    make_faceformer(tmp_path, {"F2_e01": 30, "F2_e02": 30}, fps=30)
    assert load_dataset(f"faceformer:{tmp_path}").examples[0].target_fps == 25  # BIWI's rate by default
    assert load_dataset(f"faceformer:{tmp_path}?fps=30").examples[0].target_fps == 30
    (tmp_path / "dataset.json").write_text(json.dumps({"fps": 50}))
    assert load_dataset(f"faceformer:{tmp_path}").examples[0].target_fps == 50
    assert load_dataset(f"faceformer:{tmp_path}?fps=30").examples[0].target_fps == 30  # the spec wins
    assert load_dataset(str(tmp_path)).kind == "faceformer"  # kind guessed from the folder


def test_generic_naming_hash_split_and_inferred_fps(tmp_path: Path) -> None:
    stems = {f"alice_take{i}": 30 for i in range(20)} | {f"bob_take{i}": 30 for i in range(20)}
    make_faceformer(tmp_path, stems, fps=30)  # 30 frames per 1 s wav
    ds = load_dataset(f"faceformer:{tmp_path}")
    assert ds.layout == "generic" and ds.subjects("train") == ["alice", "bob"]
    assert all(e.target_fps == 30 for e in ds.examples)  # inferred from frames / audio seconds
    for e in ds.examples:
        assert e.split == ("val" if zlib.crc32(e.id.encode()) % 10 == 0 else "train")
    assert 0 < len(ds.split("val")) < 10
    assert [e.split for e in load_dataset(f"faceformer:{tmp_path}").examples] == [e.split for e in ds.examples]

    odd = tmp_path / "odd"
    make_faceformer(odd, {"carol_a": 37, "carol_b": 37}, fps=37)
    with pytest.raises(DatasetError, match=r"\?fps=N"):
        load_dataset(f"faceformer:{odd}")
    assert load_dataset(f"faceformer:{odd}?fps=37").examples[0].target_fps == 37


def test_faceformer_errors_name_the_file(tmp_path: Path) -> None:
    make_faceformer(tmp_path, {"F2_e01": 5, "F2_e02": 5, "F3_e01": 5}, fps=25)
    npy = tmp_path / "vertices_npy" / "F2_e02.npy"
    os.remove(npy)
    with pytest.raises(DatasetError, match=re.escape(str(npy))):
        load_dataset(f"faceformer:{tmp_path}")
    assert [e.id for e in load_dataset(f"faceformer:{tmp_path}?missing=skip").examples] == ["F2_e01", "F3_e01"]

    np.save(npy, np.zeros((5, 3 * (V + 1))))
    with pytest.raises(DatasetError, match=re.escape(str(npy)) + rf".*{3 * (V + 1)} values") as err:
        load_dataset(f"faceformer:{tmp_path}")
    assert f"{V} vertices" in err.value.detail

    np.save(npy, np.zeros((5, 3 * V)))
    write_wav(tmp_path / "wav" / "M9_e01.wav")
    with pytest.raises(DatasetError, match=r"M9_e01\.wav.*'M9'"):
        load_dataset(f"faceformer:{tmp_path}")
    os.remove(tmp_path / "wav" / "M9_e01.wav")

    with pytest.raises(DatasetError, match="unknown option 'fsp'"):
        load_dataset(f"faceformer:{tmp_path}?fsp=30")
    (tmp_path / "regions").mkdir()
    (tmp_path / "regions" / "lve.txt").write_text(f"1, 2, {V}")
    with pytest.raises(DatasetError, match=r"lve\.txt.*outside 0\.\.6"):
        load_dataset(f"faceformer:{tmp_path}")
    os.remove(tmp_path / "regions" / "lve.txt")

    (tmp_path / "templates.pkl").write_bytes(pickle.dumps({"F2": os.getcwd}))  # a callable, not an array
    with pytest.raises(DatasetError, match=r"templates\.pkl"):
        load_dataset(f"faceformer:{tmp_path}")
    os.remove(tmp_path / "templates.pkl")
    with pytest.raises(DatasetError, match=r"templates\.pkl is missing"):
        load_dataset(f"faceformer:{tmp_path}")


def test_load_target_rejects_corrupt_target(tmp_path: Path) -> None:
    make_faceformer(tmp_path, {"F2_e01": 5}, fps=25)
    ds = load_dataset(f"faceformer:{tmp_path}")
    bad = np.zeros((5, 3 * V))
    bad[2, 0] = np.nan
    np.save(ds.examples[0].target_path, bad)
    with pytest.raises(DatasetError, match="NaN"):
        load_target(ds.examples[0], ds, fps=25)


# --- manifest -------------------------------------------------------------------------------------------------


def _weights_take(root: Path, name: str, n: int, seed: int) -> np.ndarray:
    w = np.random.default_rng(seed).uniform(0, 1, size=(n, 52)).astype(np.float32)
    (root / "targets").mkdir(parents=True, exist_ok=True)
    np.save(root / "targets" / f"{name}.npy", w)
    write_wav(root / "audio" / f"{name}.wav", seconds=n / 30)
    return w


def test_manifest_round_trip(tmp_path: Path) -> None:
    w1 = _weights_take(tmp_path, "a", 30, 1)
    _weights_take(tmp_path, "b", 45, 2)
    entries = [
        {
            "id": "a",
            "audio": str(tmp_path / "audio" / "a.wav"),  # absolute under the root: written relative
            "text": "hello there",
            "words": [Word("hello", 0.1, 0.4), {"word": "there", "start": 0.5, "end": 0.9}],
            "phones": [Phone("HH", 0.1, 0.2, 0), Phone("AH", 0.2, 0.4, 0)],
            "target": "targets/a.npy",
            "subject": "ann",
            "split": "train",
            "source": "studio-3",  # extra keys are kept
        },
        {"id": "b", "audio": "audio/b.wav", "target": "targets/b.npy", "subject": "ben", "split": "val", "fps": 60},
    ]
    info = {"output_space": "weights", "fps": 30, "basis_names": list(ARKIT_BLENDSHAPES), "template": "default"}
    file = write_manifest(tmp_path, entries, info)
    assert file == tmp_path / "manifest.jsonl"
    first = json.loads(file.read_text().splitlines()[0])
    assert first["audio"] == "audio/a.wav" and first["source"] == "studio-3"

    for spec in (f"manifest:{tmp_path}", f"manifest:{file}"):
        ds = load_dataset(spec)
        assert ds.kind == "manifest" and ds.output_space == "weights" and ds.output_dim == 52
        assert ds.basis_names == list(ARKIT_BLENDSHAPES) and ds.template_ref == "default" and ds.templates == {}
        a, b = ds.examples
        assert (a.id, a.subject, a.split, a.target_fps, b.target_fps) == ("a", "ann", "train", 30, 60)
        assert a.audio_path == tmp_path / "audio" / "a.wav" and a.transcript == "hello there"
        assert a.words == [Word("hello", 0.1, 0.4), Word("there", 0.5, 0.9)]
        assert a.phones == [Phone("HH", 0.1, 0.2, 0), Phone("AH", 0.2, 0.4, 0)]
        assert b.transcript is None and b.words is None
        assert ds.subjects("train") == ["ann"] and ds.subjects("val") == ["ben"]

    np.testing.assert_array_equal(load_target(a, ds, fps=30), w1)
    assert load_target(a, ds, fps=25).shape == (25, 52)
    assert load_target(b, ds, fps=30).shape == (22, 52)  # 45 frames at 60 fps = 0.75 s

    # Writing the loaded examples back gives the same lines (apart from the extra key and explicit fps).
    again = tmp_path / "again"
    again.mkdir()
    write_manifest(again, [example_to_dict(e, tmp_path) for e in ds.examples], info)
    lines = [json.loads(s) for s in (again / "manifest.jsonl").read_text().splitlines()]
    assert [line["id"] for line in lines] == ["a", "b"]
    assert lines[0]["words"][1] == {"word": "there", "start": 0.5, "end": 0.9}


def test_manifest_infers_space_without_dataset_json(tmp_path: Path) -> None:
    _weights_take(tmp_path, "a", 10, 0)
    write_manifest(tmp_path, [{"id": "a", "audio": "audio/a.wav", "target": "targets/a.npy", "subject": "s",
                               "split": "train", "fps": 30}])  # fmt: skip
    assert not (tmp_path / "dataset.json").exists()
    ds = load_dataset(f"manifest:{tmp_path}")
    assert ds.output_space == "weights" and ds.basis_names == list(ARKIT_BLENDSHAPES)

    off = tmp_path / "off"
    (off / "t").mkdir(parents=True)
    np.save(off / "t" / "x.npy", np.zeros((4, 3 * V)))
    write_wav(off / "x.wav")
    write_manifest(off, [{"id": "x", "audio": "x.wav", "target": "t/x.npy", "subject": "s", "split": "train"}],
                   {"fps": 25})  # fmt: skip
    ds = load_dataset(f"manifest:{off}")
    assert ds.output_space == "offsets" and ds.output_dim == 3 * V and ds.basis_names == []
    assert ds.template_ref is None and not ds.absolute_targets


def test_manifest_absolute_vertices_subtract_templates(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    template = rng.normal(size=(V, 3))
    verts = template.reshape(1, -1) + rng.normal(size=(8, 3 * V))
    np.save(tmp_path / "v.npy", verts)
    write_wav(tmp_path / "v.wav")
    with (tmp_path / "templates.pkl").open("wb") as f:
        pickle.dump({"kim": template}, f, protocol=2)
    info = {"output_space": "offsets", "fps": 25, "templates": "templates.pkl", "target_kind": "vertices"}
    write_manifest(tmp_path, [{"id": "v", "audio": "v.wav", "target": "v.npy", "subject": "kim", "split": "train"}],
                   info)  # fmt: skip
    ds = load_dataset(f"manifest:{tmp_path}")
    assert ds.absolute_targets
    np.testing.assert_allclose(load_target(ds.examples[0], ds, 25), verts - template.reshape(1, -1), atol=1e-5)


GOOD = {"id": "a", "audio": "audio/a.wav", "target": "targets/a.npy", "subject": "s", "split": "train"}


@pytest.mark.parametrize(
    ("second_line", "message"),
    [
        ('{"id": "b", "audio": ', r"line 2 is not valid JSON"),
        ('["a list"]', r"line 2 must be a JSON object"),
        (json.dumps({**GOOD, "id": "b", "subject": None}), r"line 2: 'subject' must be a non-empty string"),
        (json.dumps({k: v for k, v in GOOD.items() if k != "split"} | {"id": "b"}), r"line 2 lacks split"),
        (json.dumps({**GOOD, "id": "b", "audio": "audio/nope.wav"}), r"line 2: audio file .*nope\.wav does not exist"),
        (json.dumps({**GOOD, "id": "b", "target": "targets/nope.npy"}), r"line 2: target file .*nope\.npy"),
        (json.dumps({**GOOD, "id": "b", "target": "targets/narrow.npy"}), r"line 2: target .* 51 columns .* line 1"),
        (json.dumps(GOOD), r"line 2: id 'a' is already used on line 1"),
        (json.dumps({**GOOD, "id": "b", "fps": -5}), r"line 2 must be a positive number"),
        (
            json.dumps({**GOOD, "id": "b", "words": [{"word": "hi", "start": 0.5, "end": 0.2}]}),
            r"line 2: words\[0\] \('hi'\) has start 0.5",
        ),
        (json.dumps({**GOOD, "id": "b", "phones": [{"phone": "AA"}]}), r"line 2: a phone lacks"),
    ],
)
def test_manifest_line_errors_name_file_and_line(tmp_path: Path, second_line: str, message: str) -> None:
    _weights_take(tmp_path, "a", 10, 0)
    np.save(tmp_path / "targets" / "narrow.npy", np.zeros((10, 51)))
    (tmp_path / "dataset.json").write_text(json.dumps({"fps": 30}))
    file = tmp_path / "manifest.jsonl"
    file.write_text(json.dumps(GOOD) + "\n" + second_line + "\n")
    with pytest.raises(DatasetError, match=re.escape(str(file)) + " " + message):
        load_dataset(f"manifest:{file}")


def test_manifest_dataset_level_errors(tmp_path: Path) -> None:
    _weights_take(tmp_path, "a", 10, 0)
    file = tmp_path / "manifest.jsonl"
    file.write_text(json.dumps(GOOD) + "\n")
    with pytest.raises(DatasetError, match=r'line 1 has no "fps"'):
        load_dataset(f"manifest:{tmp_path}")
    (tmp_path / "dataset.json").write_text(json.dumps({"fps": 30, "basis_names": ["a", "b"]}))
    with pytest.raises(DatasetError, match=r"dataset\.json.*2 names but the targets have 52"):
        load_dataset(f"manifest:{tmp_path}")
    (tmp_path / "dataset.json").write_text(json.dumps({"fps": 30, "output_space": "blendshapes"}))
    with pytest.raises(DatasetError, match=r'dataset\.json: "output_space" must be'):
        load_dataset(f"manifest:{tmp_path}")
    (tmp_path / "dataset.json").write_text(json.dumps({"fps": 30}))
    file.write_text("\n")
    with pytest.raises(DatasetError, match="has no examples"):
        load_dataset(f"manifest:{file}")
    with pytest.raises(DatasetError, match=r"nowhere.*does not exist"):
        load_dataset(f"manifest:{tmp_path / 'nowhere'}")
    with pytest.raises(DatasetError, match="repeat ids"):
        write_manifest(tmp_path / "w", [GOOD, GOOD], {"fps": 30})


# --- Live Link Face -------------------------------------------------------------------------------------------

EXTRA = ["HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll"]


def _timecode(seconds_of_day: float, frame: float) -> str:
    s = int(seconds_of_day) % 86400
    return f"{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}:{frame:06.3f}"


def write_livelink(path: Path, weights: np.ndarray, start_s: int, tc_rate: int, per_frame: float,
                   duplicate: int | None = None, order_seed: int = 5) -> None:  # fmt: skip
    """Rows at frames k·per_frame of a tc_rate timecode; the weight columns in a shuffled (by-name) order."""
    names = [n[:1].upper() + n[1:] for n in ARKIT_BLENDSHAPES]
    order = np.random.default_rng(order_seed).permutation(52)
    header = ["Timecode", "BlendShapeCount"] + [names[i] for i in order] + EXTRA
    lines = [",".join(header)]
    for k, row in enumerate(weights):
        frames = k * per_frame
        sec, frame = start_s + int(frames // tc_rate), frames % tc_rate
        cells = [_timecode(sec, frame), "61"] + [f"{row[i]:.6f}" for i in order] + ["0.01"] * len(EXTRA)
        lines.append(",".join(cells))
        if k == duplicate:
            lines.append(",".join(cells[:2] + ["0.999"] * 52 + cells[-len(EXTRA) :]))  # same timecode again
    path.write_text("\n".join(lines) + "\n")


def test_livelink_import_resamples_to_manifest(tmp_path: Path) -> None:
    rows = np.round(np.random.default_rng(7).uniform(0, 1, size=(120, 52)), 6)  # 2 s at 60 fps
    csv = tmp_path / "take1.csv"
    # Starts half a second before midnight so the timecode wraps to 00:00:00, and repeats one timecode.
    write_livelink(csv, rows, start_s=86399, tc_rate=60, per_frame=1.0, duplicate=40)
    wav = tmp_path / "take1.wav"
    write_wav(wav, seconds=2.0)
    out = tmp_path / "ds"

    manifest = import_livelink(csv, wav, out, subject="ana", fps=25)

    assert manifest == out / "manifest.jsonl"
    ds = load_dataset(f"manifest:{out}")
    assert ds.output_space == "weights" and ds.basis_names == list(ARKIT_BLENDSHAPES)
    assert ds.template_ref == "default"
    (ex,) = ds.examples
    assert (ex.id, ex.subject, ex.split, ex.target_fps) == ("ana_take1", "ana", "train", 25)
    assert ex.audio_path.read_bytes() == wav.read_bytes()
    w = np.load(ex.target_path)
    assert w.shape == (50, 52) and w.dtype == np.float32
    # Output frame i is at i/25 s = capture frame 2.4·i: every 5th frame lands on a row, the others interpolate.
    np.testing.assert_allclose(w[::5], rows[::12], atol=1e-6)
    np.testing.assert_allclose(w[1], 0.6 * rows[2] + 0.4 * rows[3], atol=1e-6)
    np.testing.assert_allclose(w[17], 0.2 * rows[40] + 0.8 * rows[41], atol=1e-6)  # the first of the duplicates

    # A second take extends the manifest; re-importing the first replaces it rather than duplicating it.
    import_livelink(csv, wav, out, subject="bo", split="val", fps=25)
    import_livelink(csv, wav, out, subject="ana", fps=25)
    ds = load_dataset(f"manifest:{out}")
    assert [(e.id, e.split) for e in ds.examples] == [("ana_take1", "train"), ("bo_take1", "val")]


def test_livelink_subframe_timecodes_and_native_rate(tmp_path: Path) -> None:
    rows = np.round(np.random.default_rng(8).uniform(0, 1, size=(90, 52)), 6)  # 1.5 s at 60 fps
    csv60, csv30 = tmp_path / "a.csv", tmp_path / "b.csv"
    write_livelink(csv60, rows, start_s=3600, tc_rate=60, per_frame=1.0)
    write_livelink(csv30, rows, start_s=3600, tc_rate=30, per_frame=0.5)  # 30 fps timecode, .500 sub-frames
    wav = tmp_path / "a.wav"
    write_wav(wav, seconds=1.5)
    import_livelink(csv60, wav, tmp_path / "d60", subject="x")
    import_livelink(csv30, wav, tmp_path / "d30", subject="x")
    a = load_dataset(f"manifest:{tmp_path / 'd60'}").examples[0]
    b = load_dataset(f"manifest:{tmp_path / 'd30'}").examples[0]
    assert a.target_fps == 60 and b.target_fps == 60  # native rate: the rows', not the timecode's
    np.testing.assert_allclose(np.load(a.target_path), rows, atol=1e-6)
    np.testing.assert_allclose(np.load(b.target_path), rows, atol=1e-6)
    import_livelink(csv30, wav, tmp_path / "d30b", subject="x", fps=30, capture_fps=30)
    np.testing.assert_allclose(np.load(tmp_path / "d30b" / "targets" / "x_b.npy"), rows[::2], atol=1e-6)
    with pytest.raises(DatasetError, match="capture_fps"):  # a 60 fps reading of a 30 fps timecode is 2× too fast
        import_livelink(csv60, wav, tmp_path / "d60b", subject="x", capture_fps=30)


def test_livelink_errors(tmp_path: Path) -> None:
    wav = tmp_path / "a.wav"
    write_wav(wav)
    csv = tmp_path / "a.csv"
    write_livelink(csv, np.zeros((10, 52)), start_s=0, tc_rate=60, per_frame=1.0)
    text = csv.read_text().replace("JawOpen", "JawOpn").replace("TongueOut", "Tongue")
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    with pytest.raises(DatasetError, match=r"bad\.csv lacks the columns JawOpen, TongueOut"):
        import_livelink(bad, wav, tmp_path / "o", subject="x")
    lines = csv.read_text().splitlines()
    lines[3] = "12:3x:00:01.000" + lines[3][lines[3].index(",") :]
    bad.write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"bad\.csv line 4: timecode '12:3x:00:01.000'"):
        import_livelink(bad, wav, tmp_path / "o", subject="x")
    long = tmp_path / "long.csv"
    write_livelink(long, np.zeros((100, 52)), start_s=0, tc_rate=60, per_frame=1.0)
    with pytest.raises(DatasetError, match=r"frame 59, not below the timecode rate 30 fps"):
        import_livelink(long, wav, tmp_path / "o", subject="x", capture_fps=30)
    (tmp_path / "noise.wav").write_bytes(b"not audio")
    with pytest.raises(DatasetError, match=r"noise\.wav as audio"):
        import_livelink(csv, tmp_path / "noise.wav", tmp_path / "o", subject="x")
    assert not (tmp_path / "o" / "manifest.jsonl").exists()


# --- resampling -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("src", "dst"), [(60, 25), (25, 30), (30, 60), (25, 25), (60, 30), (24, 100)])
def test_resample_frames_is_exact_on_linear_ramps(src: float, dst: float) -> None:
    n = 73
    t = np.arange(n) / src
    x = np.stack([2.0 + 3.0 * t, -1.5 * t], axis=1)[:, :, None] * np.ones((1, 1, 3))  # T × 2 × 3
    y = resample_frames(x, src, dst)
    assert y.shape == (round(n * dst / src), 2, 3) and y.dtype == np.float64
    ty = np.minimum(np.arange(y.shape[0]) / dst, t[-1])  # past the last source frame it holds
    expected = np.stack([2.0 + 3.0 * ty, -1.5 * ty], axis=1)[:, :, None] * np.ones((1, 1, 3))
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-12)


def test_resample_frames_counts_and_dtypes() -> None:
    x = np.arange(10, dtype=np.float32)[:, None]
    assert resample_frames(x, 25, 25).tolist() == x.tolist()
    assert resample_frames(x, 25, 50, n_out=3).ravel().tolist() == [0.0, 0.5, 1.0]
    assert resample_frames(x, 25, 25, n_out=12).ravel().tolist()[-3:] == [9.0, 9.0, 9.0]
    assert resample_frames(np.arange(4), 1, 2).dtype == np.float32
    assert resample_frames(np.zeros((0, 3)), 25, 60).shape == (0, 3)
    with pytest.raises(ValueError, match="positive"):
        resample_frames(x, 0, 25)


def test_dataset_type_accessors() -> None:
    ds = Dataset("manifest", Path("."), [], "weights", 52, list(ARKIT_BLENDSHAPES), {}, "default")
    assert ds.split("train") == [] and ds.subjects() == [] and ds.regions == {}
    with pytest.raises(DatasetError, match="no example with id 'x'"):
        ds.example("x")


def test_several_datasets_train_together_only_when_their_outputs_agree(tmp_path):
    from speechmesh.datasets import load_datasets
    from speechmesh.datasets.manifest import write_manifest
    from speechmesh.errors import DatasetError

    def make(folder: Path, width: int, space: str) -> str:
        folder.mkdir()
        wav = folder / "a.wav"
        sf.write(wav, np.zeros(16000, np.float32), 16000)
        np.save(folder / "t.npy", np.zeros((25, width), np.float32))
        rows = [{"id": "a", "audio": "a.wav", "target": "t.npy", "subject": "s", "split": "train", "fps": 25}]
        write_manifest(folder / "manifest.jsonl", rows, {"output_space": space, "fps": 25})
        return f"manifest:{folder}"

    a, b, c = (
        make(tmp_path / "a", 52, "weights"),
        make(tmp_path / "b", 52, "weights"),
        make(tmp_path / "c", 9, "offsets"),
    )
    joined = load_datasets([a, b])
    assert [e.id for e in joined.examples] == ["a", "1:a"]
    assert joined.output_dim == 52
    with pytest.raises(DatasetError, match="must share the output space"):
        load_datasets([a, c])
