"""The Audio2Face-3D controller interface on a live server, spoken by a client built here from NVIDIA's own
published protos (../shared/a2f-protos), not from the product's copy: the bytes on the wire are what counts."""

from __future__ import annotations

import subprocess
import sys
import time

import grpc
import grpc_tools
import numpy as np
import pytest
import soundfile as sf

from shared_data import A2F_PROTOS
from speechmesh.face.arkit import ARKIT_BLENDSHAPES, UPPER_FACE_BLENDSHAPES
from test_grpc_server import GOFORWARD, SHORT, grpc_app, pb2_grpc
from test_grpc_streaming import collect, requests

METHOD = "/nvidia_ace.services.a2f_controller.v1.A2FControllerService/ProcessAudioStream"
CAPITALISED = [n[0].upper() + n[1:] for n in ARKIT_BLENDSHAPES]


@pytest.fixture(scope="module")
def nv(tmp_path_factory):
    """NVIDIA's message classes, compiled from the shared protos into a pool of their own."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    out = tmp_path_factory.mktemp("a2f") / "a2f.desc"
    include = f"{grpc_tools.__path__[0]}/_proto"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{A2F_PROTOS}", f"-I{include}", "--include_imports",
                    f"--descriptor_set_out={out}", str(A2F_PROTOS / "nvidia_ace.services.a2f_controller.v1.proto")],
                   check=True, capture_output=True)  # fmt: skip
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file:
        pool.Add(f)

    class NV:
        pass

    for full in ("nvidia_ace.controller.v1.AudioStream", "nvidia_ace.controller.v1.AnimationDataStream",
                 "nvidia_ace.controller.v1.AudioStreamHeader", "nvidia_ace.a2f.v1.AudioWithEmotion",
                 "nvidia_ace.status.v1.Status", "nvidia_ace.audio.v1.AudioHeader"):  # fmt: skip
        setattr(NV, full.rsplit(".", 1)[1], message_factory.GetMessageClass(pool.FindMessageTypeByName(full)))
    return NV


@pytest.fixture(scope="module")
def served():
    """A server whose lookahead (5 s) is longer than the clips: each stream is one window at its end, so repeated
    streams give the same frames whenever their audio happens to arrive (parameters are compared exactly)."""
    from test_server_support import free_port as port

    extra = port()
    with (grpc_app(max_batch_wait=0.0, a2f_port=extra, a2f_max_buffer_seconds=3.0, a2f_max_clip_seconds=5.0,
                   stream_lookahead_seconds=5.0) as (_, channel),
          grpc.insecure_channel(f"127.0.0.1:{extra}") as a2f_channel):  # fmt: skip
        grpc.channel_ready_future(a2f_channel).result(timeout=30)
        yield channel, a2f_channel


def pcm16(path):
    data, rate = sf.read(str(path), dtype="int16")
    return data.tobytes(), rate


def a2f_messages(nv, audio: bytes, rate: int, chunk_s: float = 0.1, header=None, end: bool = True, bits: int = 16,
                 channels: int = 1):  # fmt: skip
    if header is None:
        header = nv.AudioStreamHeader()
    header.audio_header.CopyFrom(nv.AudioHeader(audio_format=0, channel_count=channels, samples_per_second=rate,
                                                bits_per_sample=bits))  # fmt: skip
    yield nv.AudioStream(audio_stream_header=header)
    step = int(chunk_s * rate) * 2
    for i in range(0, len(audio), step):
        yield nv.AudioStream(audio_with_emotion=nv.AudioWithEmotion(audio_buffer=audio[i : i + step]))
    if end:
        yield nv.AudioStream(end_of_audio=nv.AudioStream.EndOfAudio())


def call(nv, channel, messages):
    rpc = channel.stream_stream(METHOD, request_serializer=lambda m: m.SerializeToString(),
                                response_deserializer=nv.AnimationDataStream.FromString)  # fmt: skip
    return list(rpc(messages, timeout=120))


def parse(responses):
    """(header, T × 52 weights, time codes, audio bytes, event, status), asserting A2F-3D's order."""
    kinds = [r.WhichOneof("stream_part") for r in responses]
    assert kinds[0] == "animation_data_stream_header" and kinds[-2:] == ["event", "status"]
    assert set(kinds[1:-2]) == {"animation_data"}
    frames = [r.animation_data for r in responses[1:-2]]
    weights = np.array([f.skel_animation.blend_shape_weights[0].values for f in frames], np.float32)
    times = [f.skel_animation.blend_shape_weights[0].time_code for f in frames]
    assert times == [f.audio.time_code for f in frames]
    audio = b"".join(f.audio.audio_buffer for f in frames)
    return responses[0].animation_data_stream_header, weights, times, audio, responses[-2].event, responses[-1].status


