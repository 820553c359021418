"""gRPC clients for ``speechmesh.v1.Animator``: ``GrpcClient`` (blocking) and ``AsyncGrpcClient`` (grpc.aio).

``animate`` is REST's POST /v1/animate; ``stream_animate`` feeds a WAV file or any (async) iterator of PCM chunks
(and word events) to StreamAnimate, at real-time pace or as fast as possible, and yields frames as they arrive.
"""

from __future__ import annotations

import importlib
import json
import os
import time
from collections import deque
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator, Mapping
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import grpc
import grpc.aio
import numpy as np

from .audio import FLOAT32, PCM16, PcmAudio, apaced, chunks, paced, read_wav
from .errors import ApiError, TransportError, make_error
from .rest import AudioInput, StyleInput, read_audio
from .results import (
    AnimationResult,
    Frame,
    StreamHeader,
    StreamStatus,
    Word,
    as_words,
    decode_body,
)

DEFAULT_TARGET = "127.0.0.1:50051"
MAX_MESSAGE = 128 * 1024 * 1024  # whole-clip offsets (frames x vertices x 3 floats) pass gRPC's 4 MiB default
CHANNEL_OPTIONS = [("grpc.max_receive_message_length", MAX_MESSAGE), ("grpc.max_send_message_length", MAX_MESSAGE)]
WORD_SOURCES = {1: "alignment", 2: "caller", 3: "transcription", 4: "none"}  # the REST header's names
StreamSource = str | os.PathLike | PcmAudio | Iterable[Any] | AsyncIterable[Any]


@cache
def stubs() -> tuple[ModuleType, ModuleType]:
    """(animator_pb2, animator_pb2_grpc), generated from the proto on first use (see _protogen)."""
    from ._protogen import ensure_stubs

    package = ensure_stubs()
    return importlib.import_module(f"{package}.animator_pb2"), importlib.import_module(f"{package}.animator_pb2_grpc")


# --- requests -----------------------------------------------------------------------------------------------------


def _enum(pb2: ModuleType, enum: str, prefix: str, value: str | None) -> int:
    if value is None:
        return 0
    try:
        return getattr(pb2, enum).Value(f"{prefix}_{value.upper()}")
    except ValueError:
        # the server's own words for the same mistake over REST, so callers see one error whatever the transport
        names = [n.removeprefix(prefix + "_").lower() for n in getattr(pb2, enum).keys()][1:]  # noqa: SIM118 (an EnumTypeWrapper, not a dict)
        if enum == "Backend":
            detail, kind = f"unknown backend {value!r}; choose one of: {', '.join(names)}.", "unknown-backend"
        else:
            detail, kind = f"unknown content {value!r}; choose one of {', '.join(names)}.", "unsupported-content"
        raise make_error(detail, code="INVALID_ARGUMENT", kind=kind, transport="grpc") from None


def _style(pb2: ModuleType, style: StyleInput) -> Any:
    if style is None:
        return None
    if isinstance(style, str):
        return pb2.Style(name=style)
    return pb2.Style(mix=pb2.StyleMix(weights={str(k): float(v) for k, v in style.items()}))


def _words(pb2: ModuleType, words: Any) -> list[Any]:
    return [pb2.Word(word=w.word, start=w.start, end=w.end) for w in as_words(words)]


EmotionInput = str | Mapping[str, float] | Iterable[Mapping[str, Any]] | None


def emotion_text(emotion: EmotionInput) -> str:
    """An emotion as the proto's string: a name as it is, a mix or a list of time codes as JSON ("": auto)."""
    if emotion is None:
        return ""
    if isinstance(emotion, str):
        return emotion
    return json.dumps(dict(emotion) if isinstance(emotion, Mapping) else list(emotion))


def emotion_dict(info: Any) -> dict[str, Any] | None:
    """An EmotionInfo as the REST metadata's ``emotion`` (None when the server sent none)."""
    if not info.source:
        return None
    track = [{"time": k.time, "emotion": dict(k.emotion)} for k in info.track]
    return {"source": info.source, "strength": info.strength, "track": track, "applied_by": info.applied_by or None}


