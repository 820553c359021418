"""Build hook: put the proto inside the package and compile the gRPC stubs before setuptools looks at the files.

Neither is committed: the proto's one home is the repository's proto/ folder, and the stubs follow from it. This
runs for every build (wheel, sdist, editable); from an sdist, which already carries both, it regenerates from
the packaged proto copy.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

from setuptools import setup

PACKAGE = Path(__file__).resolve().parent / "speechmesh_client"


def prepare() -> None:
    spec = importlib.util.spec_from_file_location("_speechmesh_protogen", PACKAGE / "_protogen.py")
    protogen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(protogen)
    repo_proto = protogen.REPO_PROTO_ROOT / protogen.PROTO_NAME
    if repo_proto.is_file():  # building from a checkout: carry the contract inside the package
        target = PACKAGE / "proto" / protogen.PROTO_NAME
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(repo_proto, target)
    protogen.generate(PACKAGE / protogen.GENERATED, protogen.proto_root())


prepare()
setup()
