"""Shared helpers for the server tests: a model directory with the paper's dimensions, the real clips."""

from __future__ import annotations

import csv
from pathlib import Path

from shared_data import SPEECH

STYLES = ["calm", "lively"]


def speech_clips() -> list[tuple[Path, str, float]]:
    """(path, transcript, duration in seconds from the file itself) of every real clip, shortest first."""
    import soundfile as sf

    with open(SPEECH / "manifest.tsv") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    clips = [(SPEECH / r["file"], r["transcript"], sf.info(str(SPEECH / r["file"])).duration) for r in rows]
    return sorted(clips, key=lambda c: c[2])


def make_model_dir(path: Path, seed: int = 0, n_emotions: int = 0) -> Path:
    """An untrained network with the paper's dimensions in ARKit weight space, exported to ONNX (``n_emotions``:
    with the emotion input).

    The server is what is under test, not the model's quality: its cost and shapes are the real model's.
    """
    import torch

    from speechmesh.face.arkit import ARKIT_BLENDSHAPES
    from speechmesh.model import JointAudioTextModel, ModelConfig
    from speechmesh.modeldir import ModelCard, save_model_dir
    from speechmesh.onnx_export import export_onnx

    torch.manual_seed(seed)
    cfg = ModelConfig(n_styles=len(STYLES), output_dim=len(ARKIT_BLENDSHAPES), n_emotions=n_emotions)
    model = JointAudioTextModel(cfg)
    if model.emotion_out is not None:  # trained, this path carries the expressions; untrained, make it visible
        torch.nn.init.normal_(model.emotion_out.weight, std=0.2)
    model.set_mel_statistics(torch.full((128,), -45.0), torch.full((128,), 20.0))
    card = ModelCard(id="server-test", config=cfg, fps=25.0, output_space="weights",
                     basis_names=list(ARKIT_BLENDSHAPES), styles=list(STYLES))  # fmt: skip
    save_model_dir(path, model, card)
    export_onnx(path)
    return path


_MODEL_DIR: Path | None = None


def shared_model_dir() -> Path:
    """One model directory per test process (building and exporting it takes a few seconds)."""
    global _MODEL_DIR
    if _MODEL_DIR is None:
        import atexit
        import shutil
        import tempfile

        root = Path(tempfile.mkdtemp(prefix="speechmesh-server-test-"))
        atexit.register(shutil.rmtree, root, True)
        _MODEL_DIR = make_model_dir(root / "model")
    return _MODEL_DIR


def server_settings(**overrides):
    """Server settings for tests: threads (instant start), the shared model, no environment surprises."""
    from speechmesh.server.settings import ServerSettings

    base = {"model_dir": shared_model_dir(), "prepare_mode": "thread", "workers": 2, "warmup": False,
            "api_keys": [], "cors_origins": []}  # fmt: skip
    return ServerSettings(**{**base, **overrides})


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(args: list[str], log_path: Path, *, env: dict[str, str] | None = None, timeout: float = 180.0,
                cwd: Path | None = None, poll: float = 0.2):  # fmt: skip
    """``speechmesh serve ARGS`` (give --port) in a subprocess, its output in ``log_path``, once /readyz answers 200
    (asked every ``poll`` seconds).

    Returns (process, base URL); raises RuntimeError with the log's tail when it exits or is not ready in time.
    """
    import subprocess
    import sys
    import time

    import httpx2 as httpx

    port = args[args.index("--port") + 1]
    log = log_path.open("w+")
    proc = subprocess.Popen([sys.executable, "-m", "speechmesh.cli", "serve", *args], stdout=log,
                            stderr=subprocess.STDOUT, env=env, cwd=cwd)  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    end = time.monotonic() + timeout
    while True:
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise RuntimeError(f"the server did not become ready:\n{log_path.read_text(errors='replace')[-4000:]}")
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        time.sleep(poll)


def stop_serve(proc, grace: float = 10.0) -> None:
    """Terminate (graceful shutdown), then kill if it does not exit within ``grace`` seconds."""
    import subprocess

    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