def emotion_event(time: float, emotion: str | Mapping[str, float], transition_seconds: float | None = None) -> Any:
    """A stream item that sets the emotion from ``time`` on (seconds from the stream's start): a name or a mix of
    name → 0..1, reached over ``transition_seconds`` (None: the server's 0.2 s). Put it among the audio chunks."""
    pb2, _ = stubs()
    mix = {emotion: 1.0} if isinstance(emotion, str) else {str(k): float(v) for k, v in emotion.items()}
    event = pb2.EmotionEvent(time=float(time), emotion=mix)
    if transition_seconds is not None:
        event.transition_seconds = float(transition_seconds)
    return pb2.StreamAnimateRequest(emotion=event)


def animate_request(audio: AudioInput, *, text: str | None = None, words: Any = None, style: StyleInput = None,
                    format: str | None = None, content: str | None = None, backend: str | None = None,
                    transcribe: bool | None = None, blinks: bool | None = None, seed: int | None = None,
                    emotion: EmotionInput = None, emotion_strength: float | None = None) -> Any:  # fmt: skip
    """An ``AnimateRequest``; ``format`` None asks for the raw arrays (no file). ``emotion``: "auto" (None, the
    server's default), "neutral", a name, a mix {name: 0..1} or a list of time codes [{"time", "emotion"}]."""
    pb2, _ = stubs()
    request = pb2.AnimateRequest(
        audio=read_audio(audio)[0], text=text or "", words=_words(pb2, words), style=_style(pb2, style),
        content=_enum(pb2, "Content", "CONTENT", content), format=(format or "").lower().lstrip("."),
        backend=_enum(pb2, "Backend", "BACKEND", backend), blinks=bool(blinks), seed=int(seed or 0),
        emotion=emotion_text(emotion),
    )  # fmt: skip
    if emotion_strength is not None:  # unset: 1
        request.emotion_strength = float(emotion_strength)
    if transcribe is not None:  # unset: the server's default (true), as over REST
        request.transcribe = transcribe
    return request


def stream_config(*, sample_rate: int, encoding: str = PCM16, channels: int = 1, style: StyleInput = None,
                  content: str | None = None, text: str | None = None, words: Any = None, backend: str | None = None,
                  lookahead_seconds: float | None = None, emotion: EmotionInput = None,
                  emotion_strength: float | None = None) -> Any:  # fmt: skip
    pb2, _ = stubs()
    enc = {PCM16: pb2.AUDIO_ENCODING_PCM16, FLOAT32: pb2.AUDIO_ENCODING_FLOAT32}.get(encoding)
    if enc is None:
        raise ValueError(f"encoding must be {PCM16!r} or {FLOAT32!r}, not {encoding!r}")
    config = pb2.StreamConfig(sample_rate=int(sample_rate), encoding=enc, channels=int(channels), style=_style(pb2, style),
                              content=_enum(pb2, "Content", "CONTENT", content), text=text or "",
                              words=_words(pb2, words), backend=_enum(pb2, "Backend", "BACKEND", backend),
                              lookahead_seconds=float(lookahead_seconds or 0.0), emotion=emotion_text(emotion))  # fmt: skip
    if emotion_strength is not None:
        config.emotion_strength = float(emotion_strength)
    return config


def _request(pb2: ModuleType, item: Any) -> Any:
    """A stream item as a request: bytes are audio, a list of words (or one Word) a word event, and a request
    (e.g. ``emotion_event(...)``) goes as it is."""
    if isinstance(item, (bytes, bytearray, memoryview)):
        return pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=bytes(item)))
    if isinstance(item, pb2.StreamAnimateRequest):
        return item
    items = [item] if isinstance(item, (Word, Mapping)) else item
    return pb2.StreamAnimateRequest(words=pb2.WordEvent(words=_words(pb2, items)))


