"""A real `speechmesh serve` on loopback under hostile clients: stalled and trickled bodies, unfinished headers, idle
keep-alive connections, huge headers (raw sockets), API keys from a file, CORS, and JSON logs without secrets."""

from __future__ import annotations

import json
import os
import socket
import time
import uuid

import httpx2 as httpx
import pytest

from test_server_support import free_port, shared_model_dir, speech_clips, start_serve, stop_serve

CLIPS = speech_clips()
KEY = "k3y-" + uuid.uuid4().hex  # the second key of the file; a log that holds it leaks it
BODY_TIMEOUT, HEAD_TIMEOUT, IDLE_TIMEOUT, REQUEST_TIMEOUT, MAX_TEXT = 1.0, 1.5, 1.0, 6.0, 120
ALLOWED = "https://app.example"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("reliability")
    keys = root / "keys.txt"
    keys.write_text(f"# service keys, one a line\nfirst-key-{uuid.uuid4().hex}\n\n{KEY}\n")
    port = free_port()
    env = {**os.environ, "SPEECHMESH_API_KEYS_FILE": str(keys), "SPEECHMESH_CORS_ORIGINS": ALLOWED,
           "SPEECHMESH_BODY_TIMEOUT_SECONDS": str(BODY_TIMEOUT), "SPEECHMESH_HEAD_TIMEOUT_SECONDS": str(HEAD_TIMEOUT),
           "SPEECHMESH_IDLE_TIMEOUT_SECONDS": str(IDLE_TIMEOUT), "SPEECHMESH_REQUEST_TIMEOUT": str(REQUEST_TIMEOUT),
           "SPEECHMESH_MAX_TEXT_CHARS": str(MAX_TEXT), "SPEECHMESH_GRPC_PORT": "0"}  # fmt: skip
    for name in ("SPEECHMESH_API_KEYS", "SPEECHMESH_LOG_FORMAT"):
        env.pop(name, None)  # serve's own default: JSON logs
    log_path = root / "server.log"
    try:
        proc, base = start_serve(["--port", str(port), "--model-dir", str(shared_model_dir()), "--workers", "1",
                                  "--prepare-mode", "thread"], log_path, env=env, timeout=120)  # fmt: skip
    except RuntimeError as exc:
        pytest.fail(str(exc))
    yield port, base, log_path
    stop_serve(proc, 30)


