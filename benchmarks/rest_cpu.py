"""Where the REST service's CPU goes: CPU seconds per request in each of its processes, at a given concurrency.

    .venv/bin/python benchmarks/rest_cpu.py --write docs/benchmarks.md       # about 3 minutes
    .venv/bin/python benchmarks/rest_cpu.py --prepare-threads 2              # the per-core thread pools of old

Starts `speechmesh serve` (2 preprocessing processes, the bundled default model) and, for each setting of
``--prepare-threads`` (torch and BLAS threads per preprocessing process), runs closed-loop clients at concurrency 1
and 16 for ``--seconds``, reading the utime + stime of the server, of each of its child processes and of this
client process from /proc before and after. Cores busy = all of that CPU over the wall time: with one request at
a time it should be about 1, since a request runs one stage after another.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import (  # noqa: E402
    clips,
    cpu_seconds,
    free_port,
    machine,
    model_dir,
    process_tree,
    results_note,
    start_serve,
    write_section,
)
from rest_throughput import load, request_body  # noqa: E402

TITLE = "REST service: CPU per request"
RESULTS = "rest_cpu"


def cpu_by_process(root: int) -> dict[int, float]:
    out = {}
    for pid in process_tree(root):
        with contextlib.suppress(OSError):  # ended meanwhile
            out[pid] = cpu_seconds(pid)
    return out


def measure(base: str, server_pid: int, concurrency: int, seconds: float, bodies: list) -> dict:
    before, me0 = cpu_by_process(server_pid), sum(os.times()[:2])
    result = asyncio.run(load(base, concurrency, seconds, bodies))
    after, me1 = cpu_by_process(server_pid), sum(os.times()[:2])
    n = len(result["latencies"])
    used = {pid: after[pid] - before.get(pid, 0.0) for pid in after}
    workers = sorted((v for pid, v in used.items() if pid != server_pid and v > 0.01 * seconds), reverse=True)
    return {
        "requests/s": n / result["wall"],
        "server ms": 1e3 * used.get(server_pid, 0.0) / n,
        "workers ms": 1e3 * sum(workers) / n,
        "per worker ms": [1e3 * w / n for w in workers],
        "client ms": 1e3 * (me1 - me0) / n,
        "cores": (sum(used.values()) + me1 - me0) / result["wall"],
        "errors": result["errors"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir")
    ap.add_argument("--prepare-threads", default="2,1", help="comma-separated settings to compare")
    ap.add_argument("--seconds", type=float, default=15.0, help="per concurrency level")
    ap.add_argument(
        "--write",
        type=Path,
        help=f"replace the '## {TITLE}' section of this Markdown file and write "
        f"its results to docs/results/{RESULTS}.json",
    )
    args = ap.parse_args()
    model, described = model_dir(args.model_dir)
    bodies = [request_body(*c) for c in clips()]
    before = machine()
    rows = []
    for threads in [int(t) for t in args.prepare_threads.split(",")]:
        serve_args = ["--port", str(free_port()), "--model-dir", str(model), "--workers", "2", "--queue-length",
                      "256", "--prepare-threads", str(threads)]  # fmt: skip
        proc, base = start_serve(serve_args, Path(f"/tmp/speechmesh-bench-cpu-{threads}.log"))
        try:
            asyncio.run(load(base, 2, 3.0, bodies))  # warm every worker and the model
            for concurrency in (1, 16):
                m = measure(base, proc.pid, concurrency, args.seconds, bodies)
                rows.append((threads, concurrency, m))
                print(f"threads {threads} c={concurrency}: {m['requests/s']:.2f} req/s, workers {m['workers ms']:.0f} "
                      f"ms/request, {m['cores']:.2f} cores busy", flush=True)  # fmt: skip
        finally:
            proc.terminate()
            proc.wait(timeout=60)
    report = results(rows, described, before, args.seconds)
    table = render(report)
    print(table)
    if args.write:
        write_section(args.write, TITLE, table, report, RESULTS)
    return 0


def results(rows, described: str, before: str, seconds: float) -> dict:
    """What docs/results/rest_cpu.json holds: every number of the section, rounded as it shows them."""
    by = {(t, c): m["requests/s"] for t, c, m in rows}
    return {
        "model": described, "workers": 2, "seconds_per_level": seconds, "machine_start": before, "machine_end": machine(),
        "rows": [{"prepare_threads": t, "concurrency": c, "requests_per_s": round(m["requests/s"], 2),
                  "preprocessing_ms": round(m["workers ms"]), "per_process_ms": [round(w) for w in m["per worker ms"]],
                  "server_ms": round(m["server ms"], 1), "client_ms": round(m["client ms"], 1),
                  "cores_busy": round(m["cores"], 2), "errors": m["errors"]} for t, c, m in rows],
        "scaling_16_over_1": {str(t): round(by[(t, 16)] / by[(t, 1)], 2)
                              for t in dict.fromkeys(t for t, _, _ in rows) if (t, 1) in by and (t, 16) in by},
    }  # fmt: skip


def render(r: dict) -> str:
    lines = [
        f"## {TITLE}",
        "",
        f"`speechmesh serve` with {r['workers']} preprocessing processes serving {r['model']}; closed-loop clients on "
        f"the same machine send the real clips with their transcripts for json weights, {r['seconds_per_level']:g} s "
        f"per level. CPU from /proc (utime + stime). Machine: {r['machine_start']} at the start, {r['machine_end']} at "
        f"the end. Command: `.venv/bin/python benchmarks/rest_cpu.py --write docs/benchmarks.md`; "
        f"{results_note(RESULTS)}.",
        "",
        "| torch/BLAS threads per process | concurrency | requests/s | preprocessing CPU ms/request (per process) "
        "| server ms/request | client ms/request | cores busy | errors |",
        "| ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for x in r["rows"]:
        per = " + ".join(str(w) for w in x["per_process_ms"])
        lines.append(f"| {x['prepare_threads']} | {x['concurrency']} | {x['requests_per_s']:.2f} | "
                     f"{x['preprocessing_ms']} ({per}) | {x['server_ms']:.1f} | {x['client_ms']:.1f} | "
                     f"{x['cores_busy']:.2f} | {x['errors']} |")  # fmt: skip
    lines.append("")
    for threads, ratio in r["scaling_16_over_1"].items():
        lines.append(f"{threads} thread(s): concurrency 16 gives {ratio:.2f}× the requests/s of concurrency 1.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
