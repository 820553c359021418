"""gRPC errors shared by every gRPC service speechmesh answers (its own Animator and Audio2Face-3D's): a typed
error's status code and message (what to fix), the problem kind REST would send, and the call's request id."""

from __future__ import annotations

import logging

import grpc

from ..errors import ModelDirError, SpeechmeshError
from .common import request_id as new_request_id
from .metrics import Metrics
from .pool import PoolClosedError, QueueFullError

log = logging.getLogger("speechmesh.server.grpc")


def status_code(exc: SpeechmeshError) -> grpc.StatusCode:
    """A typed error's gRPC code; a broken model directory is the server's state: UNAVAILABLE, as REST's 503."""
    if isinstance(exc, ModelDirError):
        return grpc.StatusCode.UNAVAILABLE
    return getattr(grpc.StatusCode, exc.grpc_code, grpc.StatusCode.INVALID_ARGUMENT)


class Failure(Exception):
    """An error already turned into a gRPC status."""

    def __init__(self, code: grpc.StatusCode, message: str, kind: str = "") -> None:
        super().__init__(message)
        self.code, self.message, self.kind = code, message, kind

    def metadata(self, request_id: str) -> tuple[tuple[str, str], ...]:
        """Trailing metadata: the problem kind REST puts in problem+json, so clients tell errors apart alike."""
        return (
            (("speechmesh-kind", self.kind), ("x-request-id", request_id))
            if self.kind
            else (("x-request-id", request_id),)
        )


def failure(exc: BaseException, request_id: str, metrics: Metrics) -> Failure:
    if isinstance(exc, Failure):
        return exc
    if isinstance(exc, SpeechmeshError):
        if isinstance(exc, (QueueFullError, PoolClosedError)):
            metrics.rejected.labels(exc.kind).inc()
        return Failure(status_code(exc), exc.detail, exc.kind)
    log.error("unhandled error in gRPC request %s", request_id, exc_info=exc)
    return Failure(
        grpc.StatusCode.INTERNAL, f"an internal error occurred; report the request id {request_id}.", "internal-error"
    )


def call_request_id(context: grpc.aio.ServicerContext) -> str:
    return new_request_id(dict(context.invocation_metadata() or ()).get("x-request-id", ""))
