"""The gRPC front end (proto/speechmesh/v1/animator.proto) over the REST server's worker pool and pipeline.

``Animate`` is REST's POST /v1/animate: the same checks (common.resolve_backend, exporters' check_format and
check_content, words.parse_words via the pipeline) and the same pool, so the same input gives the same numbers.
``StreamAnimate`` runs windowed inference (speechmesh.streaming) on the pipeline's loaded model; the windows of all
streams go through one batching thread, so 16 streams cost about one padded batch per hop, not 16 model calls.

Also served: grpc.health.v1.Health (SERVING while the pool is up, NOT_SERVING once shutting down; public) and
server reflection. API keys as REST: metadata ``authorization: Bearer <key>``, compared in constant time.
Errors: a SpeechmeshError's ``grpc_code`` with its ``detail`` (what to fix), INTERNAL with the request id for bugs.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import threading
import time
from collections.abc import AsyncIterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from ..animation import Animation
from ..audio import SAMPLE_RATE, Audio, frame_count
from ..errors import SpeechmeshError
from ..exporters import check_format
from ..exporters.base import check_content, require_weights
from ..features import ClipFeatures
from ..pipeline import AnimateRequest, Pipeline
from ..stream_emotion import AUTO_SPAN_S, StreamEmotion, auto_read
from ..streaming import (
    PcmDecoder,
    StreamConfigError,
    StreamParams,
    StreamState,
    Window,
    WordTrack,
    check_words,
)
from ..streaming import check_format as check_stream_format
from ..styles import style_vector
from ..text import validate_transcript
from .a2f import A2FControllerServicer, a2f_handler
from .common import bearer_matches, check_text_length, resolve_backend
from .grpc_errors import call_request_id, failure, status_code
from .livelink_forward import COMPUTE_MARGIN_S, Forwarder, check_forwarding
from .metrics import Metrics
from .pool import PoolClosedError, QueueFullError, WorkerPool
from .problems import MissingAudioError
from .proto import load
from .settings import ServerSettings

log = logging.getLogger("speechmesh.server.grpc")
pb2, pb2_grpc = load()

SERVICE = "speechmesh.v1.Animator"
PUBLIC_PREFIXES = ("/grpc.health.v1.Health/",)  # load balancers and orchestrators need no key
CONTENTS = {pb2.CONTENT_UNSPECIFIED: "all", pb2.CONTENT_ALL: "all", pb2.CONTENT_WEIGHTS: "weights",
            pb2.CONTENT_OFFSETS: "offsets", pb2.CONTENT_VERTICES: "vertices"}  # fmt: skip
BACKENDS = {pb2.BACKEND_UNSPECIFIED: None, pb2.BACKEND_MODEL: "model", pb2.BACKEND_PROCEDURAL: "procedural"}
WORD_SOURCES = {"caller": pb2.WORD_SOURCE_GIVEN, "alignment": pb2.WORD_SOURCE_ALIGNED,
                "transcription": pb2.WORD_SOURCE_TRANSCRIBED, "none": pb2.WORD_SOURCE_NONE}  # fmt: skip
ENCODINGS = {pb2.AUDIO_ENCODING_UNSPECIFIED: "pcm16", pb2.AUDIO_ENCODING_PCM16: "pcm16",
             pb2.AUDIO_ENCODING_FLOAT32: "float32"}  # fmt: skip
MAX_LOOKAHEAD = 5.0
STREAM_BATCH = 32  # most windows in one model call


class InvalidMessageError(SpeechmeshError):
    """Bytes that do not parse as the method's protobuf message."""

    kind = "invalid-message"


@dataclass(frozen=True)
class _Malformed:
    message: str


def _lenient(message_type) -> Any:
    """A deserializer that never raises: a malformed message reaches the handler, which answers INVALID_ARGUMENT
    (grpc's own answer to a deserializer failure is a bare INTERNAL)."""
    from google.protobuf.message import DecodeError

    def parse(data: bytes):
        try:
            return message_type.FromString(data)
        except (DecodeError, ValueError) as exc:
            return _Malformed(f"the request is not a valid {message_type.DESCRIPTOR.full_name} ({exc}); send the "
                              "message the proto defines (proto/speechmesh/v1/animator.proto).")  # fmt: skip

    return parse


def _check_message(message: Any) -> None:
    if isinstance(message, _Malformed):
        raise InvalidMessageError(message.message)


