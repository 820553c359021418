"""One live ``speechmesh serve`` per test process for the client tests (Python and TypeScript share it).

REST on a free port; gRPC on another once ``speechmesh.server.grpc_server`` exists (until then gRPC is off and the
gRPC tests skip). The server runs the test model (tests/test_server_support.py) with thread workers.
"""

from __future__ import annotations

import atexit
import importlib.util
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from test_server_support import free_port, shared_model_dir, start_serve, stop_serve

REPO = Path(__file__).resolve().parents[1]


def ensure_client_importable() -> None:
    """A fresh clone may not have run ``pip install -e clients/python`` yet: import it from the tree then."""
    if importlib.util.find_spec("speechmesh_client") is None:
        sys.path.insert(0, str(REPO / "clients" / "python"))


@dataclass
class LiveServer:
    url: str
    grpc_target: str  # host:port
    proc: subprocess.Popen
    log_path: Path

    def log_tail(self, chars: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-chars:]


_SERVER: LiveServer | None = None


def live_server() -> LiveServer:
    """Start the server on first use (and stop it when the process exits)."""
    global _SERVER
    if _SERVER is not None and _SERVER.proc.poll() is None:
        return _SERVER
    port = free_port()
    grpc_port = free_port()
    log_path = Path(tempfile.mkdtemp(prefix="speechmesh-client-test-")) / "server.log"
    proc, url = start_serve(["--port", str(port), "--grpc-port", str(grpc_port), "--model-dir", str(shared_model_dir()),
                             "--workers", "1", "--prepare-mode", "thread", "--max-batch-wait", "0"], log_path, cwd=REPO)  # fmt: skip
    atexit.register(stop_serve, proc)
    _SERVER = LiveServer(url, f"127.0.0.1:{grpc_port}", proc, log_path)
    return _SERVER
