"""The worker pool that every front end (REST now, gRPC later) submits to.

A request goes through the pipeline's three stages:

1. ``prepare`` (decode, mel, alignment or recognition, word vectors) on one of ``workers`` preprocessing workers,
   processes by default: preparation is mostly numpy and Python (alignment, the text model's tokens), and in
   threads the interpreter's lock would keep two preparations from running at once and stall the event loop
   meanwhile. Procedural requests also run their backend there; they have nothing to batch.
2. the model, on ``inference_workers`` threads, each with its own ONNX Runtime session: a dynamic batcher takes
   the prepared requests that are waiting, up to ``max_batch_size`` and at most ``max_batch_wait`` seconds after
   the oldest arrived, groups those of similar length (``pick_batch``) and runs them as one padded batch (the
   model masks the padding, so a batched result equals the unbatched one; tests/test_model.py).
3. ``finish`` (clip, blinks, the Animation), cheap, right after the batch.

``encode`` runs on the same preprocessing workers, so no CPU-heavy step runs in the caller's thread.

The pool holds at most ``queue_length`` requests; one more raises QueueFullError (HTTP 503 with Retry-After).
A request whose deadline passes raises RequestTimeoutError (504); a request that times out or is cancelled (the
client went away) is dropped from whatever queue it waits in, so no worker spends time on it. ``close`` stops
admitting requests and finishes those in flight.

The public API is thread-safe and loop-agnostic: ``await pool.submit(request, deadline)`` from any event loop,
``pool.run(request, timeout)`` from any thread, or ``pool.submit_future`` for a concurrent.futures.Future.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import multiprocessing
import os
import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, InvalidStateError, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, fields, replace
from functools import partial
from typing import Any, Literal

import numpy as np

from ..animation import Animation
from ..errors import SpeechmeshError
from ..exporters import Encoded, encode
from ..pipeline import AnimateRequest, Pipeline, PipelineSettings, Prepared

log = logging.getLogger("speechmesh.server")

# --- errors a front end maps to a status ----------------------------------------------------------------------


class QueueFullError(SpeechmeshError):
    http_status = 503
    grpc_code = "RESOURCE_EXHAUSTED"
    kind = "queue-full"

    def __init__(self, detail: str, retry_after: int = 1) -> None:
        super().__init__(detail)
        self.retry_after = retry_after


class RequestTimeoutError(SpeechmeshError):
    http_status = 504
    grpc_code = "DEADLINE_EXCEEDED"
    kind = "timeout"


class PoolClosedError(SpeechmeshError):
    http_status = 503
    grpc_code = "UNAVAILABLE"
    kind = "shutting-down"


class WorkerCrashedError(SpeechmeshError):
    http_status = 503
    grpc_code = "UNAVAILABLE"
    kind = "worker-crashed"


# --- settings, observer, statistics ---------------------------------------------------------------------------


@dataclass
class PoolSettings:
    workers: int = 2  # preprocessing (and encoding) workers
    prepare_mode: Literal["process", "thread"] = "process"
    inference_workers: int = 1  # model threads, each with its own ONNX Runtime session
    max_batch_size: int = 8
    max_batch_wait: float = 0.005  # seconds after the oldest waiting request
    max_batch_padding: float = 0.2  # most of a batch's frames that may be padding (see pick_batch)
    queue_length: int = 64  # requests held at once (waiting or in any stage)
    request_timeout: float = 60.0  # seconds, when a submit names no deadline
    warmup: bool = True
    torch_threads: int = 1  # torch and BLAS threads per preprocessing process: more oversubscribes the shared cores


class PoolObserver:
    """What the pool reports; metrics.py turns it into Prometheus series. Every method may run in any thread."""

    def stage(self, name: str, seconds: float) -> None: ...

    def batch(self, size: int, seconds: float) -> None: ...

    def dropped(self, reason: str) -> None: ...

    def skipped(self, stage: str) -> None: ...

    def completed(self, audio_seconds: float) -> None: ...


@dataclass
class PoolStats:
    submitted: int = 0
    completed: int = 0
    failed: int = 0
    rejected: int = 0  # refused at admission (queue full or closed)
    crashes: int = 0  # times a preprocessing process died and the processes were replaced
    prepared: int = 0
    batches: int = 0
    batched_items: int = 0
    batch_sizes: collections.Counter = field(default_factory=collections.Counter)
    dropped: collections.Counter = field(default_factory=collections.Counter)  # reason → requests
    skipped: collections.Counter = field(default_factory=collections.Counter)  # stage never run → requests

    @property
    def mean_batch_size(self) -> float:
        return self.batched_items / self.batches if self.batches else 0.0


class _Job(Future):
    """One request's future, with what the stages need to know about it."""

    def __init__(self, request: AnimateRequest, deadline: float) -> None:
        super().__init__()
        self.request = request
        self.deadline = deadline
        self.drop_reason: str | None = None
        self.submitted = time.monotonic()
        self.dispatched = 0.0
        self.batched = 0.0
        self.prepared: Prepared | None = None
        self.crashes_survived = 0  # preprocessing processes that died while holding this request


