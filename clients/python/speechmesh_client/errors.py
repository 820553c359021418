"""One exception family for both transports: REST problem+json and gRPC status codes land in the same classes.

Every error carries ``status`` (HTTP), ``code`` (gRPC canonical name), ``kind`` (the service's problem kind, e.g.
``unknown-style``), ``detail`` (what to change) and ``transport``. REST gives the HTTP status and the kind; gRPC
gives the code and the message, and the kind where the server sends it in the trailing metadata. The missing
half is filled in from the same table the service uses, so a table of cases can compare errors across transports.
"""

from __future__ import annotations

from typing import Any

# gRPC code -> the HTTP status the REST API answers the same failure with
CODE_STATUS = {
    "OK": 200,
    "INVALID_ARGUMENT": 400,
    "FAILED_PRECONDITION": 400,
    "OUT_OF_RANGE": 400,
    "UNAUTHENTICATED": 401,
    "PERMISSION_DENIED": 403,
    "NOT_FOUND": 404,
    "RESOURCE_EXHAUSTED": 503,
    "CANCELLED": 499,
    "UNIMPLEMENTED": 501,
    "UNAVAILABLE": 503,
    "DEADLINE_EXCEEDED": 504,
    "INTERNAL": 500,
    "UNKNOWN": 500,
    "DATA_LOSS": 500,
    "ABORTED": 409,
    "ALREADY_EXISTS": 409,
}
# problem kinds whose gRPC code is not what their HTTP status suggests (the service's errors.py / problems.py)
KIND_CODE = {
    "audio-too-long": "RESOURCE_EXHAUSTED",
    "upload-too-large": "RESOURCE_EXHAUSTED",
    "queue-full": "RESOURCE_EXHAUSTED",
    "timeout": "DEADLINE_EXCEEDED",
    "unauthorized": "UNAUTHENTICATED",
    "bad-model-directory": "FAILED_PRECONDITION",
}
# problem kind -> its HTTP status (problems.py's KINDS), so a gRPC error that names its kind gets REST's status
KIND_STATUS = {"missing-audio": 400, "unreadable-audio": 415, "audio-too-short": 400, "audio-too-long": 413,
               "upload-too-large": 413, "invalid-words": 400, "invalid-text": 400, "unknown-style": 400,
               "unknown-format": 400, "unsupported-content": 400, "bad-template": 400, "unknown-backend": 400,
               "unsupported-media-type": 415, "invalid-field": 422, "unauthorized": 401, "queue-full": 503,
               "timeout": 504, "shutting-down": 503, "worker-crashed": 503, "no-model": 503, "not-ready": 503,
               "internal-error": 500, "bad-model-directory": 503}  # fmt: skip
STATUS_CODE = {400: "INVALID_ARGUMENT", 401: "UNAUTHENTICATED", 403: "PERMISSION_DENIED", 404: "NOT_FOUND",
               413: "INVALID_ARGUMENT", 415: "INVALID_ARGUMENT", 422: "INVALID_ARGUMENT", 499: "CANCELLED",
               500: "INTERNAL", 501: "UNIMPLEMENTED", 503: "UNAVAILABLE", 504: "DEADLINE_EXCEEDED"}  # fmt: skip


class SpeechmeshClientError(Exception):
    """Base of every error this package raises."""


class TransportError(SpeechmeshClientError):
    """The server could not be reached, or the connection broke before an answer."""


class ApiError(SpeechmeshClientError):
    """The server answered with an error. ``str(err)`` is the detail: what to change."""

    def __init__(self, detail: str, *, status: int | None = None, code: str | None = None, kind: str | None = None,
                 title: str | None = None, request_id: str | None = None, valid: list[str] | None = None,
                 errors: list[dict[str, Any]] | None = None, retry_after: float | None = None,
                 transport: str = "rest", problem: dict[str, Any] | None = None) -> None:  # fmt: skip
        super().__init__(detail)
        self.detail = detail
        self.kind = kind
        self.code = code or KIND_CODE.get(kind or "") or STATUS_CODE.get(status or 0, "UNKNOWN")
        if status is None:
            status = KIND_STATUS.get(kind or "") or CODE_STATUS.get(self.code, 500)
        self.status = status
        self.title = title
        self.request_id = request_id
        self.valid = valid
        self.errors = errors
        self.retry_after = retry_after
        self.transport = transport
        self.problem = problem or {}

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(status={self.status}, code={self.code}, kind={self.kind!r}, detail={self.detail!r})"
        )


class InvalidRequestError(ApiError):
    """Bad input (HTTP 400/413/415/422, gRPC INVALID_ARGUMENT): the detail says what to fix."""


class AuthenticationError(ApiError):
    """An API key is required or wrong (HTTP 401, gRPC UNAUTHENTICATED)."""


class ServerBusyError(ApiError):
    """The queue is full or the input over a size limit (gRPC RESOURCE_EXHAUSTED); ``retry_after`` when known."""


class DeadlineExceededError(ApiError):
    """The request did not finish in time (HTTP 504, gRPC DEADLINE_EXCEEDED)."""


class UnavailableError(ApiError):
    """Starting, stopping, no model loaded, or a worker failed (HTTP 503, gRPC UNAVAILABLE): retry."""


class ServerError(ApiError):
    """A bug on the server (HTTP 500, gRPC INTERNAL/UNKNOWN); ``request_id`` finds it in the server's logs."""


def error_class(status: int, code: str, kind: str | None) -> type[ApiError]:
    """The exception class of a failure; the gRPC code decides where both transports agree on it."""
    if code == "UNAUTHENTICATED" or status == 401:
        return AuthenticationError
    if code == "DEADLINE_EXCEEDED" or status == 504:
        return DeadlineExceededError
    if code == "RESOURCE_EXHAUSTED":
        return ServerBusyError if kind in (None, "queue-full") else InvalidRequestError
    if code == "UNAVAILABLE":
        return UnavailableError
    if code in ("INVALID_ARGUMENT", "FAILED_PRECONDITION", "OUT_OF_RANGE") or 400 <= status < 500:
        return InvalidRequestError
    return ServerError


def make_error(detail: str, **fields: Any) -> ApiError:
    """An ``ApiError`` of the right subclass, its missing status/code filled in from the other."""
    probe = ApiError(detail, **fields)
    return error_class(probe.status, probe.code, probe.kind)(detail, **fields)


def from_problem(status: int, body: dict[str, Any] | None, text: str, headers: Any = None) -> ApiError:
    """The error of a REST response: problem+json when the body is one, else the status and the raw text."""
    body = body if isinstance(body, dict) else {}
    retry = headers.get("retry-after") if headers is not None else None
    try:
        retry_after = float(retry) if retry is not None else None
    except ValueError:
        retry_after = None
    detail = str(body.get("detail") or text.strip() or f"HTTP {status}")
    return make_error(detail, status=status, kind=body.get("kind"), title=body.get("title"),
                      request_id=body.get("request_id") or (headers.get("x-request-id") if headers is not None else None),
                      valid=body.get("valid"), errors=body.get("errors"), retry_after=retry_after, transport="rest",
                      problem=body)  # fmt: skip
