"""The animation area of the REST API: ``POST /v1/animate``, its typed inputs, how its body is read, and the
metadata headers of its answer.

The body is multipart/form-data (``AnimateForm``) or JSON with base64 audio (``AnimateJSON``). It is read by the
``read_upload`` dependency rather than by FastAPI's own form parsing, for what that cannot do: a size limit and
idle/total timeouts enforced while the body streams in (413 and 408 before the rest is read), text fields
refused unless UTF-8, unknown fields refused, and both media types on one route. The schema of both bodies is
generated from the two models (``request_body``), and the API key is checked (a router dependency) before the
body is read.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import io
import json
import time
import zipfile
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, WithJsonSchema
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from ...animation import Animation
from ...emotion import AUTO, EMOTION_NAMES, InvalidEmotionError, check_strength, parse_emotion
from ...errors import InvalidTextError, SpeechmeshError, UnknownStyleError
from ...exporters import CONTENTS, FORMATS, MEDIA_TYPES, Encoded
from ...exporters import check_format as _check_format
from ...exporters.base import check_content
from ...pipeline import BACKENDS, AnimateRequest
from ..common import check_text_length, resolve_backend
from ..deps import API_KEY, PoolDep, SettingsDep
from ..problems import (
    BodyTimeoutError,
    InvalidFieldError,
    InvalidMultipartError,
    MissingAudioError,
    UnsupportedMediaTypeError,
    UploadTooLargeError,
    problem_doc,
)

MAX_HEADER_NOTES = 4000  # characters of notes JSON in X-Notes; the notes that do not fit are counted in X-Notes-Omitted
MAX_HEADER_JSON = 6000  # bytes of words JSON that still go in a header; longer lists are only in json/npz bodies
RESULT_HEADERS = ["X-Request-ID", "X-Frame-Count", "X-FPS", "X-Duration", "X-Shape", "X-Content", "X-Model",
                  "X-Backend", "X-Blendshape-Names", "X-Word-Source", "X-Text-Used", "X-Words", "X-Words-Omitted",
                  "X-Notes", "X-Notes-Omitted", "X-Bilabials-Closed", "X-Emotion", "X-Emotion-Omitted", "X-Avatar-Unmatched", "X-Avatar-Missing",
                  "X-Avatar-Unmatched-Omitted", "X-Avatar-Missing-Omitted", "Server-Timing", "Retry-After", "Content-Disposition"]  # fmt: skip

# --- the request: typed models, the schema generated from them --------------------------------------------------

WORDS_EXAMPLE = [{"word": "go", "start": 0.45, "end": 0.7}, {"word": "forward", "start": 0.7, "end": 1.2}]
WORDS_DOC = ("word timestamps instead of a transcript: a list of {word, start, end} in seconds; starts "
             "non-decreasing, start < end, inside the audio")  # fmt: skip
EMOTION_EXAMPLE = [{"time": 0.0, "emotion": {"joy": 0.8}}, {"time": 1.0, "emotion": {"sadness": 0.5}}]
EMOTION_DOC = ("the emotion to animate: 'auto' (the default: read per phrase from the voice and the words), 'neutral', "
               "one of A2F-3D's ten names (amazement, anger, cheekiness, disgust, fear, grief, joy, outofbreath, pain, "
               "sadness) at 1.0, a mix of them as JSON weights 0–1 such as {\"joy\": 0.6, \"amazement\": 0.3}, or a "
               "JSON list of time codes [{time, emotion}] in seconds, increasing, inside the audio, interpolated "
               "between them; the response reports what was used (X-Emotion, and metadata.emotion in json/npz), in "
               "the time-coded form this field takes back")  # fmt: skip
EMOTION_STRENGTH_DOC = "0–1: scales every emotion weight (auto's and yours); 0 animates without emotion"
STYLE_DOC = ("a speaking style name (GET /v1/styles), or a mix as JSON weights that sum to 1; default: the even mix "
             "of the model's styles (procedural: neutral)")  # fmt: skip


class WordTiming(BaseModel):
    """One word of ``words``: its text and its span in seconds from the start of the audio."""

    word: str
    start: float
    end: float


def inline_defs(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with its ``$defs`` references replaced by the definitions (an operation's body schema has no
    ``$defs`` of its own in OpenAPI)."""
    defs = schema.pop("$defs", {})

    def resolve(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return resolve({k: v for k, v in defs[ref.rsplit("/", 1)[1]].items() if k != "title"})
            return {k: resolve(v) for k, v in node.items()}
        if isinstance(node, list):
            return [resolve(v) for v in node]
        return node

    return resolve(schema)


def schema_of(tp: Any) -> WithJsonSchema:
    """A field's JSON schema generated from a type, for fields validated later than pydantic could (words and style
    are checked by the pipeline, which answers invalid-words or unknown-style rather than a bare type error)."""
    return WithJsonSchema(inline_defs(TypeAdapter(tp).json_schema()))


class _Fields(BaseModel):
    """The fields of POST /v1/animate that are the same in both bodies."""

    model_config = ConfigDict(extra="forbid")

    text: str | None = Field(None, description="the transcript; it is force-aligned to the audio",
                             examples=["go forward ten meters"])  # fmt: skip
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
    # The range is checked with the emotion (invalid-emotion, 400, as gRPC's INVALID_ARGUMENT), not by pydantic.
    emotion_strength: float = Field(1.0, description=EMOTION_STRENGTH_DOC, examples=[0.7],
                                    json_schema_extra={"minimum": 0, "maximum": 1})  # fmt: skip


class EmotionKey(BaseModel):
    """One time code of a time-coded ``emotion``: from ``time`` (seconds) on, this emotion (a name or a mix)."""

    time: float
    emotion: str | dict[str, float]


class AnimateOptions(_Fields):
    """Every field of POST /v1/animate but the files, validated; ``words`` and ``style`` as sent (JSON text or
    JSON values), for the pipeline to check."""

    words: Annotated[Any, schema_of(list[WordTiming] | str | None)] = Field(
        None, description=WORDS_DOC, examples=[WORDS_EXAMPLE]
    )
    style: Annotated[Any, schema_of(str | dict[str, float] | None)] = Field(
        None, description=STYLE_DOC, examples=["neutral"])  # fmt: skip
    emotion: Annotated[Any, schema_of(str | dict[str, float] | list[EmotionKey] | None)] = Field(
        None, description=EMOTION_DOC, examples=["joy", {"joy": 0.6, "amazement": 0.3}, EMOTION_EXAMPLE])  # fmt: skip


class AnimateForm(_Fields):
    """The multipart/form-data body of POST /v1/animate: the files, and text fields (JSON values as JSON text)."""

    audio: bytes = Field(description="the audio file: WAV, FLAC, OGG/Vorbis or Opus, MP3, AIFF; any rate, any channels")
    avatar: bytes | None = Field(None, description="optional: your own ARKit-named avatar (.glb); the response is "
                                 "that file with a clip driving its morph targets (format glb; X-Avatar-Unmatched "
                                 "lists the targets nothing drives)")  # fmt: skip
    words: str | None = Field(None, description=WORDS_DOC + ", as JSON text", examples=[json.dumps(WORDS_EXAMPLE)])
    style: str | None = Field(None, description=STYLE_DOC, examples=["neutral", '{"calm": 0.5, "lively": 0.5}'])
    emotion: str | None = Field(None, description=EMOTION_DOC + " (mixes and lists as JSON text)",
                                examples=["joy", '{"joy": 0.6, "amazement": 0.3}', json.dumps(EMOTION_EXAMPLE)])  # fmt: skip


class AnimateJSON(AnimateOptions):
    """The JSON body of POST /v1/animate, for clients that cannot send multipart."""

    audio: str = Field(..., description="the audio file's bytes in base64 (a data: URL prefix is allowed)",
                       json_schema_extra={"contentEncoding": "base64"}, examples=["UklGRiQAAABXQVZFZm10IBAAAAABAAEAgD4AAAB9AAACABAAZGF0YQAAAAA="])  # fmt: skip
    avatar: str | None = Field(None, description="your own ARKit-named avatar (.glb) in base64, to be animated "
                               "instead of the default head (format glb)", json_schema_extra={"contentEncoding": "base64"})  # fmt: skip


FORM_FIELDS = tuple(AnimateForm.model_fields)  # what a multipart body may carry: the model's fields, nothing else
FILE_FIELDS = ("audio", "avatar")


def request_body(media: dict[str, type[BaseModel]]) -> dict[str, Any]:
    """The ``openapi_extra`` of a route whose body a dependency reads: each media type's schema is its model's."""
    content = {}
    for media_type, body_model in media.items():
        schema = inline_defs(body_model.model_json_schema())
        schema.pop("title", None)
        content[media_type] = {"schema": schema}
    return {"requestBody": {"required": True, "content": content}}


@dataclass(frozen=True)
class AnimateUpload:
    """What POST /v1/animate carries: the audio file, optionally the caller's avatar (glb), and the options."""

    audio: bytes
    options: AnimateOptions
    avatar: bytes | None = None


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


async def read_upload(request: Request, settings: SettingsDep) -> AnimateUpload:
    """The ``Depends`` that reads POST /v1/animate's body within the server's size and time limits."""
    return await read_animate(request, settings.max_upload_bytes, body_timeout=settings.body_timeout_seconds,
                              body_total_timeout=settings.request_timeout)  # fmt: skip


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
    """A list (the notes, an avatar's unmatched names) as a JSON list of at most ``limit`` characters, and how many
    items did not fit.

    Whole items are dropped from the end (never the JSON cut in the middle, which no client could parse); the
    count goes in an ``-Omitted`` header beside it. json and npz bodies carry every note under ``metadata``.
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
        for header, key in (("X-Avatar-Unmatched", "unmatched_targets"), ("X-Avatar-Missing", "missing_channels")):
            headers[header], omitted = notes_header(encoded.metadata.get(key, []))
            if omitted:
                headers[f"{header}-Omitted"] = str(omitted)
    words = _ascii_json(meta.get("words", []))
    if len(words) <= MAX_HEADER_JSON:
        headers["X-Words"] = words
    else:
        headers["X-Words-Omitted"] = (f"{len(meta.get('words', []))} words are too many for a header; the json and npz "
                                      "formats carry them all")  # fmt: skip
    if meta.get("emotion") is not None:
        emotion = _ascii_json(meta["emotion"])
        if len(emotion) <= MAX_HEADER_JSON:
            headers["X-Emotion"] = emotion
        else:
            headers["X-Emotion-Omitted"] = (f"{len(meta['emotion']['track'])} emotion time codes are too many for a "
                                            "header; the json and npz formats carry them all")  # fmt: skip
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
        "emotion",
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


def _emotion_problem(exc: InvalidEmotionError, name: str) -> InvalidEmotionError:
    """``exc`` with the field it is about in ``errors`` and, for ``emotion``, the names it takes in ``valid``."""
    exc.errors = [{"field": name, "message": str(exc)}]  # type: ignore[attr-defined]
    if name == "emotion":
        exc.valid = [AUTO, *EMOTION_NAMES]  # type: ignore[attr-defined]
    return exc


def check_emotion(spec: Any, strength: float) -> Any:
    """The request's emotion as the pipeline takes it (None: auto), checked before it takes a place in the queue:
    names, weights, JSON and the order of time codes here; time codes past the audio's end once it is decoded."""
    try:
        check_strength(strength)
    except InvalidEmotionError as exc:
        raise _emotion_problem(exc, "emotion_strength") from None
    try:
        parse_emotion(spec)
    except InvalidEmotionError as exc:
        raise _emotion_problem(exc, "emotion") from None
    return AUTO if spec is None else spec


# --- the route --------------------------------------------------------------------------------------------------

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
    "X-Emotion": "the emotion used, as JSON {source: auto, request or neutral; strength; track: the time codes "
    "[{time, emotion}] (what `emotion` takes, so it can be sent back changed); applied_by: network, rig or null}",
    "X-Emotion-Omitted": "why X-Emotion is absent: too many time codes for a header (json and npz bodies carry them)",
    "Server-Timing": "milliseconds per stage: queue, decode, mel, alignment, text_model, model, encode",
}
ANIMATE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "the animation in the requested format; metadata in the headers (and in json/npz bodies)",
        "headers": {k: {"description": v, "schema": {"type": "string"}} for k, v in _HEADER_DOCS.items()},
        "content": {
            **{t: {"schema": {"type": "string", "format": "binary"}} for t in sorted(set(MEDIA_TYPES.values()))
               if t != "application/json"},
            "application/json": {"schema": {"type": "object", "description": "format json: speechmesh.weights/1"}},
        },
    },
    400: problem_doc("bad input: no audio, too short, bad words, unknown style, format, content or backend, a "
                     "transcript too long or not UTF-8, a malformed multipart body, an emotion or emotion_strength "
                     "the service cannot use (invalid-emotion)"),
    401: problem_doc("an API key is required"),
    408: problem_doc("the request body stopped arriving (or arrived too slowly)"),
    413: problem_doc("the upload or the audio is too large"),
    415: problem_doc("unreadable or unsupported audio, or a body that is neither multipart nor JSON"),
    422: problem_doc("a field has the wrong type"),
    503: problem_doc("the queue is full (see Retry-After), the server is shutting down, or no model is loaded"),
    504: problem_doc("the request did not finish in time"),
}  # fmt: skip

