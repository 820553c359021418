"""Prometheus metrics of one app: its own registry, so several apps (tests) never share series."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)

from .pool import PoolObserver

disable_created_metrics()  # the _created series only add noise to every scrape

# Request latency: a health check takes a millisecond, a long clip with alignment seconds.
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
STAGES = ("decode", "mel", "alignment", "text_model", "model", "procedural", "queue", "batch_wait", "encode")


class Metrics(PoolObserver):
    content_type = CONTENT_TYPE_LATEST

    def __init__(self, max_batch_size: int = 8) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "speechmesh_requests", "HTTP requests by route and status", ["route", "method", "status"], registry=r
        )
        self.latency = Histogram("speechmesh_request_seconds", "HTTP request latency by route", ["route"],
                                 buckets=LATENCY_BUCKETS, registry=r)  # fmt: skip
        self.queue_depth = Gauge("speechmesh_queue_depth", "requests held by the worker pool, by where they wait",
                                 ["queue"], registry=r)  # fmt: skip
        self.batch_size = Histogram("speechmesh_batch_size", "requests per model batch",
                                    buckets=tuple(range(1, max_batch_size + 1)), registry=r)  # fmt: skip
        self.inference = Histogram("speechmesh_inference_seconds", "seconds per model batch", buckets=STAGE_BUCKETS,
                                   registry=r)  # fmt: skip
        self.stage_seconds = Histogram("speechmesh_stage_seconds", "seconds per request in each pipeline stage",
                                       ["stage"], buckets=STAGE_BUCKETS, registry=r)  # fmt: skip
        self.audio_seconds = Counter("speechmesh_audio_seconds", "seconds of audio animated", registry=r)
        self.dropped_requests = Counter("speechmesh_dropped_requests", "requests dropped before they finished",
                                        ["reason"], registry=r)  # fmt: skip
        self.rejected = Counter("speechmesh_rejected_requests", "requests refused at admission", ["reason"], registry=r)
        self.skipped_work = Counter("speechmesh_skipped_work", "pipeline stages not run because their request was "
                                    "dropped", ["stage"], registry=r)  # fmt: skip
        for stage in ("prepare", "model"):
            self.skipped_work.labels(stage)
        for reason in ("timeout", "cancelled"):
            self.dropped_requests.labels(reason)
        for reason in ("queue-full", "shutting-down"):
            self.rejected.labels(reason)

    def track_depths(self, depths: Callable[[], dict[str, int]]) -> None:
        """Read the pool's queue depths at every scrape."""
        for name in ("prepare_queue", "preparing", "batch_queue", "pending"):
            self.queue_depth.labels(name).set_function(lambda name=name: depths()[name])

    # --- PoolObserver ---

    def stage(self, name: str, seconds: float) -> None:
        if name in STAGES:
            self.stage_seconds.labels(name).observe(seconds)

    def batch(self, size: int, seconds: float) -> None:
        self.batch_size.observe(size)
        self.inference.observe(seconds)

    def dropped(self, reason: str) -> None:
        self.dropped_requests.labels(reason).inc()

    def skipped(self, stage: str) -> None:
        self.skipped_work.labels(stage).inc()

    def completed(self, audio_seconds: float) -> None:
        self.audio_seconds.inc(audio_seconds)

    # --- HTTP ---

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        self.requests.labels(route, method, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
