"""What the Docker image's layers would hold, measured on the installed virtualenv (no container engine needed).

    .venv/bin/python benchmarks/image_size.py --write docs/deployment.md        # a few minutes (it compresses ~2 GB)

The image installs every pin of requirements.lock that ``deploy/runtime_requirements.py`` keeps, CPU torch and the
package. This script sums, for each kept pin, the files its installed distribution records (``RECORD``, through
importlib.metadata) in the virtualenv running it, and the same for torch less its CUDA-only libraries (what the CPU
build leaves out); "gzip -1" is those files' bytes deflated at level 1 in one stream, as ``tar | gzip -1`` would.
The base image (``python:3.11.11-slim-bookworm`` with ``libgomp1``) is not measured here. ``--write`` replaces the
section "Size: measured on the virtualenv" of that file and writes its results to docs/results/image_size.json.
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib.metadata as md
import sys
import zlib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rest_common import ROOT, machine, results_note, write_section  # noqa: E402

sys.path.insert(0, str(ROOT / "deploy"))
from runtime_requirements import normalize, parse_lock, runtime_lines  # noqa: E402

TITLE = "Size: measured on the virtualenv"
RESULTS = "image_size"
CUDA_ONLY = ("libtorch_cuda*.so", "libc10_cuda.so", "libtorch_nvshmem.so", "libcaffe2_nvrtc*.so")
MIB = 2**20


def dist_files(name: str) -> list[Path]:
    dist = md.distribution(name)
    files = {Path(dist.locate_file(f)).resolve() for f in dist.files or []}
    return sorted(p for p in files if p.is_file())


def measure(files: list[Path]) -> dict:
    """Installed bytes and their deflate-1 size, in MiB."""
    raw, packed, z = 0, 0, zlib.compressobj(1)
    for p in files:
        with open(p, "rb") as f:
            while block := f.read(1 << 22):
                raw += len(block)
                packed += len(z.compress(block))
    packed += len(z.flush())
    return {"files": len(files), "mib": round(raw / MIB), "gzip1_mib": round(packed / MIB)}


def tree_mib(path: Path) -> int:
    return round(sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink()) / MIB)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--top", type=int, default=12, help="list this many of the largest kept packages")
    ap.add_argument("--write", type=Path, help=f"replace the '## {TITLE}' section of this Markdown file and write "
                    f"its results to docs/results/{RESULTS}.json")  # fmt: skip
    args = ap.parse_args()
    lock = (ROOT / "requirements.lock").read_text()
    kept = [parse_lock(line)[0][0] for line in runtime_lines(lock)]
    per_package, venv_files, missing = {}, [], []
    for name in kept:
        try:
            files = dist_files(name)
        except md.PackageNotFoundError:
            missing.append(name)
            continue
        venv_files += files
        per_package[normalize(name)] = round(sum(p.stat().st_size for p in files) / MIB)
    venv = measure(sorted(set(venv_files)))
    torch_all = dist_files("torch")
    cuda = [p for p in torch_all if any(fnmatch.fnmatch(p.name, pat) for pat in CUDA_ONLY)]
    torch_cpu = measure([p for p in torch_all if p not in set(cuda)])
    package = measure(sorted(p for p in (ROOT / "service" / "speechmesh").rglob("*")
                             if p.is_file() and "__pycache__" not in p.parts))  # fmt: skip
    site = Path(md.distribution("torch").locate_file("")).resolve()
    report = {
        "python": sys.version.split()[0], "venv": sys.prefix, "machine": machine(), "kept_pins": len(kept),
        "not_installed": missing, "venv_without_torch": venv, "torch_cpu": torch_cpu,
        "torch_installed_mib": round(sum(p.stat().st_size for p in torch_all) / MIB),
        "torch_cuda_only_mib": round(sum(p.stat().st_size for p in cuda) / MIB),
        "package_with_model": package,
        "total": {"mib": venv["mib"] + torch_cpu["mib"] + package["mib"],
                  "gzip1_mib": venv["gzip1_mib"] + torch_cpu["gzip1_mib"] + package["gzip1_mib"]},
        "dev_venv_mib": tree_mib(Path(sys.prefix)),
        "dev_cuda_mib": {d: tree_mib(site / d) for d in ("nvidia", "triton") if (site / d).is_dir()},
        "largest_packages_mib": dict(sorted(per_package.items(), key=lambda kv: -kv[1])[: args.top]),
    }  # fmt: skip
    section = render(report)
    print(section)
    if args.write:
        write_section(args.write, TITLE, section, report, RESULTS)
    return 0


def render(r: dict) -> str:
    v, t, p, total = r["venv_without_torch"], r["torch_cpu"], r["package_with_model"], r["total"]
    lines = [
        f"## {TITLE}",
        "",
        f"The files the image's layers take from the developers' virtualenv (Python {r['python']}), measured by "
        '`benchmarks/image_size.py` (installed bytes of each kept pin\'s recorded files; "gzip -1" is those bytes '
        "deflated at level 1 in one stream). The base image (`python:3.11.11-slim-bookworm` + `libgomp1`) is not "
        f"measured here and comes on top. Machine: {r['machine']}. Command: `.venv/bin/python "
        f"benchmarks/image_size.py --write docs/deployment.md`; {results_note(RESULTS)}.",
        "",
        "| part | installed (MiB) | gzip -1 (MiB) | what |",
        "|---|---:|---:|---|",
        f"| venv without torch | {v['mib']} | {v['gzip1_mib']} | {r['kept_pins']} pins kept by "
        "`deploy/runtime_requirements.py` |",
        f"| torch CPU | {t['mib']} | {t['gzip1_mib']} | the installed torch ({r['torch_installed_mib']} MiB) less "
        f"its CUDA-only libraries ({r['torch_cuda_only_mib']} MiB) |",
        f"| the package with the default model | {p['mib']} | {p['gzip1_mib']} | `service/speechmesh/` |",
        f"| **sum** | **{total['mib']}** | **{total['gzip1_mib']}** | without the base image |",
        "",
    ]
    if r["not_installed"]:
        lines += [f"Pins not installed in this virtualenv, so not counted: {', '.join(r['not_installed'])}.", ""]
    lines += [
        f"For comparison, the developers' whole virtualenv is {r['dev_venv_mib']} MiB, of which "
        + ", ".join(f"`{d}/` {mib} MiB" for d, mib in r["dev_cuda_mib"].items())
        + " are CUDA that the image leaves out. The largest kept packages (MiB installed): "
        + ", ".join(f"{n} {mib}" for n, mib in r["largest_packages_mib"].items())
        + ".",
        "",
        "The image's own size, where Docker runs:",
        "",
        "```sh",
        "docker build -t speechmesh:0.1.0 .",
        "docker image inspect speechmesh:0.1.0 --format '{{.Size}}'   # uncompressed bytes",
        "docker history speechmesh:0.1.0                               # per layer",
        "```",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
