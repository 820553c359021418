"""The REST front end: FastAPI over the worker pool. ``create_app(settings)`` builds one app with its own pool.

Routes: ``POST /v1/animate`` (multipart or JSON with base64 audio → the requested format), ``GET /v1/model``,
``GET /v1/styles``, ``GET /healthz``, ``GET /readyz``, ``GET /metrics``, ``GET /problems/{kind}``,
``/openapi.json`` and ``/docs``. Every error is RFC 9457 problem+json (problems.py).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import io
import json
import logging
import time
import zipfile
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Query, Request
from fastapi import Path as FastAPIPath
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.datastructures import MutableHeaders, UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from ..animation import Animation
from ..errors import InvalidTextError, SpeechmeshError, UnknownStyleError
from ..exporters import CONTENTS, FORMATS, MEDIA_TYPES, Encoded, UnknownFormatError, UnsupportedContentError
from ..exporters import check_format as _check_format
from ..exporters.base import check_content
from ..pipeline import BACKENDS, AnimateRequest
from .common import bearer_matches, check_text_length, resolve_backend
from .common import request_id as new_request_id
from .logging import REQUEST_ID as REQUEST_ID_VAR
from .logging import log_access
from .metrics import Metrics
from .pool import PoolClosedError, QueueFullError, WorkerPool
from .problems import (
    KINDS,
    PROBLEM_MEDIA_TYPE,
    PROBLEM_SCHEMA,
    BodyTimeoutError,
    InvalidFieldError,
    InvalidMultipartError,
    MissingAudioError,
    ModelUnavailableError,
    NotReadyError,
    UnauthorizedError,
    UnsupportedMediaTypeError,
    UploadTooLargeError,
    error_headers,
    problem_body,
    problem_response,
    status_of,
)
from .settings import ServerSettings

log = logging.getLogger("speechmesh.server")

PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})  # never need an API key (load balancers, orchestrators)
MAX_HEADER_NOTES = 4000  # characters of notes JSON in X-Notes; the notes that do not fit are counted in X-Notes-Omitted
MAX_HEADER_JSON = 6000  # bytes of words JSON that still go in a header; longer lists are only in json/npz bodies
RESULT_HEADERS = ["X-Request-ID", "X-Frame-Count", "X-FPS", "X-Duration", "X-Shape", "X-Content", "X-Model",
                  "X-Backend", "X-Blendshape-Names", "X-Word-Source", "X-Text-Used", "X-Words", "X-Words-Omitted",
                  "X-Notes", "X-Notes-Omitted", "X-Bilabials-Closed", "X-Avatar-Unmatched", "X-Avatar-Missing", "Server-Timing", "Retry-After", "Content-Disposition"]  # fmt: skip
FORM_FIELDS = (
    "audio",
    "avatar",
    "text",
    "words",
    "style",
    "content",
    "format",
    "backend",
    "transcribe",
    "blinks",
    "seed",
)


# --- the request --------------------------------------------------------------------------------------------------

WORDS_SCHEMA: dict[str, Any] = {
    "description": "word timestamps instead of a transcript: a list of {word, start, end} in seconds (in "
    "multipart, as JSON text); starts non-decreasing, start < end, inside the audio",
    "anyOf": [
        {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["word", "start", "end"],
                "properties": {"word": {"type": "string"}, "start": {"type": "number"}, "end": {"type": "number"}},
            },
        },  # fmt: skip
        {"type": "string"},
        {"type": "null"},
    ],
    "example": [{"word": "go", "start": 0.45, "end": 0.7}, {"word": "forward", "start": 0.7, "end": 1.2}],
}
STYLE_SCHEMA: dict[str, Any] = {
    "description": "a speaking style name (GET /v1/styles), or a mix as JSON weights that sum to 1; default: the "
    "even mix of the model's styles (procedural: neutral)",
    "anyOf": [{"type": "string"}, {"type": "object", "additionalProperties": {"type": "number"}}, {"type": "null"}],
    "example": "neutral",
}


class AnimateOptions(BaseModel):
    """Every field of POST /v1/animate but the audio (multipart form fields, or JSON keys)."""

    model_config = ConfigDict(extra="forbid")

    text: str | None = Field(None, description="the transcript; it is force-aligned to the audio",
                             examples=["go forward ten meters"])  # fmt: skip
    words: Any = Field(None, json_schema_extra=WORDS_SCHEMA)
    style: Any = Field(None, json_schema_extra=STYLE_SCHEMA)
    content: str = Field("all", description="which arrays: offsets, vertices, weights, or all the format carries",
                         json_schema_extra={"enum": list(CONTENTS)}, examples=["weights"])  # fmt: skip
    format: str = Field("glb", description="the output file format", json_schema_extra={"enum": list(FORMATS)},
                        examples=["glb"])  # fmt: skip
    backend: str | None = Field(None, description="model (the joint audio-text network) or procedural (the rule "
                                "rig, needs no model); default: the server's", json_schema_extra={"enum": list(BACKENDS)},
                                examples=["model"])  # fmt: skip
    transcribe: bool = Field(True, description="without text or words: recognise the speech offline (slower); "
                             "false: animate from the audio alone", examples=[False])  # fmt: skip
    blinks: bool = Field(False, description="add seeded natural blinks", examples=[True])
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of the blinks", examples=[0])


@dataclass(frozen=True)
class AnimateUpload:
    """What POST /v1/animate carries: the audio file, optionally the caller's avatar (glb), and the options."""

    audio: bytes
    options: AnimateOptions
    avatar: bytes | None = None


