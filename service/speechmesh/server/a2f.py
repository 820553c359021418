"""NVIDIA Audio2Face-3D's controller interface, answered by speechmesh: point an A2F-3D client at speechmesh.

``nvidia_ace.services.a2f_controller.v1.A2FControllerService/ProcessAudioStream`` (``proto/a2f/``, NVIDIA's
protos, Apache-2.0), message by message as A2F-3D defines it:

* in: ``AudioStreamHeader`` (PCM 16-bit mono at 16–144 kHz; face, blendshape and emotion parameters), then
  ``AudioWithEmotion`` chunks, then ``EndOfAudio``;
* out: ``AnimationDataStreamHeader`` (the audio header; the 52 ARKit names capitalised as A2F-3D writes them,
  ``EyeBlinkLeft`` …, no joints; the stream's start time since the epoch), then ``AnimationData`` per frame
  (``skel_animation.blend_shape_weights`` at ``time_code`` seconds, and the frame's span of the audio as it came
  in), then the ``END_OF_A2F_AUDIO_PROCESSING`` event, then ``Status``.

The frames are StreamAnimate's (the same windowed engine, lookahead and finishing step: this module only
translates the messages). The header's parameters act on them as ``adjust`` documents; what speechmesh cannot
honour (A2F's mask and tongue-shape knobs, some of its emotion blending) is accepted and named once in a WARNING
status. Bad input ends with an ERROR status that says what to fix, then the matching gRPC code; the server keeps
serving.

Emotions (``emotion_settings``): A2F-3D's ten emotion names are speechmesh's (``emotion.EMOTIONS``, the same
lower-case spelling; names are read case-insensitively), each 0–1, so they map one to one onto a StreamAnimate
stream's emotion:

* ``emotion_params.beginning_emotion`` → the stream's emotion from t = 0 (``StreamConfig.emotion``, a mix);
  without it the stream starts in auto mode, speechmesh's reading of the voice (A2F-3D's Audio2Emotion);
* each ``AudioWithEmotion.emotions`` time code → an ``EmotionEvent`` at its ``time_code`` (seconds from the
  audio's start): the face moves to that mix from then on, over ``emotion_params.live_transition_time``
  seconds (unset: the events' default, 0.2 s; at most 10 s), as A2F-3D's time-coded emotions do;
* ``emotion_post_processing_params.emotion_strength`` → the stream's emotion strength (unset: 1, speechmesh's
  default, not A2F-3D's 0.6: speechmesh's expressions are drawn for strength 1);
* ``enable_preferred_emotion`` false → the given emotions are not used: auto mode throughout, as A2F-3D then
  uses only what it detects.

Still ignored (and named in the WARNING when set): ``emotion_contrast``, ``live_blend_coef``, ``max_emotions``,
and ``preferred_emotion_strength`` (given emotions replace the detected ones rather than blend with them).
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np

from ..emotion import InvalidEmotionError
from ..errors import SpeechmeshError
from ..face.arkit import ARKIT_BLENDSHAPES, UPPER_FACE_BLENDSHAPES, capitalised
from ..stream_emotion import MAX_TRANSITION_S
from ..streaming import StreamConfigError
from . import a2f_proto
from .grpc_errors import call_request_id, failure
from .proto import load

pb2, _ = load()  # speechmesh's own messages: what the streaming engine reads and writes

A2F_NAMES = tuple(capitalised(n) for n in ARKIT_BLENDSHAPES)
MIN_RATE, MAX_RATE = 16000, 144000  # A2F-3D's accepted sample rates
# Face parameters (FaceParameters.float_params) that speechmesh applies, and those it cannot.
APPLIED_FACE_PARAMS = ("lowerFaceStrength", "upperFaceStrength", "lowerFaceSmoothing", "upperFaceSmoothing",
                       "skinStrength", "blinkStrength", "blinkOffset", "eyelidOpenOffset", "lipOpenOffset",
                       "tongueStrength")  # fmt: skip
UNSUPPORTED_FACE_PARAMS = ("faceMaskLevel", "faceMaskSoftness", "tongueHeightOffset", "tongueDepthOffset")


class A2FStreamError(SpeechmeshError):
    """An Audio2Face-3D stream out of order or in a format the interface does not allow."""

    kind = "invalid-a2f-stream"


@dataclass
class Adjustments:
    """What the header asks of every frame, in the 52 ARKit channels' order."""

    scale: np.ndarray  # per channel: face-part strength × blendshape multiplier
    offset: np.ndarray  # per channel
    clamp: bool  # A2F-3D's default is unclamped
    smoothing_s: np.ndarray  # per channel: one-pole low-pass time constant, seconds (0: none)
    ignored: list[str] = field(default_factory=list)  # what was asked and cannot be honoured


