"""NVIDIA's Audio2Face-3D messages (``proto/a2f/``, Apache-2.0), as message classes built at run time.

protoc's Python output for these files would be a top-level ``nvidia_ace`` package, which would clash with
NVIDIA's own stubs (PyPI ``nvidia-ace``) wherever both are installed. Instead the .proto files are compiled once
into a descriptor set (``speechmesh/_gen/a2f.desc``, gitignored; the user's cache when the package is
read-only), and the classes are made from it in a private descriptor pool. The service is served through a
generic handler (``server/a2f.py``), so no generated service code is needed either.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .proto import GEN_DIR, StubError, proto_roots

SERVICE = "nvidia_ace.services.a2f_controller.v1.A2FControllerService"
METHOD = "ProcessAudioStream"
SERVICE_FILE = "nvidia_ace.services.a2f_controller.v1.proto"
DESCRIPTOR_FILE = "a2f.desc"


def find_protos() -> Path | None:
    """The folder of NVIDIA's A2F-3D .proto files (``a2f/`` in a proto root), or None."""
    return next((r / "a2f" for r in proto_roots() if (r / "a2f" / SERVICE_FILE).is_file()), None)


def _stamp(folder: Path) -> bytes:
    digest = hashlib.sha256()
    for path in sorted(folder.glob("*.proto")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest().encode()


def _compile(folder: Path, out: Path) -> None:
    try:
        import grpc_tools
        from grpc_tools import protoc
    except ImportError as exc:
        raise StubError("the A2F-3D descriptors are not built and grpcio-tools is not installed: pip install "
                        "grpcio-tools, or run `python -m speechmesh.server.a2f_proto` where it is") from exc  # fmt: skip
    include = Path(grpc_tools.__file__).parent / "_proto"
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".a2f-") as tmp:
        built = Path(tmp) / DESCRIPTOR_FILE
        code = protoc.main(["grpc_tools.protoc", f"-I{folder}", f"-I{include}", "--include_imports",
                            f"--descriptor_set_out={built}", str(folder / SERVICE_FILE)])  # fmt: skip
        if code != 0 or not built.is_file():
            raise StubError(f"protoc failed (exit {code}) on {folder / SERVICE_FILE}")
        built.write_bytes(_stamp(folder) + b"\n" + built.read_bytes())
        os.replace(built, out)


def descriptor_set_bytes() -> bytes:
    """The serialized ``FileDescriptorSet`` of the A2F-3D controller service, built when missing or stale."""
    folder = find_protos()
    candidates = [GEN_DIR / DESCRIPTOR_FILE]
    if folder is not None:
        cache = Path(os.environ.get("SPEECHMESH_CACHE", Path.home() / ".cache" / "speechmesh"))
        candidates.append(cache / "grpc" / _stamp(folder).decode()[:16] / DESCRIPTOR_FILE)
    for path in candidates:
        if path.is_file():
            stamp, _, data = path.read_bytes().partition(b"\n")
            if folder is None or stamp == _stamp(folder):
                return data
    if folder is None:
        raise StubError("no A2F-3D descriptors were built and no proto/a2f/ folder is found; set SPEECHMESH_PROTO_DIR")
    for path in candidates:
        try:
            _compile(folder, path)
            return path.read_bytes().partition(b"\n")[2]
        except OSError:  # a read-only package folder: the cache next
            continue
    raise StubError(f"cannot write the A2F-3D descriptors to any of {', '.join(map(str, candidates))}")


@dataclass(frozen=True)
class A2FMessages:
    """The message classes speechmesh reads and writes."""

    AudioStream: Any
    AnimationDataStream: Any
    AnimationDataStreamHeader: Any
    AnimationData: Any
    Event: Any
    Status: Any
    AudioHeader: Any
    SkelAnimationHeader: Any
    pool: Any  # the private descriptor pool (for tests and reflection)


_MESSAGES: A2FMessages | None = None


def messages() -> A2FMessages:
    """The A2F-3D message classes, built once per process."""
    global _MESSAGES
    if _MESSAGES is None:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set_bytes())
        pool = descriptor_pool.DescriptorPool()
        for file in files.file:
            pool.Add(file)

        def cls(name: str) -> Any:
            return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))

        _MESSAGES = A2FMessages(
            AudioStream=cls("nvidia_ace.controller.v1.AudioStream"),
            AnimationDataStream=cls("nvidia_ace.controller.v1.AnimationDataStream"),
            AnimationDataStreamHeader=cls("nvidia_ace.controller.v1.AnimationDataStreamHeader"),
            AnimationData=cls("nvidia_ace.animation_data.v1.AnimationData"),
            Event=cls("nvidia_ace.controller.v1.Event"),
            Status=cls("nvidia_ace.status.v1.Status"),
            AudioHeader=cls("nvidia_ace.audio.v1.AudioHeader"),
            SkelAnimationHeader=cls("nvidia_ace.animation_data.v1.SkelAnimationHeader"),
            pool=pool,
        )
    return _MESSAGES


if __name__ == "__main__":
    print(f"{len(descriptor_set_bytes())} bytes of A2F-3D descriptors")
