"""What the service benchmarks share: a served `speechmesh serve`, the model it serves, the real clips, the
machine and its processes' CPU (from /proc), and the sections of docs/*.md with their results files."""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
# the live-server tests' helpers: the same real clips, free ports and serve-until-ready loop, written once
from test_server_support import free_port, stop_serve  # noqa: E402, F401 - re-exported for the benchmarks
from test_server_support import speech_clips as clips  # noqa: E402
from test_server_support import start_serve as _start_serve  # noqa: E402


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


def _stat_fields(pid: int | str) -> list[str]:
    """The fields of /proc/PID/stat after the command name (which may hold spaces and parentheses)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    return text[text.rfind(")") + 2 :].split()


def cpu_seconds(pid: int) -> float:
    """User plus system CPU seconds a process has used, from /proc."""
    fields = _stat_fields(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def parent_of(pid: int | str) -> int:
    """A process's parent id, from /proc."""
    return int(_stat_fields(pid)[1])


def process_tree(root: int) -> set[int]:
    """``root`` and its descendants (for a server: the forkserver and the preprocessing processes), from /proc."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parents[int(entry)] = parent_of(entry)
            except (OSError, IndexError, ValueError):  # ended meanwhile
                continue
    tree, grew = {root}, True
    while grew:
        found = {pid for pid, parent in parents.items() if parent in tree} - tree
        tree |= found
        grew = bool(found)
    return tree


def machine() -> str:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return f"{os.cpu_count()} cores, {platform.machine()}, load average {load}"


def results_note(name: str) -> str:
    """How a section names its results file; tests/test_docs_numbers.py checks the section's tables against it."""
    return f"results: `docs/results/{name}.json`"


def write_section(path: Path, title: str, section: str, results: dict | None = None, name: str = "") -> None:
    """Replace (or append) the '## <title>' section, leaving other benchmarks' sections alone; with ``results``, also
    write them to results/NAME.json beside the Markdown file (docs/results/ for docs/*.md), which the section must
    name (``results_note``): every number of the section's tables is to be found in that file."""
    if results is not None:
        if not name or results_note(name) not in section:
            raise ValueError(f"the section '{title}' does not name its results file ({results_note(name or '?')})")
        out = path.parent / "results" / f"{name}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2) + "\n")
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^## {re.escape(title)}\n.*?(?=^## |\Z)", re.S | re.M)
    found = pattern.search(text)
    text = pattern.sub(lambda _: section + "\n", text) if found else text.rstrip("\n") + "\n\n" + section
    path.write_text(text.rstrip("\n") + "\n")


def publish(path: Path | None, title: str, section: str, results: dict, name: str) -> None:
    """Print a benchmark's section; with ``path`` (its ``--write``), also put it there and its results beside it."""
    print(section)
    if path:
        write_section(path, title, section, results, name)


def start_serve(args: list[str], log_path: Path, *, env: dict[str, str] | None = None, timeout: float = 300.0,
                poll: float = 0.2) -> tuple[subprocess.Popen, str]:  # fmt: skip
    """``speechmesh serve ARGS`` (give --port) from the repository root, once /readyz answers 200; exits with the
    log's tail if the server stops or is not ready in time."""
    try:
        return _start_serve(args, log_path, env=env, timeout=timeout, cwd=ROOT, poll=poll)
    except RuntimeError as exc:
        raise SystemExit(f"{exc}\n(the whole log: {log_path})") from None
