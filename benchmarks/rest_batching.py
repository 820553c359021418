"""The model stage alone: items per second by batch size and ONNX Runtime threads, on real prepared clips.

    .venv/bin/python benchmarks/rest_batching.py                   # print the table
    .venv/bin/python benchmarks/rest_batching.py --write docs/benchmarks.md

Each of the real clips (with its transcript) is prepared once by the pipeline; then batches of three kinds run
through the model: equal lengths, mixed lengths in arrival order, and mixed lengths grouped as the server's batcher
groups them. Items/s counts clips.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import clips, machine, model_dir, results_note, write_section  # noqa: E402

TITLE = "REST service: model stage batching"
RESULTS = "rest_batching"


def run(pipeline, batches) -> tuple[float, int, float]:
    """Seconds, items and audio seconds of running the model on each batch (a list of Prepared) in turn."""
    t0 = time.perf_counter()
    for group in batches:
        pipeline.predictor.predict_many([(p.features, p.style) for p in group])
    seconds = time.perf_counter() - t0
    return seconds, sum(len(g) for g in batches), sum(p.audio.duration for g in batches for p in g)


def interleaved(pipeline, scenarios: dict, seconds: float, rounds: int = 6) -> dict[str, tuple[float, float]]:
    """(items/s, mean batch size) of each scenario (name → a function giving a list of batches), measured in turns
    so that a machine whose load drifts weighs on all of them alike."""
    totals = {name: [0.0, 0, 0] for name in scenarios}  # seconds, items, batches
    end = time.perf_counter() + seconds * len(scenarios)
    done = 0
    while time.perf_counter() < end or done < rounds:
        for name, batches_of in scenarios.items():
            batches = batches_of()
            took, items, _ = run(pipeline, batches)
            t = totals[name]
            t[0], t[1], t[2] = t[0] + took, t[1] + items, t[2] + len(batches)
        done += 1
    return {name: (items / took, items / n) for name, (took, items, n) in totals.items()}


def grouped(prepared, size: int) -> list[list]:
    """The server's batches of a queue of every clip in turn (twice or more): pick_batch by length, oldest first."""
    from speechmesh.server.pool import PoolSettings, pick_batch

    queue = list(prepared) * max(2, -(-2 * size // len(prepared)))
    batches = []
    while queue:
        picked = pick_batch([p.features.n_frames for p in queue], size, PoolSettings().max_batch_padding)
        batches.append([queue[i] for i in picked])
        queue = [p for i, p in enumerate(queue) if i not in set(picked)]
    return batches


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir")
    ap.add_argument("--batch-sizes", default="1,2,4,8,16")
    ap.add_argument("--threads", default="1,2", help="ONNX Runtime intra-op threads to compare")
    ap.add_argument("--seconds", type=float, default=5.0, help="per batch size")
    ap.add_argument(
        "--write",
        type=Path,
        help=f"replace the '## {TITLE}' section of this Markdown file and write "
        f"its results to docs/results/{RESULTS}.json",
    )
    args = ap.parse_args()

    from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings
    from speechmesh.server.pool import PoolSettings

    path, described = model_dir(args.model_dir)
    before = machine()
    rows = []
    prepared = None
    for threads in [int(t) for t in args.threads.split(",")]:
        pipeline = Pipeline(PipelineSettings(model_dir=path, threads=threads))
        if prepared is None:
            prepared = [pipeline.prepare(AnimateRequest(audio=p.read_bytes(), text=t)) for p, t, _ in clips()]
            middle = min(prepared, key=lambda p: abs(p.audio.duration - 4.0))
        run(pipeline, [[prepared[0]]] * 5)  # warm the session
        for b in [int(x) for x in args.batch_sizes.split(",")]:
            fifo = itertools.cycle(prepared)
            r = interleaved(pipeline, {
                "equal alone": lambda m=middle: [[m]] * 4,
                "mixed alone": lambda p=prepared: [[x] for x in p],
                "equal": lambda b=b, m=middle: [[m] * b] * 4,
                "fifo": lambda b=b, f=fifo: [[next(f) for _ in range(b)] for _ in range(4)],
                "grouped": lambda b=b, p=prepared: grouped(p, b),
            }, args.seconds / 5)  # fmt: skip
            ratios = {"equal": r["equal"][0] / r["equal alone"][0], "fifo": r["fifo"][0] / r["mixed alone"][0],
                      "grouped": r["grouped"][0] / r["mixed alone"][0]}  # fmt: skip
            rows.append({"ort_threads": threads, "max_batch": b, **{
                k: {"items_per_s": round(r[k][0], 1), "x_alone": round(ratios[k], 2), "mean_batch": round(r[k][1], 1)}
                for k in ratios}})  # fmt: skip
            print(threads, b, {k: f"{r[k][0]:.1f}/s x{x:.2f} (mean batch {r[k][1]:.1f})" for k, x in ratios.items()},
                  flush=True)  # fmt: skip
    report = {"model": described, "clips": len(prepared), "mean_audio_s": round(statistics.mean(p.audio.duration
              for p in prepared), 1), "equal_clip_s": round(middle.audio.duration, 1), "max_padding": PoolSettings().max_batch_padding,
              "machine_start": before, "machine_end": machine(), "rows": rows}  # fmt: skip
    lines = [
        f"## {TITLE}",
        "",
        f"The fusion model alone (ONNX Runtime, CPU) on the {report['clips']} real clips of ../shared/speech with their "
        f"transcripts (mean {report['mean_audio_s']:.1f} s), batches padded to their longest clip; {described}. Machine: "
        f"{before} at the start, {report['machine_end']} at the end. Command: `.venv/bin/python benchmarks/rest_batching.py "
        f"--write docs/benchmarks.md`; {results_note(RESULTS)}.",
        "",
        f"Equal: {report['equal_clip_s']:.1f} s clips only (what batching itself gains); FIFO: the clips in turn, "
        "padded to the longest of each batch (a batcher blind to length); grouped: the server's batches "
        f"(`pool.pick_batch`, at most {report['max_padding']:.0%} padding) of a queue of the clips in turn. Items/s, "
        "and in brackets × the same clips one at a time, measured in turns with them.",
        "",
        "| ORT threads | max batch | equal | FIFO | grouped | grouped: mean batch |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
        *(
            f"| {r['ort_threads']} | {r['max_batch']} | "
            + " | ".join(f"{r[k]['items_per_s']:.1f} ({r[k]['x_alone']:.2f}×)" for k in ("equal", "fifo", "grouped"))
            + f" | {r['grouped']['mean_batch']:.1f} |"
            for r in rows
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
