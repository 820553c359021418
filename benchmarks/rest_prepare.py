"""Preprocessing (decode, mel, alignment, text model) of many requests: one at a time, in threads, in processes.

    .venv/bin/python benchmarks/rest_prepare.py --write docs/benchmarks.md

Why the server prepares requests in processes: pocketsphinx keeps the GIL for the whole of a decode (its module
never releases it), so alignment, the largest stage, runs one at a time however many threads there are, and the
event loop's thread waits meanwhile. Each round prepares every real clip of ../shared/speech (with its transcript)
``--rounds`` times through the server's own pool (``WorkerPool`` in thread or process mode, model stage included,
so the numbers are the pool's throughput), after a warm-up round.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import clips, machine, model_dir, results_note, write_section  # noqa: E402

TITLE = "REST service: preprocessing in threads or processes"
RESULTS = "rest_prepare"


def throughput(pool, requests) -> float:
    async def all_at_once():
        return await asyncio.gather(*(pool.submit(r) for r in requests))

    t0 = time.perf_counter()
    asyncio.run(all_at_once())
    return len(requests) / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument(
        "--write",
        type=Path,
        help=f"replace the '## {TITLE}' section of this Markdown file and write "
        f"its results to docs/results/{RESULTS}.json",
    )
    args = ap.parse_args()

    from speechmesh.pipeline import AnimateRequest, PipelineSettings
    from speechmesh.server.pool import PoolSettings, WorkerPool

    path, described = model_dir(args.model_dir)
    requests = [AnimateRequest(audio=p.read_bytes(), text=t) for p, t, _ in clips()]
    audio = sum(d for *_, d in clips())
    before = machine()
    rows = []
    for mode, workers in (("thread", 1), ("thread", 2), ("process", 1), ("process", 2)):
        pool = WorkerPool(PipelineSettings(model_dir=path), PoolSettings(workers=workers, prepare_mode=mode))
        pool.start()
        try:
            throughput(pool, requests)  # warm every worker
            rps = throughput(pool, requests * args.rounds)
        finally:
            pool.close()
        rows.append((mode, workers, rps, rps * audio / len(requests)))
        print(f"{mode} × {workers}: {rps:.2f} requests/s", flush=True)
    base = {mode: rps for mode, workers, rps, _ in rows if workers == 1}
    report = {"model": described, "clips": len(requests), "rounds": args.rounds, "machine_start": before,
              "machine_end": machine(), "rows": [{"workers": w, "kind": m, "requests_per_s": round(r, 2),
              "audio_s_per_s": round(a, 1), "x_one_worker": round(r / base[m], 2)} for m, w, r, a in rows]}  # fmt: skip
    lines = [
        f"## {TITLE}",
        "",
        f"The worker pool on {report['clips']} real clips with transcripts, {args.rounds} rounds submitted at once; "
        f"{described}. Machine: {before} at the start, {report['machine_end']} at the end. Command: "
        f"`.venv/bin/python benchmarks/rest_prepare.py --write docs/benchmarks.md`; {results_note(RESULTS)}.",
        "",
        "| workers | kind | requests/s | audio s/s | × one worker of its kind |",
        "| ---: | --- | ---: | ---: | ---: |",
        *(
            f"| {r['workers']} | {r['kind']} | {r['requests_per_s']:.2f} | {r['audio_s_per_s']:.1f} | "
            f"{r['x_one_worker']:.2f} |"
            for r in report["rows"]
        ),  # fmt: skip
        "",
    ]
    table = "\n".join(lines)
    print(table)
    if args.write:
        write_section(args.write, TITLE, table, report, RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
