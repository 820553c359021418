"""A bounded run of each atheris harness (fuzz/): a few seconds of coverage-guided inputs from seeds written at test
time. A harness that finds an input raising anything but a typed SpeechmeshError exits non-zero with a traceback."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "fuzz"))
# (harness, corpus, runs): each stops at its runs or at SECONDS, whichever comes first
HARNESSES = [("fuzz_audio.py", "audio", 3000), ("fuzz_words.py", "words", 20000),
             ("fuzz_multipart.py", "multipart", 3000)]  # fmt: skip
SECONDS = 20


@pytest.fixture(scope="module")
def corpora(tmp_path_factory) -> Path:
    from seeds import write_seeds

    out = tmp_path_factory.mktemp("fuzz")
    counts = write_seeds(out)
    assert counts["audio"] >= 12 and counts["words"] >= 15 and counts["multipart"] >= 7
    return out


@pytest.mark.parametrize("harness,corpus,runs", HARNESSES, ids=[h for h, _, _ in HARNESSES])
def test_the_harness_finds_no_crash(corpora, harness, corpus, runs, tmp_path):
    seeds = sorted(p.name for p in (corpora / corpus).iterdir())
    cmd = [sys.executable, str(ROOT / "fuzz" / harness), str(corpora / corpus), f"-atheris_runs={runs}",
           f"-max_total_time={SECONDS}", "-rss_limit_mb=4096", f"-artifact_prefix={tmp_path}/"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=SECONDS + 120, cwd=tmp_path)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{harness} found a crash:\n{log[-6000:]}"
    done = re.search(r"Done (\d+) (?:runs )?in", log)
    assert done and int(done.group(1)) > len(seeds), log[-2000:]  # it ran past the seeds
    assert not list(tmp_path.glob("crash-*"))