def auth(key: str = KEY) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def read_response(sock: socket.socket, seconds: float = 15) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and how long that took."""
    sock.settimeout(seconds)
    started, data = time.monotonic(), b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except ConnectionResetError:  # the server closed with our unread bytes in its buffer; what came before counts
        pass
    return data, time.monotonic() - started


def problem_of(raw: bytes) -> tuple[int, dict]:
    head, _, body = raw.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    assert b"application/problem+json" in head.lower(), head
    return status, json.loads(body)


def multipart(text: str, audio: bytes) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    body = (f'--{boundary}\r\nContent-Disposition: form-data; name="text"\r\n\r\n{text}\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="format"\r\n\r\njson\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="content"\r\n\r\nweights\r\n'
            f'--{boundary}\r\nContent-Disposition: form-data; name="audio"; filename="a.wav"\r\n'
            "Content-Type: audio/wav\r\n\r\n").encode() + audio + f"\r\n--{boundary}--\r\n".encode()  # fmt: skip
    return body, f"multipart/form-data; boundary={boundary}"


def post_head(port: int, body: bytes, ctype: str) -> bytes:
    return (f"POST /v1/animate HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: Bearer {KEY}\r\n"
            f"Content-Type: {ctype}\r\nContent-Length: {len(body)}\r\n\r\n").encode()  # fmt: skip


def pending(base: str) -> int:
    return httpx.get(f"{base}/readyz", timeout=5).json()["pool"]["pending"]


# --- slow clients -----------------------------------------------------------------------------------------------


def test_a_client_that_stalls_mid_body_gets_408_and_the_connection_is_freed(server):
    port, base, _ = server
    path, text, _ = CLIPS[0]
    body, ctype = multipart(text, path.read_bytes())
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(post_head(port, body, ctype) + body[: len(body) // 2])  # then nothing
        raw, waited = read_response(sock)
    status, problem = problem_of(raw)
    assert status == 408 and problem["kind"] == "request-timeout"
    assert "stopped arriving" in problem["detail"] and problem["request_id"]
    assert waited < BODY_TIMEOUT + 10  # answered and closed, not held until the client gives up
    assert pending(base) == 0  # it never reached the worker pool


def test_a_client_that_trickles_its_body_is_cut_off_at_the_request_timeout(server):
    port, _, _ = server
    path, text, _ = CLIPS[-1]
    body, ctype = multipart(text, path.read_bytes())
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(post_head(port, body, ctype))
        started = time.monotonic()
        sock.setblocking(False)
        answer = b""
        for i in range(0, len(body), 64):  # 64 bytes every 0.25 s: each chunk in time, the whole far too slow
            try:
                sock.sendall(body[i : i + 64])
                answer += sock.recv(65536)
            except BlockingIOError:
                pass
            except (BrokenPipeError, ConnectionResetError):
                break
            if answer or time.monotonic() - started > REQUEST_TIMEOUT + 20:
                break
            time.sleep(0.25)
        sock.setblocking(True)
        raw = answer + read_response(sock)[0]
    status, problem = problem_of(raw)
    assert status == 408 and problem["kind"] == "request-timeout"
    assert time.monotonic() - started < REQUEST_TIMEOUT + 20


def test_a_client_that_never_finishes_its_headers_gets_408_and_is_closed(server):
    port, _, _ = server
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(f"POST /v1/animate HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: multi".encode())
        raw, waited = read_response(sock)
    status, problem = problem_of(raw)
    assert status == 408 and "headers did not arrive" in problem["detail"]
    assert HEAD_TIMEOUT - 0.5 < waited < HEAD_TIMEOUT + 10


def test_an_idle_keep_alive_connection_is_closed(server):
    port, _, _ = server
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        raw, waited = read_response(sock)  # the answer, then the server closes the idle connection
    assert raw.startswith(b"HTTP/1.1 200") and b'"status":"ok"' in raw
    assert waited < IDLE_TIMEOUT + 10


def test_headers_beyond_the_servers_limit_get_a_4xx_not_a_hang(server):
    port, _, _ = server
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(f"GET /v1/styles HTTP/1.1\r\nHost: x\r\nX-Pad: {'a' * 40_000}\r\n\r\n".encode())
        raw, waited = read_response(sock)
    assert 400 <= int(raw.split(b" ", 2)[1]) < 500 and waited < 10  # uvicorn's own 400, then it closes


# --- limits -----------------------------------------------------------------------------------------------------


def test_a_transcript_over_max_text_chars_is_400_invalid_text(server):
    _, base, _ = server
    path, _, _ = CLIPS[0]
    r = httpx.post(f"{base}/v1/animate", headers=auth(), files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                   data={"text": "ten of clubs " * 20}, timeout=60)  # fmt: skip
    assert r.status_code == 400 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["kind"] == "invalid-text"
    assert f"limit of {MAX_TEXT}" in r.json()["detail"] and "260 characters" in r.json()["detail"]


# --- access -----------------------------------------------------------------------------------------------------


def test_api_keys_from_a_file_on_every_route_but_health(server):
    _, base, _ = server
    for route in ("/healthz", "/readyz"):
        assert httpx.get(base + route, timeout=5).status_code == 200
    for route in ("/v1/styles", "/v1/model", "/metrics", "/openapi.json", "/problems/timeout"):
        r = httpx.get(base + route, timeout=5)
        assert r.status_code == 401 and r.json()["kind"] == "unauthorized", route
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert httpx.get(f"{base}/v1/styles", headers=auth(KEY[:-1]), timeout=5).status_code == 401
    assert httpx.get(f"{base}/v1/styles", headers=auth(KEY + "x"), timeout=5).status_code == 401
    assert httpx.get(f"{base}/v1/styles", headers={"Authorization": KEY}, timeout=5).status_code == 401  # no scheme
    assert httpx.get(f"{base}/v1/styles", headers={"Authorization": "# service"}, timeout=5).status_code == 401
    r = httpx.get(f"{base}/v1/styles", headers=auth(), timeout=5)
    assert r.status_code == 200 and r.json()["styles"] == ["calm", "lively"]


def test_cors_answers_the_configured_origin_only(server):
    _, base, _ = server
    preflight = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization"}
    ok = httpx.options(f"{base}/v1/animate", headers={"Origin": ALLOWED, **preflight}, timeout=5)
    assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == ALLOWED
    bad = httpx.options(f"{base}/v1/animate", headers={"Origin": "https://evil.example", **preflight}, timeout=5)
    assert bad.status_code == 400 and "access-control-allow-origin" not in bad.headers
    simple = httpx.get(f"{base}/v1/styles", headers={"Origin": "https://evil.example", **auth()}, timeout=5)
    assert simple.status_code == 200 and "access-control-allow-origin" not in simple.headers


def test_json_logs_name_the_request_id_but_never_the_key_or_the_transcript(server):
    _, base, log_path = server
    path, _, _ = CLIPS[0]
    marker = "zebrafinch" + uuid.uuid4().hex[:8]  # a transcript word that must not be logged
    request_id = "rel-" + uuid.uuid4().hex[:12]
    r = httpx.post(f"{base}/v1/animate", headers={**auth(), "X-Request-ID": request_id},
                   files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                   data={"text": f"ten of {marker}", "format": "json", "content": "weights"}, timeout=60)  # fmt: skip
    assert r.status_code == 200 and r.headers["x-request-id"] == request_id
    httpx.get(f"{base}/v1/styles", headers=auth("wrong-" + KEY), timeout=5)  # a rejected key is not logged either
    time.sleep(0.5)
    text = log_path.read_text()
    lines = [json.loads(line) for line in text.splitlines() if line.startswith("{")]
    assert len(lines) >= 5 and all({"time", "level", "logger", "message"} <= set(d) for d in lines)
    mine = [d for d in lines if d.get("request_id") == request_id]
    access = [d for d in mine if d["logger"] == "speechmesh.access"]
    assert len(access) == 1
    assert access[0]["route"] == "/v1/animate" and access[0]["status"] == 200 and access[0]["duration_ms"] > 0
    assert KEY not in text and marker not in text
    rejected = [d for d in lines if d["logger"] == "speechmesh.access" and d["status"] == 401]
    assert rejected and all(d["route"] for d in rejected)