class AnimateJSON(AnimateOptions):
    """The JSON body of POST /v1/animate, for clients that cannot send multipart."""

    audio: str = Field(..., description="the audio file's bytes in base64 (a data: URL prefix is allowed)",
                       json_schema_extra={"contentEncoding": "base64"}, examples=["UklGRiQAAABXQVZFZm10IBAAAAABAAEAgD4AAAB9AAACABAAZGF0YQAAAAA="])  # fmt: skip
    avatar: str | None = Field(None, description="your own ARKit-named avatar (.glb) in base64, to be animated "
                               "instead of the default head (format glb)", json_schema_extra={"contentEncoding": "base64"})  # fmt: skip


def _options_schema(model: type[BaseModel], audio: dict[str, Any]) -> dict[str, Any]:
    schema = model.model_json_schema()
    schema.pop("title", None)
    props = schema["properties"]
    props["audio"] = audio
    schema["properties"] = {"audio": props.pop("audio"), **props}
    schema["required"] = ["audio"]
    return schema


MULTIPART_SCHEMA = _options_schema(AnimateOptions, {"type": "string", "format": "binary", "description":
                                   "the audio file: WAV, FLAC, OGG/Vorbis or Opus, MP3, AIFF; any rate, any channels"})  # fmt: skip


def _as_form_field(prop: dict[str, Any]) -> dict[str, Any]:
    """A multipart field is text (JSON goes in as a string) and never null."""
    prop = {k: v for k, v in prop.items() if k != "anyOf" and not (k == "default" and v is None)}
    if "type" not in prop:
        prop["type"] = "string"
    if not isinstance(prop.get("example", ""), str):
        prop["example"] = json.dumps(prop["example"])
    return prop


MULTIPART_SCHEMA["properties"] = {k: v if k == "audio" else _as_form_field(v)
                                  for k, v in MULTIPART_SCHEMA["properties"].items()}  # fmt: skip
MULTIPART_SCHEMA["properties"]["avatar"] = {
    "type": "string", "format": "binary", "description": "optional: your own ARKit-named avatar (.glb); the "
    "response is that file with a clip driving its morph targets (format glb; X-Avatar-Unmatched lists the targets "
    "nothing drives)"}  # fmt: skip
JSON_SCHEMA = _options_schema(AnimateJSON, AnimateJSON.model_json_schema()["properties"]["audio"])

ANIMATE_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {"schema": MULTIPART_SCHEMA, "encoding": {"audio": {"contentType": "audio/*"}}},
        "application/json": {"schema": JSON_SCHEMA},
    },
}


def _problem(description: str) -> dict[str, Any]:
    return {"description": description, "content": {PROBLEM_MEDIA_TYPE: {"schema": PROBLEM_SCHEMA}}}