def _channel(name: str) -> int:
    return ARKIT_BLENDSHAPES.index(name)


def adjustments(header: Any) -> Adjustments:
    """The header's face and blendshape parameters as per-channel operations; unknown names are errors.

    * ``upperFaceStrength`` / ``lowerFaceStrength`` scale the upper (brows, eyes, cheeks, nose) and lower (jaw,
      mouth, tongue) channels; ``skinStrength`` scales all; ``blinkStrength`` the blinks and ``tongueStrength``
      ``tongueOut``; ``blinkOffset`` and ``eyelidOpenOffset`` (the opposite sign) add to the blinks and
      ``lipOpenOffset`` to ``jawOpen``;
    * ``upperFaceSmoothing`` / ``lowerFaceSmoothing``: a causal one-pole low-pass with that time constant in
      seconds on their channels;
    * ``bs_weight_multipliers`` and ``bs_weight_offsets`` by A2F-3D blendshape name: value × multiplier + offset,
      then clamped to [0, 1] when ``enable_clamping_bs_weight`` (A2F-3D's order of operations).
    """
    n = len(ARKIT_BLENDSHAPES)
    scale, offset, smoothing = np.ones(n), np.zeros(n), np.zeros(n)
    upper = np.array([name in UPPER_FACE_BLENDSHAPES for name in ARKIT_BLENDSHAPES])
    blinks = [_channel("eyeBlinkLeft"), _channel("eyeBlinkRight")]
    ignored: list[str] = []
    face = dict(header.face_params.float_params)
    for key, value in face.items():
        if not math.isfinite(value):
            raise A2FStreamError(f"face parameter {key} is {value}; send a finite number.")
        if key in UNSUPPORTED_FACE_PARAMS:
            ignored.append(f"face parameter {key}")
        elif key not in APPLIED_FACE_PARAMS:
            raise A2FStreamError(f"unknown face parameter {key!r}; A2F-3D's are "
                                 f"{', '.join(APPLIED_FACE_PARAMS + UNSUPPORTED_FACE_PARAMS)}.")  # fmt: skip
    scale[upper] *= face.get("upperFaceStrength", 1.0)
    scale[~upper] *= face.get("lowerFaceStrength", 1.0)
    scale *= face.get("skinStrength", 1.0)
    scale[blinks] *= face.get("blinkStrength", 1.0)
    scale[_channel("tongueOut")] *= face.get("tongueStrength", 1.0)
    offset[blinks] += face.get("blinkOffset", 0.0) - face.get("eyelidOpenOffset", 0.0)
    offset[_channel("jawOpen")] += face.get("lipOpenOffset", 0.0)
    for key in ("upperFaceSmoothing", "lowerFaceSmoothing"):
        if face.get(key, 0.0) < 0:
            raise A2FStreamError(f"face parameter {key} is {face[key]}; a smoothing time is 0 or more seconds.")
    smoothing[upper] = face.get("upperFaceSmoothing", 0.0)
    smoothing[~upper] = face.get("lowerFaceSmoothing", 0.0)
    if header.face_params.integer_params or header.face_params.float_array_params:
        ignored.append("face integer/array parameters (A2F-3D defines none)")

    bs = header.blendshape_params
    for field_name, table, combine in (("bs_weight_multipliers", scale, np.multiply),
                                       ("bs_weight_offsets", offset, np.add)):  # fmt: skip
        for key, value in getattr(bs, field_name).items():
            if key not in A2F_NAMES:
                raise A2FStreamError(f"{field_name} names {key!r}, not an A2F-3D blendshape (e.g. JawOpen, "
                                     "EyeBlinkLeft: the 52 ARKit names, capitalised).")  # fmt: skip
            if not math.isfinite(value):
                raise A2FStreamError(f"{field_name}[{key}] is {value}; send a finite number.")
            k = A2F_NAMES.index(key)
            table[k] = combine(table[k], value)
    clamp = bs.enable_clamping_bs_weight if bs.HasField("enable_clamping_bs_weight") else False

    return Adjustments(scale, offset, clamp, smoothing, ignored)