def animator_handler(servicer: AnimatorServicer) -> grpc.GenericRpcHandler:
    """The Animator service as the generated add_AnimatorServicer_to_server registers it, but with deserializers
    that let a malformed message get a proper INVALID_ARGUMENT."""
    return grpc.method_handlers_generic_handler(SERVICE, {
        "Animate": grpc.unary_unary_rpc_method_handler(
            servicer.Animate, request_deserializer=_lenient(pb2.AnimateRequest),
            response_serializer=pb2.AnimateResponse.SerializeToString),
        "StreamAnimate": grpc.stream_stream_rpc_method_handler(
            servicer.StreamAnimate, request_deserializer=_lenient(pb2.StreamAnimateRequest),
            response_serializer=pb2.StreamAnimateResponse.SerializeToString),
    })  # fmt: skip


# --- API keys ---------------------------------------------------------------------------------------------------


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """Every method but health needs ``authorization: Bearer <key>`` when the server has keys."""

    def __init__(self, keys: list[bytes]) -> None:
        self.keys = keys

    def authorized(self, metadata: tuple) -> bool:
        return bearer_matches(dict(metadata or ()).get("authorization", ""), self.keys)  # REST's constant-time compare

    async def intercept_service(self, continuation, details: grpc.HandlerCallDetails):
        handler = await continuation(details)
        if not self.keys or handler is None or details.method.startswith(PUBLIC_PREFIXES):
            return handler
        if self.authorized(details.invocation_metadata):
            return handler
        message = "this server needs an API key: send metadata `authorization: Bearer <key>`."

        async def deny(request: Any, context: grpc.aio.ServicerContext) -> None:
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message, (("speechmesh-kind", "unauthorized"),))

        async def deny_stream(request: Any, context: grpc.aio.ServicerContext):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message, (("speechmesh-kind", "unauthorized"),))
            yield  # pragma: no cover - makes this an async generator, as streaming handlers are

        if handler.unary_unary:
            return grpc.unary_unary_rpc_method_handler(deny, handler.request_deserializer, handler.response_serializer)
        if handler.unary_stream:
            return grpc.unary_stream_rpc_method_handler(deny_stream, handler.request_deserializer,
                                                        handler.response_serializer)  # fmt: skip
        if handler.stream_unary:
            return grpc.stream_unary_rpc_method_handler(deny, handler.request_deserializer,
                                                        handler.response_serializer)  # fmt: skip
        return grpc.stream_stream_rpc_method_handler(deny_stream, handler.request_deserializer,
                                                     handler.response_serializer)  # fmt: skip


# --- the stream windows' model batcher ----------------------------------------------------------------------------


@dataclass
class _WindowJob:
    features: ClipFeatures
    style: np.ndarray
    emotion: np.ndarray | None  # the window's emotion frames, for a model with the emotion input
    future: Future = field(default_factory=Future)


class WindowBatcher:
    """One thread that runs the pending windows of every stream as one padded batch (the model masks padding, so
    each result equals the window run alone)."""

    def __init__(self, pipeline: Pipeline, max_batch: int = STREAM_BATCH) -> None:
        self.pipeline = pipeline
        self.max_batch = max_batch
        self._cond = threading.Condition()
        self._queue: collections.deque[_WindowJob] = collections.deque()
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="speechmesh-stream-model", daemon=True)
        self._thread.start()

    def submit(self, features: ClipFeatures, style: np.ndarray, first: bool = False,
               emotion: np.ndarray | None = None) -> Future:  # fmt: skip
        """Queue a window; a stream's ``first`` goes ahead of the queue (its latency is the first-frame latency,
        while a later window's wait only makes the next one cover more frames)."""
        job = _WindowJob(features, style, emotion)
        with self._cond:
            if self._stopping:
                raise PoolClosedError("the server is shutting down; open the stream again (to another instance).")
            if first:
                self._queue.appendleft(job)
            else:
                self._queue.append(job)
            self._cond.notify()
        return job.future

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue:
                    return
                batch = [self._queue.popleft() for _ in range(min(self.max_batch, len(self._queue)))]
            try:
                outputs = self.pipeline.predictor.predict_many([(j.features, j.style, j.emotion) for j in batch])
            except BaseException as exc:  # noqa: BLE001 - handed to each waiting stream
                for j in batch:
                    j.future.set_exception(exc)
                continue
            for j, out in zip(batch, outputs, strict=True):
                j.future.set_result(out)

    def close(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout=10)


