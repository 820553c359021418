"""Faults, for real: a preprocessing process killed (SIGKILL) mid-request or while idle, a request past its
deadline, and shutdown while requests are in flight, through the HTTP app over a process-mode worker pool."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
from starlette.testclient import TestClient

from speechmesh.pipeline import AnimateRequest
from speechmesh.server.app import create_app
from speechmesh.server.pool import RequestTimeoutError
from test_server_support import server_settings, speech_clips

CLIPS = speech_clips()
SHORT, LONGEST = CLIPS[0], CLIPS[-1]


@pytest.fixture(scope="module")
def served():
    """One preprocessing process, so a request held by it is the only one and a kill hits exactly that one."""
    app = create_app(server_settings(prepare_mode="process", workers=1, warmup=False, max_batch_wait=0.0))
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client, app.state.pool


@pytest.fixture(scope="module")
def long_clip(tmp_path_factory):
    """About 28 s of real speech (the longest clip four times) and its transcript: well over a second of
    preprocessing, so a kill 0.2 s after it starts lands inside it."""
    import numpy as np
    import soundfile as sf

    path, text, duration = LONGEST
    samples, rate = sf.read(path)
    out = tmp_path_factory.mktemp("long") / "long.wav"
    sf.write(out, np.tile(samples, 4), rate)
    return out, " ".join([text] * 4), 4 * duration


def post(client, clip, **data):
    path, text, _ = clip
    return client.post("/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                       data={"text": text, "format": "json", "content": "weights", **data})  # fmt: skip


def wait_until(predicate, seconds: float = 60) -> None:
    end = time.monotonic() + seconds
    while not predicate():
        assert time.monotonic() < end, "timed out waiting"
        time.sleep(0.01)


def kill_while_preparing(pool, crashes: int) -> int:
    """SIGKILL the one preprocessing process inside an alignment, once the pool has seen ``crashes`` crashes."""
    wait_until(lambda: pool.stats.crashes == crashes and pool.depths()["preparing"] == 1 and pool.worker_pids())
    time.sleep(0.2)  # inside the alignment
    [pid] = pool.worker_pids()
    os.kill(pid, signal.SIGKILL)
    return pid


def test_a_request_held_by_a_worker_killed_mid_request_runs_again_on_a_new_one(served, long_clip):
    client, pool = served
    assert post(client, SHORT).status_code == 200  # the process is up and warm
    crashes = pool.stats.crashes
    result: list = []
    t = threading.Thread(target=lambda: result.append(post(client, long_clip)))
    t.start()
    pid = kill_while_preparing(pool, crashes)
    t.join(timeout=60)
    r = result[0]
    assert r.status_code == 200, r.text
    assert r.json()["frame_count"] == round(long_clip[2] * 25) and len(r.json()["words"]) > 40
    assert pool.stats.crashes == crashes + 1
    assert pool.worker_pids() and pid not in pool.worker_pids()
    assert pool.depths() == {"prepare_queue": 0, "preparing": 0, "batch_queue": 0, "pending": 0}


def test_a_request_held_through_two_worker_deaths_fails_fast_with_503_and_the_pool_serves_on(served, long_clip):
    client, pool = served
    assert post(client, SHORT).status_code == 200
    crashes = pool.stats.crashes
    result: list = []
    t = threading.Thread(target=lambda: result.append(post(client, long_clip)))
    t.start()
    kill_while_preparing(pool, crashes)
    kill_while_preparing(pool, crashes + 1)  # the same request, run again on the new process
    killed = time.monotonic()
    t.join(timeout=60)
    r = result[0]
    assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["kind"] == "worker-crashed" and "send the request again" in r.json()["detail"]
    assert int(r.headers["retry-after"]) >= 1
    assert time.monotonic() - killed < 30  # failed when the process died, not at the 60 s deadline
    assert pool.stats.crashes == crashes + 2
    ok = post(client, SHORT)
    assert ok.status_code == 200 and ok.json()["frame_count"] == round(SHORT[2] * 25)
    assert pool.depths() == {"prepare_queue": 0, "preparing": 0, "batch_queue": 0, "pending": 0}


def test_the_requests_a_death_caught_rerun_one_at_a_time_so_a_second_death_fails_only_its_own(long_clip):
    """Two processes, each holding a long request, and one is killed: both requests run again, alone. Killing the
    process of the first rerun fails that request only; the other still succeeds."""
    app = create_app(server_settings(prepare_mode="process", workers=2, warmup=False, max_batch_wait=0.0))
    with TestClient(app, raise_server_exceptions=False) as client:
        pool = app.state.pool
        results: list = []
        threads = [threading.Thread(target=lambda: results.append(post(client, long_clip))) for _ in range(2)]
        for t in threads:
            t.start()
        wait_until(lambda: pool.depths()["preparing"] == 2 and len(pool.worker_pids()) == 2)
        time.sleep(0.2)  # inside both alignments
        os.kill(pool.worker_pids()[0], signal.SIGKILL)  # the whole process pool breaks: both requests are caught
        # the first rerun, alone on the new processes
        wait_until(lambda: pool.stats.crashes == 1 and pool.depths()["preparing"] == 1 and pool.worker_pids())
        assert pool.depths()["prepare_queue"] == 1  # the other rerun waits rather than run beside it
        time.sleep(0.2)
        for pid in pool.worker_pids():
            os.kill(pid, signal.SIGKILL)
        for t in threads:
            t.join(timeout=120)
        assert sorted(r.status_code for r in results) == [200, 503], [r.text for r in results]
        failed = next(r for r in results if r.status_code == 503)
        assert failed.json()["kind"] == "worker-crashed" and "died twice" in failed.json()["detail"]
        assert pool.stats.crashes == 2
        assert post(client, SHORT).status_code == 200
        assert pool.depths() == {"prepare_queue": 0, "preparing": 0, "batch_queue": 0, "pending": 0}


def test_a_worker_that_dies_while_idle_is_replaced_before_the_next_request(served):
    client, pool = served
    [pid] = pool.worker_pids()
    os.kill(pid, signal.SIGKILL)
    wait_until(lambda: pid not in pool.worker_pids())
    r = post(client, SHORT)  # reaches a new process instead of failing on the broken pool
    assert r.status_code == 200 and r.json()["frame_count"] == round(SHORT[2] * 25)
    glb = client.post("/v1/animate", files={"audio": ("a.wav", SHORT[0].read_bytes(), "audio/wav")},
                      data={"text": SHORT[1], "format": "glb"})  # fmt: skip
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"  # encoding runs on the new processes too
    # the same after a death while idle, when the next call is an encode (weights-free glb goes to a process)
    [pid] = pool.worker_pids()
    os.kill(pid, signal.SIGKILL)
    wait_until(lambda: pid not in pool.worker_pids())
    glb = client.post("/v1/animate", files={"audio": ("a.wav", SHORT[0].read_bytes(), "audio/wav")},
                      data={"text": SHORT[1], "format": "glb"})  # fmt: skip
    assert glb.status_code in (200, 503), glb.text
    assert post(client, SHORT).status_code == 200


def test_a_request_past_its_deadline_releases_its_place_and_its_worker(served):
    _, pool = served
    path, text, _ = LONGEST
    skipped = pool.stats.skipped["model"]
    with pytest.raises(RequestTimeoutError, match="deadline"):
        # 50 ms: far less than preparing 7 s of speech takes (its alignment alone is ~0.25 s on a fast core)
        pool.run(AnimateRequest(audio=path.read_bytes(), text=text), timeout=0.05)
    assert pool.depths()["pending"] == 0  # its place in the queue is free at once
    wait_until(lambda: pool.depths() == {"prepare_queue": 0, "preparing": 0, "batch_queue": 0, "pending": 0})
    wait_until(lambda: pool.stats.skipped["model"] == skipped + 1)  # its prepared features never reached the model
    assert pool.stats.dropped["timeout"] >= 1


def test_an_avatar_is_encoded_on_a_worker_process(served):
    """The default head's glb sent back as an avatar: encoded on the process (which has the template already)."""
    from speechmesh.exporters.glb import read_glb

    client, _ = served
    path, text, _ = SHORT
    audio = (path.name, path.read_bytes(), "audio/wav")
    head = client.post(
        "/v1/animate", files={"audio": audio}, data={"text": text, "format": "glb", "content": "weights"}
    )
    assert head.status_code == 200, head.text
    r = client.post("/v1/animate", files={"audio": audio, "avatar": ("head.glb", head.content, "model/gltf-binary")},
                    data={"text": text, "format": "glb"})  # fmt: skip
    assert r.status_code == 200, r.text
    assert [a["name"] for a in read_glb(r.content)[0]["animations"]] == ["speech", "speechmesh"]
    assert r.headers["x-avatar-unmatched"] == "[]"


def test_shutdown_finishes_in_flight_requests_and_refuses_new_ones(served):
    """Runs last: it closes the pool (as the app's lifespan does on SIGTERM)."""
    client, pool = served
    results: list = []
    threads = [threading.Thread(target=lambda: results.append(post(client, CLIPS[1]))) for _ in range(2)]
    for t in threads:
        t.start()
    wait_until(lambda: pool.depths()["pending"] == 2)
    closer = threading.Thread(target=pool.close, args=(60,))
    closer.start()
    wait_until(lambda: pool._closed)
    refused = post(client, SHORT)
    assert refused.status_code == 503 and refused.json()["kind"] == "shutting-down"
    for t in threads:
        t.join(timeout=60)
    closer.join(timeout=60)
    assert sorted(r.status_code for r in results) == [200, 200]
    assert pool.depths()["pending"] == 0