def stream_animate(channel, clip):
    audio, rate = pcm16(clip[0])
    stub = pb2_grpc.AnimatorStub(channel)
    _, frames, _ = collect(stub.StreamAnimate(requests(audio, rate), timeout=120))
    return np.array([f.weights for f in frames], np.float32)


def test_an_a2f_client_gets_header_frames_event_and_status(nv, served):
    audio, rate = pcm16(GOFORWARD[0])
    t0 = time.time()
    header, weights, times, sent_back, event, status = parse(call(nv, served[1], a2f_messages(nv, audio, rate)))
    assert list(header.skel_animation_header.blend_shapes) == CAPITALISED and not header.skel_animation_header.joints
    assert header.audio_header.samples_per_second == rate and header.audio_header.bits_per_sample == 16
    assert abs(header.start_time_code_since_epoch - t0) < 30
    assert len(weights) == round(GOFORWARD[2] * 25) and weights.shape[1] == 52
    np.testing.assert_allclose(times, np.arange(len(weights)) / 25.0, atol=1e-9)
    assert audio.startswith(sent_back) and len(audio) - len(sent_back) <= 2 * rate // 25  # each frame's own audio
    assert event.event_type == 0  # END_OF_A2F_AUDIO_PROCESSING
    assert status.code == nv.Status.Code.Value("SUCCESS") and "frames" in status.message


def test_the_frames_are_stream_animate_s(nv, served):
    """To 1e-5, after the names are mapped (one window each: see ``served``)."""
    channel, a2f_channel = served
    audio, rate = pcm16(GOFORWARD[0])
    _, weights, *_ = parse(call(nv, a2f_channel, a2f_messages(nv, audio, rate)))
    np.testing.assert_allclose(weights, stream_animate(channel, GOFORWARD), atol=1e-5)


def test_frames_leave_while_the_audio_is_still_coming(nv):
    """Real-time pace: the first frame arrives long before the audio ends (the engine's lookahead, not the clip)."""
    audio, rate = pcm16(GOFORWARD[0])
    t0 = time.monotonic()

    def paced():
        for message in a2f_messages(nv, audio, rate):
            yield message
            if message.WhichOneof("stream_part") == "audio_with_emotion":
                time.sleep(len(message.audio_with_emotion.audio_buffer) / 2 / rate)

    first_frame = None
    with grpc_app(max_batch_wait=0.0) as (_, channel):  # the default 0.3 s lookahead
        rpc = channel.stream_stream(METHOD, request_serializer=lambda m: m.SerializeToString(),
                                    response_deserializer=nv.AnimationDataStream.FromString)  # fmt: skip
        for r in rpc(paced(), timeout=120):
            if first_frame is None and r.WhichOneof("stream_part") == "animation_data":
                first_frame = time.monotonic() - t0
    assert first_frame is not None and first_frame < GOFORWARD[2] - 1.0


