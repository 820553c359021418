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
from rest_common import clips, machine, model_dir, write_section  # noqa: E402

TITLE = "REST service: model stage batching"


def run(pipeline, batches) -> tuple[float, int, float]:
    """Seconds, items and audio seconds of running the model on each batch (a list of Prepared) in turn."""
    t0 = time.perf_counter()
    for group in batches:
        pipeline.predictor.predict_many([(p.features, p.style) for p in group])
    seconds = time.perf_counter() - t0
    return seconds, sum(len(g) for g in batches), sum(p.audio.duration for g in batches for p in g)


def scenario(pipeline, batches_of, seconds: float) -> tuple[float, float, float]:
    """(items/s, audio s/s, mean batch size) over repeated rounds of ``batches_of()`` for about ``seconds``."""
    total = items = audio = 0.0
    n_batches = 0
    while total < seconds or n_batches < 3:
        batches = batches_of()
        s, i, a = run(pipeline, batches)
        total, items, audio, n_batches = total + s, items + i, audio + a, n_batches + len(batches)
    return items / total, audio / total, items / n_batches


def grouped(prepared, size: int, rounds: int = 4) -> list[list]:
    """The server's batches of a queue of mixed clips: pick_batch by length, oldest first, until it is empty."""
    from speechmesh.server.pool import PoolSettings, pick_batch

    queue = [prepared[i % len(prepared)] for i in range(size * rounds)]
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
    ap.add_argument("--write", type=Path, help=f"replace the '## {TITLE}' section of this Markdown file")
    args = ap.parse_args()

    from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings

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
        base: dict[str, float] = {}
        for b in [int(x) for x in args.batch_sizes.split(",")]:
            fifo = itertools.cycle(prepared)
            results = {
                "equal": scenario(pipeline, lambda b=b, m=middle: [[m] * b] * 4, args.seconds),
                "fifo": scenario(
                    pipeline, lambda b=b, f=fifo: [[next(f) for _ in range(b)] for _ in range(4)], args.seconds
                ),
                "grouped": scenario(pipeline, lambda b=b, p=prepared: grouped(p, b), args.seconds),
            }
            for k, (ips, _, _) in results.items():
                base.setdefault(k, ips)
            rows.append((threads, b, {k: (ips, ips / base[k], mean) for k, (ips, _, mean) in results.items()}))
            print(threads, b, {k: f"{v[0]:.1f}/s x{v[0] / base[k]:.2f} (mean batch {v[2]:.1f})"
                               for k, v in results.items()}, flush=True)  # fmt: skip
    mean_audio = statistics.mean(p.audio.duration for p in prepared)
    lines = [
        f"## {TITLE}",
        "",
        f"The fusion model alone (ONNX Runtime, CPU) on the {len(prepared)} real clips of ../shared/speech with their "
        f"transcripts (mean {mean_audio:.1f} s), batches padded to their longest clip; {described}. Machine: "
        f"{before} at the start, {machine()} at the end. Command: `.venv/bin/python benchmarks/rest_batching.py "
        "--write docs/benchmarks.md`.",
        "",
        f"Equal: {middle.audio.duration:.1f} s clips only (what batching itself gains); FIFO: the clips in turn, "
        "padded to the longest of each batch (a batcher blind to length); grouped: the server's batches "
        "(`pool.pick_batch`, at most 20% padding) of a queue of the clips in turn. Items/s (× batch size 1).",
        "",
        "| ORT threads | max batch | equal | FIFO | grouped | grouped: mean batch |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
        *(
            f"| {t} | {b} | "
            + " | ".join(f"{r[k][0]:.1f} ({r[k][1]:.2f}×)" for k in ("equal", "fifo", "grouped"))
            + f" | {r['grouped'][2]:.1f} |"
            for t, b, r in rows
        ),  # fmt: skip
        "",
    ]
    table = "\n".join(lines)
    print(table)
    if args.write:
        write_section(args.write, TITLE, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