def pick_batch(lengths: Sequence[int], max_size: int, max_padding: float) -> list[int]:
    """Which waiting requests run together: the oldest (index 0) and those nearest its length, up to ``max_size``,
    while padding stays at most ``max_padding`` of the batch's padded frames.

    On a CPU the model's cost follows the padded frames (batch size × longest), and a batch of equal lengths is only
    about 1.25× cheaper per item than one at a time (docs/benchmarks.md), so a batch of mixed lengths can cost more
    than running them apart. With an accelerator, where padding is nearly free, set ``max_padding`` to 1.
    """
    chosen = [0]
    for i in sorted(range(1, len(lengths)), key=lambda i: (abs(lengths[i] - lengths[0]), i)):
        if len(chosen) >= max_size:
            break
        trial = [*chosen, i]
        longest = max(lengths[j] for j in trial)
        if 1.0 - sum(lengths[j] for j in trial) / (len(trial) * longest) <= max_padding:
            chosen = trial
    return sorted(chosen)


# --- what runs on a preprocessing worker ----------------------------------------------------------------------

_WORKER_PIPELINE: Pipeline | None = None  # in a worker process


def _set_compute_threads(n: int, *, preload_scipy: bool = False) -> Callable[[], None]:
    """Torch's and BLAS's thread pools in this process to ``n`` threads; returns what puts them back.

    Torch only when it is loaded: the ONNX engine never imports it, and importing it here would add seconds to every
    start-up. ``preload_scipy``: load scipy's own OpenBLAS first, so that the limit covers it, for a process that
    will run preprocessing in threads (avatar retargeting loads it later, beyond threadpoolctl's reach); processes
    forked from the forkserver have the limit from their environment instead (``start_forkserver``).
    """
    if preload_scipy:
        import scipy.linalg  # noqa: F401 - see above
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    torch_before = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(n)
    blas = threadpool_limits(limits=n, user_api="blas")

    def restore() -> None:
        blas.restore_original_limits()
        if torch is not None and torch_before is not None:
            torch.set_num_threads(torch_before)

    return restore


