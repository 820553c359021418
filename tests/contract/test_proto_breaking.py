"""The protos stay compatible with the last released version: ``buf breaking`` (npm @bufbuild/buf) against the latest
``v*`` git tag, or, before the first tag, against the commit named in proto/BREAKING_BASELINE (moved only for a
deliberate pre-release change, whose reason it records), or without that file the commit that added the proto. And
the check can fail: a copy of the proto with a field removed is reported.

Run by hand: ``tests/contract/tools/node_modules/.bin/buf breaking proto --against '.git#ref=<tag>,subdir=proto'``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from contract_cases import REPO

PROTO_DIR = REPO / "proto"
PROTO = "speechmesh/v1/animator.proto"
BASELINE = PROTO_DIR / "BREAKING_BASELINE"


def git(*args: str) -> str:
    done = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"git {' '.join(args)}: {done.stderr}"
    return done.stdout.strip()


def last_version_ref() -> str:
    """The newest tag v* (by version order), else the baseline commit, else the commit that first added the proto."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: there is no released version to compare the protos with")
    tags = git("tag", "--list", "v*", "--sort=-v:refname").split()
    if tags:
        return tags[0]
    if BASELINE.is_file():
        [commit] = [line.strip() for line in BASELINE.read_text().splitlines() if line.strip()[:1] not in ("", "#")]
        git("cat-file", "-e", f"{commit}:proto/{PROTO}")  # the baseline holds the proto (fails if it does not)
        return commit
    added = git("log", "--diff-filter=A", "--format=%H", "--", f"proto/{PROTO}").split()
    if not added:
        pytest.skip(f"proto/{PROTO} is in no commit yet: nothing to compare with")
    if git("rev-parse", "--is-shallow-repository") == "true":
        pytest.skip("a shallow clone may lack the commit that added the proto; fetch the full history")
    return added[-1]  # log lists newest first: the last is the first addition


def buf(buf_bin: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "BUF_CACHE_DIR": str(REPO / ".cache" / "buf")}  # keep buf's cache inside the repo's .cache
    return subprocess.run([str(buf_bin), *args], cwd=REPO, capture_output=True, text=True, timeout=120, env=env)


def test_protos_keep_compatibility_with_the_last_version(buf_bin: Path) -> None:
    ref = last_version_ref()
    done = buf(buf_bin, "breaking", "proto", "--against", f".git#ref={ref},subdir=proto")
    assert done.returncode == 0, (f"proto/ breaks compatibility with {ref} (buf breaking, FILE rules):\n"
                                  f"{done.stdout}{done.stderr}")  # fmt: skip


def test_protos_pass_buf_lint(buf_bin: Path) -> None:
    done = buf(buf_bin, "lint", "proto")
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_check_reports_a_removed_field(buf_bin: Path, tmp_path: Path) -> None:
    """Against the same git input as the check above, so that input provably holds the proto (not an empty module)."""
    ref = last_version_ref()
    changed = tmp_path / "proto"
    shutil.copytree(PROTO_DIR, changed)
    text = (changed / PROTO).read_text()
    without = re.sub(r"^\s*string template_id = 12;.*\n", "", text, count=1, flags=re.M)
    assert without != text, "the field to remove is not in the proto any more; pick another"
    (changed / PROTO).write_text(without)
    done = buf(buf_bin, "breaking", str(changed), "--against", f".git#ref={ref},subdir=proto")
    report = done.stdout + done.stderr
    assert done.returncode != 0, report
    assert '"template_id"' in report and "AnimationInfo" in report and PROTO in report, report
