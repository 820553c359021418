"""REST service throughput and latency against concurrency, batching on and off, and where the time goes.

    .venv/bin/python benchmarks/rest_throughput.py --write docs/benchmarks.md     # about 10 minutes
    .venv/bin/python benchmarks/rest_throughput.py --quick                        # a minute: checks it works

Starts `speechmesh serve` on a free port of 127.0.0.1 (only there), once with batching (max batch 8) and once
without (max batch 1). At each concurrency, that many clients send requests in a closed loop for ``--seconds``:
the real clips of ../shared/speech in turn, each with its transcript, answered as json weights. Reported: requests/s,
audio seconds/s, latency percentiles, the mean batch size (from /metrics) and the mean time per stage (from each
response's Server-Timing header). The real-time factor is the median end-to-end latency of the ~5 s clip with its
transcript at concurrency 1 (one keep-alive connection), over its duration. The clients run on the same machine and take some of its CPU.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import (  # noqa: E402
    clip_near,
    clips,
    free_port,
    machine,
    model_dir,
    results_note,
    start_serve,
    write_section,
)

TITLE = "REST service: throughput and latency"
RESULTS = "rest_throughput"
STAGES = ("queue", "decode", "mel", "alignment", "text_model", "batch_wait", "model", "encode")


def start_server(model: Path, batch: int, workers: int, log: Path) -> tuple[subprocess.Popen, str]:
    args = ["--port", str(free_port()), "--model-dir", str(model), "--workers", str(workers), "--max-batch-size",
            str(batch), "--queue-length", "256"]  # fmt: skip
    if batch == 1:
        args += ["--max-batch-wait", "0"]
    return start_serve(args, log)


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


def batch_counts(base: str) -> tuple[float, float]:
    import httpx2 as httpx

    found = {}
    for line in httpx.get(f"{base}/metrics").text.splitlines():
        for name in ("speechmesh_batch_size_sum", "speechmesh_batch_size_count"):
            if line.startswith(name + " "):
                found[name] = float(line.split()[-1])
    return found.get("speechmesh_batch_size_sum", 0.0), found.get("speechmesh_batch_size_count", 0.0)


async def load(base: str, concurrency: int, seconds: float, bodies: list) -> dict:
    """``concurrency`` closed-loop clients for ``seconds``; per-request latency, audio seconds and stage times."""
    import httpx2 as httpx

    latencies: list[float] = []
    audio = 0.0
    stages: dict[str, list[float]] = defaultdict(list)
    errors = 0
    end = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base, timeout=300, limits=limits) as client:

        async def worker(k: int) -> None:
            nonlocal audio, errors
            i = k
            while time.monotonic() < end:
                files, data, duration = bodies[i % len(bodies)]
                i += concurrency
                t0 = time.perf_counter()
                r = await client.post("/v1/animate", files=files, data=data)
                if r.status_code != 200:
                    errors += 1
                    continue
                latencies.append(time.perf_counter() - t0)
                audio += duration
                for part in r.headers.get("server-timing", "").split(","):
                    if ";dur=" in part:
                        name, ms = part.strip().split(";dur=")
                        stages[name].append(float(ms))

        started = time.perf_counter()
        await asyncio.gather(*(worker(k) for k in range(concurrency)))
        wall = time.perf_counter() - started
    return {"latencies": latencies, "audio": audio, "wall": wall, "stages": stages, "errors": errors}


def one_request(client, base: str, body) -> float:
    files, data, _ = body
    t0 = time.perf_counter()
    r = client.post(f"{base}/v1/animate", files=files, data=data, timeout=300)
    r.raise_for_status()
    return time.perf_counter() - t0


def real_time_factor(base: str, clip: tuple[Path, str, float], repeats: int = 10) -> float:
    """Median latency of ``clip`` alone over its duration, on one keep-alive connection as an app's HTTP client
    keeps it (a new httpx client per call would add its own set-up, which is not the service's)."""
    import httpx2 as httpx

    with httpx.Client() as client:
        single = [one_request(client, base, request_body(*clip)) for _ in range(repeats + 1)][1:]
    return statistics.median(single) / clip[2]


def request_body(path: Path, text: str, duration: float):
    files = {"audio": (path.name, path.read_bytes(), "audio/wav")}
    return files, {"text": text, "format": "json", "content": "weights"}, duration


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir")
    ap.add_argument("--concurrency", default="1,2,4,8,16,32")
    ap.add_argument("--seconds", type=float, default=30.0, help="per concurrency level")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="preprocessing processes")
    ap.add_argument("--quick", action="store_true", help="concurrency 1,4,16 for 5 s each")
    ap.add_argument(
        "--write",
        type=Path,
        help=f"replace the '## {TITLE}' section of this Markdown file and write "
        f"its results to docs/results/{RESULTS}.json",
    )
    args = ap.parse_args()
    levels = [1, 4, 16] if args.quick else [int(c) for c in args.concurrency.split(",")]
    seconds = 5.0 if args.quick else args.seconds
    model, described = model_dir(args.model_dir)
    bodies = [request_body(*c) for c in clips()]
    five = clip_near(5.0)
    before = machine()
    rows, rtf, stage_rows = [], {}, {}
    for label, batch in (("batched", 8), ("unbatched", 1)):
        proc, base = start_server(model, batch, args.workers, Path(f"/tmp/speechmesh-bench-{label}.log"))
        try:
            asyncio.run(load(base, 2, 3.0, bodies))  # warm every worker and the model
            rtf[label] = real_time_factor(base, five)
            for c in levels:
                s0, n0 = batch_counts(base)
                result = asyncio.run(load(base, c, seconds, bodies))
                s1, n1 = batch_counts(base)
                lat = result["latencies"]
                rows.append((label, c, len(lat) / result["wall"], result["audio"] / result["wall"],
                             percentile(lat, 50), percentile(lat, 95), percentile(lat, 99),
                             (s1 - s0) / max(1.0, n1 - n0), result["errors"]))  # fmt: skip
                if c == levels[0] or c == 16:
                    stage_rows[(label, c)] = {k: statistics.mean(v) for k, v in result["stages"].items() if v}
                print(f"{label} c={c}: {rows[-1][2]:.2f} req/s, {rows[-1][3]:.1f} audio s/s, p50 {rows[-1][4]:.3f} s, "
                      f"mean batch {rows[-1][7]:.2f}", flush=True)  # fmt: skip
        finally:
            proc.terminate()
            proc.wait(timeout=60)
    report = results(rows, rtf, stage_rows, five, described, before, seconds, args.workers)
    table = render(report)
    print(table)
    if args.write:
        write_section(args.write, TITLE, table, report, RESULTS)
    return 0