class _ComputeThreads:
    """The process's thread limits, held while any pool runs, until the last one lets go (pools may overlap: a
    reload, tests, REST and a second front end in one process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holders = 0
        self._restore: Callable[[], None] | None = None

    def hold(self, n: int, preload_scipy: bool = False) -> Callable[[], None]:
        with self._lock:
            # again at every hold: libraries loaded since the last one get it too
            undo = _set_compute_threads(n, preload_scipy=preload_scipy)
            if self._holders == 0:
                self._restore = undo  # the limits from before the first hold are what the last release restores
            self._holders += 1
        released = threading.Event()

        def release() -> None:
            with self._lock:
                if released.is_set():
                    return
                released.set()
                self._holders -= 1
                if self._holders == 0 and self._restore is not None:
                    self._restore()
                    self._restore = None

        return release


_COMPUTE_THREADS = _ComputeThreads()


def limit_compute_threads(n: int, preload_scipy: bool = False) -> Callable[[], None]:
    """Hold torch's and BLAS's thread pools in this process to ``n`` threads; returns what lets go of the hold.

    The server's parallelism is its workers. Left at one thread per core, OpenBLAS's idle threads busy-wait after
    every call (the mel filterbank, the text model's matrices) and take the core another request needs: with one
    request at a time, preprocessing kept 1.7 cores busy instead of 1 (docs/benchmarks.md, REST CPU per request).
    Giving torch's count back is best effort: OpenMP keeps it per thread, for threads that have already run torch.
    """
    return _COMPUTE_THREADS.hold(n, preload_scipy)


def _init_process(settings: PipelineSettings, warmup: bool, torch_threads: int) -> None:
    global _WORKER_PIPELINE
    # A worker prepares requests and never runs the network: it reads the model card alone (loading the network
    # would need torch, which a serving install lacks, and cost each worker seconds of imports).
    _WORKER_PIPELINE = Pipeline(replace(settings, engine="card"))
    _WORKER_PIPELINE.has_model  # noqa: B018 - load now, not on the first request
    if warmup:
        warm_up(_WORKER_PIPELINE)
    _set_compute_threads(torch_threads)  # after loading: threadpoolctl sets only the libraries loaded so far


_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


FORKSERVER_PRELOAD = ["speechmesh.pipeline", "speechmesh.exporters", "speechmesh.server.preload"]


def start_forkserver(threads: int) -> None:
    """Start this process's forkserver (once; later calls return at once) with BLAS and OpenMP held to ``threads``
    from their first load: a library a worker loads only on some request is beyond threadpoolctl's reach at
    start-up. ``speechmesh serve`` calls it before it imports the web stack, so that the forkserver's preload
    (seconds: the text model, the acoustic model) runs beside those imports rather than after them."""
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload(FORKSERVER_PRELOAD)
    saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, str(threads))  # an operator's own setting wins
    try:
        forkserver.ensure_running()
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _process_pid() -> int:
    time.sleep(0.05)  # long enough that every worker of a burst takes one, so all of them start and warm up
    return os.getpid()


def prepare_one(pipeline: Pipeline, request: AnimateRequest) -> tuple[Prepared, np.ndarray | None]:
    """Stage 1; the procedural backend's output too, since it has no model to batch."""
    prepared = pipeline.prepare(request)
    output = pipeline.infer([prepared])[0] if prepared.request.backend == "procedural" else None
    prepared.request = replace(prepared.request, audio=b"")  # decoded in prepared.audio; do not ship it back
    return prepared, output


def _prepare_in_process(request: AnimateRequest) -> tuple[Prepared, np.ndarray | None]:
    assert _WORKER_PIPELINE is not None
    return prepare_one(_WORKER_PIPELINE, request)


def _encode_in_process(payload: dict[str, Any], fmt: str, content: str, avatar_glb: bytes | None = None) -> Encoded:
    """Encode on a worker; the (large, identical) default template is the worker's own, not shipped."""
    assert _WORKER_PIPELINE is not None
    return encode(Animation(template=_WORKER_PIPELINE.template, **payload), fmt, content, avatar_glb=avatar_glb)


def _light(fmt: str, content: str) -> bool:
    """Outputs of the blendshape weights alone (T × K floats): cheaper to write than to ship to another process."""
    return fmt == "json" or (fmt in ("npy", "f32") and content == "weights")


def warm_up(pipeline: Pipeline) -> None:
    """One short request per backend through every stage this process runs: decoders, text model, first call.

    Both ask for ``emotion="auto"`` with words, so auto mode's first call (loading the VADER lexicon, about a second)
    is paid here, not by the first real request.
    """
    from ..audio import Audio

    rng = np.random.default_rng(0)
    audio = Audio((0.05 * rng.standard_normal(16000)).astype(np.float32))
    words = [{"word": "hello", "start": 0.2, "end": 0.6}]
    for backend in ("model", "procedural") if pipeline.has_model else ("procedural",):
        pipeline.prepare(AnimateRequest(audio=audio, text="hello", backend=backend, transcribe=False, emotion="auto"))
        pipeline.prepare(AnimateRequest(audio=audio, words=words, backend=backend, emotion="auto"))


def _warm_model(pipeline: Pipeline) -> None:
    """First ONNX Runtime run of a session (graph optimisation, allocations) on a blank batch."""
    from ..features import ClipFeatures

    card = pipeline.predictor.card
    blank = ClipFeatures(mel=np.full((25, card.config.n_mels), -100.0, np.float32),
                         text=np.zeros((25, card.config.text_dim), np.float32), words=[], phones=[],
                         text_present=False)  # fmt: skip
    pipeline.predictor.predict_many([(blank, np.full(len(card.styles), 1.0 / len(card.styles), np.float32))])


# --- the pool -------------------------------------------------------------------------------------------------


class WorkerPool:
    """Preprocessing workers, a dynamic batcher over model workers, admission, deadlines and drops."""

    def __init__(
        self,
        pipeline: Pipeline | PipelineSettings | None = None,
        settings: PoolSettings | None = None,
        observer: PoolObserver | None = None,
    ) -> None:
        self.pipeline = pipeline if isinstance(pipeline, Pipeline) else Pipeline(pipeline)
        self.settings = settings or PoolSettings()
        self.observer = observer or PoolObserver()
        self.stats = PoolStats()
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._jobs: set[_Job] = set()
        self._encodes: set[Future] = set()
        self._closed = False
        self._started = False
        self._release_threads: Callable[[], None] = lambda: None  # the thread-limit hold (start)
        self._up = False  # start() finished
        self._service_ema = 1.0  # seconds per request, for Retry-After
        # stage 1: the coordinator thread owns this deque and the count of jobs on workers
        self._events: queue.Queue = queue.Queue()
        self._waiting: collections.deque[_Job] = collections.deque()
        self._preparing = 0
        self._alone: _Job | None = None  # a crash survivor being prepared with nothing beside it
        # stage 2: the batch queue
        self._batch_cond = threading.Condition()
        self._batch_queue: collections.deque[_Job] = collections.deque()
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._executor: Executor | None = None
        self._executor_lock = threading.Lock()
        self._light_encoder = ThreadPoolExecutor(1, thread_name_prefix="speechmesh-encode")
        self._model_pipelines: list[Pipeline] = []

    # --- life cycle ---------------------------------------------------------------------------------------------

    def start(self) -> None:
        """Load the model, start and warm the workers (blocking; seconds with processes)."""
        with self._lock:
            if self._started and not self._closed:
                return
            if self._closed:  # a second lifespan (a reload, a test harness) starts a closed pool afresh
                self._reset_after_close()
            self._started = True
        s = self.settings
        processes = s.prepare_mode == "process"
        try:
            warming: list[Future] = []
            if processes:
                # Started first, so that the forkserver's preload and the workers' warm-up (their own processes)
                # run while this one loads the model: seconds off the time to ready.
                self._executor = self._make_executor()
                warming = [self._executor.submit(_process_pid) for _ in range(s.workers)]
            if self.pipeline.has_model:
                # the first model worker is the shared pipeline; each further one gets its own session
                self._model_pipelines = [self.pipeline] + [Pipeline(self.pipeline.settings)
                                                           for _ in range(s.inference_workers - 1)]  # fmt: skip
                for p in self._model_pipelines:
                    _warm_model(p)
            self.pipeline.template  # noqa: B018 - finish() needs it
            # Preprocessing threads, encodes and the torch engine run in this process too (after loading:
            # threadpoolctl sets only the libraries loaded so far); close() lets go.
            self._release_threads = limit_compute_threads(s.torch_threads, preload_scipy=not processes)
            if not processes:
                self._executor = self._make_executor()
            self._warm_workers(warming)
        except BaseException:  # nothing started: let go of the limits and the processes; a later start() tries afresh
            if self._executor is not None:
                self._executor.shutdown(wait=False, cancel_futures=True)
                self._executor = None
            self._release_threads()
            self._release_threads = lambda: None
            self._started = False
            raise
        self._threads = [threading.Thread(target=self._coordinate, name="speechmesh-coordinator", daemon=True)]
        for i, p in enumerate(self._model_pipelines or [self.pipeline]):
            self._threads.append(threading.Thread(target=self._infer_loop, args=(p,), name=f"speechmesh-model-{i}",
                                                  daemon=True))  # fmt: skip
        for t in self._threads:
            t.start()
        self._up = True
        log.info("worker pool up: %d %s workers, %d model workers, batches of up to %d within %.0f ms",
                 s.workers, s.prepare_mode, len(self._threads) - 1, s.max_batch_size, s.max_batch_wait * 1e3)  # fmt: skip

    def _reset_after_close(self) -> None:
        """Back to the state of a new pool (called with the lock held, after ``close`` stopped every thread)."""
        self._closed = self._up = self._stopping = False
        self._events = queue.Queue()
        self._waiting.clear()
        self._preparing = 0
        self._alone = None
        self._batch_queue.clear()
        self._threads = []
        self._executor = None
        self._light_encoder = ThreadPoolExecutor(1, thread_name_prefix="speechmesh-encode")
        self._model_pipelines = []

    def _make_executor(self) -> Executor:
        s = self.settings
        if s.prepare_mode == "thread":
            return ThreadPoolExecutor(s.workers, thread_name_prefix="speechmesh-prepare")
        # forkserver: workers fork from a clean single-threaded server that has imported the heavy modules once,
        # rather than from this process (threads, ONNX Runtime and OpenMP pools do not survive fork safely).
        ctx = multiprocessing.get_context("forkserver")
        if self._executor is None:  # at start; a replacement reuses the running forkserver (and leaves os.environ be)
            start_forkserver(s.torch_threads)
        return ProcessPoolExecutor(s.workers, mp_context=ctx, initializer=_init_process,
                                   initargs=(self.pipeline.settings, s.warmup, s.torch_threads))  # fmt: skip

    def _warm_workers(self, started: Sequence[Future] = ()) -> None:
        """Wait until every preprocessing worker is up and warm; ``started``: process probes already submitted."""
        assert self._executor is not None
        s = self.settings
        if s.prepare_mode == "thread":
            if s.warmup:  # pocketsphinx decoders are per thread: warm every worker thread
                barrier = threading.Barrier(s.workers)

                def warm() -> None:
                    warm_up(self.pipeline)
                    barrier.wait(timeout=300)

                for f in [self._executor.submit(warm) for _ in range(s.workers)]:
                    f.result()
            return
        seen: set[int] = {f.result() for f in started}
        for _ in range(20):  # start every process; each warms itself up in its initializer
            if len(seen) >= s.workers:
                break
            seen.update(f.result() for f in [self._executor.submit(_process_pid) for _ in range(s.workers)])

    @property
    def ready(self) -> bool:
        return self._up and not self._closed and all(t.is_alive() for t in self._threads)

    def close(self, timeout: float | None = 30.0) -> None:
        """Stop admitting requests, finish those in flight (up to ``timeout`` s), then stop the workers."""
        with self._lock:
            self._closed = True
            end = None if timeout is None else time.monotonic() + timeout
            while self._jobs or self._encodes:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    break
                self._idle.wait(left)
            leftover = list(self._jobs)
        for job in leftover:
            self._fail(job, PoolClosedError("the server shut down before this request finished; send it again."))
        self._events.put(None)
        with self._batch_cond:
            self._stopping = True
            self._batch_cond.notify_all()
        for t in self._threads:
            t.join(timeout=10)
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
        self._light_encoder.shutdown(wait=True)
        self._release_threads()  # idempotent: a second close() lets go of nothing more

    async def aclose(self, timeout: float | None = 30.0) -> None:
        await asyncio.to_thread(self.close, timeout)

    # --- submitting ---------------------------------------------------------------------------------------------

    def submit_future(self, request: AnimateRequest, deadline: float | None = None) -> Future:
        """Admit a request; ``deadline`` is a time.monotonic() value (default: now + request_timeout)."""
        if deadline is None:
            deadline = time.monotonic() + self.settings.request_timeout
        with self._lock:
            if self._closed or not self._started:
                self.stats.rejected += 1
                raise PoolClosedError("the server is shutting down or not started; send the request again later.")
            if len(self._jobs) >= self.settings.queue_length:
                self.stats.rejected += 1
                retry = self._retry_after()
                raise QueueFullError(
                    f"the server is busy ({len(self._jobs)} requests queued, the limit); retry in {retry} s.", retry
                )
            job = _Job(request, deadline)
            self._jobs.add(job)
            self.stats.submitted += 1
        job.add_done_callback(self._job_done)
        self._events.put(job)
        return job

    async def submit(self, request: AnimateRequest, deadline: float | None = None) -> Animation:
        """Run a request through the pool; cancelling the awaiting task drops the request's queued work."""
        job = self.submit_future(request, deadline)
        assert isinstance(job, _Job)
        waiter = asyncio.wrap_future(job)
        try:
            # shield: our own handlers below cancel the job, so that they can say why
            return await asyncio.wait_for(asyncio.shield(waiter), max(0.0, job.deadline - time.monotonic()))
        except asyncio.TimeoutError:
            if job.done() and not job.cancelled():
                return job.result()
            self.drop(job, "timeout")
            raise self._timeout_error(job) from None
        except asyncio.CancelledError:
            self.drop(job, "cancelled")
            raise

    def run(self, request: AnimateRequest, timeout: float | None = None) -> Animation:
        """Blocking submit for threaded front ends."""
        deadline = time.monotonic() + (self.settings.request_timeout if timeout is None else timeout)
        job = self.submit_future(request, deadline)
        assert isinstance(job, _Job)
        try:
            return job.result(timeout=max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            self.drop(job, "timeout")
            raise self._timeout_error(job) from None

    def drop(self, job: Future, reason: str) -> None:
        """Cancel a request's remaining work (it is skipped in whatever queue it waits in)."""
        assert isinstance(job, _Job)
        job.cancel()
        with self._lock:
            if job.cancelled() and job.drop_reason is None:
                job.drop_reason = reason
                self.stats.dropped[reason] += 1
        if job.drop_reason == reason:
            self.observer.dropped(reason)

    async def encode(self, animation: Animation, format: str, content: str = "all", *,
                     avatar_glb: bytes | None = None) -> Encoded:  # fmt: skip
        """Encode on a preprocessing worker, or for weights alone on a thread (never in the event loop's thread).

        ``avatar_glb``: retarget into the caller's own avatar (glb), on a worker.
        """
        fut = self.encode_future(animation, format, content, avatar_glb=avatar_glb)
        try:
            return await asyncio.wrap_future(fut)
        except BrokenProcessPool:
            raise WorkerCrashedError("a worker process died while encoding this animation; send the request "
                                     "again.") from None  # fmt: skip

    def encode_future(self, animation: Animation, format: str, content: str = "all", *,
                      avatar_glb: bytes | None = None) -> Future:  # fmt: skip
        assert self._executor is not None, "start the pool first"
        t0 = time.perf_counter()
        try:
            if avatar_glb is None and _light(format, content):  # a few kB of weights: not worth a queue
                fut = self._light_encoder.submit(encode, animation, format, content)
            elif isinstance(self._executor, ProcessPoolExecutor) and animation.template is self.pipeline.template:
                payload = {f.name: getattr(animation, f.name) for f in fields(Animation) if f.name != "template"}
                fut = self._executor.submit(_encode_in_process, payload, format, content, avatar_glb)
            else:
                fut = self._executor.submit(partial(encode, avatar_glb=avatar_glb), animation, format, content)
        except BrokenProcessPool:  # a worker died: new ones for this and the next requests
            broken = self._executor
            if self._replace_executor(broken) is broken or self._closed:
                raise PoolClosedError("the encoder is not available; send the request again.") from None
            return self.encode_future(animation, format, content, avatar_glb=avatar_glb)
        except RuntimeError as exc:  # shut down
            raise PoolClosedError(f"the encoder is not available ({exc}); send the request again.") from None
        with self._lock:
            self._encodes.add(fut)

        def done(f: Future) -> None:
            with self._lock:
                self._encodes.discard(f)
                self._idle.notify_all()
            if not f.cancelled() and f.exception() is None:
                self.observer.stage("encode", time.perf_counter() - t0)

        fut.add_done_callback(done)
        return fut

    # --- what is going on ---------------------------------------------------------------------------------------

    def depths(self) -> dict[str, int]:
        """Requests waiting for a preprocessing worker, on one, waiting for the model, and held in all."""
        waiting = sum(1 for j in list(self._waiting) if not j.done())
        with self._batch_cond:
            batch = sum(1 for j in self._batch_queue if not j.done())
        return {
            "prepare_queue": waiting,
            "preparing": self._preparing,
            "batch_queue": batch,
            "pending": len(self._jobs),
        }

    def _retry_after(self) -> int:
        per_worker = self._service_ema * len(self._jobs) / max(1, self.settings.workers)
        return int(min(60, max(1, math.ceil(per_worker))))

    def _timeout_error(self, job: _Job) -> RequestTimeoutError:
        waited = time.monotonic() - job.submitted
        return RequestTimeoutError(
            f"the request did not finish within its deadline ({waited:.2f} s); send shorter audio, retry when the "
            "server is less busy, or allow more time."
        )

    # --- stage bookkeeping --------------------------------------------------------------------------------------

    def _job_done(self, job: Future) -> None:
        assert isinstance(job, _Job)
        ok = not job.cancelled() and job.exception() is None
        with self._lock:
            self._jobs.discard(job)
            if ok:
                self.stats.completed += 1
                self._service_ema = 0.8 * self._service_ema + 0.2 * (time.monotonic() - job.submitted)
            elif not job.cancelled():
                self.stats.failed += 1
            self._idle.notify_all()
        job.prepared = None

    def _live(self, job: _Job, stage: str) -> bool:
        """Whether a job should still run ``stage``; fails it when its deadline has passed."""
        if not job.done() and time.monotonic() > job.deadline:
            self._fail(job, self._timeout_error(job))
            with self._lock:
                if job.drop_reason is None:
                    job.drop_reason = "timeout"
                    self.stats.dropped["timeout"] += 1
            self.observer.dropped("timeout")
        if job.done():
            with self._lock:
                self.stats.skipped[stage] += 1
            self.observer.skipped(stage)
            return False
        return True

    @staticmethod
    def _fail(job: _Job, exc: BaseException) -> None:
        with contextlib.suppress(InvalidStateError):  # cancelled or timed out meanwhile
            job.set_exception(exc)

    def _complete(self, job: _Job, animation: Animation) -> None:
        timings = animation.metadata.get("timings", {})
        for name, seconds in timings.items():
            if name != "batch_size":
                self.observer.stage(name, float(seconds))
        self.observer.completed(animation.duration)
        with contextlib.suppress(InvalidStateError):
            job.set_result(animation)

    # --- stage 1: the coordinator -------------------------------------------------------------------------------

    def _coordinate(self) -> None:
        """Own the preprocessing queue: dispatch in order to free workers, collect results, hand on to the model."""
        while True:
            event = self._events.get()
            if event is None:
                return
            if isinstance(event, _Job):
                self._waiting.append(event)
            else:
                if event[0] is self._alone:
                    self._alone = None
                self._on_prepared(*event)  # before the count drops: the batcher must not see a gap in between
                self._preparing -= 1
            self._dispatch()
            if self._preparing == 0 and not self._waiting:
                with self._batch_cond:  # nothing more is coming: a batch waiting for company can go now
                    self._batch_cond.notify_all()

    def _dispatch(self) -> None:
        assert self._executor is not None
        while self._waiting and self._preparing < self.settings.workers and self._alone is None:
            job = self._waiting[0]
            if job.crashes_survived and self._preparing and self._live(job, "prepare"):
                break  # a request that was held by a dying process runs alone: a second death is then its own
            self._waiting.popleft()
            if not self._live(job, "prepare"):
                continue
            job.dispatched = time.monotonic()
            self._preparing += 1  # counted before the submit, so the batcher never sees it neither queued nor preparing
            try:
                executor, fut = self._submit_prepare_replacing(job)
            except (BrokenProcessPool, RuntimeError) as exc:  # the new processes failed too, or shut down meanwhile
                self._preparing -= 1
                self._fail(job, WorkerCrashedError(f"a preprocessing worker failed ({exc}); send the request again."))
                continue
            if job.crashes_survived:
                self._alone = job
            fut.add_done_callback(lambda f, job=job, ex=executor: self._events.put((job, f, ex)))

    def _submit_prepare_replacing(self, job: _Job) -> tuple[Executor, Future]:
        executor = self._executor
        assert executor is not None
        try:
            return executor, self._submit_prepare(executor, job)
        except BrokenProcessPool:  # a worker died while idle: this job never reached it, so it gets new ones
            executor = self._replace_executor(executor)
            return executor, self._submit_prepare(executor, job)

    def _submit_prepare(self, executor: Executor, job: _Job) -> Future:
        if isinstance(executor, ProcessPoolExecutor):
            return executor.submit(_prepare_in_process, job.request)
        return executor.submit(prepare_one, self.pipeline, job.request)

    def _replace_executor(self, broken: Executor) -> Executor:
        """New preprocessing processes in place of a pool one of whose processes died (once per broken pool).

        ProcessPoolExecutor fails every future it holds when any of its processes dies; ``_on_prepared`` runs those
        requests once more on the replacement, one at a time (encodes fail fast with WorkerCrashedError, 503).
        """
        with self._executor_lock:
            if broken is not self._executor or self._closed:
                return self._executor  # type: ignore[return-value]
            log.error("a preprocessing process died; starting new ones")
            self.stats.crashes += 1
            self._executor = self._make_executor()
        broken.shutdown(wait=False, cancel_futures=True)
        return self._executor

    def worker_pids(self) -> list[int]:
        """Process ids of the preprocessing processes now running (none in thread mode)."""
        executor = self._executor
        processes = getattr(executor, "_processes", None) or {}
        return sorted(pid for pid, proc in list(processes.items()) if proc.is_alive())

    def _on_prepared(self, job: _Job, fut: Future, executor: Executor) -> None:
        try:
            prepared, output = fut.result()
        except SpeechmeshError as exc:
            self._fail(job, exc)
            return
        except BrokenProcessPool as exc:
            self._replace_executor(executor)
            # ProcessPoolExecutor fails every request its processes hold when one of them dies, and most of those
            # only stood beside the one that killed it: each gets one more run, first in line and alone (see
            # _dispatch), so that a request that kills its process again fails without taking others with it.
            if job.crashes_survived == 0 and self._live(job, "prepare"):
                job.crashes_survived += 1
                self._waiting.appendleft(job)
                return
            self._fail(job, WorkerCrashedError(f"a preprocessing worker died twice while holding this request "
                                               f"({exc}); send the request again, and if it fails again, report "
                                               f"it with its X-Request-ID."))  # fmt: skip
            return
        except BaseException as exc:  # a bug: the front end answers 500 with the request id
            log.exception("preprocessing failed")
            self._fail(job, exc)
            return
        with self._lock:
            self.stats.prepared += 1
        prepared.timings["queue"] = job.dispatched - job.submitted
        if not self._live(job, "model"):
            return
        if output is not None:  # procedural: already computed on the worker
            self._finish(self.pipeline, job, prepared, output)
            return
        job.prepared = prepared
        job.batched = time.monotonic()
        with self._batch_cond:
            self._batch_queue.append(job)
            self._batch_cond.notify()

    def _finish(self, pipeline: Pipeline, job: _Job, prepared: Prepared, output: np.ndarray) -> None:
        try:
            animation = pipeline.finish(prepared, output)
        except BaseException as exc:
            log.exception("finishing failed")
            self._fail(job, exc)
            return
        self._complete(job, animation)

    # --- stage 2: the dynamic batcher ---------------------------------------------------------------------------

    def _next_batch(self) -> list[_Job] | None:
        s = self.settings
        with self._batch_cond:
            while True:
                while self._batch_queue and not self._live(self._batch_queue[0], "model"):
                    self._batch_queue.popleft()
                if self._batch_queue:
                    left = self._batch_queue[0].batched + s.max_batch_wait - time.monotonic()
                    # Only requests being prepared now could join; one admitted later needs its whole preprocessing
                    # (tens of milliseconds at least), so with none being prepared, waiting only adds latency.
                    none_coming = self._preparing == 0 and not self._waiting
                    if len(self._batch_queue) >= s.max_batch_size or left <= 0 or self._stopping or none_coming:
                        waiting = [job for job in self._batch_queue if self._live(job, "model")]
                        if not waiting:
                            self._batch_queue.clear()
                            continue
                        lengths = [job.prepared.features.n_frames for job in waiting]  # type: ignore[union-attr]
                        picked = set(pick_batch(lengths, s.max_batch_size, s.max_batch_padding))
                        self._batch_queue = collections.deque(j for i, j in enumerate(waiting) if i not in picked)
                        return [waiting[i] for i in sorted(picked)]
                    self._batch_cond.wait(left)
                elif self._stopping:
                    return None
                else:
                    self._batch_cond.wait()

    def _infer_loop(self, pipeline: Pipeline) -> None:
        while (batch := self._next_batch()) is not None:
            started = time.monotonic()
            prepared = [job.prepared for job in batch]
            for job, p in zip(batch, prepared, strict=True):
                assert p is not None
                p.timings["batch_wait"] = started - job.batched
            t0 = time.perf_counter()
            try:
                outputs = pipeline.infer(prepared)  # type: ignore[arg-type]
            except BaseException as exc:
                log.exception("the model failed on a batch of %d", len(batch))
                for job in batch:
                    self._fail(job, exc)
                continue
            seconds = time.perf_counter() - t0
            with self._lock:
                self.stats.batches += 1
                self.stats.batched_items += len(batch)
                self.stats.batch_sizes[len(batch)] += 1
            self.observer.batch(len(batch), seconds)
            for job, p, out in zip(batch, prepared, outputs, strict=True):
                self._finish(pipeline, job, p, out)  # type: ignore[arg-type]
