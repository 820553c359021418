"""One live ``speechmesh serve`` (REST + gRPC, the bundled default model) for the whole contract session, and the
third-party tools (grpcurl, buf, the built TypeScript client), each made ready once and skipped with the reason
when its toolchain is missing."""

from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from contract_cases import REPO

INSTALL = REPO / "tests" / "contract" / "tools" / "install.sh"
TOOLS = REPO / "tests" / "contract" / "tools"
TS = REPO / "clients" / "typescript"
START_TIMEOUT = 240


@dataclass(frozen=True)
class Server:
    url: str  # http://127.0.0.1:PORT
    grpc_target: str  # 127.0.0.1:PORT
    log_path: Path

    def log_tail(self, chars: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-chars:]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/readyz", timeout=2) as response:
            return response.status == 200
    except OSError:
        return False


@pytest.fixture(scope="session")
def server() -> Iterator[Server]:
    """The service as users run it: the CLI, the bundled model, REST and gRPC on free loopback ports."""
    port, grpc_port = free_port(), free_port()
    while grpc_port == port:
        grpc_port = free_port()
    log_path = Path(tempfile.mkdtemp(prefix="speechmesh-contract-")) / "server.log"
    # a developer's SPEECHMESH_* (API keys, another model) must not change what the contract sees
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPEECHMESH_")}
    cmd = [sys.executable, "-m", "speechmesh.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--grpc-port", str(grpc_port), "--workers", "1", "--prepare-mode", "thread", "--max-batch-wait", "0",
           "--log-format", "text"]  # fmt: skip
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + START_TIMEOUT
        while not _ready(url):
            if proc.poll() is not None or time.monotonic() > end:
                pytest.fail(f"the server did not become ready:\n{log_path.read_text(errors='replace')[-4000:]}")
            time.sleep(0.2)
        yield Server(url, f"127.0.0.1:{grpc_port}", log_path)
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def install(tool: str, timeout: float) -> None:
    """tools/install.sh for one tool: a missing toolchain skips, any other failure fails with the output."""
    done = subprocess.run(["bash", str(INSTALL), tool], capture_output=True, text=True, timeout=timeout)
    if done.returncode == 3:
        pytest.skip(f"{tool} cannot be installed: {done.stderr.strip()}")
    assert done.returncode == 0, f"installing {tool} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"


@pytest.fixture(scope="session")
def grpcurl_bin() -> Path:
    # a cold build downloads grpcurl's modules from the Go module proxy (about 6 minutes here; seconds when cached)
    install("grpcurl", timeout=1200)
    return REPO / ".cache" / "bin" / "grpcurl"


@pytest.fixture(scope="session")
def buf_bin() -> Path:
    install("buf", timeout=600)
    return TOOLS / "node_modules" / ".bin" / "buf"


@pytest.fixture(scope="session")
def python_client() -> None:
    """speechmesh_client, imported from the tree when a fresh clone has not pip-installed clients/python."""
    if importlib.util.find_spec("speechmesh_client") is None:
        sys.path.insert(0, str(REPO / "clients" / "python"))


def _stale(dist: Path, src: Path) -> bool:
    return not dist.exists() or any(p.stat().st_mtime > dist.stat().st_mtime for p in src.glob("*.ts"))


@pytest.fixture(scope="session")
def ts_client() -> Path:
    """The TypeScript client's dist, built with its own locked tsc when missing or older than its sources."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not (node and npm):
        pytest.skip("node and npm are needed for the TypeScript client (apt-get install nodejs npm)")
    dist = TS / "dist" / "index.js"
    if _stale(dist, TS / "src"):
        tsc = TS / "node_modules" / ".bin" / "tsc"
        if not tsc.exists():
            done = subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=TS, capture_output=True, text=True,
                                  timeout=600)  # fmt: skip
            assert done.returncode == 0, f"npm ci in clients/typescript failed:\n{done.stderr[-3000:]}"
        done = subprocess.run([str(tsc), "-p", "tsconfig.json"], cwd=TS, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, f"building clients/typescript failed:\n{done.stdout[-3000:]}"
    return dist
