"""The image's requirements from the developers' lock: CPU torch, no CUDA wheels, no test tools.

``requirements.lock`` is what a developer's machine resolves (torch from PyPI pulls CUDA: nvidia-*, cuda-*, triton) plus
the test tools. The image installs every other pin exactly (``pip install --no-deps``) and torch at the same version from
PyTorch's CPU index; ``pip check`` in the Dockerfile proves that nothing the service imports was dropped.

    python deploy/runtime_requirements.py requirements.lock          # the pins to install
    python deploy/runtime_requirements.py --torch requirements.lock  # torch's version, for the CPU index
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

# CUDA: only the GPU build of torch needs these.
GPU_PREFIXES = ("nvidia-", "cuda-")
GPU_PACKAGES = frozenset({"triton"})
# Installed separately, from https://download.pytorch.org/whl/cpu.
CPU_INDEX_PACKAGES = frozenset({"torch"})
# The dev extra (tests, lint, fuzzing, plots) and what only those tools require (checked by tests/test_deploy_static.py).
DEV_PACKAGES = frozenset({
    "pytest", "pluggy", "iniconfig", "ruff", "atheris", "hypothesis", "sortedcontainers",
    "schemathesis", "harfile", "hypothesis-graphql", "graphql-core", "jsonschema-rs", "pyrate-limiter", "werkzeug",
    "matplotlib", "contourpy", "cycler", "fonttools", "kiwisolver", "pyparsing",
})  # fmt: skip

_PIN = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*==\s*([^\s;#]+)")


def normalize(name: str) -> str:
    """PEP 503 name: case and runs of ``-_.`` do not matter."""
    return re.sub(r"[-_.]+", "-", name).lower()


def excluded(name: str) -> bool:
    n = normalize(name)
    return n.startswith(GPU_PREFIXES) or n in GPU_PACKAGES | CPU_INDEX_PACKAGES | DEV_PACKAGES


def parse_lock(text: str) -> list[tuple[str, str, str]]:
    """(name, version, line) of every ``name==version`` pin; comments, blanks and options are skipped."""
    pins = []
    for line in text.splitlines():
        m = _PIN.match(line)
        if m:
            pins.append((m.group(1), m.group(2), line.strip()))
    return pins


def runtime_lines(text: str) -> list[str]:
    return [line for name, _, line in parse_lock(text) if not excluded(name)]


def torch_version(text: str) -> str:
    """The lock's torch version without a local label (``2.15.0+cu132`` -> ``2.15.0``)."""
    for name, version, _ in parse_lock(text):
        if normalize(name) == "torch":
            return version.split("+", 1)[0]
    raise SystemExit("requirements.lock pins no torch; the image needs torch==VERSION to take it from the CPU index")


def main(argv: list[str]) -> int:
    args = [a for a in argv if not a.startswith("--")]
    if len(args) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    text = Path(args[0]).read_text()
    print(torch_version(text) if "--torch" in argv else "\n".join(runtime_lines(text)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
