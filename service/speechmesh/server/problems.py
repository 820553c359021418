"""RFC 9457 problem details (application/problem+json) for every error the service answers with.

Each speechmesh error has a ``kind``; its problem ``type`` is ``/problems/<kind>`` on this server, which serves a
short description of it. ``detail`` is the error's own message, written to say what to change.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

from fastapi.responses import JSONResponse

from ..errors import ModelDirError, SpeechmeshError

PROBLEM_MEDIA_TYPE = "application/problem+json"


class MissingAudioError(SpeechmeshError):
    kind = "missing-audio"


class UploadTooLargeError(SpeechmeshError):
    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"
    kind = "upload-too-large"


class UnsupportedMediaTypeError(SpeechmeshError):
    http_status = 415
    kind = "unsupported-media-type"


class InvalidFieldError(SpeechmeshError):
    http_status = 422
    kind = "invalid-field"


class UnauthorizedError(SpeechmeshError):
    http_status = 401
    grpc_code = "UNAUTHENTICATED"
    kind = "unauthorized"


class BodyTimeoutError(SpeechmeshError):
    """The client stopped sending its request body (or sent it too slowly): its slot is freed."""

    http_status = 408
    grpc_code = "DEADLINE_EXCEEDED"
    kind = "request-timeout"


class InvalidMultipartError(SpeechmeshError):
    """The multipart/form-data body does not parse (bad boundary, truncated part, field not UTF-8)."""

    kind = "invalid-multipart"


class ModelUnavailableError(SpeechmeshError):
    http_status = 503
    grpc_code = "UNAVAILABLE"
    kind = "no-model"


class NotReadyError(SpeechmeshError):
    http_status = 503
    grpc_code = "UNAVAILABLE"
    kind = "not-ready"


# kind → (status, title, what it means); the source of /problems/<kind> and of the OpenAPI description
KINDS: dict[str, tuple[int, str, str]] = {
    "missing-audio": (
        400,
        "No audio",
        "The request has no audio: send a file in the multipart field `audio`, or base64 in the JSON field `audio`.",
    ),
    "unreadable-audio": (415, "Unreadable audio", "The audio is not a file the service decodes, or is corrupt."),
    "audio-too-short": (400, "Audio too short", "The audio is empty or shorter than 0.1 s."),
    "audio-too-long": (
        413,
        "Audio too long",
        "The audio is longer than the server's limit (max_audio_seconds in GET /readyz); split it.",
    ),
    "upload-too-large": (413, "Upload too large", "The request body is larger than the server accepts."),
    "request-timeout": (
        408,
        "Request timed out",
        "The request's headers or body stopped arriving, or took longer than the server waits; send it again "
        "without pauses.",
    ),
    "invalid-multipart": (
        400,
        "Malformed multipart body",
        "The multipart/form-data body does not parse: check the boundary, that every part is complete, and that "
        "text fields are UTF-8.",
    ),
    "invalid-words": (
        400,
        "Bad word timestamps",
        "`words` must be a JSON list of {word, start, end} in seconds, "
        "start < end, starts non-decreasing, inside the audio.",
    ),
    "invalid-text": (400, "Bad transcript", "The transcript cannot be used (for example, it is too long)."),
    "unknown-style": (
        400,
        "Unknown style",
        "The style is not one of the model's (GET /v1/styles), or a mix's "
        "weights are not non-negative and summing to 1.",
    ),
    "invalid-emotion": (
        400,
        "Bad emotion",
        "`emotion` must be auto, neutral, one of the ten emotion names, a JSON mix of them with weights 0–1, or a "
        "JSON list of {time, emotion} time codes, increasing and inside the audio; `emotion_strength` is 0–1.",
    ),
    "unknown-format": (400, "Unknown format", "The output format is not one the service writes."),
    "unsupported-content": (
        400,
        "Unsupported content",
        "The content cannot be written in that format, or this model does not produce it.",
    ),
    "bad-template": (
        400,
        "Unusable avatar",
        "The uploaded avatar is not a binary glTF 2.0 file with morph targets (ARKit-named blendshapes).",
    ),
    "unknown-backend": (400, "Unknown backend", "The backend is neither 'model' nor 'procedural'."),
    "unsupported-media-type": (
        415,
        "Unsupported media type",
        "POST /v1/animate takes multipart/form-data or application/json.",
    ),
    "invalid-field": (422, "Invalid field", "A field has the wrong type or value; `errors` lists each one."),
    "unauthorized": (401, "Unauthorized", "This server needs an API key: send `Authorization: Bearer <key>`."),
    "queue-full": (503, "Server busy", "The request queue is full; retry after the Retry-After seconds."),
    "timeout": (504, "Timed out", "The request did not finish within the server's time limit."),
    "shutting-down": (503, "Shutting down", "The server is stopping; send the request again (to another instance)."),
    "worker-crashed": (503, "Worker failed", "A worker process died while handling the request; send it again."),
    "no-model": (503, "No model loaded", "This server has no model loaded; use backend 'procedural'."),
    "not-ready": (503, "Not ready", "The server is starting or stopping."),
    "internal-error": (500, "Internal error", "A bug in the service; the request id identifies it in the logs."),
}


def problem_type(kind: str) -> str:
    return f"/problems/{kind}" if kind in KINDS else "about:blank"


def status_of(exc: SpeechmeshError) -> int:
    # A broken model directory is the server's state, not the caller's mistake: unavailable, not a 500.
    return 503 if isinstance(exc, ModelDirError) else int(exc.http_status)


def problem_body(status: int, kind: str | None, detail: str, *, instance: str | None = None,
                 request_id: str | None = None, **extensions: Any) -> dict[str, Any]:  # fmt: skip
    title = KINDS[kind][1] if kind in KINDS else HTTPStatus(status).phrase
    body: dict[str, Any] = {"type": problem_type(kind) if kind else "about:blank", "title": title,
                            "status": status, "detail": detail}  # fmt: skip
    if instance:
        body["instance"] = instance
    if kind:
        body["kind"] = kind
    if request_id:
        body["request_id"] = request_id
    body.update({k: v for k, v in extensions.items() if v is not None})
    return body


def problem_response(status: int, kind: str | None, detail: str, *, headers: dict[str, str] | None = None,
                     **fields: Any) -> JSONResponse:  # fmt: skip
    return JSONResponse(problem_body(status, kind, detail, **fields), status_code=status, headers=headers,
                        media_type=PROBLEM_MEDIA_TYPE)  # fmt: skip


def error_headers(exc: SpeechmeshError) -> dict[str, str]:
    headers: dict[str, str] = {}
    retry = getattr(exc, "retry_after", None)
    if retry is not None:
        headers["Retry-After"] = str(int(retry))
    elif status_of(exc) == 503:
        headers["Retry-After"] = "5"
    if isinstance(exc, UnauthorizedError):
        headers["WWW-Authenticate"] = 'Bearer realm="speechmesh"'
    if isinstance(exc, (BodyTimeoutError, UploadTooLargeError)):
        # the rest of the body is unread: close, or a client that keeps trickling keeps the connection forever
        headers["Connection"] = "close"
    return headers


# The schema of a problem, for OpenAPI.
PROBLEM_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["type", "title", "status", "detail"],
    "properties": {
        "type": {
            "type": "string",
            "description": "`/problems/<kind>` (or about:blank)",
            "example": "/problems/unknown-style",
        },
        "title": {"type": "string", "example": "Unknown style"},
        "status": {"type": "integer", "example": 400},
        "detail": {
            "type": "string",
            "description": "what to change",
            "example": "unknown style 'grumpy'; valid styles are: calm, lively.",
        },  # fmt: skip
        "instance": {"type": "string", "example": "/v1/animate"},
        "kind": {"type": "string", "enum": sorted(KINDS), "example": "unknown-style"},
        "request_id": {"type": "string", "example": "5f0c6a7e2b8d4c1e9a3f"},
        "valid": {
            "type": "array",
            "items": {"type": "string"},
            "description": "the accepted values, where a field takes one of a list",
        },  # fmt: skip
        "errors": {"type": "array", "items": {"type": "object"}, "description": "each invalid field (422)"},
    },
}


def problem_doc(description: str) -> dict[str, Any]:
    """An OpenAPI response that is a problem+json (for a route's ``responses=``)."""
    return {"description": description, "content": {PROBLEM_MEDIA_TYPE: {"schema": PROBLEM_SCHEMA}}}