_HEADER_DOCS = {
    "X-Request-ID": "the request's id (yours, when you sent one)",
    "X-Frame-Count": "frames in the animation",
    "X-FPS": "frames per second",
    "X-Duration": "seconds of audio (the clip's length)",
    "X-Shape": "shape of each array in the body, e.g. weights=70,52",
    "X-Blendshape-Names": "comma-separated channel names of the weights",
    "X-Word-Source": "where the word timings came from: caller, alignment, transcription or none",
    "X-Text-Used": "whether the text branch was used (false: audio-only; X-Notes says why)",
    "X-Words": "the aligned words as JSON [{word, start, end}], when short enough for a header",
    "X-Notes": "JSON list of notes, e.g. that a transcript could not be aligned and the clip went audio-only",
    "X-Notes-Omitted": "how many notes did not fit in X-Notes (sent only when some did not; json and npz bodies "
    "carry them all)",
    "X-Bilabials-Closed": "how many bilabials (P, B, M) the lip-closure constraint shut the lips over",
    "Server-Timing": "milliseconds per stage: queue, decode, mel, alignment, text_model, model, encode",
}
ANIMATE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "the animation in the requested format; metadata in the headers (and in json/npz bodies)",
        "headers": {k: {"description": v, "schema": {"type": "string"}} for k, v in _HEADER_DOCS.items()},
        "content": {
            **{
                t: {"schema": {"type": "string", "format": "binary"}}
                for t in sorted(set(MEDIA_TYPES.values()))
                if t != "application/json"
            },
            "application/json": {"schema": {"type": "object", "description": "format json: speechmesh.weights/1"}},
        },  # fmt: skip
    },
    400: _problem(
        "bad input: no audio, too short, bad words, unknown style, format, content or backend, a "
        "transcript too long or not UTF-8, a malformed multipart body"
    ),
    401: _problem("an API key is required"),
    408: _problem("the request body stopped arriving (or arrived too slowly)"),
    413: _problem("the upload or the audio is too large"),
    415: _problem("unreadable or unsupported audio, or a body that is neither multipart nor JSON"),
    422: _problem("a field has the wrong type"),
    503: _problem("the queue is full (see Retry-After), the server is shutting down, or no model is loaded"),
    504: _problem("the request did not finish in time"),
}
COMMON_RESPONSES = {401: _problem("an API key is required"), 422: _problem("a field has the wrong type")}


# --- reading a request ------------------------------------------------------------------------------------------


def _limited(receive, limit: int, idle_timeout: float | None = None, total_timeout: float | None = None):
    """The ASGI receive of a request body that may not exceed ``limit`` bytes (checked while it streams).

    ``idle_timeout``: seconds to wait for each next chunk; ``total_timeout``: seconds for the whole body. A client
    that stalls or trickles gets BodyTimeoutError (408), so it holds the connection for bounded time only.
    """
    seen = 0
    end = None if total_timeout is None else time.monotonic() + total_timeout

    async def receive_limited():
        nonlocal seen
        wait = idle_timeout
        if end is not None:
            left = end - time.monotonic()
            wait = left if wait is None else min(wait, left)
        if wait is None:
            message = await receive()
        else:
            try:
                message = await asyncio.wait_for(receive(), max(wait, 0.0))
            except asyncio.TimeoutError:
                raise BodyTimeoutError(
                    f"the request body stopped arriving after {seen} bytes (the server waits {idle_timeout:g} s for "
                    f"each chunk and {total_timeout:g} s for all of it); send the whole body without pauses."
                ) from None
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                raise UploadTooLargeError(f"the request body is over the limit of {limit} bytes; send a shorter or "
                                          "more compressed file (FLAC, OGG, MP3).")  # fmt: skip
        return message

    return receive_limited


class _StrictMultiPartParser(MultiPartParser):
    """Starlette's parser, but a text field that is not UTF-8 is an error rather than silently read as latin-1."""

    def on_part_end(self) -> None:
        part = self._current_part
        if part.file is None:
            try:
                bytes(part.data).decode("utf-8")
            except UnicodeDecodeError as exc:
                name = part.field_name
                detail = (f"field {name!r} is not UTF-8 text (invalid byte at position {exc.start}); send text fields "
                          "encoded as UTF-8.")  # fmt: skip
                raise (InvalidTextError(detail) if name == "text" else InvalidFieldError(detail)) from None
        super().on_part_end()


async def _read_multipart(request: Request) -> Any:
    try:
        async with contextlib.aclosing(request.stream()) as stream:
            return await _StrictMultiPartParser(request.headers, stream, max_files=4, max_fields=32).parse()
    except MultiPartException as exc:
        raise InvalidMultipartError(f"the multipart body is malformed ({exc.message}); send multipart/form-data "
                                    "with the boundary of its Content-Type and complete parts.") from None  # fmt: skip


def _decode_base64(text: str, name: str) -> bytes:
    if text.startswith("data:") and "," in text:
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise InvalidFieldError(f"`{name}` is not valid base64; send the file's bytes in standard base64 "
                                "(RFC 4648, with padding).") from None  # fmt: skip