def resolve_source(source: StreamSource, sample_rate: int | None, encoding: str | None, channels: int | None,
                   chunk_seconds: float) -> tuple[Any, int, str, int]:  # fmt: skip
    """(items, sample rate, encoding, channels) of a stream source: a WAV path, PcmAudio, or chunks + their format."""
    if isinstance(source, (str, os.PathLike)):
        source = read_wav(Path(source))
    if isinstance(source, PcmAudio):
        return chunks(source, chunk_seconds), source.sample_rate, source.encoding, source.channels
    if sample_rate is None:
        raise ValueError("streaming raw chunks needs their sample_rate (and encoding/channels if not pcm16 mono)")
    return source, int(sample_rate), encoding or PCM16, int(channels or 1)


# --- responses ----------------------------------------------------------------------------------------------------


def _array(fa: Any) -> np.ndarray | None:
    if not fa.shape:
        return None
    return np.frombuffer(fa.data, dtype="<f4").reshape(tuple(fa.shape)).astype(np.float32)


def _content_name(pb2: ModuleType, value: int) -> str:
    return pb2.Content.Name(value).removeprefix("CONTENT_").lower() if value else "all"


def result_from_response(response: Any, format: str | None, content: str | None = None) -> AnimationResult:
    info = response.info
    result = AnimationResult(
        fps=info.fps, frame_count=info.frame_count, duration=info.duration, blendshape_names=list(info.blendshape_names),
        words=[Word(w.word, w.start, w.end) for w in info.words], notes=list(info.notes), model_id=info.model_id,
        backend=info.backend, word_source=WORD_SOURCES.get(info.word_source, ""), request_id=info.request_id,
        template_id=info.template_id, vertex_count=info.vertex_count, format=format,
        bilabials_closed=info.bilabials_closed, emotion=emotion_dict(info.emotion),
    )  # fmt: skip
    content = content or "all"
    result.weights = _array(response.weights) if response.HasField("weights") else None
    offsets = _array(response.offsets) if response.HasField("offsets") else None
    if content == "vertices":  # arrays mode carries vertex positions in the offsets field
        result.vertices = offsets
    else:
        result.offsets = offsets
    if format:
        result.file, result.media_type = bytes(response.file), response.media_type or None
        shapes = {"weights": (info.frame_count, len(info.blendshape_names)),
                  "offsets": (info.frame_count, info.vertex_count, 3), "vertices": (info.frame_count, info.vertex_count, 3)}  # fmt: skip
        result.extra.update(shapes=shapes, content=content)
        decode_body(result, format, result.file)
    return result


def header_from(msg: Any) -> StreamHeader:
    return StreamHeader(fps=msg.fps, blendshape_names=list(msg.blendshape_names), vertex_count=msg.vertex_count,
                        template_id=msg.template_id, model_id=msg.model_id, backend=msg.backend,
                        lookahead_seconds=msg.lookahead_seconds, request_id=msg.request_id)  # fmt: skip


def status_from(msg: Any) -> StreamStatus:
    return StreamStatus(frame_count=msg.frame_count, audio_seconds=msg.audio_seconds,
                        processing_seconds=msg.processing_seconds, first_frame_latency=msg.first_frame_latency,
                        windows=msg.windows, words=[Word(w.word, w.start, w.end) for w in msg.words],
                        notes=list(msg.notes), bilabials_closed=msg.bilabials_closed,
                        emotion=emotion_dict(msg.emotion))  # fmt: skip


def frames_from(batch: Any, received: float) -> list[Frame]:
    out = []
    for f in batch.frames:
        weights = np.asarray(f.weights, dtype=np.float32) if len(f.weights) else None
        offsets = np.asarray(f.offsets, dtype=np.float32).reshape(-1, 3) if len(f.offsets) else None
        out.append(Frame(index=f.index, time=f.time, weights=weights, offsets=offsets, received=received))
    return out


