"""The deployed topology as processes on loopback: two ``speechmesh serve`` replicas behind Debian's nginx.

nginx runs ``deploy/nginx/nginx.conf`` itself, with only its upstream servers, listen addresses and /tmp scratch
paths substituted, so what is tested is the shipped balancer config. REST (and gRPC, once the gRPC server exists)
goes through the balancer to both replicas; then one replica is SIGKILLed while requests flow, and no client sees an
error: nginx retries each cut-off request on the other replica and the results are the same.

The tests share one topology and run in file order: the kill comes last.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import httpx2 as httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from test_server_support import free_port, speech_clips

REPO = Path(__file__).resolve().parents[1]
NGINX_CONF = REPO / "deploy" / "nginx" / "nginx.conf"
NGINX = shutil.which("nginx") or "/usr/sbin/nginx"

CLIPS = speech_clips()[:3]  # the shortest real clips: the topology is under test, not long-clip throughput
READY_SECONDS = 150  # two replicas load the model and warm up at once on a loaded 2-core machine


# --- the balancer's config --------------------------------------------------------------------------------------


def _sub_once(pattern: str, replace, text: str, what: str) -> str:
    out, n = re.subn(pattern, replace, text, flags=re.MULTILINE)
    if n != 1:
        raise AssertionError(f"{NGINX_CONF.name}: expected exactly one {what}, found {n}; the test's renderer and "
                             "the shipped config disagree")  # fmt: skip
    return out


def render_nginx_conf(text: str, *, http_upstreams: list[str], grpc_upstreams: list[str], http_listen: str,
                      grpc_listen: str, scratch: Path) -> str:  # fmt: skip
    """The shipped config with the compose service's address replaced by the given replicas, each keeping the
    shipped server parameters; the listen addresses and the /tmp scratch paths moved. Nothing else changes."""

    def servers(addresses: list[str]):
        return lambda m: "\n".join(f"{m[1]}server {a}{m[2] or ''};" for a in addresses)

    text = _sub_once(r"^(\s*)server speechmesh:8000((?: [^;]*)?);$", servers(http_upstreams), text, "HTTP upstream")
    text = _sub_once(r"^(\s*)server speechmesh:50051((?: [^;]*)?);$", servers(grpc_upstreams), text, "gRPC upstream")
    text = _sub_once(r"^(\s*)listen 8080;$", rf"\g<1>listen {http_listen};", text, "HTTP listen")
    text = _sub_once(r"^(\s*)listen 50051 http2;$", rf"\g<1>listen {grpc_listen} http2;", text, "gRPC listen")
    text, n = re.subn(r"(?<=\s)/tmp/", f"{scratch}/", text)
    assert n >= 6, f"{NGINX_CONF.name}: expected the pid and five temp paths under /tmp/, found {n}"
    return text


# --- processes --------------------------------------------------------------------------------------------------


@dataclass
class Replica:
    http_port: int
    grpc_port: int
    proc: subprocess.Popen
    log: Path

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.http_port}"


def start_replica(tmp: Path, name: str) -> Replica:
    http_port, grpc_port = free_port(), free_port()
    log = tmp / f"{name}.log"
    # Threads: one process per replica, so SIGKILL takes the whole replica down (no orphaned workers).
    env = {**os.environ, "SPEECHMESH_WORKERS": "1", "SPEECHMESH_PREPARE_MODE": "thread", "SPEECHMESH_API_KEYS": "",
           "SPEECHMESH_CORS_ORIGINS": "", "SPEECHMESH_MAX_BATCH_WAIT": "0"}  # fmt: skip
    cmd = [sys.executable, "-m", "speechmesh.cli", "serve", "--host", "127.0.0.1", "--port", str(http_port),
           "--grpc-port", str(grpc_port)]  # fmt: skip
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tmp)
    return Replica(http_port, grpc_port, proc, log)


def wait_ready(url: str, proc: subprocess.Popen, log: Path, seconds: float) -> None:
    end = time.monotonic() + seconds
    while True:
        if proc.poll() is not None or time.monotonic() > end:
            tail = log.read_text()[-4000:] if log.exists() else ""
            pytest.fail(f"{url} did not become ready (exit {proc.poll()}):\n{tail}")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(url, timeout=2).status_code == 200:
                return
        time.sleep(0.25)


@dataclass
class Topology:
    replicas: list[Replica]
    nginx: subprocess.Popen
    http: str  # the balancer's REST base URL
    grpc: str  # the balancer's gRPC target
    access_log: Path


@pytest.fixture(scope="module")
def topology(tmp_path_factory):
    if not Path(NGINX).is_file():
        pytest.fail("nginx is not installed (the Makefile's apt list has it: make deps)")
    tmp = tmp_path_factory.mktemp("topology")
    replicas = [start_replica(tmp, "replica-a"), start_replica(tmp, "replica-b")]
    nginx = None
    try:
        for r in replicas:
            wait_ready(f"{r.base}/readyz", r.proc, r.log, READY_SECONDS)
        scratch = tmp / "nginx"
        scratch.mkdir()
        http_port, grpc_port = free_port(), free_port()
        grpc_ports = [r.grpc_port for r in replicas]
        conf = scratch / "nginx.conf"
        conf.write_text(render_nginx_conf(NGINX_CONF.read_text(), http_upstreams=[r.address for r in replicas],
                                          grpc_upstreams=[f"127.0.0.1:{p}" for p in grpc_ports],
                                          http_listen=f"127.0.0.1:{http_port}", grpc_listen=f"127.0.0.1:{grpc_port}",
                                          scratch=scratch))  # fmt: skip
        access_log, error_log = tmp / "nginx-access.log", tmp / "nginx-error.log"
        with access_log.open("w") as out, error_log.open("w") as err:
            nginx = subprocess.Popen([NGINX, "-p", str(scratch), "-c", str(conf), "-g", "daemon off;"], stdout=out,
                                     stderr=err)  # fmt: skip
        wait_ready(f"http://127.0.0.1:{http_port}/healthz", nginx, error_log, 20)
        yield Topology(replicas, nginx, f"http://127.0.0.1:{http_port}", f"127.0.0.1:{grpc_port}", access_log)
    finally:
        for proc in [nginx, *(r.proc for r in replicas)]:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM if proc is nginx else signal.SIGKILL)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


# --- requests ---------------------------------------------------------------------------------------------------


def animate(client: httpx.Client, base: str, clip, **headers) -> httpx.Response:
    path, text, _ = clip
    return client.post(f"{base}/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                       data={"text": text, "format": "json", "content": "weights"}, headers=headers, timeout=120)  # fmt: skip


def essence(response: httpx.Response) -> dict:
    """What must not depend on the replica that answered: everything but request IDs and timings."""
    body = response.json()
    return {k: body[k] for k in ("fps", "frame_count", "names", "weights", "words")}


def animate_count(replica: Replica, status: str = "200") -> float:
    """The replica's own count of /v1/animate requests answered with ``status``."""
    text = httpx.get(f"{replica.base}/metrics", timeout=10).text
    return sum(s.value for family in text_string_to_metric_families(text) for s in family.samples
               if s.name == "speechmesh_requests_total" and s.labels.get("route") == "/v1/animate"
               and s.labels.get("status") == status)  # fmt: skip


