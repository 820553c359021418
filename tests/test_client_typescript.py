"""The TypeScript client (clients/typescript): built with tsc, its node tests run against a live server, and its
types checked against the live server's OpenAPI schema (openapi-typescript)."""

from __future__ import annotations

import os
import shutil
import subprocess

import httpx2 as httpx
import pytest

from client_live_server import REPO, live_server

TS = REPO / "clients" / "typescript"
SPEECH = REPO.parent / "shared" / "speech"
NODE, NPM = shutil.which("node"), shutil.which("npm")
pytestmark = pytest.mark.skipif(not (NODE and NPM), reason="node and npm are needed (apt install nodejs npm)")


def run(cmd: list[str], timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=TS, capture_output=True, text=True, timeout=timeout, env={**os.environ, **env})
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout[-6000:]}\n{done.stderr[-4000:]}"
    return done


@pytest.fixture(scope="module")
def built():
    """node_modules from the lock (the Makefile's `npm ci`, done here when missing), then the tsc build."""
    if not (TS / "node_modules" / ".bin" / "tsc").exists():
        run([NPM, "ci", "--no-audit", "--no-fund"], timeout=600)
    run([str(TS / "node_modules" / ".bin" / "tsc"), "-p", "tsconfig.json"])
    return TS


def test_node_tests_pass_against_a_live_server(built):
    server = live_server()
    done = run([NODE, "--test", "test/"], SPEECHMESH_URL=server.url, SPEECHMESH_SPEECH_DIR=str(SPEECH))
    summary = {k: int(v) for k, v in (line[2:].split() for line in done.stdout.splitlines()
                                      if line.startswith(("# pass", "# fail", "# skipped")))}  # fmt: skip
    assert summary["fail"] == 0 and summary["skipped"] == 0 and summary["pass"] >= 6, done.stdout[-3000:]


def test_types_match_the_live_openapi_schema(built, tmp_path):
    """The committed src/openapi.d.ts is what openapi-typescript makes of the server's schema now (and the build
    compiled the client against it). After an API change: `npm run openapi` with the server running."""
    schema = tmp_path / "openapi.json"
    schema.write_text(httpx.get(f"{live_server().url}/openapi.json", timeout=30).text)
    src = tmp_path / "src"
    shutil.copytree(TS / "src", src)
    run([str(TS / "node_modules" / ".bin" / "openapi-typescript"), str(schema), "-o", str(src / "openapi.d.ts")])
    fresh, committed = (src / "openapi.d.ts").read_text(), (TS / "src" / "openapi.d.ts").read_text()
    if fresh == committed:
        return  # the `built` fixture compiled the client against exactly these types
    # out of date: say whether the client still compiles against the new schema (a breaking change if not)
    shutil.copy(TS / "tsconfig.json", tmp_path / "tsconfig.json")
    check = subprocess.run([str(TS / "node_modules" / ".bin" / "tsc"), "-p", str(tmp_path / "tsconfig.json"),
                            "--noEmit"], cwd=TS, capture_output=True, text=True, timeout=300)  # fmt: skip
    verdict = (
        "the client still compiles" if check.returncode == 0 else f"the client no longer compiles:\n{check.stdout}"
    )
    pytest.fail("clients/typescript/src/openapi.d.ts is out of date with the server's schema "
                f"({verdict}); regenerate it in clients/typescript with the server running: "
                "`SPEECHMESH_OPENAPI=http://HOST:PORT/openapi.json npm run openapi`")  # fmt: skip
