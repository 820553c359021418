"""What the service benchmarks share: a served `speechmesh serve`, the model it serves, the real clips, the
machine, and docs/benchmarks.md."""

from __future__ import annotations

import csv
import os
import platform
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPEECH = ROOT.parent / "shared" / "speech"


def clips() -> list[tuple[Path, str, float]]:
    """(path, transcript, duration) of the real clips, shortest first."""
    import soundfile as sf

    with open(SPEECH / "manifest.tsv") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    found = [(SPEECH / r["file"], r["transcript"], sf.info(str(SPEECH / r["file"])).duration) for r in rows]
    return sorted(found, key=lambda c: c[2])


def clip_near(seconds: float) -> tuple[Path, str, float]:
    return min(clips(), key=lambda c: abs(c[2] - seconds))


def model_dir(given: str | None) -> tuple[Path, str]:
    """The model to serve and how to describe it: the given one, the bundled one, or an untrained stand-in.

    The stand-in has the paper's dimensions (the bundled model's architecture), so it costs the same to run; only
    its outputs are meaningless, which a throughput benchmark does not look at.
    """
    if given:
        return Path(given), f"model {given}"
    bundled = ROOT / "service" / "speechmesh" / "models" / "default"
    if (bundled / "model.json").is_file():
        return bundled, "the bundled default model"
    import torch

    from speechmesh.face.arkit import ARKIT_BLENDSHAPES
    from speechmesh.model import JointAudioTextModel, ModelConfig
    from speechmesh.modeldir import ModelCard, save_model_dir
    from speechmesh.onnx_export import export_onnx

    out = Path(tempfile.mkdtemp(prefix="speechmesh-bench-model-"))
    torch.manual_seed(0)
    cfg = ModelConfig(n_styles=2, output_dim=len(ARKIT_BLENDSHAPES))
    model = JointAudioTextModel(cfg)
    model.set_mel_statistics(torch.full((128,), -45.0), torch.full((128,), 20.0))
    card = ModelCard(id="bench-untrained", config=cfg, basis_names=list(ARKIT_BLENDSHAPES), styles=["a", "b"])
    save_model_dir(out, model, card)
    export_onnx(out)
    return out, "an untrained stand-in with the paper's dimensions (the bundled model had not landed)"


def machine() -> str:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return f"{os.cpu_count()} cores, {platform.machine()}, load average {load}"


def write_section(path: Path, title: str, section: str) -> None:
    """Replace (or append) the '## <title>' section, leaving other benchmarks' sections alone."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^## {re.escape(title)}\n.*?(?=^## |\Z)", re.S | re.M)
    found = pattern.search(text)
    text = pattern.sub(lambda _: section + "\n", text) if found else text.rstrip("\n") + "\n\n" + section
    path.write_text(text.rstrip("\n") + "\n")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(args: list[str], log_path: Path, *, env: dict[str, str] | None = None,
                timeout: float = 300.0) -> tuple[subprocess.Popen, str]:  # fmt: skip
    """``speechmesh serve ARGS`` (give --port) in a subprocess logging to ``log_path``, once /readyz answers 200.

    Returns (process, base URL); exits with the log's path if the server stops or is not ready in time.
    """
    import httpx2 as httpx

    port = args[args.index("--port") + 1]
    with log_path.open("w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "speechmesh.cli", "serve", *args], stdout=log,
                                stderr=subprocess.STDOUT, env=env, cwd=ROOT)  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise SystemExit(f"the server did not start; see {log_path}")
