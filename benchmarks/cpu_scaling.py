"""How far two busy processes scale on this machine: the ceiling for any CPU-bound throughput target.

    .venv/bin/python benchmarks/cpu_scaling.py --json docs/results/cpu_scaling.json

The same pure-CPU work that dominates a request (pocketsphinx forced alignment of the real clips of
../shared/speech) runs for 20 s in one process, then in two at once, twice over; alignments per second are
printed. On a machine whose two vCPUs are not two independent cores, two processes do not do twice the work.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the results here (docs/results/cpu_scaling.json)")
    args = ap.parse_args()
    load_before = [round(x, 1) for x in os.getloadavg()]
    ctx = get_context("spawn")
    rates: dict[int, list[float]] = {1: [], 2: []}
    for procs in (1, 2, 1, 2):
        with ctx.Pool(procs) as pool:
            done = sum(pool.map(work, [SECONDS] * procs))
        rates[procs].append(done / SECONDS)
        print(f"{procs} process(es): {done / SECONDS:.2f} alignments/s")
    low, high = round(min(rates[2]) / max(rates[1]), 2), round(max(rates[2]) / min(rates[1]), 2)
    print(f"two processes over one: {low:.2f}–{high:.2f}×")
    if args.json:
        report = {"seconds": SECONDS, "alignments_per_s": {str(k): [round(r, 2) for r in v] for k, v in rates.items()},
                  "two_over_one": {"low": low, "high": high}, "load_average_start": load_before,
                  "load_average_end": [round(x, 1) for x in os.getloadavg()]}  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