# --- the servicer ----------------------------------------------------------------------------------------------


def style_spec(style) -> str | dict[str, float] | None:
    """A proto Style as the pipeline's StyleSpec: a name, a mix, or None (the default)."""
    which = style.WhichOneof("choice")
    if which == "name":
        return style.name or None
    if which == "mix":
        return dict(style.mix.weights)
    return None


def float_array(x: np.ndarray):
    x = np.ascontiguousarray(x, dtype="<f4")
    return pb2.FloatArray(shape=list(x.shape), data=x.tobytes())


def _words_pb(words) -> list:
    return [pb2.Word(word=w.word, start=w.start, end=w.end) for w in words]


def emotion_pb(meta: dict | None):
    """The pipeline's emotion metadata (``Emotion.metadata``, ``StreamEmotion.info``) as an EmotionInfo."""
    if not meta:
        return None
    track = [pb2.EmotionKey(time=k["time"], emotion=k["emotion"]) for k in meta.get("track", [])]
    return pb2.EmotionInfo(source=str(meta.get("source", "")), strength=float(meta.get("strength", 1.0)),
                           track=track, applied_by=meta.get("applied_by") or "")  # fmt: skip


@dataclass
class _Stream:
    """What one StreamAnimate call set up from its config."""

    state: StreamState
    decoder: PcmDecoder
    content: str
    style: Any  # model: style vector; procedural: a TeacherStyle
    names: list[str]
    text: str | None
    emotion: StreamEmotion
    notes: list[str] = field(default_factory=list)
    bilabials_closed: int = 0  # over the frames sent (each window counts the closures of the frames it emits)
    pushing: bool = False  # a large chunk's STFT is running on a thread: no window until it is done
    computing_to: int = 0  # the frames up to here are in a window being computed (their emotion is set)