router = APIRouter(tags=["animation"], dependencies=API_KEY)


@router.post("/v1/animate", response_class=Response, responses=ANIMATE_RESPONSES, summary="Animate a face from speech",
             openapi_extra=request_body({"multipart/form-data": AnimateForm, "application/json": AnimateJSON}))  # fmt: skip
async def animate(request: Request, upload: Annotated[AnimateUpload, Depends(read_upload)], settings: SettingsDep,
                  pool: PoolDep) -> Response:  # fmt: skip
    """Audio and a transcript (or word timestamps) in; the animation in the requested format out."""
    audio, opts = upload.audio, upload.options
    check_text_length(opts.text, settings.max_text_chars)
    fmt = _check_format(opts.format)
    if upload.avatar is not None and fmt != "glb":
        raise InvalidFieldError(f"an avatar is animated into its own glb file; send format glb, not {fmt}.")
    check_content(opts.content)
    backend = resolve_backend(opts.backend, settings.backend, pool.pipeline.has_model)
    emotion = check_emotion(opts.emotion, opts.emotion_strength)
    job = AnimateRequest(audio=audio, text=opts.text or None, words=opts.words, style=opts.style,
                         backend=backend, transcribe=opts.transcribe, blinks=opts.blinks, seed=opts.seed,
                         emotion=emotion, emotion_strength=opts.emotion_strength)  # type: ignore[arg-type]  # fmt: skip
    try:
        animation = await _unless_disconnected(pool.submit(job, time.monotonic() + settings.request_timeout),
                                               request)  # fmt: skip
    except ClientDisconnect:
        return Response(status_code=499)  # nginx's "client closed request": nobody reads it, the metrics count it
    except UnknownStyleError as exc:
        exc.valid = pool.pipeline.styles(backend)  # type: ignore[attr-defined]
        raise
    except InvalidEmotionError as exc:  # only the audio's length is checked after the body: a time code past it
        raise _emotion_problem(exc, "emotion") from None
    t0 = time.perf_counter()
    encoded = await pool.encode(animation, fmt, opts.content, avatar_glb=upload.avatar)
    animation.metadata["timings"]["encode"] = time.perf_counter() - t0
    request_id = request.scope["state"]["request_id"]
    return Response(annotate(encoded, animation, request_id), media_type=encoded.media_type,
                    headers=result_headers(animation, encoded, opts.content, request_id))  # fmt: skip