def upstreams_of(access_log: Path, request_path: str) -> list[list[str]]:
    """For each logged request to ``request_path``: the upstream addresses nginx tried, in order."""
    rows = []
    for line in access_log.read_text().splitlines():
        m = re.search(r'"\S+ (\S+) [^"]*" .* upstream=(.*?) upstream_status=', line)
        if m and m[1] == request_path:
            rows.append([a.strip() for a in m[2].split(",")])
    return rows


@pytest.fixture(scope="module")
def references(topology):
    """Each clip animated once, straight from the first replica (not through the balancer)."""
    with httpx.Client() as client:
        out = {}
        for clip in CLIPS:
            r = animate(client, topology.replicas[0].base, clip)
            assert r.status_code == 200, r.text
            out[clip[0]] = essence(r)
        return out


# --- REST -------------------------------------------------------------------------------------------------------


def test_rest_through_the_balancer_reaches_both_replicas_with_the_same_results(topology, references):
    before = [animate_count(r) for r in topology.replicas]
    n = 2 * len(CLIPS)
    with httpx.Client() as client:  # one keep-alive connection to nginx: balancing is per request, not connection
        for i in range(n):
            clip = CLIPS[i % len(CLIPS)]
            r = animate(client, topology.http, clip, **{"X-Request-ID": f"through-nginx-{i}"})
            assert r.status_code == 200, r.text
            assert r.headers["x-request-id"] == f"through-nginx-{i}"  # the client's ID reaches the replica and back
            assert r.headers["x-frame-count"] == str(round(clip[2] * 25))
            assert essence(r) == references[clip[0]]
    served = [animate_count(r) - b for r, b in zip(topology.replicas, before, strict=True)]
    assert sum(served) == n and min(served) >= 1, f"requests per replica: {served}"


def test_client_errors_pass_through_once_and_are_not_retried(topology):
    before = sum(animate_count(r, "415") for r in topology.replicas)
    r = httpx.post(f"{topology.http}/v1/animate", files={"audio": ("x.wav", b"not audio", "audio/wav")}, timeout=30)
    assert r.status_code == 415 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["status"] == 415
    assert sum(animate_count(r, "415") for r in topology.replicas) == before + 1  # one replica saw it, once