@dataclass(frozen=True)
class A2FEmotion:
    """The header's emotion parameters as a StreamAnimate stream's (see the module docstring)."""

    config: str  # StreamConfig.emotion: a JSON mix, or "auto"
    strength: float | None  # StreamConfig.emotion_strength (None: unset, 1)
    transition: float | None  # EmotionEvent.transition_seconds of the time codes (None: the default)
    use_time_codes: bool  # False: enable_preferred_emotion is off, the chunks' emotions are not used
    ignored: list[str]


STILL_IGNORED_EMOTION = ("emotion_contrast", "live_blend_coef", "preferred_emotion_strength", "max_emotions")


def emotion_settings(header: Any) -> A2FEmotion:
    """The header's ``emotion_params`` and ``emotion_post_processing_params`` as the stream's emotion."""
    params, post = header.emotion_params, header.emotion_post_processing_params
    use = not post.HasField("enable_preferred_emotion") or post.enable_preferred_emotion
    beginning = dict(params.beginning_emotion)
    config = json.dumps(beginning) if beginning and use else "auto"
    transition = None
    if params.HasField("live_transition_time"):
        value = params.live_transition_time
        if not (math.isfinite(value) and value > 0):
            raise A2FStreamError(f"emotion_params.live_transition_time is {value}; send seconds > 0.")
        transition = min(float(value), MAX_TRANSITION_S)
    strength = post.emotion_strength if post.HasField("emotion_strength") else None
    ignored = [f"emotion post-processing parameter {name}" for name in STILL_IGNORED_EMOTION if post.HasField(name)]
    return A2FEmotion(config, strength, transition, use, ignored)


