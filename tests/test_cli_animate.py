"""`speechmesh animate`: one real clip in, one file out, through the service's pipeline."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import soundfile as sf

from shared_data import SPEECH
from speechmesh.cli import main
from speechmesh.face.default import default_template

CLIP = SPEECH / "cmusphinx_goforward.wav"
TEXT = "go forward ten meters"


def test_animate_writes_the_format_named_by_the_extension(tmp_path, capsys):
    out = tmp_path / "clip.npz"
    assert main(["animate", str(CLIP), "--text", TEXT, "--backend", "procedural", "-o", str(out)]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["format"] == "npz" and summary["fps"] == 25.0
    for stage in ("decode=", "mel=", "alignment=", "procedural=", "encode=", "total="):
        assert stage in captured.err
    data = np.load(out)
    weights = data["weights"]
    assert weights.shape == (summary["frames"], 52)
    assert summary["frames"] == round(sf.info(str(CLIP)).duration * 25)
    assert data["offsets"].shape == (summary["frames"], default_template().n_vertices, 3)
    words = json.loads(str(data["words"]))
    assert [w["word"] for w in words] == TEXT.split()
    assert float(data["fps"]) == 25.0
    jaw = list(data["blendshape_names"]).index("jawOpen")
    assert weights[:, jaw].max() > 0.1  # the mouth opens while speaking


def test_animate_glb_with_word_timestamps_and_blinks(tmp_path, capsys):
    words = tmp_path / "words.json"
    words.write_text(
        json.dumps([{"word": "go", "start": 0.45, "end": 0.7}, {"word": "forward", "start": 0.7, "end": 1.2}])
    )
    out = tmp_path / "clip.glb"
    assert main(["animate", str(CLIP), "--words", str(words), "--backend", "procedural", "--blinks",
                 "-o", str(out)]) == 0  # fmt: skip
    data = out.read_bytes()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert magic == b"glTF" and version == 2 and length == len(data)
    assert "note:" not in capsys.readouterr().err  # caller words: nothing to report


def test_animate_errors_say_what_to_fix(tmp_path, capsys):
    bad = tmp_path / "not_audio.wav"
    bad.write_bytes(b"this is not audio at all" * 10)
    assert main(["animate", str(bad), "--backend", "procedural", "-o", str(tmp_path / "o.glb")]) == 2
    assert "audio" in capsys.readouterr().err
    assert main(["animate", str(CLIP), "--backend", "procedural", "-o", str(tmp_path / "o.xyz")]) == 2
    assert ".glb" in capsys.readouterr().err
    assert main(["animate", str(CLIP), "--backend", "procedural", "--style", "grumpy",
                 "-o", str(tmp_path / "o.json")]) == 2  # fmt: skip
    assert "valid styles are" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["json", "usdz"])
def test_animate_other_formats(tmp_path, fmt):
    out = tmp_path / f"clip.{fmt}"
    assert main(["animate", str(CLIP), "--text", TEXT, "--backend", "procedural", "-o", str(out)]) == 0
    assert out.stat().st_size > 0


def _fresh_interpreter(script: str) -> dict:
    """Run ``script`` in a new Python process (this one has imported everything by now) and return its JSON."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_animating_with_the_model_never_loads_librosa_or_numba(tmp_path):
    """librosa's first call compiles numba kernels (seconds in every cold process); the model backend's front end
    is numpy, and only the teacher (backend procedural) may load librosa."""
    out = tmp_path / "clip.json"
    script = f"""
import json, sys
from speechmesh.cli import main
assert main(["animate", {str(CLIP)!r}, "--text", {TEXT!r}, "-o", {str(out)!r}]) == 0
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & {{"librosa", "numba", "llvmlite"}})))
"""
    assert _fresh_interpreter(script) == []
    assert json.loads(out.read_text())["frame_count"] == round(sf.info(str(CLIP)).duration * 25)


def test_the_command_line_parser_loads_no_audio_or_model_stack():
    """Every command builds the whole parser first: it must not import what only some commands use."""
    script = """
import json, sys
from speechmesh.cli import build_parser
build_parser().parse_args(["animate", "a.wav", "-o", "a.json"])
heavy = {"scipy", "torch", "onnxruntime", "librosa", "numba", "transformers", "soundfile", "pocketsphinx", "fastapi"}
print(json.dumps(sorted({m.split(".")[0] for m in sys.modules} & heavy)))
"""
    assert _fresh_interpreter(script) == []
