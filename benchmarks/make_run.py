"""From a fresh clone to a serving `make run`: how long a new machine waits (apt packages already present).

    .venv/bin/python benchmarks/make_run.py --write docs/deployment.md     # a few minutes; downloads from PyPI

Clones this repository (its committed HEAD) into a temporary folder, then runs `make run` there with empty pip and
npm caches (as on a fresh machine) and SPEECHMESH_PORT set to a free loopback port, and times: the virtualenv with
the runtime set installed (its stamp file appears), and /readyz answering 200. It also records the virtualenv's
size and whether torch got installed (it must not: serving needs only requirements-runtime.lock). Then it animates
one real clip with its transcript through that server (the bundled model, JSON weights): a serving install that
is up but cannot animate is a failure, not a time.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, free_port, machine, publish, results_note  # noqa: E402

TITLE = "From a fresh clone: make run to serving"
RESULTS = "make_run"
TARGET_S = 300.0  # issue 17: serving within 5 minutes


def tree_mib(path: Path) -> int:
    return round(sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink()) / 2**20)


def run(timeout: float) -> dict:
    import httpx2 as httpx

    work = Path(tempfile.mkdtemp(prefix="speechmesh-make-run-"))
    clone = work / "main"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    port = free_port()
    env = {**os.environ, "SPEECHMESH_PORT": str(port), "PIP_NO_CACHE_DIR": "1",
           "npm_config_cache": str(work / "npm-cache"), "SPEECHMESH_CACHE": str(work / "cache")}  # fmt: skip
    env.pop("VIRTUAL_ENV", None)
    log = (work / "make-run.log").open("w")
    t0 = time.monotonic()
    proc = subprocess.Popen(["make", "run"], cwd=clone, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)  # fmt: skip
    venv_s = ready_s = None
    try:
        while time.monotonic() - t0 < timeout and proc.poll() is None:
            if venv_s is None and (clone / ".venv" / ".runtime-installed").exists():
                venv_s = time.monotonic() - t0
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    ready_s = time.monotonic() - t0
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.5)
        animated = animate_once(port) if ready_s is not None else None
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(60)
    venv = clone / ".venv"
    torch_installed = any(venv.glob("lib/python*/site-packages/torch"))
    tail = (work / "make-run.log").read_text(errors="replace")[-3000:]
    if ready_s is None:
        raise SystemExit(f"make run did not serve within {timeout:.0f} s; the log's tail:\n{tail}")
    if animated["status"] != 200:
        raise SystemExit(f"make run serves, but POST /v1/animate answered {animated}; the log's tail:\n{tail}")
    return {
        "venv_installed_s": round(venv_s, 1) if venv_s is not None else None,
        "ready_s": round(ready_s, 1),
        "target_s": TARGET_S,
        "met": ready_s <= TARGET_S,
        "venv_mib": tree_mib(venv),
        "torch_installed": torch_installed,
        "animate": animated,
    }


def animate_once(port: int) -> dict:
    """One POST /v1/animate of a real clip with its transcript: the status, and the frames and model it answered."""
    import httpx2 as httpx

    from shared_data import SPEECH

    clip = SPEECH / "cmusphinx_goforward.wav"
    try:
        r = httpx.post(f"http://127.0.0.1:{port}/v1/animate", timeout=120,
                       files={"audio": (clip.name, clip.read_bytes(), "audio/wav")},
                       data={"text": "go forward ten meters", "format": "json"})  # fmt: skip
    except httpx.TransportError as exc:  # the server died or hung: reported with the log, not as a traceback
        return {"status": None, "body": f"{type(exc).__name__}: {exc}"}
    if r.status_code != 200:
        return {"status": r.status_code, "body": r.text[:500]}
    body = r.json()
    return {"status": 200, "frames": body["frame_count"], "model": r.headers.get("x-model", "")}


def render(r: dict) -> str:
    x = r["result"]
    return "\n".join([
        f"## {TITLE}",
        "",
        "A fresh clone of the repository, `make run` with empty pip and npm caches (apt packages already present), "
        f"timed until /readyz answers. Machine: {r['machine']}. Command: `.venv/bin/python benchmarks/make_run.py "
        f"--write docs/deployment.md`; {results_note(RESULTS)}.",
        "",
        "| runtime venv installed (s) | serving (s) | target (s) | venv (MiB) | torch installed | animates a clip |",
        "|---:|---:|---:|---:|---|---|",
        f"| {x['venv_installed_s']} | {x['ready_s']} | {x['target_s']:.0f} | {x['venv_mib']} | "
        f"{'yes' if x['torch_installed'] else 'no'} | {animates(x)} |",
        "",
    ])  # fmt: skip


def animates(x: dict) -> str:
    a = x.get("animate")
    return f"yes ({a['frames']} frames)" if a and a.get("status") == 200 else "no"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--write", type=Path, help="replace this section of the Markdown file and write the results JSON")
    args = ap.parse_args()
    report = {"machine": machine(), "result": run(args.timeout)}
    report["machine_end"] = machine()
    publish(args.write, TITLE, render(report), report, RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