def results(rows, rtf, stage_rows, five, described, before, seconds, workers) -> dict:
    """What docs/results/rest_throughput.json holds: every number of the section, rounded as it shows them."""
    by = {(r[0], r[1]): r for r in rows}
    scaling = {label: round(by[(label, 16)][2] / by[(label, 1)][2], 2)
               for label in ("batched", "unbatched") if (label, 16) in by and (label, 1) in by}  # fmt: skip
    return {
        "model": described, "workers": workers, "seconds_per_level": seconds, "machine_start": before,
        "machine_end": machine(), "rtf_clip": five[0].name, "rtf_clip_s": round(five[2], 1), "rtf_repeats": 10,
        "real_time_factor": {k: round(v, 3) for k, v in rtf.items()}, "rtf_target": 0.05,
        "rows": [{"batching": r[0], "concurrency": r[1], "requests_per_s": round(r[2], 2), "audio_s_per_s": round(r[3], 1),
                  "p50_s": round(r[4], 3), "p95_s": round(r[5], 3), "p99_s": round(r[6], 3), "mean_batch": round(r[7], 2),
                  "errors": r[8]} for r in rows],
        "scaling_16_over_1": scaling, "scaling_target": 1.8,
        "stages_ms": [{"batching": label, "concurrency": c, **{s: round(means.get(s, 0.0), 1) for s in STAGES}}
                      for (label, c), means in sorted(stage_rows.items())],
    }  # fmt: skip


def render(r: dict) -> str:
    lines = [
        f"## {TITLE}",
        "",
        f"`speechmesh serve` with {r['workers']} preprocessing processes and one model worker (ONNX Runtime, 1 thread) "
        f"serving {r['model']}; closed-loop clients on the same machine send the real clips in turn with their "
        f"transcripts for json weights, {r['seconds_per_level']:g} s per level. Machine: {r['machine_start']} at the "
        f"start, {r['machine_end']} at the end. Command: `.venv/bin/python benchmarks/rest_throughput.py --write "
        f"docs/benchmarks.md`; {results_note(RESULTS)}.",
        "",
        f"Real-time factor at concurrency 1 ({r['rtf_clip']}, {r['rtf_clip_s']:.1f} s, with transcript; median of "
        f"{r['rtf_repeats']}, one keep-alive connection): "
        + ", ".join(f"{k} {v:.3f}" for k, v in r["real_time_factor"].items())
        + f" (target ≤ {r['rtf_target']:g}).",
        "",
        "| batching | concurrency | requests/s | audio s/s | p50 s | p95 s | p99 s | mean batch | errors |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *(
            f"| {x['batching']} | {x['concurrency']} | {x['requests_per_s']:.2f} | {x['audio_s_per_s']:.1f} | "
            f"{x['p50_s']:.3f} | {x['p95_s']:.3f} | {x['p99_s']:.3f} | {x['mean_batch']:.2f} | {x['errors']} |"
            for x in r["rows"]
        ),  # fmt: skip
        "",
    ]
    for label, ratio in r["scaling_16_over_1"].items():
        lines.append(f"Throughput at concurrency 16 over concurrency 1, {label}: {ratio:.2f}× "
                     f"(target ≥ {r['scaling_target']:g}×).")  # fmt: skip
    lines += ["", "Mean milliseconds per request in each stage (Server-Timing):", "",
              "| batching | concurrency | " + " | ".join(STAGES) + " |",
              "| --- | ---: | " + " | ".join("---:" for _ in STAGES) + " |"]  # fmt: skip
    for x in r["stages_ms"]:
        lines.append(f"| {x['batching']} | {x['concurrency']} | " + " | ".join(f"{x[s]:.1f}" for s in STAGES) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