def test_the_header_s_parameters_act(nv, served):
    channel = served[0]
    audio, rate = pcm16(GOFORWARD[0])
    _, base, *_ = parse(call(nv, channel, a2f_messages(nv, audio, rate)))
    upper = [ARKIT_BLENDSHAPES.index(n) for n in UPPER_FACE_BLENDSHAPES]
    lower = [k for k in range(52) if k not in upper]
    a, b = sorted(lower, key=lambda k: -base[:, k].mean())[:2]  # the test model's two busiest lower-face channels
    assert base[:, a].max() > 0.05 and np.abs(base[:, upper]).max() > 0

    header = nv.AudioStreamHeader()
    header.blendshape_params.bs_weight_multipliers[CAPITALISED[a]] = 30.0
    header.blendshape_params.bs_weight_offsets[CAPITALISED[b]] = -1.0
    _, got, *_ = parse(call(nv, channel, a2f_messages(nv, audio, rate, header=header)))
    np.testing.assert_allclose(got[:, a], base[:, a] * 30.0, atol=1e-5)
    np.testing.assert_allclose(got[:, b], base[:, b] - 1.0, atol=1e-6)  # unclamped by default, as A2F-3D
    others = [k for k in range(52) if k not in (a, b)]
    np.testing.assert_allclose(got[:, others], base[:, others], atol=1e-6)
    header.blendshape_params.enable_clamping_bs_weight = True
    _, clamped, *_ = parse(call(nv, channel, a2f_messages(nv, audio, rate, header=header)))
    np.testing.assert_allclose(clamped[:, a], np.clip(base[:, a] * 30.0, 0, 1), atol=1e-5)
    assert clamped[:, a].max() == 1.0 and clamped[:, b].max() == 0.0

    face = nv.AudioStreamHeader()
    face.face_params.float_params["upperFaceStrength"] = 0.0
    face.face_params.float_params["lowerFaceStrength"] = 0.5
    _, scaled, *_ = parse(call(nv, channel, a2f_messages(nv, audio, rate, header=face)))
    assert np.abs(scaled[:, upper]).max() == 0.0
    np.testing.assert_allclose(scaled[:, lower], base[:, lower] * 0.5, atol=1e-6)

    smooth = nv.AudioStreamHeader()
    smooth.face_params.float_params["lowerFaceSmoothing"] = 0.1
    _, smoothed, *_ = parse(call(nv, channel, a2f_messages(nv, audio, rate, header=smooth)))
    assert np.abs(np.diff(smoothed[:, a])).sum() < 0.8 * np.abs(np.diff(base[:, a])).sum()
    np.testing.assert_allclose(smoothed[:, upper], base[:, upper], atol=1e-6)  # only the lower face's


def test_what_speechmesh_cannot_honour_is_named_in_a_warning(nv, served):
    audio, rate = pcm16(SHORT[0])
    header = nv.AudioStreamHeader()
    header.face_params.float_params["faceMaskLevel"] = 0.6
    header.emotion_params.beginning_emotion["joy"] = 1.0  # applied: not named
    header.emotion_post_processing_params.emotion_contrast = 2.0  # still ignored
    *_, status = parse(call(nv, served[0], a2f_messages(nv, audio, rate, header=header)))
    assert status.code == nv.Status.Code.Value("WARNING")
    assert "faceMaskLevel" in status.message and "emotion_contrast" in status.message
    assert "beginning" not in status.message and "time-coded" not in status.message


SMILE = [ARKIT_BLENDSHAPES.index(n) for n in ("mouthSmileLeft", "mouthSmileRight", "cheekSquintLeft",
                                              "cheekSquintRight")]  # fmt: skip


def with_time_codes(nv, messages, codes):
    """A2F-3D messages with ``codes`` ((time_code, {name: weight}), ...) in the first audio chunk."""
    first = True
    for message in messages:
        if first and message.WhichOneof("stream_part") == "audio_with_emotion":
            for t, mix in codes:
                message.audio_with_emotion.emotions.add(time_code=t, emotion=mix)
            first = False
        yield message