def rpc_error(exc: grpc.RpcError) -> ApiError:
    """A gRPC failure as the same ``ApiError`` REST raises; the kind comes from trailing metadata when sent."""
    code = exc.code() if hasattr(exc, "code") else None
    details = (exc.details() if hasattr(exc, "details") else None) or str(exc)
    trailing = {}
    try:
        trailing = {k.lower(): v for k, v in (exc.trailing_metadata() or ())}  # type: ignore[attr-defined]
    except Exception:  # some RpcErrors (e.g. from a failed channel) carry none
        trailing = {}
    kind = next((v for k, v in trailing.items() if k in ("kind", "speechmesh-kind", "problem-kind", "x-kind")), None)
    retry = trailing.get("retry-after")
    code_name = code.name if code is not None else "UNKNOWN"
    if code_name == "UNAVAILABLE" and "connect" in details.lower() and kind is None:
        return TransportError(f"cannot reach the gRPC server: {details}")  # type: ignore[return-value]
    return make_error(details, code=code_name, kind=kind,
                      request_id=trailing.get("request-id") or trailing.get("x-request-id"),
                      retry_after=float(retry) if retry and retry.replace(".", "", 1).isdigit() else None,
                      transport="grpc", problem=trailing)  # fmt: skip


def _raise(exc: grpc.RpcError) -> None:
    err = rpc_error(exc)
    raise err from exc


# --- streams ------------------------------------------------------------------------------------------------------


class StreamResult:
    """A finished stream: the header, every frame stacked, the status."""

    def __init__(self, header: StreamHeader | None, frames: list[Frame], status: StreamStatus | None) -> None:
        self.header, self.frames, self.status = header, frames, status

    @property
    def weights(self) -> np.ndarray | None:
        rows = [f.weights for f in self.frames if f.weights is not None]
        return np.stack(rows) if rows else None

    @property
    def offsets(self) -> np.ndarray | None:
        rows = [f.offsets for f in self.frames if f.offsets is not None]
        return np.stack(rows) if rows else None


class FrameStream:
    """Frames of a StreamAnimate call as they arrive: ``for frame in stream``; ``stream.header`` (waits for it),
    ``stream.status`` once the last frame is read; ``collect()`` reads it all; ``cancel()`` hangs up."""

    def __init__(self, call: Any) -> None:
        self._call = call
        self._pending: deque[Frame] = deque()
        self._header: StreamHeader | None = None
        self.status: StreamStatus | None = None
        self._done = False

    def _pump(self) -> bool:
        """Read one response; False when the stream is over."""
        if self._done:
            return False
        try:
            msg = next(self._call)
        except StopIteration:
            self._done = True
            return False
        except grpc.RpcError as exc:
            self._done = True
            _raise(exc)
        which = msg.WhichOneof("message")
        if which == "header":
            self._header = header_from(msg.header)
        elif which == "frames":
            self._pending.extend(frames_from(msg.frames, time.monotonic()))
        elif which == "status":
            self.status = status_from(msg.status)
        return True

    @property
    def header(self) -> StreamHeader | None:
        while self._header is None and self._pump():
            pass
        return self._header

    def __iter__(self) -> Iterator[Frame]:
        while True:
            while self._pending:
                yield self._pending.popleft()
            if not self._pump():
                return

    def collect(self) -> StreamResult:
        frames = list(self)
        return StreamResult(self._header, frames, self.status)

    def cancel(self) -> None:
        self._call.cancel()


