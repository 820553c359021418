"""`speechmesh train`, `evaluate` and `export-onnx` end to end on tiny datasets in each layout, on real speech."""

from __future__ import annotations

import csv
import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from shared_data import SPEECH
from speechmesh.cli import main
from speechmesh.modeldir import load_model_dir


def clips() -> list[tuple[Path, str]]:
    with open(SPEECH / "manifest.tsv") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    rows.sort(key=lambda r: float(r["duration_s"]))
    return [(SPEECH / r["file"], r["transcript"]) for r in rows[:4]]  # the shortest four keep this fast


def smooth_targets(n_frames: int, dim: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n_frames)[:, None]
    return (0.3 + 0.2 * np.sin(2 * np.pi * (t * rng.uniform(1, 4, dim) + rng.uniform(0, 1, dim)))).astype(np.float32)


@pytest.fixture(scope="module")
def biwi_layout(tmp_path_factory) -> Path:
    """FaceFormer's BIWI layout: wav/, vertices_npy/ (T × 3V absolute vertices at 25 fps), templates.pkl, text/."""
    root = tmp_path_factory.mktemp("biwi")
    for d in ("wav", "vertices_npy", "text", "regions"):
        (root / d).mkdir()
    n_vertices = 40
    templates = {s: np.random.default_rng(i).normal(size=(n_vertices, 3)).astype(np.float32)
                 for i, s in enumerate(["F2", "M3", "F1"])}  # fmt: skip
    # two training subjects (sentences 1, 2 train; 33 validation; 37 Test A) and one unseen subject (Test B)
    layout = [("F2", 1), ("F2", 2), ("M3", 1), ("M3", 2), ("F2", 33), ("M3", 37), ("F1", 37)]
    for i, (subject, sentence) in enumerate(layout):
        wav, transcript = clips()[i % 4]
        stem = f"{subject}_e{sentence:02d}"
        shutil.copy(wav, root / "wav" / f"{stem}.wav")
        (root / "text" / f"{stem}.txt").write_text(transcript)
        n = round(sf.info(str(wav)).duration * 25)
        offsets = smooth_targets(n, n_vertices * 3, seed=i) * 0.01
        np.save(root / "vertices_npy" / f"{stem}.npy", templates[subject].reshape(1, -1) + offsets)
    with open(root / "templates.pkl", "wb") as f:
        pickle.dump(templates, f, protocol=2)
    (root / "regions" / "lve.txt").write_text(" ".join(str(i) for i in range(0, 10)))
    (root / "regions" / "fdd.txt").write_text(" ".join(str(i) for i in range(20, 40)))
    return root