def test_a2f_emotions_drive_the_face(nv, served):
    """beginning_emotion from the start, time codes from their time on, emotion_strength scales: A2F-3D's ten
    names are speechmesh's; what was applied is no longer named in a WARNING."""
    audio, rate = pcm16(GOFORWARD[0])
    neutral_header = nv.AudioStreamHeader()
    neutral_header.emotion_params.beginning_emotion["neutral"] = 1.0
    _, neutral, *_, status = parse(call(nv, served[1], a2f_messages(nv, audio, rate, header=neutral_header)))
    assert status.code == nv.Status.Code.Value("SUCCESS")

    joy_header = nv.AudioStreamHeader()
    joy_header.emotion_params.beginning_emotion["joy"] = 1.0
    _, joy, *_, status = parse(call(nv, served[1], a2f_messages(nv, audio, rate, header=joy_header)))
    assert status.code == nv.Status.Code.Value("SUCCESS"), status.message
    assert joy[:, SMILE].mean() > neutral[:, SMILE].mean() + 0.1
    joy_header.emotion_post_processing_params.emotion_strength = 0.5
    _, half, *_ = parse(call(nv, served[1], a2f_messages(nv, audio, rate, header=joy_header)))
    assert neutral[:, SMILE].mean() < half[:, SMILE].mean() < joy[:, SMILE].mean()

    coded = nv.AudioStreamHeader()
    coded.emotion_params.beginning_emotion["neutral"] = 1.0
    coded.emotion_params.live_transition_time = 0.1
    messages = with_time_codes(nv, a2f_messages(nv, audio, rate, header=coded), [(1.5, {"joy": 1.0})])
    _, timed, *_, status = parse(call(nv, served[1], messages))
    assert status.code == nv.Status.Code.Value("SUCCESS"), status.message
    before, after = int(1.5 * 25), int(np.ceil(1.6 * 25))
    np.testing.assert_allclose(timed[:before], neutral[:before], atol=1e-6)  # nothing before the time code
    np.testing.assert_allclose(timed[after:], joy[after:], atol=1e-5)  # joy in full after its transition

    coded.emotion_post_processing_params.enable_preferred_emotion = False  # A2F-3D: its own reading only
    messages = with_time_codes(nv, a2f_messages(nv, audio, rate, header=coded), [(1.5, {"joy": 1.0})])
    *_, status = parse(call(nv, served[1], messages))
    assert status.code == nv.Status.Code.Value("WARNING") and "enable_preferred_emotion" in status.message


def test_bad_a2f_emotions_end_with_an_error_status(nv, served):
    audio, rate = pcm16(SHORT[0])
    header = nv.AudioStreamHeader()
    header.emotion_params.beginning_emotion["rage"] = 1.0
    code, details = _error(nv, served[1], a2f_messages(nv, audio, rate, header=header))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "unknown emotion 'rage'" in details
    messages = with_time_codes(nv, a2f_messages(nv, audio, rate), [(0.8, {"joy": 1.0}), (0.4, {"fear": 1.0})])
    code, details = _error(nv, served[1], messages)
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "emotion time codes in increasing time" in details


def _error(nv, channel, messages):
    rpc = channel.stream_stream(METHOD, request_serializer=lambda m: m.SerializeToString(),
                                response_deserializer=nv.AnimationDataStream.FromString)  # fmt: skip
    responses = []
    with pytest.raises(grpc.RpcError) as info:
        for r in rpc(messages, timeout=60):
            responses.append(r)
    assert responses and responses[-1].WhichOneof("stream_part") == "status"
    assert responses[-1].status.code == nv.Status.Code.Value("ERROR")
    assert responses[-1].status.message == info.value.details()
    return info.value.code(), info.value.details()


def test_bad_streams_end_with_an_error_status_that_says_what_to_fix(nv, served):
    channel = served[0]
    audio, rate = pcm16(SHORT[0])
    cases = [
        (a2f_messages(nv, audio, rate, bits=8), "16-bit"),
        (a2f_messages(nv, audio, rate, channels=2), "mono"),
        (a2f_messages(nv, audio, 8000), "16000"),
        (iter([nv.AudioStream(audio_with_emotion=nv.AudioWithEmotion(audio_buffer=audio))]), "AudioStreamHeader"),
        (iter([*a2f_messages(nv, audio, rate, end=False), nv.AudioStream(audio_stream_header=nv.AudioStreamHeader())]),
         "once"),
        (iter([*a2f_messages(nv, audio, rate), nv.AudioStream(audio_with_emotion=nv.AudioWithEmotion(audio_buffer=audio))]),
         "after EndOfAudio"),
        (a2f_messages(nv, audio * 4, rate, chunk_s=4.0), "at most 3 s"),  # the buffer limit (3 s in this server)
        (a2f_messages(nv, audio * 6, rate, chunk_s=1.0), "longer than 5 s"),  # the clip limit (5 s in this server)
    ]  # fmt: skip
    bad_name = nv.AudioStreamHeader()
    bad_name.blendshape_params.bs_weight_multipliers["jaw_open"] = 2.0
    cases.append((a2f_messages(nv, audio, rate, header=bad_name), "JawOpen"))
    for messages, fix in cases:
        code, details = _error(nv, channel, messages)
        assert code == grpc.StatusCode.INVALID_ARGUMENT, details
        assert fix in details, details
    _, weights, *_ = parse(call(nv, channel, a2f_messages(nv, audio, rate)))  # and it keeps serving
    assert len(weights) == round(SHORT[2] * 25)


