"""One bounded run of each atheris harness (fuzz/) from the seeds of fuzz/seeds.py: corpus growth, executions,
coverage and crashes.

    .venv/bin/python benchmarks/fuzz_corpus.py --write docs/reliability.md          # about 3 minutes

Each harness runs for ``--seconds`` (60 by default) on a fresh corpus folder holding only its seeds; libFuzzer adds
the inputs that reach new coverage to that folder. Read from libFuzzer's last status line: executions, coverage
(edges / features of the instrumented Python in ``speechmesh``); crashes are the crash files it left (it stops at
the first). ``--write`` replaces the section "Fuzzing: corpus and executions" of that file and writes its results
to docs/results/fuzz_corpus.json.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, machine, publish, results_note  # noqa: E402

sys.path.insert(0, str(ROOT / "fuzz"))
TITLE = "Fuzzing: corpus and executions"
RESULTS = "fuzz_corpus"
HARNESSES = [("fuzz_audio", "audio"), ("fuzz_words", "words"), ("fuzz_multipart", "multipart")]
STATUS = re.compile(r"#(\d+)\s+(?:DONE|pulse|NEW|REDUCE|INITED)\s+cov: (\d+) ft: (\d+)")


def run(harness: str, corpus: Path, seconds: int, work: Path) -> dict:
    seeds = len(list(corpus.iterdir()))
    cmd = [sys.executable, str(ROOT / "fuzz" / f"{harness}.py"), str(corpus), f"-max_total_time={seconds}",
           "-rss_limit_mb=4096", f"-artifact_prefix={work}/"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 300, cwd=work)
    log = proc.stdout + proc.stderr
    status = STATUS.findall(log)
    if not status:
        raise SystemExit(f"{harness}: no libFuzzer status line\n{log[-3000:]}")
    execs, edges, features = (int(x) for x in status[-1])
    files = [p for p in corpus.iterdir() if p.is_file()]
    return {"harness": harness, "seeds": seeds, "corpus_after": len(files),
            "corpus_bytes": sum(p.stat().st_size for p in files), "executions": execs, "seconds": seconds,
            "coverage_edges": edges, "coverage_features": features,
            "crashes": len(list(work.glob("crash-*"))), "exit_code": proc.returncode}  # fmt: skip


def render(r: dict) -> str:
    lines = [
        f"## {TITLE}",
        "",
        f"One {r['seconds']} s run per harness from the seeds of `fuzz/seeds.py`. Machine: {r['machine_start']} at "
        f"the start, {r['machine_end']} at the end. Command: `.venv/bin/python benchmarks/fuzz_corpus.py --write "
        f"docs/reliability.md`; {results_note(RESULTS)}.",
        "",
        "| harness | seeds | corpus after | corpus bytes | executions | coverage (edges / features) | crashes |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for x in r["harnesses"]:
        lines.append(f"| {x['harness']} | {x['seeds']} | {x['corpus_after']} | {x['corpus_bytes']:,} | "
                     f"{x['executions']:,} | {x['coverage_edges']} / {x['coverage_features']} | {x['crashes']} |")  # fmt: skip
    lines += ["", "(Coverage counts instrumented Python in `speechmesh` only; libsndfile's C code is exercised but not "
              "instrumented.)"]  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=int, default=60, help="per harness")
    ap.add_argument("--write", type=Path, help=f"replace the '## {TITLE}' section of this Markdown file and write "
                    f"its results to docs/results/{RESULTS}.json")  # fmt: skip
    args = ap.parse_args()
    from seeds import write_seeds

    before, rows = machine(), []
    with tempfile.TemporaryDirectory() as tmp:
        write_seeds(Path(tmp) / "corpora")
        for harness, corpus in HARNESSES:
            work = Path(tmp) / harness
            work.mkdir()
            rows.append(run(harness, Path(tmp) / "corpora" / corpus, args.seconds, work))
            print(rows[-1], flush=True)
    report = {"seconds": args.seconds, "machine_start": before, "machine_end": machine(), "harnesses": rows}
    publish(args.write, TITLE, render(report), report, RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
