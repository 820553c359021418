"""REST real-time factor at concurrency 1 by what the caller sends: a transcript, word timestamps, or audio alone.

    .venv/bin/python benchmarks/rest_rtf.py --write docs/benchmarks.md      # about a minute

Starts `speechmesh serve` (the bundled default model, default settings) on a free loopback port and sends each
of the real clips of ../shared/speech that last 5-7 s, one request at a time on one keep-alive connection, as json
weights: with its transcript; with the word timestamps that the transcript's answer gave (so the service aligns
no words, only phones inside each given word); and with neither (``transcribe=false``: audio only). Real-time
factor = median latency over the clip's duration; the per-stage means come from each answer's Server-Timing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import (  # noqa: E402
    clips,
    free_port,
    machine,
    model_dir,
    publish,
    results_note,
    start_serve,
    stop_serve,
)

TITLE = "REST service: real-time factor by input"
RESULTS = "rest_rtf"
MODES = ("transcript", "word timestamps", "audio only")
TARGETS = {"transcript": 0.02, "word timestamps": 0.01, "audio only": 0.008}  # issue 17, at concurrency 1
STAGES = ("decode", "mel", "alignment", "text_model", "model", "encode")


def form(mode: str, text: str, words: list[dict]) -> dict[str, str]:
    data = {"format": "json", "content": "weights"}
    if mode == "transcript":
        data["text"] = text
    elif mode == "word timestamps":
        data["words"] = json.dumps(words)
    else:
        data["transcribe"] = "false"
    return data


def server_timing(header: str) -> dict[str, float]:
    """``name;dur=ms, ...`` as {name: ms}."""
    out = {}
    for part in header.split(","):
        name, _, rest = part.strip().partition(";dur=")
        if rest:
            out[name] = float(rest)
    return out


def measure(base: str, clip: tuple[Path, str, float], repeats: int) -> dict:
    import httpx2 as httpx

    path, text, seconds = clip
    audio = path.read_bytes()
    rows = {}
    with httpx.Client(base_url=base, timeout=300) as client:

        def post(data: dict) -> tuple[float, httpx.Response]:
            t0 = time.perf_counter()
            r = client.post("/v1/animate", files={"audio": (path.name, audio, "audio/wav")}, data=data)
            r.raise_for_status()
            return time.perf_counter() - t0, r

        _, first = post(form("transcript", text, []))
        words = [{"word": w["word"], "start": w["start"], "end": w["end"]} for w in first.json()["words"]]
        for mode in MODES:
            post(form(mode, text, words))  # warm this path (caches, first-call set-up)
            latencies, stages = [], defaultdict(list)
            for _ in range(repeats):
                latency, r = post(form(mode, text, words))
                latencies.append(latency)
                for name, ms in server_timing(r.headers.get("server-timing", "")).items():
                    stages[name].append(ms)
            median = statistics.median(latencies)
            rows[mode] = {
                "latency_ms": round(1000 * median, 1),
                "rtf": round(median / seconds, 4),
                "target": TARGETS[mode],
                "met": median / seconds <= TARGETS[mode],
                "stages_ms": {k: round(statistics.mean(stages[k]), 1) for k in STAGES if k in stages},
            }
    return {"clip": path.name, "seconds": round(seconds, 2), "words": len(words), "modes": rows}


def render(r: dict) -> str:
    lines = [
        f"## {TITLE}",
        "",
        f"One request at a time on one keep-alive connection, json weights, the bundled default model; median of "
        f"{r['repeats']} per clip and input after a warm-up. Word timestamps are those the transcript's answer gave. "
        f"Machine: {r['machine_start']} at the start, {r['machine_end']} at the end. Command: `.venv/bin/python "
        f"benchmarks/rest_rtf.py --write docs/benchmarks.md`; {results_note(RESULTS)}.",
        "",
        "| clip | seconds | input | latency (ms) | real-time factor | target | "
        + " | ".join(f"{s} (ms)" for s in STAGES)
        + " |",
        "|---|---:|---|---:|---:|---:|" + "---:|" * len(STAGES),
    ]
    for c in r["clips"]:
        for mode, row in c["modes"].items():
            stages = " | ".join(str(row["stages_ms"].get(s, "")) for s in STAGES)
            lines.append(
                f"| {c['clip']} | {c['seconds']} | {mode} | {row['latency_ms']} | {row['rtf']} | {row['target']} | "
                f"{stages} |"
            )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--write", type=Path, help="replace this section of the Markdown file and write the results JSON")
    args = ap.parse_args()
    model, described = model_dir(args.model_dir)
    chosen = [c for c in clips() if 5.0 <= c[2] <= 7.5]
    start = machine()
    proc, base = start_serve(["--port", str(free_port()), "--model-dir", str(model)], Path("/tmp/rest_rtf.log"))
    try:
        measured = [measure(base, clip, args.repeats) for clip in chosen]
    finally:
        stop_serve(proc, grace=30)
    report = {"model": described, "repeats": args.repeats, "machine_start": start, "machine_end": machine(),
              "command": "benchmarks/rest_rtf.py --write docs/benchmarks.md", "clips": measured}  # fmt: skip
    publish(args.write, TITLE, render(report), report, RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