class AnimatorServicer(pb2_grpc.AnimatorServicer):
    def __init__(self, pool: WorkerPool, settings: ServerSettings, metrics: Metrics) -> None:
        self.pool, self.settings, self.metrics = pool, settings, metrics
        self.pipeline = pool.pipeline
        self.batcher: WindowBatcher | None = None
        self.streams = 0

    def _batcher(self) -> WindowBatcher:
        if self.batcher is None:
            self.batcher = WindowBatcher(self.pipeline)
        return self.batcher

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()

    def _observe(self, method: str, code: grpc.StatusCode, started: float) -> None:
        self.metrics.observe_request(f"/{SERVICE}/{method}", "grpc", code.name, time.perf_counter() - started)  # type: ignore[arg-type]

    # --- Animate ---

    @contextlib.asynccontextmanager
    async def _rpc(self, method: str, context: grpc.aio.ServicerContext, request_id: str):
        """One call, observed in the metrics: an error becomes its gRPC status (``grpc_errors.failure``: what to fix,
        and the problem kind in the trailers), a cancelled call stays cancelled."""
        started = time.perf_counter()
        code = grpc.StatusCode.OK
        try:
            yield
        except (asyncio.CancelledError, GeneratorExit):
            code = grpc.StatusCode.CANCELLED
            raise
        except BaseException as exc:
            failed = failure(exc, request_id, self.metrics)
            code = failed.code
            await context.abort(failed.code, failed.message, failed.metadata(request_id))
        finally:
            self._observe(method, code, started)

    async def Animate(self, request, context: grpc.aio.ServicerContext):  # noqa: N802 - the proto's name
        request_id = call_request_id(context)
        async with self._rpc("Animate", context, request_id):
            await context.send_initial_metadata((("x-request-id", request_id),))
            return await self._animate(request, context, request_id)

    async def _animate(self, request, context: grpc.aio.ServicerContext, request_id: str):
        _check_message(request)
        fmt = request.format.strip().lower()
        arrays = fmt in ("", "arrays")
        if not arrays:
            fmt = check_format(fmt)
        content = CONTENTS.get(request.content, str(request.content))
        check_content(content)
        backend = resolve_backend(
            BACKENDS.get(request.backend, str(request.backend)), self.settings.backend, self.pipeline.has_model
        )
        if not request.audio:
            raise MissingAudioError(
                "no audio: put the audio file's bytes (WAV, FLAC, OGG, MP3) in AnimateRequest.audio."
            )
        check_text_length(request.text, self.settings.max_text_chars)
        words = [{"word": w.word, "start": w.start, "end": w.end} for w in request.words] or None
        transcribe = request.transcribe if request.HasField("transcribe") else True  # unset: true, as over REST
        job = AnimateRequest(audio=bytes(request.audio), text=request.text or None, words=words,
                             style=style_spec(request.style), backend=backend, transcribe=transcribe,  # type: ignore[arg-type]
                             blinks=request.blinks, seed=request.seed, emotion=request.emotion or "auto",
                             emotion_strength=request.emotion_strength if request.HasField("emotion_strength")
                             else 1.0)  # fmt: skip
        left = context.time_remaining()
        timeout = self.settings.request_timeout if left is None else min(self.settings.request_timeout, left)
        animation = await self.pool.submit(job, time.monotonic() + timeout)
        response = pb2.AnimateResponse(info=self._info(animation, request_id))
        if arrays:
            notes = await asyncio.to_thread(self._fill_arrays, response, animation, content)
            response.info.notes.extend(notes)
        else:
            encoded = await self.pool.encode(animation, fmt, content)
            response.file, response.media_type = encoded.data, encoded.media_type
        return response

    def _info(self, animation: Animation, request_id: str):
        meta = animation.metadata
        return pb2.AnimationInfo(
            fps=animation.fps, frame_count=animation.n_frames, duration=animation.duration,
            blendshape_names=list(animation.weight_names) if animation.weights is not None else [],
            vertex_count=int(animation.template.vertices.shape[0]), model_id=animation.model_id,
            backend=str(meta.get("backend", "")), words=_words_pb(animation.words),
            word_source=WORD_SOURCES.get(meta.get("word_source", "none"), pb2.WORD_SOURCE_UNSPECIFIED),
            notes=[str(n) for n in meta.get("notes", [])], request_id=request_id,
            template_id=animation.template.name, bilabials_closed=int(meta.get("bilabials_closed", 0)),
            emotion=emotion_pb(meta.get("emotion")),
        )  # fmt: skip

    @staticmethod
    def _fill_arrays(response, animation: Animation, content: str) -> list[str]:
        """Raw arrays: weights and/or offsets (content vertices: the positions travel in ``offsets``)."""
        notes = []
        if content == "weights":
            response.weights.CopyFrom(float_array(require_weights(animation, "arrays")))
        elif content == "vertices":
            response.offsets.CopyFrom(float_array(animation.vertices))
            notes.append("content vertices: AnimateResponse.offsets holds absolute vertex positions")
        else:
            response.offsets.CopyFrom(float_array(animation.offsets))
            if content == "all" and animation.weights is not None:
                response.weights.CopyFrom(float_array(animation.weights))
        return notes

    # --- StreamAnimate ---

    async def StreamAnimate(self, request_iterator, context: grpc.aio.ServicerContext):  # noqa: N802
        request_id = call_request_id(context)
        async with self._rpc("StreamAnimate", context, request_id):
            async for response in self.open_stream(request_iterator, context, request_id):
                yield response

    async def open_stream(self, request_iterator, context, request_id: str,
                          max_seconds: float | None = None) -> AsyncIterator:  # fmt: skip
        """The streaming engine for any front end that speaks StreamAnimate's messages (StreamAnimate itself, the
        Audio2Face-3D interface): admission against the stream limit, then the stream. ``max_seconds``: the
        stream's audio limit (default: the server's ``max_audio_seconds``)."""
        self.streams += 1
        try:
            if self.streams > self.settings.queue_length:
                raise QueueFullError(f"the server is serving {self.streams - 1} streams, its limit; retry shortly.")
            if not self.pool.ready:
                raise PoolClosedError("the server is starting or shutting down; open the stream again shortly.")
            async for response in self._stream(request_iterator, context, request_id, max_seconds):
                yield response
        finally:
            self.streams -= 1

    def _setup(self, config, request_id: str, max_seconds: float | None = None) -> tuple[_Stream, Any]:
        s = self.settings
        max_seconds = max_seconds or s.max_audio_seconds
        fmt = check_stream_format(config.sample_rate, ENCODINGS.get(config.encoding, "unknown"), config.channels or 1)
        content = {pb2.CONTENT_UNSPECIFIED: "weights", pb2.CONTENT_WEIGHTS: "weights",
                   pb2.CONTENT_OFFSETS: "offsets", pb2.CONTENT_VERTICES: "vertices"}.get(config.content)  # fmt: skip
        if content is None:
            raise StreamConfigError("a stream carries one content: WEIGHTS (the default), OFFSETS or VERTICES; "
                                    "CONTENT_ALL is for Animate.")  # fmt: skip
        backend = resolve_backend(BACKENDS.get(config.backend, str(config.backend)), s.backend, self.pipeline.has_model)
        lookahead = config.lookahead_seconds or s.stream_lookahead_seconds
        if not (0 <= lookahead <= MAX_LOOKAHEAD) or math.isnan(lookahead):
            raise StreamConfigError(f"lookahead_seconds {config.lookahead_seconds} is out of range; send 0 (the "
                                    f"server's default, {s.stream_lookahead_seconds:g} s) up to {MAX_LOOKAHEAD:g}.")  # fmt: skip
        check_text_length(config.text, s.max_text_chars)
        text = validate_transcript(config.text) if config.text.strip() else None
        spec = style_spec(config.style)
        if backend == "model":
            card = self.pipeline.predictor.card
            fps, model_id = card.fps, card.id
            style: Any = style_vector(card.styles, spec)
            if content == "weights" and card.output_space != "weights":
                raise StreamConfigError("this model predicts vertex offsets, not blendshape weights; send content "
                                        "OFFSETS or VERTICES.")  # fmt: skip
            names = list(card.basis_names) if card.output_space == "weights" else []
            track = WordTrack(fps, card.text_model, card.config.text_dim - card.config.phone_dim,
                              phone_features=card.config.phone_dim > 0)  # fmt: skip
            params = StreamParams(fps, lookahead, max_seconds=max_seconds)  # the defaults are the model's
        else:
            from ..face.arkit import ARKIT_BLENDSHAPES

            fps, model_id = self.pipeline.fps, "procedural"
            style = Pipeline._teacher_style(spec)
            names = list(ARKIT_BLENDSHAPES)
            track = WordTrack(fps, None, 0, vectors=False)
            # the rig's cost is per window, not per frame: longer hops keep 16 streams within two cores
            params = StreamParams(fps, lookahead, left_context=0.6, min_hop=0.2, max_seconds=max_seconds)
        if config.words:
            track.add(check_words([{"word": w.word, "start": w.start, "end": w.end} for w in config.words]))
        strength = config.emotion_strength if config.HasField("emotion_strength") else None
        emotion = StreamEmotion.from_config(config.emotion or None, strength, fps)
        stream = _Stream(StreamState(params, track, backend), PcmDecoder(fmt), content, style, names, text, emotion)
        template = self.pipeline.template
        header = pb2.StreamHeader(
            fps=fps, blendshape_names=names if content == "weights" else [],
            vertex_count=int(template.vertices.shape[0]) if content != "weights" else 0,
            template_id=template.name, model_id=model_id, backend=backend, lookahead_seconds=lookahead,
            request_id=request_id,
        )  # fmt: skip
        return stream, header

    async def _stream(self, request_iterator, context, request_id: str, max_seconds: float | None) -> AsyncIterator:
        messages = request_iterator.__aiter__()
        try:
            first = await messages.__anext__()
        except StopAsyncIteration:
            raise StreamConfigError("the stream closed before its config; send StreamConfig first.") from None
        _check_message(first)
        if first.WhichOneof("message") != "config":
            raise StreamConfigError(f"the first message must be a StreamConfig, got {first.WhichOneof('message') or 'an empty message'}; "
                                    "send config, then audio (and word events), then end.")  # fmt: skip
        st, header = self._setup(first.config, request_id, max_seconds)
        yield pb2.StreamAnimateResponse(header=header)

        state = st.state
        progress = asyncio.Event()
        clock = {"first_audio": None, "compute": 0.0}
        reader = asyncio.ensure_future(self._read(messages, st, progress, clock))
        reader.add_done_callback(lambda _: progress.set())  # its end or error wakes the loop below
        first_frame_latency = None
        forward = None
        if self.settings.livelink_forward and st.content == "weights":
            forward = Forwarder(self.settings.livelink_forward, self.settings.livelink_subject, header.fps,
                                st.names, header.lookahead_seconds + COMPUTE_MARGIN_S)  # fmt: skip
        try:
            while True:
                if reader.done() and reader.exception() is not None:
                    raise reader.exception()  # type: ignore[misc]
                await self._refresh_vectors(state, clock)
                await self._read_emotion(st, clock)
                t0 = time.perf_counter()
                window = None if st.pushing else state.next_window()
                if window is None:
                    clock["compute"] += time.perf_counter() - t0
                    if state.mel.ended and state.emitted >= (state.total_frames or 0):
                        break
                    if not reader.done():
                        # no await since next_window, so nothing the reader did since is missed
                        progress.clear()
                        await progress.wait()
                    elif not state.mel.ended:  # the client half-closed without EndOfStream
                        state.end(st.decoder.decode(b"", last=True))
                        st.notes.append("the client closed the stream without EndOfStream; treated as the end")
                    continue
                output = await self._run_window(st, window)
                rows = state.accept(window, output)
                batch = self._frames(st, window.emit_from, rows)
                clock["compute"] += time.perf_counter() - t0
                if first_frame_latency is None and clock["first_audio"] is not None:
                    first_frame_latency = time.monotonic() - clock["first_audio"]
                if forward is not None:
                    for k, row in enumerate(rows):
                        forward.put(clock["first_audio"], (window.emit_from + k) / state.p.fps, row)
                yield pb2.StreamAnimateResponse(frames=batch)
        finally:
            if forward is not None:
                forward.close()
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader
        words, notes = state.words.words, list(st.notes) + st.emotion.notes
        if not words and st.text is None:
            notes.append("no words or transcript: animated from the audio alone (send StreamConfig.words or "
                         "WordEvent for the text)")  # fmt: skip
        if st.text is not None and not words:
            aligned = await asyncio.to_thread(_align, state, st.text)
            words = aligned.words
            notes.append("the transcript was aligned once the audio ended (status words); frames are animated from "
                         "the audio alone, since a transcript has no timing until its audio has arrived: send word "
                         "timestamps (StreamConfig.words or WordEvent) for text in real time" if aligned.ok else
                         f"the transcript could not be aligned ({aligned.message})")  # fmt: skip
        self.metrics.completed(state.mel.duration)
        yield pb2.StreamAnimateResponse(status=pb2.StreamStatus(
            frame_count=state.emitted, audio_seconds=state.mel.duration, processing_seconds=clock["compute"],
            first_frame_latency=first_frame_latency or 0.0, windows=state.windows, words=_words_pb(words),
            notes=[n for n in notes if n], bilabials_closed=st.bilabials_closed,
            emotion=emotion_pb(st.emotion.info(self.pipeline.emotion_drawn_by(state.backend), state.mel.duration))))  # fmt: skip

    async def _read(self, messages, st: _Stream, progress: asyncio.Event, clock: dict) -> None:
        """Feed the stream's audio and words into its state as they arrive (in the event loop: cheap per chunk)."""
        state = st.state
        async for message in messages:
            _check_message(message)
            kind = message.WhichOneof("message")
            if state.mel.ended:
                raise StreamConfigError(f"a {kind or 'message'} came after EndOfStream; end the stream last.")
            t0 = time.perf_counter()
            if kind == "audio":
                if clock["first_audio"] is None:
                    clock["first_audio"] = time.monotonic()
                samples = st.decoder.decode(message.audio.data)
                if len(samples) > 16000 * 2:  # a large chunk (as fast as possible): its STFT off the event loop
                    st.pushing = True  # the stream runs no window meanwhile: one thread at a time in its state
                    try:
                        await asyncio.to_thread(_push_and_update, state, samples)
                    finally:
                        st.pushing = False
                else:
                    state.push_audio(samples)
            elif kind == "words":
                if message.words.words:
                    state.words.add(check_words([{"word": w.word, "start": w.start, "end": w.end}
                                                 for w in message.words.words]))  # fmt: skip
            elif kind == "emotion":
                event = message.emotion
                transition = event.transition_seconds if event.HasField("transition_seconds") else None
                sent = max(state.emitted, st.computing_to) / state.p.fps
                st.emotion.event(event.time, dict(event.emotion), transition, sent)
            elif kind == "end":
                state.end(st.decoder.decode(b"", last=True))
            elif kind == "config":
                raise StreamConfigError("StreamConfig comes once, as the first message; send audio, words or end.")
            else:
                raise StreamConfigError("an empty StreamAnimateRequest; set one of config, audio, words, emotion or "
                                        "end.")  # fmt: skip
            clock["compute"] += time.perf_counter() - t0
            if kind != "audio" or state.due():  # wake the stream only when it has work: not on every 20 ms chunk
                progress.set()
            if state.mel.ended:
                return

    async def _refresh_vectors(self, state: StreamState, clock: dict) -> None:
        """New words: their vectors, once per word list, on a thread (the text model takes milliseconds)."""
        track = state.words
        if state.backend == "model" and track.words and track.stale():
            key = tuple(track.words)
            t0 = time.perf_counter()
            track.set_vectors(key, await asyncio.to_thread(track.embed, key))
            clock["compute"] += time.perf_counter() - t0

    async def _read_emotion(self, st: _Stream, clock: dict) -> None:
        """Auto mode: read the emotion of the last few seconds (``stream_emotion``), on a thread; the audio, words
        and mel are copied here first, so the reader can keep appending meanwhile."""
        state = st.state
        if st.pushing or not st.emotion.read_due(state.mel.duration, state.mel.ended):
            return
        t0 = time.perf_counter()
        fps = state.p.fps
        duration = state.mel.duration
        stop = state.mel.complete_frames(fps)
        start = max(0, int(math.floor((duration - AUTO_SPAN_S) * fps)))
        if stop <= start:
            return
        offset = start / fps
        audio = Audio(state.mel.samples.view[int(round(offset * SAMPLE_RATE)) :].copy())
        mel = state.mel.frames(start, stop, fps)
        words, phones = list(state.words.words), list(state.words.phones())
        vector = await asyncio.to_thread(auto_read, audio, words, phones, mel, fps, offset)
        sent = max(state.emitted, st.computing_to) / fps
        st.emotion.read(vector, duration, sent)
        clock["compute"] += time.perf_counter() - t0

    async def _run_window(self, st: _Stream, window: Window) -> np.ndarray:
        """The window's final frames (T × D rows), finished by the same step as offline requests
        (``Pipeline.finish_frames``: clipping, the rig's emotion for a model without the emotion input, and the
        model's lip closure over the window's phones). Its emotion frames are read from the stream's track now,
        before any await, so an event arriving meanwhile applies from the next window's frames on."""
        fps = st.state.p.fps
        st.computing_to = window.emit_to
        rig_emotion = None
        if st.state.backend == "model":
            features = ClipFeatures(mel=window.mel, text=window.text, words=[], phones=[],
                                    text_present=window.text_present)  # type: ignore[arg-type]  # fmt: skip
            emotion = _nonzero(st.emotion.frames(window.start, window.stop))
            takes = self.pipeline.predictor.n_emotions > 0
            job = self._batcher().submit(features, st.style, first=window.emit_from == 0,
                                         emotion=emotion if takes else None)  # fmt: skip
            rig_emotion = None if takes else emotion
            output = await asyncio.wrap_future(job)
            card = self.pipeline.predictor.card
            space, names = card.output_space, list(card.basis_names)
        else:
            from ..teacher.rig import teacher_weights

            assert window.audio is not None
            n = frame_count(window.audio.duration, fps)
            emotion = _nonzero(st.emotion.frames(window.start, window.start + n))
            output = await asyncio.to_thread(teacher_weights, window.audio, window.words, window.phones, fps,
                                             st.style, emotion)  # fmt: skip
            space, names = "weights", st.names
        frames = self.pipeline.finish_frames(
            output, backend=st.state.backend, space=space, names=names, phones=window.phones,
            duration=(window.stop - window.start) / fps, fps=fps,
            count_span=((window.emit_from - window.start) / fps, (window.emit_to - window.start) / fps),
            emotion=rig_emotion,
        )  # fmt: skip
        st.bilabials_closed += frames.bilabials_closed
        if frames.weights is not None:
            return frames.weights
        assert frames.offsets is not None
        return frames.offsets.reshape(len(frames.offsets), -1)

    def _frames(self, st: _Stream, first: int, rows: np.ndarray):
        fps = st.state.p.fps
        batch = pb2.FrameBatch()
        if st.content == "weights":
            for k, row in enumerate(rows):
                batch.frames.add(index=first + k, time=(first + k) / fps, weights=row.tolist())
            return batch
        template = self.pipeline.template
        if st.state.backend == "procedural" or self.pipeline.predictor.card.output_space == "weights":
            anim = Animation(fps=fps, duration=len(rows) / fps, template=template, weights=rows,
                             weight_names=st.names)  # fmt: skip
            values = anim.offsets if st.content == "offsets" else anim.vertices
        else:
            values = rows.reshape(len(rows), -1, 3)
            if st.content == "vertices":
                values = template.vertices[None] + values
        for k, v in enumerate(np.asarray(values, np.float32)):
            batch.frames.add(index=first + k, time=(first + k) / fps, offsets=v.reshape(-1).tolist())
        return batch


