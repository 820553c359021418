"""How far two busy processes scale on this machine: the ceiling for any CPU-bound throughput target.

    .venv/bin/python benchmarks/cpu_scaling.py

The same pure-CPU work that dominates a request (pocketsphinx forced alignment of the real clips of
../shared/speech) runs for 20 s in one process, then in two at once, twice over; alignments per second are
printed. On a machine whose two vCPUs are not two independent cores, two processes do not do twice the work.
"""

from __future__ import annotations

import csv
import time
from multiprocessing import get_context
from pathlib import Path

SPEECH = Path(__file__).resolve().parents[1].parent / "shared" / "speech"
SECONDS = 20.0


def work(seconds: float) -> int:
    from speechmesh.alignment import align
    from speechmesh.audio import decode_audio

    with open(SPEECH / "manifest.tsv", newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    clips = [(decode_audio(SPEECH / r["file"]), r["transcript"]) for r in rows]
    align(*clips[0])  # warm: decoders and dictionary
    n, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        audio, text = clips[n % len(clips)]
        align(audio, text)
        n += 1
    return n


def main() -> int:
    ctx = get_context("spawn")
    rates: dict[int, list[float]] = {1: [], 2: []}
    for procs in (1, 2, 1, 2):
        with ctx.Pool(procs) as pool:
            done = sum(pool.map(work, [SECONDS] * procs))
        rates[procs].append(done / SECONDS)
        print(f"{procs} process(es): {done / SECONDS:.2f} alignments/s")
    print(f"two processes over one: {min(rates[2]) / max(rates[1]):.2f}–{max(rates[2]) / min(rates[1]):.2f}×")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