def adjust(frames: np.ndarray, adj: Adjustments, fps: float, state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Frames (T × 52) with the header's parameters applied; ``state``: the low-pass's last output (None at the
    start). Returns (frames, new state). Pure."""
    out = np.asarray(frames, np.float64) * adj.scale + adj.offset
    if adj.smoothing_s.any():
        alpha = np.where(adj.smoothing_s > 0, 1.0 - np.exp(-1.0 / (fps * np.maximum(adj.smoothing_s, 1e-9))), 1.0)
        prev = out[0] if state is None else state
        for t in range(len(out)):
            prev = prev + alpha * (out[t] - prev)
            out[t] = prev
        state = prev.copy()
    elif len(out):
        state = out[-1].copy()
    if adj.clamp:
        out = np.clip(out, 0.0, 1.0)
    return out.astype(np.float32), state


def check_audio_header(audio_header: Any, messages: a2f_proto.A2FMessages) -> int:
    """The sample rate of an A2F-3D audio header, or A2FStreamError saying what to send."""
    h = audio_header
    if h.audio_format != messages.AudioHeader.AudioFormat.Value("AUDIO_FORMAT_PCM"):
        raise A2FStreamError("audio_format must be AUDIO_FORMAT_PCM.")
    if h.channel_count != 1:
        raise A2FStreamError(f"channel_count is {h.channel_count}; A2F-3D streams are mono: send 1 channel.")
    if h.bits_per_sample != 16:
        raise A2FStreamError(f"bits_per_sample is {h.bits_per_sample}; send 16-bit PCM (bits_per_sample 16).")
    if not MIN_RATE <= h.samples_per_second <= MAX_RATE:
        raise A2FStreamError(f"samples_per_second is {h.samples_per_second}; send {MIN_RATE} to {MAX_RATE} Hz "
                             "(e.g. 16000).")  # fmt: skip
    return int(h.samples_per_second)


class A2FControllerServicer:
    """``ProcessAudioStream`` over the Animator's StreamAnimate engine (``grpc_server.AnimatorServicer``)."""

    def __init__(self, animator: Any, max_buffer_seconds: float = 10.0, max_clip_seconds: float = 300.0) -> None:
        self.animator = animator
        self.max_buffer_seconds = max_buffer_seconds
        self.max_clip_seconds = max_clip_seconds
        self.m = a2f_proto.messages()

    async def ProcessAudioStream(self, request_iterator, context: grpc.aio.ServicerContext):  # noqa: N802
        started = time.perf_counter()
        request_id = call_request_id(context)
        code = grpc.StatusCode.OK
        try:
            await context.send_initial_metadata((("x-request-id", request_id),))
            async for response in self._process(request_iterator, context, request_id):
                yield response
        except (asyncio.CancelledError, GeneratorExit):
            code = grpc.StatusCode.CANCELLED
            raise
        except BaseException as exc:
            failed = failure(exc, request_id, self.animator.metrics)
            code = failed.code
            yield self.m.AnimationDataStream(status=self.m.Status(code=self.m.Status.Code.Value("ERROR"),
                                                                  message=failed.message))  # fmt: skip
            await context.abort(failed.code, failed.message, failed.metadata(request_id))
        finally:
            self.animator._observe("ProcessAudioStream", code, started)

    async def _process(self, request_iterator, context, request_id: str) -> AsyncIterator:
        m = self.m
        messages = request_iterator.__aiter__()
        try:
            first = await messages.__anext__()
        except StopAsyncIteration:
            raise A2FStreamError("the stream closed before its AudioStreamHeader; send the header first.") from None
        if first.WhichOneof("stream_part") != "audio_stream_header":
            raise A2FStreamError(f"the first message must be an AudioStreamHeader, got "
                                 f"{first.WhichOneof('stream_part') or 'an empty AudioStream'}; send the header, "
                                 "then AudioWithEmotion chunks, then EndOfAudio.")  # fmt: skip
        header = first.audio_stream_header
        rate = check_audio_header(header.audio_header, m)
        adj = adjustments(header)
        emo = emotion_settings(header)
        received = bytearray()  # the audio as it came, to send back with each frame
        emotions_unused = False

        async def translated():
            nonlocal emotions_unused
            yield pb2.StreamAnimateRequest(
                config=pb2.StreamConfig(
                    sample_rate=rate,
                    encoding=pb2.AUDIO_ENCODING_PCM16,
                    channels=1,
                    content=pb2.CONTENT_WEIGHTS,
                    emotion=emo.config,
                    emotion_strength=emo.strength,
                )
            )
            ended = False
            async for message in messages:
                part = message.WhichOneof("stream_part")
                if ended:
                    raise A2FStreamError(
                        f"an {part or 'empty AudioStream'} came after EndOfAudio; end the stream last."
                    )
                if part == "audio_with_emotion":
                    chunk = message.audio_with_emotion
                    seconds = len(chunk.audio_buffer) / 2 / rate
                    if seconds > self.max_buffer_seconds + 1e-9:
                        raise A2FStreamError(f"an audio buffer holds {seconds:.1f} s; send at most "
                                             f"{self.max_buffer_seconds:g} s per AudioWithEmotion.")  # fmt: skip
                    if (len(received) + len(chunk.audio_buffer)) / 2 / rate > self.max_clip_seconds + 1e-9:
                        raise A2FStreamError(f"the stream is longer than {self.max_clip_seconds:g} s of audio; end it "
                                             "and start another for the rest.")  # fmt: skip
                    for coded in chunk.emotions:  # before the chunk's audio: its time codes are usually in it
                        if not emo.use_time_codes:
                            emotions_unused = True
                            continue
                        yield pb2.StreamAnimateRequest(emotion=pb2.EmotionEvent(
                            time=coded.time_code, emotion=dict(coded.emotion),
                            transition_seconds=emo.transition))  # fmt: skip
                    received.extend(chunk.audio_buffer)
                    yield pb2.StreamAnimateRequest(audio=pb2.AudioChunk(data=bytes(chunk.audio_buffer)))
                elif part == "end_of_audio":
                    ended = True
                    yield pb2.StreamAnimateRequest(end=pb2.EndOfStream())
                elif part == "audio_stream_header":
                    raise A2FStreamError("the AudioStreamHeader comes once, first; send audio, then EndOfAudio.")
                else:
                    raise A2FStreamError("an empty AudioStream; set audio_stream_header, audio_with_emotion or "
                                         "end_of_audio.")  # fmt: skip

        names: list[int] = []
        fps = 25.0
        state = None
        stream = self.animator.open_stream(translated(), context, request_id, max_seconds=self.max_clip_seconds)
        try:
            async for response in stream:
                kind = response.WhichOneof("message")
                if kind == "header":
                    fps = response.header.fps
                    given = list(response.header.blendshape_names)
                    names = [given.index(n) if n in given else -1 for n in ARKIT_BLENDSHAPES]
                    yield m.AnimationDataStream(animation_data_stream_header=m.AnimationDataStreamHeader(
                        audio_header=header.audio_header,
                        skel_animation_header=m.SkelAnimationHeader(blend_shapes=list(A2F_NAMES)),
                        start_time_code_since_epoch=time.time()))  # fmt: skip
                elif kind == "frames":
                    rows = np.zeros((len(response.frames.frames), len(ARKIT_BLENDSHAPES)), np.float32)
                    for i, frame in enumerate(response.frames.frames):
                        w = np.asarray(frame.weights, np.float32)
                        rows[i] = [w[k] if k >= 0 else 0.0 for k in names]
                    rows, state = adjust(rows, adj, fps, state)
                    for frame, values in zip(response.frames.frames, rows, strict=True):
                        a, b = (int(round(t * rate)) * 2 for t in (frame.time, frame.time + 1.0 / fps))
                        data = m.AnimationData()
                        data.skel_animation.blend_shape_weights.add(time_code=frame.time, values=values.tolist())
                        data.audio.time_code = frame.time
                        data.audio.audio_buffer = bytes(received[a:b])
                        yield m.AnimationDataStream(animation_data=data)
                else:
                    await self._nothing_after_the_end(messages)
                    yield m.AnimationDataStream(event=m.Event(
                        event_type=m.Event.DESCRIPTOR.fields_by_name["event_type"].enum_type.values_by_name[
                            "END_OF_A2F_AUDIO_PROCESSING"].number))  # fmt: skip
                    unused = ["time-coded emotions (enable_preferred_emotion is false)"] if emotions_unused else []
                    ignored = adj.ignored + emo.ignored + unused
                    if ignored:
                        yield m.AnimationDataStream(status=m.Status(
                            code=m.Status.Code.Value("WARNING"),
                            message=f"processed {response.status.frame_count} frames; speechmesh accepted but does "
                                    f"not apply: {', '.join(ignored)} (docs/engines.md lists what each parameter "
                                    "does here)."))  # fmt: skip
                    else:
                        yield m.AnimationDataStream(status=m.Status(
                            code=m.Status.Code.Value("SUCCESS"),
                            message=f"processed {response.status.frame_count} frames"))  # fmt: skip
        except StreamConfigError as exc:  # the engine's words for StreamAnimate's messages: say it in A2F's terms
            raise A2FStreamError(
                str(exc).replace("EndOfStream", "EndOfAudio").replace("StreamConfig", "AudioStreamHeader")
            ) from None
        except InvalidEmotionError as exc:  # an EmotionEvent is an AudioWithEmotion time code here
            raise InvalidEmotionError(str(exc).replace("emotion event", "emotion time code")) from None

    @staticmethod
    async def _nothing_after_the_end(messages, wait_s: float = 0.2) -> None:
        """A message after EndOfAudio is an error, not something to drop: look for one before the status (briefly,
        so that a client that keeps its side open until the status is not held up)."""
        try:
            late = await asyncio.wait_for(messages.__anext__(), wait_s)
        except (StopAsyncIteration, asyncio.TimeoutError):
            return
        part = late.WhichOneof("stream_part") or "empty AudioStream"
        raise A2FStreamError(f"an {part} came after EndOfAudio; end the stream last.")


def a2f_handler(servicer: A2FControllerServicer) -> grpc.GenericRpcHandler:
    """The service as a generic handler: the message classes come from a private descriptor pool."""
    m = servicer.m
    method = grpc.stream_stream_rpc_method_handler(
        servicer.ProcessAudioStream,
        request_deserializer=m.AudioStream.FromString,
        response_serializer=lambda message: message.SerializeToString(),
    )
    return grpc.method_handlers_generic_handler(a2f_proto.SERVICE, {a2f_proto.METHOD: method})