def test_the_balancer_keeps_metrics_private_and_passes_health(topology):
    assert httpx.get(f"{topology.http}/metrics", timeout=10).status_code == 404  # Prometheus scrapes each replica
    ready = httpx.get(f"{topology.http}/readyz", timeout=10)
    assert ready.status_code == 200 and ready.json()["status"] == "ready"


# --- gRPC -------------------------------------------------------------------------------------------------------


def grpc_animate(target: str, clip):
    import grpc

    from speechmesh.server.proto import load

    pb2, pb2_grpc = load()
    path, text, _ = clip
    with grpc.insecure_channel(target) as channel:
        stub = pb2_grpc.AnimatorStub(channel)
        return stub.Animate(
            pb2.AnimateRequest(audio=path.read_bytes(), text=text, content=pb2.CONTENT_WEIGHTS), timeout=120
        )


def grpc_health(target: str) -> int:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(target) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10).status


def weights_of(response) -> np.ndarray:
    w = response.weights
    return np.frombuffer(w.data, dtype="<f4").reshape(tuple(w.shape))


def test_grpc_through_the_balancer_reaches_both_replicas(topology, references):
    from grpc_health.v1 import health_pb2

    assert grpc_health(topology.grpc) == health_pb2.HealthCheckResponse.SERVING
    for clip in CLIPS[:2] * 2:
        response = grpc_animate(topology.grpc, clip)
        ref = references[clip[0]]
        assert response.info.frame_count == ref["frame_count"]
        assert list(response.info.blendshape_names) == ref["names"]
        np.testing.assert_allclose(weights_of(response), np.array(ref["weights"]), atol=1e-4)  # JSON rounds
    tried = upstreams_of(topology.access_log, "/speechmesh.v1.Animator/Animate")
    expected = {f"127.0.0.1:{r.grpc_port}" for r in topology.replicas}
    assert {row[-1] for row in tried} == expected, f"gRPC calls went to {tried}"


# --- a replica dies ---------------------------------------------------------------------------------------------


def in_flight(replica: Replica) -> int:
    with contextlib.suppress(httpx.TransportError, KeyError, json.JSONDecodeError):
        return sum(httpx.get(f"{replica.base}/readyz", timeout=5).json()["pool"].values())
    return 0


def test_a_replica_killed_mid_run_loses_no_request(topology, references):
    victim, survivor = topology.replicas
    stop = threading.Event()
    results: list[tuple[Path, int, dict | str]] = []
    lock = threading.Lock()

    def client(offset: int) -> None:
        with httpx.Client() as c:
            k = offset
            while not stop.is_set():
                clip = CLIPS[k % len(CLIPS)]
                k += 1
                try:
                    r = animate(c, topology.http, clip)
                    outcome = (clip[0], r.status_code, essence(r) if r.status_code == 200 else r.text)
                except httpx.HTTPError as exc:  # the balancer itself failed the client: a lost request
                    outcome = (clip[0], -1, repr(exc))
                with lock:
                    results.append(outcome)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    try:
        end = time.monotonic() + 60
        while in_flight(victim) == 0:  # kill it while it holds a request that nginx has already sent it
            assert time.monotonic() < end, "the victim never received a request"
            time.sleep(0.01)
        victim.proc.send_signal(signal.SIGKILL)
        victim.proc.wait(10)
        with lock:
            at_kill = len(results)
        while len(results) < at_kill + 6:
            assert time.monotonic() < end + 60, f"requests stopped flowing after the kill: {len(results)} done"
            time.sleep(0.05)
    finally:
        stop.set()
        for t in threads:
            t.join(150)

    failed = [(p.name, status, str(body)[:300]) for p, status, body in results if status != 200]
    assert not failed, f"requests failed when a replica died: {failed}"
    for path, _, body in results:
        assert body == references[path], f"{path.name}: a different result after the kill"
    # nginx really did move a cut-off request: some request tried the victim first and the survivor next
    retried = [row for row in upstreams_of(topology.access_log, "/v1/animate") if len(row) > 1]
    assert any(row[0] == victim.address and row[-1] == survivor.address for row in retried), retried
    assert httpx.get(f"{topology.http}/readyz", timeout=10).status_code == 200


def test_grpc_routes_around_the_dead_replica(topology, references):
    from grpc_health.v1 import health_pb2

    victim = topology.replicas[0]
    assert victim.proc.poll() is not None, "runs after the kill"
    for clip in CLIPS[:2] * 2:  # round robin sends every other call to the dead address first
        assert grpc_health(topology.grpc) == health_pb2.HealthCheckResponse.SERVING
        response = grpc_animate(topology.grpc, clip)
        assert response.info.frame_count == references[clip[0]]["frame_count"]