def _validation_error(exc: ValidationError) -> InvalidFieldError:
    errors = [{"field": ".".join(str(p) for p in e["loc"]), "message": e["msg"]} for e in exc.errors()]
    detail = "; ".join(f"{e['field'] or 'body'}: {e['message']}" for e in errors)
    err = InvalidFieldError(f"invalid fields: {detail}.")
    err.errors = errors  # type: ignore[attr-defined]
    return err


async def read_animate(request: Request, max_upload_bytes: int, *, body_timeout: float | None = None,
                       body_total_timeout: float | None = None) -> AnimateUpload:  # fmt: skip
    """The audio bytes, the avatar and the options of POST /v1/animate, from multipart or JSON.

    ``body_timeout``: seconds to wait for each chunk of the body; ``body_total_timeout``: for all of it (408).
    """
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    limit = max_upload_bytes if ctype != "application/json" else max_upload_bytes * 4 // 3 + 65536  # base64
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise UploadTooLargeError(f"the request body is {int(length)} bytes, over the limit of {limit}; send a shorter "
                                  "or more compressed file (FLAC, OGG, MP3).")  # fmt: skip
    body_request = Request(request.scope, receive=_limited(request.receive, limit, body_timeout, body_total_timeout))
    if ctype == "multipart/form-data":
        form = await _read_multipart(body_request)
        try:
            fields: dict[str, str] = {}
            audio: bytes | None = None
            avatar: bytes | None = None
            for key, value in form.multi_items():
                if key not in FORM_FIELDS:
                    raise InvalidFieldError(f"unknown field {key!r}; the fields are: {', '.join(FORM_FIELDS)}.")
                if key == "audio":
                    audio = await value.read() if isinstance(value, UploadFile) else value.encode()
                elif key == "avatar":
                    if not isinstance(value, UploadFile):
                        raise InvalidFieldError("field 'avatar' must be a .glb file (curl -F avatar=@head.glb).")
                    avatar = await value.read()
                elif isinstance(value, UploadFile):
                    raise InvalidFieldError(f"field {key!r} must be text, not a file.")
                else:
                    fields[key] = value
        finally:
            await form.close()
        if not audio:
            raise MissingAudioError("no audio: send the audio file in the multipart field `audio` "
                                    "(e.g. curl -F audio=@clip.wav).")  # fmt: skip
        try:
            return AnimateUpload(audio, AnimateOptions.model_validate(fields), avatar or None)
        except ValidationError as exc:
            raise _validation_error(exc) from None
    if ctype == "application/json":
        body = await body_request.body()
        try:
            doc = json.loads(body)
        except (ValueError, RecursionError) as exc:  # also not UTF-8, nested too deep, an integer of 4300+ digits
            raise InvalidFieldError(f"the body is not valid JSON ({str(exc)[:200]}).") from None
        if not isinstance(doc, dict):
            raise InvalidFieldError("the JSON body must be an object with `audio` (base64) and the options.")
        if not doc.get("audio"):
            raise MissingAudioError("no audio: put the audio file's bytes, base64-encoded, in the JSON field `audio`.")
        try:
            parsed = AnimateJSON.model_validate(doc)
        except ValidationError as exc:
            raise _validation_error(exc) from None
        avatar = _decode_base64(parsed.avatar, "avatar") if parsed.avatar else None
        options = AnimateOptions.model_validate(parsed.model_dump(exclude={"audio", "avatar"}))
        return AnimateUpload(_decode_base64(parsed.audio, "audio"), options, avatar)
    raise UnsupportedMediaTypeError(
        f"POST /v1/animate takes multipart/form-data (field `audio`) or application/json (base64 `audio`), not "
        f"{ctype or 'a body without a Content-Type'}."
    )


async def _until_disconnected(receive) -> None:
    while (await receive())["type"] != "http.disconnect":
        pass


async def _unless_disconnected(work, request: Request):
    """Await ``work`` unless the client goes away first; then cancel it, which drops its queued stages."""
    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_until_disconnected(request.receive))
    try:
        done, _ = await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watcher.cancel()
    if task in done:
        return task.result()
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError, SpeechmeshError):
        await task
    raise ClientDisconnect


# --- the response -----------------------------------------------------------------------------------------------


def _ascii_json(value: Any) -> str:
    return json.dumps(value, ensure_ascii=True, separators=(",", ":"))