def _nonzero(frames: np.ndarray) -> np.ndarray | None:
    """Emotion frames, or None where they are all zero (neutral: the same numbers as without emotion)."""
    return frames if frames.any() else None


def _push_and_update(state: StreamState, samples: np.ndarray) -> None:
    state.push_audio(samples)
    state.mel.update()


def _align(state: StreamState, text: str):
    from ..alignment import align

    return align(state.audio(), text)


# --- the server -------------------------------------------------------------------------------------------------


class GrpcServer(grpc.aio.Server):
    """The grpc.aio server with what its stop must do first: say NOT_SERVING, then stop the stream batcher."""

    def __init__(self, server: grpc.aio.Server, health_servicer, servicer: AnimatorServicer, port: int) -> None:
        self._server, self._health, self._servicer, self.port = server, health_servicer, servicer, port

    def add_generic_rpc_handlers(self, generic_rpc_handlers) -> None:
        self._server.add_generic_rpc_handlers(generic_rpc_handlers)

    def add_insecure_port(self, address: str) -> int:
        return self._server.add_insecure_port(address)

    def add_secure_port(self, address: str, server_credentials) -> int:
        return self._server.add_secure_port(address, server_credentials)

    async def start(self) -> None:
        await self._server.start()

    async def stop(self, grace: float | None) -> None:
        await self._health.enter_graceful_shutdown()  # NOT_SERVING: balancers stop sending while streams finish
        try:
            await self._server.stop(grace)
        finally:
            await asyncio.to_thread(self._servicer.close)

    async def wait_for_termination(self, timeout: float | None = None) -> bool:
        return await self._server.wait_for_termination(timeout)

    def add_registered_method_handlers(self, service_name, method_handlers) -> None:
        self._server.add_registered_method_handlers(service_name, method_handlers)


