"""gRPC stubs generated from the one contract, ``proto/speechmesh/v1/animator.proto``; never committed.

Where the proto comes from: a source checkout reads the repository's ``proto/`` (so the stubs always follow the
contract); a built wheel or sdist carries a copy in ``speechmesh_client/proto/`` (setup.py copies it at build
time). The stubs go to ``speechmesh_client/_generated/`` (gitignored) with a stamp of the proto's hash, so they
are regenerated whenever the proto changes; wheels ship them prebuilt, and only a source checkout needs
grpcio-tools at import time.

The proto is compiled with ``-I proto`` so the descriptor is registered as ``speechmesh/v1/animator.proto``: a
server generating from the same file under the same root can share one process with this client.
This module imports nothing from the package, so setup.py can load it by path before anything is installed.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

PROTO_NAME = "speechmesh/v1/animator.proto"
PACKAGE_DIR = Path(__file__).resolve().parent
REPO_PROTO_ROOT = PACKAGE_DIR.parents[2] / "proto"  # clients/python/speechmesh_client -> repository root
PACKAGED_PROTO_ROOT = PACKAGE_DIR / "proto"
GENERATED = "_generated"


def proto_root() -> Path:
    """The folder holding ``speechmesh/v1/animator.proto``: the repository's in a checkout, else the packaged copy."""
    for root in (REPO_PROTO_ROOT, PACKAGED_PROTO_ROOT):
        if (root / PROTO_NAME).is_file():
            return root
    raise FileNotFoundError(
        f"cannot find {PROTO_NAME}: neither the repository's proto/ ({REPO_PROTO_ROOT}) nor a packaged copy "
        f"({PACKAGED_PROTO_ROOT}); reinstall speechmesh-client."
    )


def _stamp(proto: Path) -> str:
    return hashlib.sha256(proto.read_bytes()).hexdigest()


def _relative_imports(code: str) -> str:
    """protoc writes ``from speechmesh.v1 import animator_pb2``; inside our package it must be relative (and must
    never resolve to the server's own ``speechmesh`` package)."""
    return re.sub(r"^from speechmesh\.v1 import (\w+_pb2)", r"from . import \1", code, flags=re.M)


def generate(out_dir: Path, root: Path | None = None) -> Path:
    """Compile the proto into ``out_dir`` (a package: animator_pb2.py, animator_pb2_grpc.py, stamp); returns it."""
    from grpc_tools import protoc  # build-time tool; a wheel never needs it

    root = root or proto_root()
    proto = root / PROTO_NAME
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir.parent) as tmp:
        include = str(Path(protoc.__file__).parent / "_proto")  # google/protobuf/*.proto
        args = ["grpc_tools.protoc", f"-I{root}", f"-I{include}", f"--python_out={tmp}", f"--grpc_python_out={tmp}",
                str(proto)]  # fmt: skip
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {proto}")
        staged = Path(tmp) / "pkg"
        staged.mkdir()
        for name in ("animator_pb2.py", "animator_pb2_grpc.py"):
            code = (Path(tmp) / "speechmesh" / "v1" / name).read_text()
            (staged / name).write_text(_relative_imports(code))
        (staged / "__init__.py").write_text('"""Generated from proto/speechmesh/v1/animator.proto; do not edit."""\n')
        (staged / "STAMP").write_text(_stamp(proto))
        if out_dir.exists():
            shutil.rmtree(out_dir, ignore_errors=True)
        os.replace(staged, out_dir)  # atomic: a concurrent importer sees the old folder or the new one
    return out_dir


def _fresh(out_dir: Path, root: Path | None) -> bool:
    stamp = out_dir / "STAMP"
    if not stamp.is_file() or not (out_dir / "animator_pb2_grpc.py").is_file():
        return False
    if root is None:  # an installed wheel without the proto source: its prebuilt stubs are the contract
        return True
    return stamp.read_text().strip() == _stamp(root / PROTO_NAME)


def ensure_stubs() -> str:
    """The importable package name of up-to-date stubs, generating them first where needed."""
    out_dir = PACKAGE_DIR / GENERATED
    try:
        root: Path | None = proto_root()
    except FileNotFoundError:
        root = None
    if not _fresh(out_dir, root):
        if root is None:
            raise FileNotFoundError(f"no gRPC stubs in {out_dir} and no {PROTO_NAME} to generate them from")
        if os.access(PACKAGE_DIR, os.W_OK):
            generate(out_dir, root)
        else:  # a read-only install: generate into a per-user cache and import from there
            cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "speechmesh-client"
            target = cache / f"stubs_{_stamp(root / PROTO_NAME)[:16]}"
            if not _fresh(target, root):
                generate(target, root)
            return _load_from(target)
    return f"{__package__ or 'speechmesh_client'}.{GENERATED}"


def _load_from(folder: Path) -> str:
    """Import a stub folder outside the package under a private name (the relative import inside still works)."""
    name = "speechmesh_client._generated_cache"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, folder / "__init__.py", submodule_search_locations=[str(folder)]
        )
        assert spec and spec.loader
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return name


if __name__ == "__main__":  # python -m speechmesh_client._protogen: regenerate now
    print(generate(PACKAGE_DIR / GENERATED))