def _shapes(animation: Animation, content: str) -> str:
    t = animation.n_frames
    v = int(animation.template.vertices.shape[0])
    shapes = {"offsets": (t, v, 3), "vertices": (t, v, 3)}
    if animation.weights is not None:
        shapes["weights"] = tuple(animation.weights.shape)
    names = [content] if content != "all" else list(shapes)
    return ";".join(f"{n}={','.join(map(str, shapes[n]))}" for n in names if n in shapes)


def notes_header(notes: list, limit: int = MAX_HEADER_NOTES) -> tuple[str, int]:
    """The notes as a JSON list of at most ``limit`` characters, and how many did not fit.

    Whole notes are dropped from the end (never the JSON cut in the middle, which no client could parse); the
    count goes in ``X-Notes-Omitted``. json and npz bodies carry every note under ``metadata``.
    """
    kept = [str(n) for n in notes]
    text = _ascii_json(kept)
    while len(text) > limit:
        kept.pop()
        text = _ascii_json(kept)
    return text, len(notes) - len(kept)


def result_headers(animation: Animation, encoded: Encoded, content: str, request_id: str) -> dict[str, str]:
    meta = animation.metadata
    headers = {
        "X-Frame-Count": str(animation.n_frames),
        "X-FPS": f"{animation.fps:g}",
        "X-Duration": f"{animation.duration:.6g}",
        "X-Shape": _shapes(animation, content),
        "X-Content": content,
        "X-Model": animation.model_id,
        "X-Backend": str(meta.get("backend", "")),
        "X-Word-Source": str(meta.get("word_source", "")),
        "X-Text-Used": "true" if meta.get("text_used") else "false",
        "Content-Disposition": f'attachment; filename="speechmesh-{request_id}.{encoded.extension}"',
    }
    headers["X-Notes"], omitted = notes_header(meta.get("notes", []))
    if omitted:
        headers["X-Notes-Omitted"] = str(omitted)
    headers["X-Bilabials-Closed"] = str(int(meta.get("bilabials_closed", 0)))
    if animation.weights is not None:
        headers["X-Blendshape-Names"] = ",".join(animation.weight_names)
    if encoded.metadata.get("space") == "avatar":  # the caller's own avatar: say what it could not follow
        headers["X-Avatar-Unmatched"] = _ascii_json(encoded.metadata.get("unmatched_targets", []))[:4000]
        headers["X-Avatar-Missing"] = _ascii_json(encoded.metadata.get("missing_channels", []))[:4000]
    words = _ascii_json(meta.get("words", []))
    if len(words) <= MAX_HEADER_JSON:
        headers["X-Words"] = words
    else:
        headers["X-Words-Omitted"] = (f"{len(meta.get('words', []))} words are too many for a header; the json and npz "
                                      "formats carry them all")  # fmt: skip
    timings = {k: v for k, v in meta.get("timings", {}).items() if k != "batch_size"}
    headers["Server-Timing"] = ", ".join(f"{k};dur={1e3 * float(v):.1f}" for k, v in timings.items())
    return headers


def request_metadata(animation: Animation, request_id: str) -> dict[str, Any]:
    meta = animation.metadata
    keys = (
        "backend",
        "transcript",
        "word_source",
        "text_used",
        "unaligned_words",
        "notes",
        "bilabials_closed",
        "timings",
    )
    return {"request_id": request_id, **{k: meta.get(k) for k in keys}}


def annotate(encoded: Encoded, animation: Animation, request_id: str) -> bytes:
    """json and npz bodies also carry the request's metadata (notes, word source, timings) under ``metadata``."""
    data = encoded.data
    if encoded.extension == "json" and data.endswith(b"}") and b'"metadata":' not in data:
        return data[:-1] + b',"metadata":' + _ascii_json(request_metadata(animation, request_id)).encode() + b"}"
    if encoded.extension == "npz":
        buf = io.BytesIO(data)
        with zipfile.ZipFile(buf, "a") as zf:
            if "metadata.npy" not in zf.namelist():
                with zf.open("metadata.npy", "w") as member:
                    text = np.asarray(json.dumps(request_metadata(animation, request_id)))
                    np.lib.format.write_array(member, text, allow_pickle=False)
        return buf.getvalue()
    return data


# --- middleware: request ids, API keys, metrics, last-resort errors ---------------------------------------------