def test_a_96_to_144_khz_stream_is_resampled(nv, served):
    audio, rate = pcm16(SHORT[0])
    x = np.frombuffer(audio, "<i2").astype(np.float32)
    up = np.interp(np.arange(len(x) * 9) / 9, np.arange(len(x)), x).astype("<i2").tobytes()  # 144 kHz
    *_, status = parse(call(nv, served[0], a2f_messages(nv, up, rate * 9)))
    assert status.code == nv.Status.Code.Value("SUCCESS")


def test_the_product_speaks_nvidia_s_protos_byte_for_byte():
    from pathlib import Path

    ours = Path(__file__).resolve().parents[1] / "proto" / "a2f"
    for name in sorted(p.name for p in ours.glob("*.proto")):
        assert (ours / name).read_bytes() == (A2F_PROTOS / name).read_bytes(), name
    assert "SPDX-License-Identifier: Apache-2.0" in (ours / "nvidia_ace.controller.v1.proto").read_text()


@pytest.mark.parametrize(("param", "value", "channels", "expect"), [
    ("skinStrength", 0.5, None, lambda base: base * 0.5),
    ("blinkStrength", 2.0, ["eyeBlinkLeft", "eyeBlinkRight"], lambda base: base * 2.0),
    ("tongueStrength", 0.0, ["tongueOut"], lambda base: base * 0.0),
    ("blinkOffset", 0.25, ["eyeBlinkLeft", "eyeBlinkRight"], lambda base: base + 0.25),
    ("eyelidOpenOffset", 0.25, ["eyeBlinkLeft", "eyeBlinkRight"], lambda base: base - 0.25),
    ("lipOpenOffset", 0.1, ["jawOpen"], lambda base: base + 0.1),
    ("upperFaceStrength", 3.0, sorted(UPPER_FACE_BLENDSHAPES), lambda base: base * 3.0),
])  # fmt: skip
def test_each_face_parameter_acts_on_its_channels_only(nv, param, value, channels, expect):
    """The pure step the service applies to every frame (``server.a2f.adjust``), one parameter at a time."""
    from speechmesh.server.a2f import adjust, adjustments

    rng = np.random.default_rng(0)
    base = rng.uniform(0, 0.5, (40, 52)).astype(np.float32)
    header = nv.AudioStreamHeader()
    header.face_params.float_params[param] = value
    from speechmesh.server.a2f_proto import messages

    ours = messages().AudioStream.FromString(nv.AudioStream(audio_stream_header=header).SerializeToString())
    out, _ = adjust(base, adjustments(ours.audio_stream_header), 25.0, None)
    idx = list(range(52)) if channels is None else [ARKIT_BLENDSHAPES.index(c) for c in channels]
    rest = [k for k in range(52) if k not in idx]
    np.testing.assert_allclose(out[:, idx], expect(base[:, idx]), atol=1e-6)
    np.testing.assert_allclose(out[:, rest], base[:, rest], atol=1e-7)


def test_upper_face_smoothing_is_a_causal_low_pass_of_that_time_constant(nv):
    from speechmesh.server.a2f import adjust, adjustments
    from speechmesh.server.a2f_proto import messages

    header = nv.AudioStreamHeader()
    header.face_params.float_params["upperFaceSmoothing"] = 0.2
    ours = messages().AudioStream.FromString(nv.AudioStream(audio_stream_header=header).SerializeToString())
    adj = adjustments(ours.audio_stream_header)
    step = np.zeros((50, 52), np.float32)
    step[5:] = 1.0
    out, state = adjust(step[:25], adj, 25.0, None)
    rest, _ = adjust(step[25:], adj, 25.0, state)  # a stream's second batch carries on from the first
    out = np.concatenate([out, rest])
    brow = ARKIT_BLENDSHAPES.index("browInnerUp")
    assert out[4, brow] == 0.0  # nothing before the step: causal
    assert out[5 + 5, brow] == pytest.approx(1 - np.exp(-6 / (25 * 0.2)), abs=1e-5)  # 1 − e^(−t/τ) at 6 frames in
    assert np.array_equal(out[:, ARKIT_BLENDSHAPES.index("jawOpen")], step[:, 0])  # the lower face untouched
