"""Cold start: the wall time of one `speechmesh animate` in a fresh process, and of `speechmesh serve` until ready.

    .venv/bin/python benchmarks/cold_start.py --write docs/benchmarks.md

The clip is 4.0 s of real speech (../shared/speech/cmusphinx_cards_005.wav, 3.5 s, padded with silence), animated
to JSON weights with the bundled model three ways: with its transcript (``--text``), with word timestamps
(``--words``, found once beforehand by the aligner) and audio-only (``--no-transcribe``). Each run is a new Python
process, timed from its start to its exit; the server is timed from ``speechmesh serve`` (free loopback ports,
gRPC on) to the first 200 from ``/readyz``. The medians are of ``--runs`` runs after one run that fills the caches.

Caches: the runs use their own cache folder (``SPEECHMESH_CACHE``), so the first run of each command starts from an
empty one (what a fresh install does once: the ONNX export of the model, for instance); it is reported apart from
the medians, which are warm-cache cold-process runs. The operating system's file cache is warm in every run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE_CLIP = ROOT.parent / "shared" / "speech" / "cmusphinx_cards_005.wav"
TRANSCRIPT = "eight of spades four of clubs seven of hearts"
CLIP_SECONDS = 4.0
TARGETS = {"animate": 2.0, "serve": 5.0}  # seconds (issue 17)
_STAGE = re.compile(r"(\w+)=([0-9.]+)s\b")


def make_clip(folder: Path) -> tuple[Path, Path]:
    """The 4 s clip and its words JSON (the aligner's times, found here, outside every measurement)."""
    import numpy as np
    import soundfile as sf

    from speechmesh.alignment import align
    from speechmesh.audio import decode_audio
    from speechmesh.words import words_to_json

    x, rate = sf.read(str(SOURCE_CLIP), dtype="float32")
    clip = folder / "clip_4s.wav"
    sf.write(str(clip), np.concatenate([x, np.zeros(int(CLIP_SECONDS * rate) - len(x), np.float32)]), rate,
             subtype="PCM_16")  # fmt: skip
    aligned = align(decode_audio(clip), TRANSCRIPT)
    if not aligned.ok:
        raise SystemExit(f"the benchmark clip did not align: {aligned.message}")
    words = folder / "words.json"
    words.write_text(json.dumps(words_to_json(aligned.words)))
    return clip, words


def animate_once(args: list[str], env: dict[str, str], out: Path) -> tuple[float, dict[str, float]]:
    """Wall seconds of one `speechmesh animate` process, and the stage timings it prints (its own clock)."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "speechmesh.cli", "animate", *args, "-o", str(out)], env=env,
                          capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"speechmesh animate failed:\n{done.stderr[-4000:]}")
    line = next((ln for ln in done.stderr.splitlines() if "total=" in ln), "")
    return wall, {k: float(v) for k, v in _STAGE.findall(line)}


def _proc_kib(pid: int, path: str, key: str) -> int:
    for line in Path(f"/proc/{pid}/{path}").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def process_memory(root: int) -> list[dict]:
    """RSS and PSS (MiB) of the server process and every process under it, each named by its role. PSS divides
    the pages that forked workers share copy-on-write among them, so the PSS column adds up to the real total.
    A process that ends while it is read is left out."""
    from rest_common import parent_of, process_tree

    seen = {}  # pid -> (parent, command line)
    for pid in sorted(process_tree(root)):
        try:
            seen[pid] = parent_of(pid), Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
    forkservers = {pid for pid, (ppid, cmd) in seen.items() if ppid == root and "forkserver" in cmd}
    rows = []
    for pid, (ppid, cmd) in seen.items():
        # a worker forked from the forkserver has the forkserver's command line: tell them apart by parent
        role = ("server (REST, gRPC, model)" if pid == root else "forkserver" if pid in forkservers
                else "preprocessing worker" if ppid in forkservers
                else "resource tracker" if "resource_tracker" in cmd else "other")  # fmt: skip
        try:
            rss, pss = _proc_kib(pid, "status", "VmRSS"), _proc_kib(pid, "smaps_rollup", "Pss")
        except OSError:
            continue
        rows.append({"role": role, "rss_mib": round(rss / 1024, 1), "pss_mib": round(pss / 1024, 1)})
    return rows


def serve_once(env: dict[str, str], log_path: Path, timeout: float = 300.0) -> tuple[float, list[dict]]:
    """Seconds from starting `speechmesh serve` until /readyz answers 200, and the memory of its processes then;
    the server is then stopped."""
    import httpx2  # noqa: F401 - the readiness probe's client, imported before the clock starts
    from rest_common import free_port, start_serve, stop_serve

    args = ["--host", "127.0.0.1", "--port", str(free_port()), "--grpc-port", str(free_port())]
    t0 = time.perf_counter()
    proc, _ = start_serve(args, log_path, env=env, timeout=timeout, poll=0.02)
    ready = time.perf_counter() - t0
    memory = process_memory(proc.pid)
    stop_serve(proc, grace=30)
    return ready, memory


def summarise(first: float, walls: list[float], stages: list[dict[str, float]] | None = None) -> dict:
    out = {"median_s": round(statistics.median(walls), 3), "runs_s": [round(w, 3) for w in walls],
           "first_run_s": round(first, 3)}  # fmt: skip
    if stages:
        names = [k for k in stages[0] if k != "batch_size"]
        out["stages_s"] = {k: round(statistics.median(s.get(k, 0.0) for s in stages), 3) for k in names}
        # what the process spent before the pipeline's clock started: the interpreter, imports, argument parsing
        out["outside_pipeline_s"] = round(out["median_s"] - out["stages_s"]["total"], 3)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3, help="measured runs per command (after the cache-filling one)")
    p.add_argument("--no-serve", action="store_true", help="time `speechmesh animate` only")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--write", type=Path, help="replace the section in this Markdown file (docs/benchmarks.md)")
    args = p.parse_args(argv)
    if not SOURCE_CLIP.is_file():
        raise SystemExit(f"the benchmark clip is missing: {SOURCE_CLIP}")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from rest_common import machine

    results: dict = {"machine": machine(), "runs": args.runs, "clip_seconds": CLIP_SECONDS,
                     "clip": f"{SOURCE_CLIP.name} padded to {CLIP_SECONDS:g} s", "transcript": TRANSCRIPT,
                     "targets_s": TARGETS, "cases": {}}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="cold-start-") as tmp:
        folder = Path(tmp)
        clip, words = make_clip(folder)
        env = {**os.environ, "SPEECHMESH_CACHE": str(folder / "cache"), "SPEECHMESH_LOG_FORMAT": "text"}
        cases = {
            "animate, transcript": [str(clip), "--text", TRANSCRIPT],
            "animate, word timestamps": [str(clip), "--words", str(words)],
            "animate, audio only": [str(clip), "--no-transcribe"],
        }
        for name, case_args in cases.items():
            first, _ = animate_once(case_args, env, folder / "out.json")
            timed = [animate_once(case_args, env, folder / "out.json") for _ in range(args.runs)]
            results["cases"][name] = summarise(first, [w for w, _ in timed], [s for _, s in timed])
            print(name, json.dumps(results["cases"][name]), file=sys.stderr)
        if not args.no_serve:
            first, _ = serve_once(env, folder / "serve.log")
            timed = [serve_once(env, folder / "serve.log") for _ in range(args.runs)]
            results["cases"]["serve, until /readyz"] = summarise(first, [w for w, _ in timed])
            results["serve_memory_at_ready"] = timed[-1][1]
            results["serve_memory_pss_total_mib"] = round(sum(m["pss_mib"] for m in timed[-1][1]), 1)
            print("serve", json.dumps(results["cases"]["serve, until /readyz"]), file=sys.stderr)
    results["command"] = "benchmarks/cold_start.py" + (f" --runs {args.runs}" if args.runs != 3 else "") + (
        " --no-serve" if args.no_serve else "") + (f" --write {args.write}" if args.write else "")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    if args.write:
        write_docs(args.write, results)
    print(json.dumps(results, indent=2))
    return 0


def write_docs(path: Path, results: dict) -> None:
    from rest_common import results_note, write_section

    rows = []
    for name, r in results["cases"].items():
        target = {"animate, transcript": TARGETS["animate"], "serve, until /readyz": TARGETS["serve"]}.get(name)
        stages = r.get("stages_s", {})
        pipeline = f"{stages['total']:.2f} s" if stages else "–"
        outside = f"{r['outside_pipeline_s']:.2f} s" if stages else "–"
        rows.append(f"| {name} | {r['median_s']:.2f} s | {r['first_run_s']:.2f} s | {pipeline} | {outside} | "
                    f"{'≤ ' + format(target, 'g') + ' s' if target else '–'} |")  # fmt: skip
    stage_names = [k for k in next(iter(results["cases"].values())).get("stages_s", {}) if k != "total"]
    stage_rows = [f"| {name} | " + " | ".join(f"{r['stages_s'].get(k, 0.0):.3f}" for k in stage_names) + " |"
                  for name, r in results["cases"].items() if "stages_s" in r]  # fmt: skip
    section = "\n".join([
        "## Cold start", "",
        f"Wall time of one `speechmesh animate` of a {results['clip_seconds']:g} s real clip ({results['clip']}) to "
        f"JSON weights with the bundled model, each run a new process, and of `speechmesh serve` until `/readyz` "
        f"answers 200 (gRPC on, default workers). Median of {results['runs']} runs with warm caches; the first run "
        "starts from an empty `SPEECHMESH_CACHE` (a fresh install's one-time work). \"In the pipeline\" is the "
        "command's own `total=` (decode to encode); the rest is the interpreter, imports and parsing. "
        f"Machine: {results['machine']}. Command: `{results['command']}`; {results_note('cold_start')}.", "",
        "| what | median wall | first run | in the pipeline | before it | target |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
        *rows, "",
        "Stages of the animate runs (seconds, medians, as the command prints them on stderr):", "",
        "| what | " + " | ".join(stage_names) + " |",
        "| --- |" + " ---: |" * len(stage_names),
        *stage_rows, "",
        *memory_lines(results.get("serve_memory_at_ready", []), results.get("serve_memory_pss_total_mib", 0.0)),
    ])  # fmt: skip
    write_section(path, "Cold start", section, results, "cold_start")


def memory_lines(memory: list[dict], total: float) -> list[str]:
    """The serving processes' memory once ready (the last serve run), one row per process."""
    if not memory:
        return []
    return [
        "Memory of `speechmesh serve`'s processes once ready (default settings; MiB; PSS shares the pages forked "
        f"processes hold in common among them, so it adds up: {total:.1f} MiB in all):", "",
        "| process | RSS | PSS |", "| --- | ---: | ---: |",
        *(f"| {m['role']} | {m['rss_mib']:.1f} | {m['pss_mib']:.1f} |" for m in memory), "",
    ]  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