class ServiceMiddleware:
    def __init__(self, app, *, api_keys: list[bytes], metrics: Metrics) -> None:
        self.app = app
        self.api_keys = api_keys
        self.metrics = metrics

    def _authorized(self, scope) -> bool:
        if not self.api_keys or scope["path"] in PUBLIC_PATHS:
            return True
        return bearer_matches(dict(scope.get("headers", [])).get(b"authorization", b""), self.api_keys)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = dict(scope.get("headers", [])).get(b"x-request-id", b"").decode("latin-1")
        request_id = new_request_id(incoming)
        scope.setdefault("state", {})["request_id"] = request_id
        token = REQUEST_ID_VAR.set(request_id)  # every log line of this request names it
        started = time.perf_counter()
        status = 500
        response_started = False

        async def send_with_id(message) -> None:
            nonlocal status, response_started
            if message["type"] == "http.response.start":
                status, response_started = message["status"], True
                MutableHeaders(scope=message)["X-Request-ID"] = request_id
            await send(message)

        try:
            if not self._authorized(scope):
                exc = UnauthorizedError("this server needs an API key: send `Authorization: Bearer <key>`.")
                response = problem_response(401, exc.kind, exc.detail, headers=error_headers(exc),
                                            instance=scope["path"], request_id=request_id)  # fmt: skip
                await response(scope, receive, send_with_id)
                return
            await self.app(scope, receive, send_with_id)
        except ClientDisconnect:  # the client went away while uploading: nobody to answer
            status = 499
        except Exception:
            log.exception("unhandled error in request %s", request_id)
            if not response_started:
                response = problem_response(500, "internal-error", "an internal error occurred; report the request "
                                            f"id {request_id}.", instance=scope["path"], request_id=request_id)  # fmt: skip
                await response(scope, receive, send_with_id)
        finally:
            route = getattr(scope.get("route"), "path", "other")
            seconds = time.perf_counter() - started
            self.metrics.observe_request(route, scope.get("method", ""), status, seconds)
            log_access(route, scope.get("method", ""), status, seconds, request_id)
            REQUEST_ID_VAR.reset(token)


# --- the app ----------------------------------------------------------------------------------------------------