async def start_grpc_server(pool: WorkerPool, settings: ServerSettings, metrics: Metrics) -> grpc.aio.Server:
    """Serve Animator, Health and reflection on ``settings.host:settings.grpc_port`` over a started pool.

    The returned server's ``port`` is the bound one (useful with grpc_port 0). ``await server.stop(grace)`` first
    reports NOT_SERVING, then lets calls in flight finish for ``grace`` seconds.
    """
    keys = settings.all_api_keys()  # the environment's and the keys file's, as REST
    if settings.livelink_forward:
        check_forwarding(settings.livelink_forward)
    options = [
        ("grpc.max_concurrent_streams", settings.grpc_max_streams_per_connection),
        ("grpc.max_receive_message_length", settings.max_upload_bytes + (1 << 20)),  # the audio plus the fields
        ("grpc.max_send_message_length", 512 << 20),
        ("grpc.so_reuseport", 0),
    ]
    server = grpc.aio.server(options=options, interceptors=[ApiKeyInterceptor(keys)])
    servicer = AnimatorServicer(pool, settings, metrics)
    a2f = A2FControllerServicer(servicer, settings.a2f_max_buffer_seconds, settings.a2f_max_clip_seconds)
    server.add_generic_rpc_handlers((animator_handler(servicer), a2f_handler(a2f)))
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    names = (pb2.DESCRIPTOR.services_by_name["Animator"].full_name, health.SERVICE_NAME, reflection.SERVICE_NAME)
    # (A2F-3D's service is answered but not listed: reflection serves descriptors from the default pool only)
    reflection.enable_server_reflection(names, server)
    address = f"{settings.host}:{settings.grpc_port}"
    port = server.add_insecure_port(address)
    if not port:
        raise OSError(f"cannot bind the gRPC port {address}; choose another with --grpc-port")
    if settings.a2f_port and not server.add_insecure_port(f"{settings.host}:{settings.a2f_port}"):
        raise OSError(f"cannot bind the Audio2Face-3D port {settings.host}:{settings.a2f_port}; choose another "
                      "with --a2f-port")  # fmt: skip
    await server.start()
    status = health_pb2.HealthCheckResponse.SERVING if pool.ready else health_pb2.HealthCheckResponse.NOT_SERVING
    for name in ("", SERVICE):
        await health_servicer.set(name, status)
    log.info("gRPC on %s:%d", settings.host, port)
    return GrpcServer(server, health_servicer, servicer, port)


__all__ = ["AnimatorServicer", "ApiKeyInterceptor", "GrpcServer", "WindowBatcher", "start_grpc_server", "status_code"]
