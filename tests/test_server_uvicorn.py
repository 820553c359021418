"""`speechmesh serve` as a real uvicorn process on 127.0.0.1: requests over TCP, disconnects, graceful shutdown."""

from __future__ import annotations

import json
import signal
import socket
import threading
import time
import uuid

import httpx2 as httpx
import pytest

from test_server_support import free_port, shared_model_dir, speech_clips, start_serve

CLIPS = speech_clips()
LONGEST = CLIPS[-1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One preprocessing process (the default kind), so a second request waits in the queue behind the first."""
    port = free_port()
    log_path = tmp_path_factory.mktemp("serve") / "server.log"
    try:
        proc, base = start_serve(["--port", str(port), "--model-dir", str(shared_model_dir()), "--workers", "1",
                                  "--prepare-mode", "process", "--max-batch-wait", "0"], log_path)  # fmt: skip
    except RuntimeError as exc:
        pytest.fail(str(exc))
    log = log_path.open()
    yield proc, base, log
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    log.close()


def animate(base: str, clip, **data):
    path, text, _ = clip
    return httpx.post(f"{base}/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                      data={"text": text, **data}, timeout=120)  # fmt: skip


def pool_depths(base: str) -> dict:
    return httpx.get(f"{base}/readyz", timeout=5).json()["pool"]


def metric(base: str, line_start: str) -> float:
    for line in httpx.get(f"{base}/metrics", timeout=5).text.splitlines():
        if line.startswith(line_start + " "):
            return float(line.split()[-1])
    raise AssertionError(f"no metric {line_start}")


def wait_until(predicate, seconds: float = 60) -> None:
    end = time.monotonic() + seconds
    while not predicate():
        assert time.monotonic() < end, "timed out waiting"
        time.sleep(0.02)


def test_animate_over_tcp(server):
    _, base, _ = server
    r = animate(base, CLIPS[0], format="glb", content="all")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary" and r.content[:4] == b"glTF"
    assert r.headers["x-frame-count"] == str(round(CLIPS[0][2] * 25))
    assert json.loads(r.headers["x-words"])[0]["word"] == "ten"
    problem = httpx.post(f"{base}/v1/animate", files={"audio": b"not audio"}, timeout=30)
    assert problem.status_code == 415 and problem.headers["content-type"] == "application/problem+json"
    assert 'route="/v1/animate",status="200"' in httpx.get(f"{base}/metrics").text


def multipart_request(port: int, clip) -> bytes:
    path, text, _ = clip
    boundary = uuid.uuid4().hex
    body = (f'--{boundary}\r\nContent-Disposition: form-data; name="text"\r\n\r\n{text}\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="audio"; filename="{path.name}"\r\n'
            "Content-Type: audio/wav\r\n\r\n").encode() + path.read_bytes() + f"\r\n--{boundary}--\r\n".encode()  # fmt: skip
    head = (f"POST /v1/animate HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: multipart/form-data; "
            f"boundary={boundary}\r\nContent-Length: {len(body)}\r\n\r\n").encode()  # fmt: skip
    return head + body


def test_a_client_that_disconnects_has_its_queued_work_dropped(server):
    _, base, _ = server
    port = int(base.rsplit(":", 1)[1])
    dropped_before = metric(base, 'speechmesh_dropped_requests_total{reason="cancelled"}')
    skipped_before = metric(base, 'speechmesh_skipped_work_total{stage="prepare"}')
    first: list = []
    t = threading.Thread(target=lambda: first.append(animate(base, LONGEST, format="json", content="weights")))
    t.start()
    wait_until(lambda: pool_depths(base)["preparing"] == 1)  # the only worker is busy with the first request
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(multipart_request(port, CLIPS[1]))
        wait_until(lambda: pool_depths(base)["prepare_queue"] == 1)  # the second waits for the worker
    # the socket is closed: the server notices, drops the queued request, and never preprocesses it
    wait_until(lambda: metric(base, 'speechmesh_dropped_requests_total{reason="cancelled"}') == dropped_before + 1)
    t.join()
    assert first[0].status_code == 200
    wait_until(lambda: metric(base, 'speechmesh_skipped_work_total{stage="prepare"}') == skipped_before + 1)
    assert pool_depths(base)["pending"] == 0


def test_sigterm_finishes_in_flight_requests(server):
    """Runs last: it stops the server."""
    proc, base, log = server
    results: list = []
    threads = [threading.Thread(target=lambda: results.append(animate(base, LONGEST, format="json",
                                                                      content="weights"))) for _ in range(3)]  # fmt: skip
    for t in threads:
        t.start()
    wait_until(lambda: pool_depths(base)["pending"] == 3)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    with pytest.raises(httpx.TransportError):  # no longer accepting connections
        httpx.get(f"{base}/healthz", timeout=2)
    for t in threads:
        t.join(timeout=120)
    assert [r.status_code for r in results] == [200, 200, 200]
    assert all(json.loads(r.content)["frame_count"] == round(LONGEST[2] * 25) for r in results)
    # uvicorn re-raises the signal it handled once it has shut down, as process managers expect
    assert proc.wait(timeout=60) in (0, -signal.SIGTERM)
    log.seek(0)
    assert "Application shutdown complete" in log.read()
