"""The worker pool: batching parity, concurrency, backpressure, deadlines, drops and graceful close."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx2 as httpx
import numpy as np
import pytest
from starlette.testclient import TestClient

from speechmesh.exporters.arrays import decode_npy
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings
from speechmesh.server.app import create_app
from speechmesh.server.pool import PoolClosedError, PoolSettings, QueueFullError, RequestTimeoutError, WorkerPool
from test_server_support import STYLES, server_settings, shared_model_dir, speech_clips

CLIPS = speech_clips()
NO_MODEL = Path("/nonexistent/speechmesh-no-model")  # procedural only, and nothing to load
SHORT = CLIPS[:4]  # 1.1 to 3.0 s


@pytest.fixture(scope="module")
def reference() -> Pipeline:
    """The unbatched, in-process pipeline every pooled result must equal."""
    return Pipeline(PipelineSettings(model_dir=shared_model_dir()))


def request_for(clip, style: str | None = None, **kw) -> AnimateRequest:
    path, text, _ = clip
    return AnimateRequest(audio=path.read_bytes(), text=text, style=style, **kw)


def thread_pool(**kw) -> WorkerPool:
    settings = PoolSettings(**{"workers": 2, "prepare_mode": "thread", "warmup": False, **kw})
    pool = WorkerPool(PipelineSettings(model_dir=shared_model_dir()), settings)
    pool.start()
    return pool


# --- batching ---------------------------------------------------------------------------------------------------


def test_a_batch_of_different_lengths_equals_each_request_alone(reference):
    # padding allowed: 1.1 to 3.3 s in one batch; it closes when full, not after the wait
    pool = thread_pool(max_batch_size=4, max_batch_wait=5.0, max_batch_padding=1.0)
    try:
        requests = [request_for(c, STYLES[i % 2]) for i, c in enumerate(SHORT)]

        async def all_at_once():
            return await asyncio.gather(*(pool.submit(r) for r in requests))

        results = asyncio.run(all_at_once())
        assert pool.stats.batch_sizes == {4: 1}
        for request, animation in zip(requests, results, strict=True):
            alone = reference.run(request)
            assert animation.weights.shape == alone.weights.shape
            assert np.abs(animation.weights - alone.weights).max() <= 1e-5
            assert animation.metadata["timings"]["batch_size"] == 4
    finally:
        pool.close()


def test_a_lone_request_does_not_wait_for_a_batch_nothing_could_join():
    pool = thread_pool(max_batch_wait=5.0)
    try:
        path, text, _ = SHORT[0]
        animation = pool.run(AnimateRequest(audio=path.read_bytes(), text=text), timeout=60)
        assert animation.metadata["timings"]["batch_wait"] < 0.5  # not the 5 s a batch may wait for company
        assert pool.stats.batch_sizes == {1: 1}
    finally:
        pool.close()


def test_sixteen_simultaneous_http_requests_batch_and_equal_their_sequential_runs(reference):
    """The default configuration: preprocessing in worker processes, the model batched in this one."""
    settings = server_settings(prepare_mode="process", max_batch_size=8, max_batch_wait=0.25)
    cases = [(clip, style) for clip in SHORT for style in STYLES]  # 8 distinct requests, each sent twice
    with TestClient(create_app(settings)) as client:

        def call(case):
            (path, text, _), style = case
            r = client.post("/v1/animate", files={"audio": (path.name, path.read_bytes())},
                            data={"text": text, "style": style, "format": "npy", "content": "weights"})  # fmt: skip
            assert r.status_code == 200, r.text
            return decode_npy(r.content)

        with ThreadPoolExecutor(16) as ex:
            results = list(ex.map(call, cases * 2))
        stats = client.app.state.pool.stats
    assert stats.completed == 16 and stats.batched_items == 16
    assert stats.mean_batch_size > 1, stats.batch_sizes
    for (clip, style), first, second in zip(cases, results[:8], results[8:], strict=True):
        sequential = reference.run(request_for(clip, style)).weights
        for weights in (first, second):
            assert weights.shape == sequential.shape
            assert np.abs(weights - sequential).max() <= 1e-5


def test_preprocessing_processes_and_the_server_hold_torch_and_blas_to_one_thread_each():
    """Idle OpenBLAS threads busy-wait after every call: unheld, one request at a time kept 1.7 cores busy.

    The server's own process is checked in a fresh interpreter, as `speechmesh serve` starts: this one's libraries
    have been through every earlier test's pools."""
    import json
    import subprocess
    import sys

    import torch
    from threadpoolctl import threadpool_info

    def blas_threads(info: list[dict]) -> set[int]:
        return {lib["num_threads"] for lib in info if lib["user_api"] == "blas"}

    pool = WorkerPool(PipelineSettings(model_dir=shared_model_dir()),
                      PoolSettings(workers=1, prepare_mode="process", warmup=False))  # fmt: skip
    pool.start()
    try:
        path, text, _ = SHORT[0]
        pool.run(AnimateRequest(audio=path.read_bytes(), text=text), timeout=60)  # loads what a request needs
        in_worker = pool._executor.submit(threadpool_info).result()
        assert blas_threads(in_worker) == {1}, in_worker
        assert pool._executor.submit(torch.get_num_threads).result() == 1
    finally:
        pool.close()

    script = f"""
import json, torch
from threadpoolctl import threadpool_info
from speechmesh.pipeline import AnimateRequest, PipelineSettings
from speechmesh.server.pool import PoolSettings, WorkerPool
blas = lambda: sorted({{lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}})
before = (torch.get_num_threads(), blas())
pool = WorkerPool(PipelineSettings(model_dir={str(shared_model_dir())!r}), PoolSettings(workers=1, prepare_mode="thread"))
pool.start()
pool.run(AnimateRequest(audio=open({str(path)!r}, "rb").read(), text={text!r}), timeout=60)
held = (torch.get_num_threads(), blas())
pool.close()
print(json.dumps({{"before": before, "held": held, "after": (torch.get_num_threads(), blas())}}))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen["held"] == [1, [1]], seen
    assert seen["after"] == seen["before"], seen  # given back: the process may train or export next


# --- backpressure, deadlines, drops -------------------------------------------------------------------------------


def test_a_full_queue_refuses_with_retry_after():
    pool = thread_pool(queue_length=2, workers=1)
    try:

        async def burst():
            return await asyncio.gather(*(pool.submit(request_for(SHORT[0])) for _ in range(4)),
                                        return_exceptions=True)  # fmt: skip

        results = asyncio.run(burst())
        refused = [r for r in results if isinstance(r, QueueFullError)]
        assert len(refused) == 2 and all(r.retry_after >= 1 for r in refused)
        assert "retry in" in refused[0].detail
        assert sum(1 for r in results if not isinstance(r, Exception)) == 2
        assert pool.stats.rejected == 2
    finally:
        pool.close()


def test_http_503_with_retry_after_when_the_queue_is_full():
    app = create_app(server_settings(model_dir=NO_MODEL, backend="procedural", queue_length=1, workers=1))
    path, text, _ = SHORT[1]

    async def three_at_once():
        pool = app.state.pool
        await asyncio.to_thread(pool.start)
        try:
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://127.0.0.1") as c:
                return await asyncio.gather(*(c.post("/v1/animate", files={"audio": path.read_bytes()},
                                                     data={"text": text, "format": "json"}) for _ in range(3)))  # fmt: skip
        finally:
            await pool.aclose()

    responses = asyncio.run(three_at_once())
    assert sorted(r.status_code for r in responses) == [200, 503, 503]
    busy = next(r for r in responses if r.status_code == 503)
    assert busy.headers["content-type"] == "application/problem+json" and busy.json()["kind"] == "queue-full"
    assert int(busy.headers["retry-after"]) >= 1


def test_a_deadline_gives_504_and_the_work_is_dropped():
    app = create_app(server_settings(model_dir=NO_MODEL, backend="procedural", request_timeout=0.001))
    path, text, _ = SHORT[0]
    with TestClient(app) as client:
        r = client.post("/v1/animate", files={"audio": path.read_bytes()}, data={"text": text})
        assert r.status_code == 504 and r.json()["kind"] == "timeout"
        assert "deadline" in r.json()["detail"]
        stats = app.state.pool.stats
        end = time.monotonic() + 30
        while not stats.skipped and time.monotonic() < end:  # its preprocessing finishes, then it goes no further
            time.sleep(0.02)
        assert stats.dropped == {"timeout": 1} and stats.completed == 0
        assert sum(stats.skipped.values()) == 1
        assert 'speechmesh_dropped_requests_total{reason="timeout"} 1.0' in client.get("/metrics").text


def test_queued_work_of_a_request_that_timed_out_or_was_cancelled_never_runs():
    pool = thread_pool(workers=1)
    try:

        async def scenario():
            first = asyncio.ensure_future(pool.submit(request_for(CLIPS[-1])))  # occupies the only worker
            late = asyncio.ensure_future(pool.submit(request_for(SHORT[0]), deadline=time.monotonic() + 0.05))
            cancelled = [asyncio.ensure_future(pool.submit(request_for(c))) for c in SHORT[1:]]
            while pool.depths()["prepare_queue"] < 4:
                await asyncio.sleep(0.001)
            for task in cancelled:
                task.cancel()
            with pytest.raises(RequestTimeoutError):
                await late
            return await first

        animation = asyncio.run(scenario())
        assert animation.n_frames == round(CLIPS[-1][2] * 25)
        stats = pool.stats
        assert stats.dropped == {"timeout": 1, "cancelled": 3}
        assert stats.prepared == 1 and stats.skipped["prepare"] == 4
        assert pool.depths()["pending"] == 0
    finally:
        pool.close()


def test_close_finishes_in_flight_requests_then_refuses_new_ones():
    pool = thread_pool()
    futures = [pool.submit_future(request_for(c)) for c in SHORT]
    blocking: list = []
    t = threading.Thread(target=lambda: blocking.append(pool.run(request_for(SHORT[0]), timeout=60)))
    t.start()
    while pool.depths()["pending"] < len(futures) + 1:
        time.sleep(0.001)
    pool.close(timeout=60)
    t.join()
    assert all(f.result().n_frames > 0 for f in futures) and blocking[0].n_frames > 0
    with pytest.raises(PoolClosedError):
        pool.submit_future(request_for(SHORT[0]))
    assert not pool.ready


def test_a_closed_pool_starts_again_for_a_second_lifespan():
    app = create_app(server_settings(model_dir=NO_MODEL))
    clip = SHORT[0]
    for _ in range(2):  # e.g. a schema loader's lifespan, then the server's own
        with TestClient(app) as client:
            response = client.post("/v1/animate", data={"text": clip[1], "format": "json", "backend": "procedural"},
                                   files={"audio": (clip[0].name, clip[0].read_bytes(), "audio/wav")})  # fmt: skip
            assert response.status_code == 200, response.text


def test_pool_errors_carry_statuses_for_both_front_ends():
    assert (QueueFullError("x").http_status, QueueFullError("x").grpc_code) == (503, "RESOURCE_EXHAUSTED")
    assert (RequestTimeoutError("x").http_status, RequestTimeoutError("x").grpc_code) == (504, "DEADLINE_EXCEEDED")
    assert (PoolClosedError("x").http_status, PoolClosedError("x").grpc_code) == (503, "UNAVAILABLE")


def test_batches_group_requests_of_similar_length():
    from speechmesh.server.pool import pick_batch

    # the oldest (index 0) always goes; the others join nearest its length first, while padding stays ≤ 20 %
    assert pick_batch([100, 30, 95, 110, 102], 8, 0.2) == [0, 2, 3, 4]
    assert pick_batch([100, 30, 95, 110, 102], 2, 0.2) == [0, 4]
    assert pick_batch([30, 100, 95], 8, 0.2) == [0]
    assert pick_batch([30, 100, 95], 8, 1.0) == [0, 1, 2]  # padding is free: one batch
    assert pick_batch([50], 8, 0.0) == [0]
    lengths = [27, 70, 75, 82, 133, 150, 165, 177]
    for size in (2, 4, 8):
        picked = pick_batch(lengths, size, 0.2)
        real = sum(lengths[i] for i in picked)
        assert picked[0] == 0 and len(picked) <= size
        assert 1 - real / (len(picked) * max(lengths[i] for i in picked)) <= 0.2