@pytest.fixture(scope="module")
def weights_manifest(tmp_path_factory) -> Path:
    """The manifest layout in ARKit weight space, with transcripts for some clips and word times for one."""
    from speechmesh.face.arkit import ARKIT_BLENDSHAPES

    root = tmp_path_factory.mktemp("manifest")
    rows = []
    for i, (wav, transcript) in enumerate(clips()):
        n = round(sf.info(str(wav)).duration * 25)
        np.save(root / f"target{i}.npy", smooth_targets(n, 52, seed=10 + i))
        shutil.copy(wav, root / wav.name)
        rows.append({"id": f"clip{i}", "audio": wav.name, "text": transcript, "target": f"target{i}.npy",
                     "subject": ["calm", "lively"][i % 2], "split": "train" if i < 3 else "val", "fps": 25})  # fmt: skip
    (root / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (root / "dataset.json").write_text(json.dumps(
        {"output_space": "weights", "fps": 25, "basis_names": list(ARKIT_BLENDSHAPES), "template": None}))  # fmt: skip
    return root


def test_train_evaluate_and_export_on_the_faceformer_layout(biwi_layout, tmp_path, capsys):
    out = tmp_path / "model"
    cache = tmp_path / "cache"
    args = ["train", "--dataset", f"faceformer:{biwi_layout}", "--out", str(out), "--epochs", "2",
            "--cache", str(cache)]  # fmt: skip
    assert main(args) == 0
    model, card = load_model_dir(out)
    assert card.output_space == "offsets" and card.config.output_dim == 120
    assert card.styles == ["F2", "M3"]  # one-hot over the training subjects only
    assert card.training["epochs"] == 2 and len(card.training["history"]) == 2
    assert (out / "templates.npz").is_file()
    capsys.readouterr()

    assert main(["evaluate", "--model", str(out), "--dataset", f"faceformer:{biwi_layout}", "--split", "test_b",
                 "--cache", str(cache)]) == 0  # fmt: skip
    result = json.loads(capsys.readouterr().out)
    assert result["clips"] == 1 and result["split"] == "test_b"
    for key in ("lve", "fdd", "mve"):
        assert np.isfinite(result[key])
    assert result["lve"] > 0 and result["mve"] > 0
    assert Path(result["report"]).is_file()

    assert main(["export-onnx", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["max_abs_diff_vs_torch"] <= 1e-4


def test_training_resumes_and_is_deterministic(weights_manifest, tmp_path):
    cache = tmp_path / "cache"
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    common = ["--dataset", f"manifest:{weights_manifest}", "--cache", str(cache)]
    assert main(["train", *common, "--out", str(straight), "--epochs", "3"]) == 0
    assert main(["train", *common, "--out", str(resumed), "--epochs", "1"]) == 0
    assert main(["train", *common, "--out", str(resumed), "--epochs", "3"]) == 0
    a, card_a = load_model_dir(straight)
    b, card_b = load_model_dir(resumed)
    assert card_b.training["epochs"] == 3
    assert card_a.training["history"] == card_b.training["history"]
    for k, v in a.state_dict().items():
        assert np.array_equal(v.numpy(), b.state_dict()[k].numpy()), k
    assert card_a.output_space == "weights" and card_a.basis_names[17] == "jawOpen"
    assert card_a.styles == ["calm", "lively"]


def test_the_console_script_reports_bad_datasets_without_a_traceback(tmp_path):
    exe = Path(sys.executable).with_name("speechmesh")
    proc = subprocess.run([str(exe), "train", "--dataset", f"faceformer:{tmp_path / 'nowhere'}", "--out",
                           str(tmp_path / "m")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "nowhere" in proc.stderr


def test_settings_at_odds_are_refused_with_what_to_add(weights_manifest, tmp_path, capsys):
    args = ["train", "--dataset", f"manifest:{weights_manifest}", "--out", str(tmp_path / "m"), "--epochs", "1"]
    assert main([*args, "--contact-weight", "2"]) == 2
    err = capsys.readouterr().err
    assert "training settings" in err and "--lip-gap-weight" in err
    assert not (tmp_path / "m").exists()  # refused before any work
    assert main([*args, "--lip-gap-weight", "0.5", "--contact-weight", "-1"]) == 2
    assert "must be 0 or more" in capsys.readouterr().err


def test_lip_losses_on_targets_without_a_lip_opening_are_refused(biwi_layout, tmp_path, capsys):
    """Vertex targets of another mesh have no default-head lip opening to pull on: say so, do not train silently
    without the loss asked for."""
    args = ["train", "--dataset", f"faceformer:{biwi_layout}", "--out", str(tmp_path / "m"), "--epochs", "1",
            "--lip-gap-weight", "0.5"]  # fmt: skip
    assert main(args) == 2
    assert "need ARKit weights on the default head" in capsys.readouterr().err


def test_evaluate_reports_weight_errors_by_face_region(weights_manifest, tmp_path, capsys):
    out = tmp_path / "model"
    common = ["--dataset", f"manifest:{weights_manifest}", "--cache", str(tmp_path / "cache")]
    assert main(["train", *common, "--out", str(out), "--epochs", "1", "--modalities", "audio"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--model", str(out), *common, "--split", "val", "--engine", "onnx"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["clips"] == 1
    assert 0 < result["weight_mae_lower"] < 1 and 0 < result["weight_mae_upper"] < 1
    report = json.loads(Path(result["report"]).read_text())
    assert report["per_clip"][0]["id"] == "clip3"


def test_evaluate_names_a_missing_split(weights_manifest, tmp_path, capsys):
    out = tmp_path / "model"
    common = ["--dataset", f"manifest:{weights_manifest}", "--cache", str(tmp_path / "cache")]
    assert main(["train", *common, "--out", str(out), "--epochs", "1"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--model", str(out), *common, "--split", "test_z"]) == 2
    err = capsys.readouterr().err
    assert "test_z" in err and "train" in err and "val" in err