class AsyncFrameStream:
    """``async for frame in stream``; ``await stream.read_header()``; ``await stream.collect()``."""

    def __init__(self, call: Any) -> None:
        self._call = call
        self._responses = call.__aiter__()
        self._pending: deque[Frame] = deque()
        self.header: StreamHeader | None = None
        self.status: StreamStatus | None = None
        self._done = False

    async def _pump(self) -> bool:
        if self._done:
            return False
        try:
            msg = await self._responses.__anext__()
        except StopAsyncIteration:
            self._done = True
            return False
        except grpc.RpcError as exc:
            self._done = True
            _raise(exc)
        which = msg.WhichOneof("message")
        if which == "header":
            self.header = header_from(msg.header)
        elif which == "frames":
            self._pending.extend(frames_from(msg.frames, time.monotonic()))
        elif which == "status":
            self.status = status_from(msg.status)
        return True

    async def read_header(self) -> StreamHeader | None:
        while self.header is None and await self._pump():
            pass
        return self.header

    def __aiter__(self) -> AsyncIterator[Frame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[Frame]:
        while True:
            while self._pending:
                yield self._pending.popleft()
            if not await self._pump():
                return

    async def collect(self) -> StreamResult:
        frames = [f async for f in self]
        return StreamResult(self.header, frames, self.status)

    def cancel(self) -> None:
        self._call.cancel()


# --- clients ------------------------------------------------------------------------------------------------------


def _metadata(api_key: str | None) -> list[tuple[str, str]]:
    key = api_key if api_key is not None else os.environ.get("SPEECHMESH_API_KEY")
    return [("authorization", f"Bearer {key}")] if key else []


class GrpcClient:
    """Blocking gRPC client: ``with GrpcClient("127.0.0.1:50051") as c: c.animate("clip.wav", text="...")``."""

    def __init__(self, target: str | None = None, *, api_key: str | None = None, timeout: float | None = 120.0,
                 credentials: grpc.ChannelCredentials | None = None) -> None:  # fmt: skip
        self.target = target or os.environ.get("SPEECHMESH_GRPC") or DEFAULT_TARGET
        self.metadata = _metadata(api_key)
        self.timeout = timeout
        if credentials is None:
            self.channel = grpc.insecure_channel(self.target, options=CHANNEL_OPTIONS)
        else:
            self.channel = grpc.secure_channel(self.target, credentials, options=CHANNEL_OPTIONS)
        self.stub = stubs()[1].AnimatorStub(self.channel)

    def __enter__(self) -> GrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def animate(self, audio: AudioInput, *, text: str | None = None, words: Any = None, style: StyleInput = None,
                format: str | None = None, content: str | None = None, backend: str | None = None,
                transcribe: bool | None = None, blinks: bool | None = None, seed: int | None = None,
                emotion: EmotionInput = None, emotion_strength: float | None = None,
                timeout: float | None = None) -> AnimationResult:  # fmt: skip
        """As ``RestClient.animate``; ``format`` None returns the raw arrays without a file."""
        request = animate_request(audio, text=text, words=words, style=style, format=format, content=content,
                                  backend=backend, transcribe=transcribe, blinks=blinks, seed=seed,
                                  emotion=emotion, emotion_strength=emotion_strength)  # fmt: skip
        try:
            response = self.stub.Animate(request, timeout=timeout or self.timeout, metadata=self.metadata)
        except grpc.RpcError as exc:
            _raise(exc)
        return result_from_response(response, format, content)

    def stream_animate(self, source: StreamSource, *, sample_rate: int | None = None, encoding: str | None = None,
                       channels: int | None = None, realtime: bool = False, chunk_seconds: float = 0.02,
                       style: StyleInput = None, content: str | None = None, text: str | None = None,
                       words: Any = None, backend: str | None = None, lookahead_seconds: float | None = None,
                       emotion: EmotionInput = None, emotion_strength: float | None = None,
                       timeout: float | None = None) -> FrameStream:  # fmt: skip
        """Stream a WAV file (path or ``PcmAudio``) or an iterator of PCM chunks / word lists; returns the frames.

        ``realtime``: send each chunk when its audio would have been spoken (a live microphone or TTS engine);
        otherwise as fast as the server takes them. ``emotion``: the emotion from the start (as ``animate``'s;
        None: auto); put ``emotion_event(time, mix)`` items among the chunks to change it from a time on.
        """
        pb2, _ = stubs()
        items, rate, enc, ch = resolve_source(source, sample_rate, encoding, channels, chunk_seconds)
        config = stream_config(sample_rate=rate, encoding=enc, channels=ch, style=style, content=content, text=text,
                               words=words, backend=backend, lookahead_seconds=lookahead_seconds, emotion=emotion,
                               emotion_strength=emotion_strength)  # fmt: skip

        def requests() -> Iterator[Any]:
            yield pb2.StreamAnimateRequest(config=config)
            for item in paced(items, rate, ch, enc, realtime):
                yield _request(pb2, item)
            yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())

        call = self.stub.StreamAnimate(requests(), timeout=timeout or self.timeout, metadata=self.metadata)
        return FrameStream(call)