def create_app(
    settings: ServerSettings | None = None, *, pool: WorkerPool | None = None, grpc: bool = False
) -> FastAPI:
    """An app with its own worker pool (started by the app's lifespan) and its own metrics registry.

    ``grpc``: the lifespan also serves the gRPC front end on ``settings.grpc_port``, over the same pool.
    """
    settings = settings or ServerSettings()
    metrics = Metrics(settings.max_batch_size)
    if pool is None:
        pool = WorkerPool(settings.pipeline_settings(), settings.pool_settings(), observer=metrics)
    else:
        pool.observer = metrics
    metrics.track_depths(pool.depths)

    lifespans = 0  # test harnesses may nest a second lifespan on the same app: the last one out closes the pool

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        nonlocal lifespans
        lifespans += 1
        await asyncio.to_thread(pool.start)
        grpc_server = None
        if grpc:
            from .grpc_server import start_grpc_server

            grpc_server = await start_grpc_server(pool, settings, metrics)
        try:
            yield
        finally:
            lifespans -= 1
            if grpc_server is not None:
                await grpc_server.stop(settings.graceful_shutdown_seconds)
            if lifespans == 0:
                await pool.aclose(settings.graceful_shutdown_seconds)

    app = FastAPI(
        title="speechmesh",
        version="0.1.0",
        summary="Speech in, 3D face animation out.",
        description=_DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings, app.state.pool, app.state.metrics = settings, pool, metrics
    keys = settings.all_api_keys()
    app.add_middleware(ServiceMiddleware, api_keys=keys, metrics=metrics)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type", "X-Request-ID"],
                           expose_headers=RESULT_HEADERS)  # fmt: skip
    _install_error_handlers(app, pool, metrics)

    def backend_of(name: str | None) -> str:
        return resolve_backend(name, settings.backend, pool.pipeline.has_model)

    @app.post("/v1/animate", response_class=Response, responses=ANIMATE_RESPONSES, tags=["animation"],
              openapi_extra={"requestBody": ANIMATE_BODY}, summary="Animate a face from speech")  # fmt: skip
    async def animate(request: Request) -> Response:
        """Audio and a transcript (or word timestamps) in; the animation in the requested format out."""
        upload = await read_animate(request, settings.max_upload_bytes, body_timeout=settings.body_timeout_seconds,
                                    body_total_timeout=settings.request_timeout)  # fmt: skip
        audio, opts = upload.audio, upload.options
        check_text_length(opts.text, settings.max_text_chars)
        fmt = _check_format(opts.format)
        if upload.avatar is not None and fmt != "glb":
            raise InvalidFieldError(f"an avatar is animated into its own glb file; send format glb, not {fmt}.")
        check_content(opts.content)
        backend = backend_of(opts.backend)
        job = AnimateRequest(audio=audio, text=opts.text or None, words=opts.words, style=opts.style,
                             backend=backend, transcribe=opts.transcribe, blinks=opts.blinks, seed=opts.seed)  # type: ignore[arg-type]  # fmt: skip
        try:
            animation = await _unless_disconnected(pool.submit(job, time.monotonic() + settings.request_timeout),
                                                   request)  # fmt: skip
        except ClientDisconnect:
            return Response(status_code=499)  # nginx's "client closed request": nobody reads it, the metrics count it
        except UnknownStyleError as exc:
            exc.valid = pool.pipeline.styles(backend)  # type: ignore[attr-defined]
            raise
        t0 = time.perf_counter()
        encoded = await pool.encode(animation, fmt, opts.content, avatar_glb=upload.avatar)
        animation.metadata["timings"]["encode"] = time.perf_counter() - t0
        request_id = request.scope["state"]["request_id"]
        return Response(annotate(encoded, animation, request_id), media_type=encoded.media_type,
                        headers=result_headers(animation, encoded, opts.content, request_id))  # fmt: skip

    @app.get("/v1/model", tags=["model"], summary="The model card", responses={
        200: {"content": {"application/json": {"example": {"format": "speechmesh-model/1", "id": "speechmesh-default-v1",
                                                           "fps": 25.0, "output_space": "weights",
                                                           "styles": ["calm", "lively"]}}}},
        503: _problem("no model is loaded (backend procedural only)"), 401: COMMON_RESPONSES[401]})  # fmt: skip
    async def model_card() -> JSONResponse:
        """id, fps, styles, output space and basis names, training and metrics of the loaded model."""
        if not pool.pipeline.has_model:
            raise ModelUnavailableError("no model is loaded; this server animates with backend 'procedural' only "
                                        "(GET /v1/styles?backend=procedural).")  # fmt: skip
        return JSONResponse(jsonable_encoder(pool.pipeline.predictor.card.to_json()))

    @app.get("/v1/styles", tags=["model"], summary="Speaking styles", responses={
        200: {"content": {"application/json": {"example": {"backend": "model", "styles": ["calm", "lively"],
                                                           "default": "the even mix of all styles",
                                                           "mix_example": {"calm": 0.5, "lively": 0.5}}}}},
        **COMMON_RESPONSES, 400: _problem("unknown backend"), 503: _problem("no model is loaded")})  # fmt: skip
    async def styles(
        backend: str | None = Query(
            None,
            description="model or procedural; default: the server's",
            json_schema_extra={"enum": list(BACKENDS)},
            examples=["procedural"],
        ),  # fmt: skip
    ) -> dict[str, Any]:
        """The style names the `style` field takes, for a backend."""
        name = backend_of(backend)
        names = pool.pipeline.styles(name)  # type: ignore[arg-type]
        default = "the even mix of all styles" if name == "model" else "neutral"
        mix = {n: round(1.0 / min(2, len(names)), 6) for n in names[:2]}
        return {"backend": name, "styles": names, "default": default, "mix_example": mix}

    @app.get("/healthz", tags=["operations"], summary="Alive")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["operations"], summary="Ready: model loaded, pool up",
             responses={503: _problem("starting, stopping, or the default backend's model is missing")})  # fmt: skip
    async def readyz() -> JSONResponse:
        if not pool.ready:
            raise NotReadyError("the worker pool is starting or stopping; retry shortly.")
        has_model = pool.pipeline.has_model
        if settings.backend == "model" and not has_model:
            raise ModelUnavailableError("the default backend is 'model' but no model is loaded; give --model-dir, or "
                                        "--backend procedural.")  # fmt: skip
        return JSONResponse({
            "status": "ready",
            "model": pool.pipeline.predictor.card.id if has_model else None,
            "default_backend": settings.backend,
            "backends": ["model", "procedural"] if has_model else ["procedural"],
            "pool": pool.depths(),
            "limits": {"max_audio_seconds": settings.max_audio_seconds, "max_upload_bytes": settings.max_upload_bytes,
                       "max_batch_size": settings.max_batch_size, "queue_length": settings.queue_length,
                       "request_timeout": settings.request_timeout},
        })  # fmt: skip

    @app.get("/metrics", tags=["operations"], summary="Prometheus metrics", response_class=Response,
             responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}, 401: COMMON_RESPONSES[401]})  # fmt: skip
    async def prometheus() -> Response:
        return Response(metrics.render(), media_type=metrics.content_type)

    @app.get("/problems/{kind}", tags=["operations"], summary="What a problem type means",
             responses={404: _problem("no such problem type"), **COMMON_RESPONSES})  # fmt: skip
    async def problem_doc(
        kind: str = FastAPIPath(..., description="a problem's kind", examples=["unknown-style"]),
    ) -> JSONResponse:
        if kind not in KINDS:
            raise StarletteHTTPException(404, f"no problem type {kind!r}; the types are: {', '.join(KINDS)}.")
        status, title, description = KINDS[kind]
        return JSONResponse({"kind": kind, "status": status, "title": title, "description": description})

    _mount_web_demo(app)
    return app


