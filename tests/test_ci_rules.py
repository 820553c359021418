"""The rules CI holds the test suite to (``tests/conftest.py``): under ``CI=1`` a skip is a failure."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run_suite(tmp_path: Path, ci: str | None) -> subprocess.CompletedProcess:
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_needs_a_tool.py").write_text(
        "import pytest\n\n"
        "def test_runs():\n    assert True\n\n"
        "@pytest.mark.skipif(True, reason='foo is not installed (apt-get install foo)')\n"
        "def test_needs_foo():\n    pass\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)  # fmt: skip


def test_under_ci_a_skip_fails_and_names_the_fix(tmp_path):
    done = _run_suite(tmp_path, "1")
    assert done.returncode == 1, done.stdout
    assert "1 passed, 1 error" in done.stdout  # a skip at set-up (skipif) turns into an error there
    assert "apt-get install foo" in done.stdout


def test_off_ci_a_skip_stays_a_skip(tmp_path):
    for ci in (None, "0", "false"):
        done = _run_suite(tmp_path, ci)
        assert done.returncode == 0, done.stdout
        assert "1 passed, 1 skipped" in done.stdout