class AsyncGrpcClient:
    """asyncio gRPC client (grpc.aio): ``async with AsyncGrpcClient(target) as c: await c.animate(...)``."""

    def __init__(self, target: str | None = None, *, api_key: str | None = None, timeout: float | None = 120.0,
                 credentials: grpc.ChannelCredentials | None = None) -> None:  # fmt: skip
        self.target = target or os.environ.get("SPEECHMESH_GRPC") or DEFAULT_TARGET
        self.metadata = _metadata(api_key)
        self.timeout = timeout
        self._credentials = credentials
        self._channel: grpc.aio.Channel | None = None
        self._stub: Any = None

    @property
    def stub(self) -> Any:
        if self._stub is None:  # made on first use, inside the running event loop
            if self._credentials is None:
                self._channel = grpc.aio.insecure_channel(self.target, options=CHANNEL_OPTIONS)
            else:
                self._channel = grpc.aio.secure_channel(self.target, self._credentials, options=CHANNEL_OPTIONS)
            self._stub = stubs()[1].AnimatorStub(self._channel)
        return self._stub

    async def __aenter__(self) -> AsyncGrpcClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._channel is not None:
            await self._channel.close()
            self._channel = self._stub = None

    async def animate(self, audio: AudioInput, *, text: str | None = None, words: Any = None,
                      style: StyleInput = None, format: str | None = None, content: str | None = None,
                      backend: str | None = None, transcribe: bool | None = None, blinks: bool | None = None,
                      seed: int | None = None, emotion: EmotionInput = None, emotion_strength: float | None = None,
                      timeout: float | None = None) -> AnimationResult:  # fmt: skip
        request = animate_request(audio, text=text, words=words, style=style, format=format, content=content,
                                  backend=backend, transcribe=transcribe, blinks=blinks, seed=seed,
                                  emotion=emotion, emotion_strength=emotion_strength)  # fmt: skip
        try:
            response = await self.stub.Animate(request, timeout=timeout or self.timeout, metadata=self.metadata)
        except grpc.RpcError as exc:
            _raise(exc)
        return result_from_response(response, format, content)

    def stream_animate(self, source: StreamSource, *, sample_rate: int | None = None, encoding: str | None = None,
                       channels: int | None = None, realtime: bool = False, chunk_seconds: float = 0.02,
                       style: StyleInput = None, content: str | None = None, text: str | None = None,
                       words: Any = None, backend: str | None = None, lookahead_seconds: float | None = None,
                       emotion: EmotionInput = None, emotion_strength: float | None = None,
                       timeout: float | None = None) -> AsyncFrameStream:  # fmt: skip
        """As ``GrpcClient.stream_animate``; ``source`` may also be an async iterator."""
        pb2, _ = stubs()
        items, rate, enc, ch = resolve_source(source, sample_rate, encoding, channels, chunk_seconds)
        config = stream_config(sample_rate=rate, encoding=enc, channels=ch, style=style, content=content, text=text,
                               words=words, backend=backend, lookahead_seconds=lookahead_seconds, emotion=emotion,
                               emotion_strength=emotion_strength)  # fmt: skip

        async def requests() -> AsyncIterator[Any]:
            yield pb2.StreamAnimateRequest(config=config)
            async for item in apaced(items, rate, ch, enc, realtime):
                yield _request(pb2, item)
            yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())

        call = self.stub.StreamAnimate(requests(), timeout=timeout or self.timeout, metadata=self.metadata)
        return AsyncFrameStream(call)