WEB_DIR = Path(__file__).parent / "web"  # the built web demo (clients/web, `make web`); not in git


def _mount_web_demo(app: FastAPI) -> None:
    """The web demo at ``/`` when it is built; otherwise ``/`` says how to build it."""
    if (WEB_DIR / "index.html").exists():
        # the router's fallback, not a mount at "/": a mount would answer every path, so OPTIONS /v1/animate got the
        # files' 405 (Allow: GET, HEAD) instead of the route's (Allow: POST)
        app.router.default = StaticFiles(directory=WEB_DIR, html=True)
        return

    @app.get("/", include_in_schema=False)
    async def web_missing() -> HTMLResponse:
        return HTMLResponse("<!doctype html><title>speechmesh</title><p>The web demo is not built: run <code>make "
                            "web</code> (or <code>make run</code>). The API is at <a href=/docs>/docs</a>.</p>")  # fmt: skip


def _install_error_handlers(app: FastAPI, pool: WorkerPool, metrics: Metrics) -> None:
    static_valid = {UnknownFormatError: list(FORMATS), UnsupportedContentError: list(CONTENTS)}

    @app.exception_handler(SpeechmeshError)
    async def speechmesh_error(request: Request, exc: SpeechmeshError) -> JSONResponse:
        if isinstance(exc, (QueueFullError, PoolClosedError)):
            metrics.rejected.labels(exc.kind).inc()
        valid = getattr(exc, "valid", None) or next((v for t, v in static_valid.items() if isinstance(exc, t)), None)
        return problem_response(status_of(exc), exc.kind, exc.detail, headers=error_headers(exc),
                                instance=request.url.path, request_id=request.scope["state"].get("request_id"),
                                valid=valid, errors=getattr(exc, "errors", None))  # fmt: skip

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"field": ".".join(str(p) for p in e["loc"]), "message": e["msg"]} for e in exc.errors()]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        return problem_response(422, "invalid-field", f"invalid fields: {detail}.", instance=request.url.path,
                                request_id=request.scope["state"].get("request_id"), errors=errors)  # fmt: skip

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        body = problem_body(exc.status_code, None, str(exc.detail), instance=request.url.path,
                            request_id=request.scope["state"].get("request_id"))  # fmt: skip
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers, media_type=PROBLEM_MEDIA_TYPE)


_DESCRIPTION = """
Turns speech (audio plus a transcript or word timestamps) into 3D face animation with the joint audio-text
model of Fan et al. 2022, or with the procedural rig (backend `procedural`, no model needed).

`POST /v1/animate` takes multipart/form-data (the audio file in `audio`) or JSON with the audio in base64, and
answers with the file in the requested `format`: `glb` (model/gltf-binary, morph-target animation of the default
head), `usdz`/`usdc`/`usda` (USD), `json` (blendshape weights per frame), `npz`, `npy`, `f32` (arrays).
Metadata comes in headers: `X-Request-ID`, `X-Frame-Count`, `X-FPS`, `X-Shape`, `X-Blendshape-Names`,
`X-Words` (the aligned words), `X-Notes` (for example that a transcript could not be aligned and the clip was
animated from the audio alone), `Server-Timing`; json and npz bodies carry it under `metadata`.

Errors are RFC 9457 `application/problem+json`; `detail` says what to change, `type` is `/problems/<kind>`.
When the server has API keys, every route but `/healthz` and `/readyz` needs `Authorization: Bearer <key>`.

    curl -F audio=@clip.wav -F text="go forward ten meters" -F format=glb http://127.0.0.1:8000/v1/animate -o a.glb
"""
