"""The gRPC front end on a real server (create_app(..., grpc=True), the same app and pool as REST), real clips."""

from __future__ import annotations

import asyncio
import io
import json
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from starlette.testclient import TestClient

from speechmesh.server import proto
from speechmesh.server.app import create_app
from test_server_support import STYLES, free_port, server_settings, speech_clips

pb2, pb2_grpc = proto.load()
CLIPS = speech_clips()
SHORT = CLIPS[0]  # cards_001, 1.1 s
GOFORWARD = next(c for c in CLIPS if c[0].name == "cmusphinx_goforward.wav")
LONGEST = CLIPS[-1]  # 7.1 s
MAX_AUDIO_SECONDS = 6.5
KEY = "test-key-1234"


@contextmanager
def grpc_app(**overrides):
    """A REST client and a gRPC channel on one app (one pool), the app's lifespan serving both."""
    port = free_port()
    app = create_app(server_settings(grpc_port=port, **overrides), grpc=True)
    with TestClient(app) as client, grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        grpc.channel_ready_future(channel).result(timeout=30)
        yield client, channel


@pytest.fixture(scope="module")
def served():
    with grpc_app(max_audio_seconds=MAX_AUDIO_SECONDS, max_batch_wait=0.0) as pair:
        yield pair


@pytest.fixture(scope="module")
def stub(served):
    return pb2_grpc.AnimatorStub(served[1])


def animate(stub, clip=SHORT, **fields):
    return stub.Animate(pb2.AnimateRequest(audio=clip[0].read_bytes(), **fields), timeout=60)


def array(fa) -> np.ndarray:
    return np.frombuffer(fa.data, "<f4").reshape(tuple(fa.shape))


def rpc_error(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value


# --- the generated stubs -----------------------------------------------------------------------------------------


def test_stubs_match_the_committed_proto(tmp_path: Path):
    """Regenerating from proto/ gives the descriptor the server loaded: CI fails when .proto and stubs disagree."""
    root = proto.find_proto()
    assert root is not None and root == Path(__file__).resolve().parents[1] / "proto"
    out = proto.generate(root, tmp_path / "gen")
    text = (out / "animator_pb2.py").read_text()
    start = text.index("AddSerializedFile(b") + len("AddSerializedFile(")
    fresh = eval(text[start : text.index("')", start) + 1])  # noqa: S307 - the bytes literal protoc wrote
    assert fresh == pb2.DESCRIPTOR.serialized_pb
    assert "from . import animator_pb2" in (out / "animator_pb2_grpc.py").read_text()
    assert (out / proto.STAMP).read_text().strip() == proto.source_stamp(root)
    assert {m.name for m in pb2.DESCRIPTOR.services_by_name["Animator"].methods} == {"Animate", "StreamAnimate"}


def test_stale_stubs_are_regenerated(tmp_path: Path):
    root = proto.find_proto()
    out = proto.generate(root, tmp_path / "gen")
    assert proto._fresh(out, root)
    (out / proto.STAMP).write_text("an older proto\n")
    assert not proto._fresh(out, root)


# --- Animate: REST's semantics ---------------------------------------------------------------------------------


def test_animate_equals_rest(served, stub):
    client, _ = served
    path, text, duration = GOFORWARD
    words = [{"word": "go", "start": 0.45, "end": 0.8}, {"word": "forward", "start": 0.8, "end": 1.5}]
    r = animate(stub, GOFORWARD, words=[pb2.Word(**w) for w in words], style=pb2.Style(name=STYLES[1]),
                content=pb2.CONTENT_WEIGHTS)  # fmt: skip
    rest = client.post("/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                       data={"words": json.dumps(words), "style": STYLES[1], "format": "npy", "content": "weights"})  # fmt: skip
    assert rest.status_code == 200, rest.text
    expected = np.load(io.BytesIO(rest.content))
    weights = array(r.weights)
    assert weights.shape == expected.shape == (round(duration * 25), 52)
    np.testing.assert_array_equal(weights, expected)
    info = r.info
    assert info.frame_count == int(rest.headers["X-Frame-Count"]) and info.fps == 25.0
    assert list(info.blendshape_names) == rest.headers["X-Blendshape-Names"].split(",")
    assert info.word_source == pb2.WORD_SOURCE_GIVEN and [w.word for w in info.words] == ["go", "forward"]
    assert info.model_id == rest.headers["X-Model"] == "server-test" and info.backend == "model"
    assert info.template_id and info.vertex_count > 0 and len(info.request_id) >= 8
    assert not r.HasField("offsets") and not r.file


def test_animate_file_format_equals_rest(served, stub):
    client, _ = served
    path, text, _ = SHORT
    r = animate(stub, SHORT, text=text, format="json", content=pb2.CONTENT_WEIGHTS,
                style=pb2.Style(mix=pb2.StyleMix(weights={STYLES[0]: 0.25, STYLES[1]: 0.75})))  # fmt: skip
    rest = client.post("/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                       data={"text": text, "format": "json", "content": "weights",
                             "style": json.dumps({STYLES[0]: 0.25, STYLES[1]: 0.75})})  # fmt: skip
    assert r.media_type == "application/json"
    mine, theirs = json.loads(r.file), json.loads(rest.content)
    assert mine["weights"] == theirs["weights"] and len(mine["weights"]) == r.info.frame_count
    assert r.info.word_source == pb2.WORD_SOURCE_ALIGNED and len(r.info.words) >= 2


def test_without_a_transcript_speech_is_recognised_unless_transcribe_is_false(stub):
    """As over REST: ``transcribe`` left unset means true (a proto3 ``optional``, so unset and false differ)."""
    recognised = animate(stub, GOFORWARD, content=pb2.CONTENT_WEIGHTS)
    assert recognised.info.word_source == pb2.WORD_SOURCE_TRANSCRIBED
    assert "forward" in [w.word for w in recognised.info.words]
    audio_only = animate(stub, GOFORWARD, content=pb2.CONTENT_WEIGHTS, transcribe=False)
    assert audio_only.info.word_source == pb2.WORD_SOURCE_NONE and not audio_only.info.words
    assert audio_only.info.notes == ["no transcript or words given: audio-only"]


def test_animate_offsets_and_procedural(stub):
    r = animate(stub, SHORT, backend=pb2.BACKEND_PROCEDURAL, content=pb2.CONTENT_ALL, transcribe=False)
    offsets, weights = array(r.offsets), array(r.weights)
    assert offsets.shape == (r.info.frame_count, r.info.vertex_count, 3) and weights.shape[1] == 52
    assert r.info.model_id == "procedural" and r.info.backend == "procedural"
    assert weights.min() >= 0 and weights.max() <= 1 and np.abs(offsets).max() > 0


# --- errors: the code and a message that says what to fix ------------------------------------------------------


@pytest.mark.parametrize("fields, code, message", [
    ({"format": "mp4"}, grpc.StatusCode.INVALID_ARGUMENT, "unknown output format 'mp4'"),
    ({"style": pb2.Style(name="grumpy")}, grpc.StatusCode.INVALID_ARGUMENT, "unknown style 'grumpy'; valid styles are: calm, lively"),
    ({"style": pb2.Style(mix=pb2.StyleMix(weights={"calm": 0.3}))}, grpc.StatusCode.INVALID_ARGUMENT, "sum to 0.3000"),
    ({"words": [pb2.Word(word="go", start=0.5, end=0.2)]}, grpc.StatusCode.INVALID_ARGUMENT, "words[0]"),
    ({"text": "x" * 20000}, grpc.StatusCode.INVALID_ARGUMENT, ""),
    ({"audio": b"RIFF....not a wav"}, grpc.StatusCode.INVALID_ARGUMENT, "not readable audio"),
    ({"audio": b""}, grpc.StatusCode.INVALID_ARGUMENT, "no audio: put the audio file's bytes"),
    ({"audio": LONGEST[0].read_bytes()}, grpc.StatusCode.RESOURCE_EXHAUSTED, "over the limit of 6.5 s"),
    ({"backend": 7}, grpc.StatusCode.INVALID_ARGUMENT, "unknown backend"),
    ({"content": 9}, grpc.StatusCode.INVALID_ARGUMENT, "unknown content"),
])  # fmt: skip
def test_animate_errors(stub, fields, code, message):
    fields.setdefault("audio", SHORT[0].read_bytes())
    err = rpc_error(lambda: stub.Animate(pb2.AnimateRequest(**fields), timeout=60))
    assert err.code() == code, err.details()
    assert message in err.details()


def test_deadline_is_honoured(stub):
    err = rpc_error(lambda: stub.Animate(pb2.AnimateRequest(audio=CLIPS[-2][0].read_bytes(), text=CLIPS[-2][1]),
                                         timeout=0.05))  # fmt: skip
    assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert animate(stub, transcribe=False).info.frame_count > 0  # and the server goes on


def test_malformed_message_is_invalid_argument(served, stub):
    channel = served[1]
    raw = channel.unary_unary("/speechmesh.v1.Animator/Animate", request_serializer=None, response_deserializer=None)
    err = rpc_error(lambda: raw(b"\x0a\xff\xff\xff\xff\x0f garbage", timeout=30))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a valid speechmesh.v1.AnimateRequest" in err.details()
    streamed = channel.stream_stream("/speechmesh.v1.Animator/StreamAnimate", request_serializer=None,
                                     response_deserializer=None)  # fmt: skip
    err = rpc_error(lambda: list(streamed(iter([b"\x12\xff\xff"]), timeout=30)))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert animate(stub, transcribe=False).info.frame_count > 0


# --- health, reflection, metrics ----------------------------------------------------------------------------------


def test_health_and_reflection(served):
    client, channel = served
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "speechmesh.v1.Animator"):
        assert health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status == \
            health_pb2.HealthCheckResponse.SERVING  # fmt: skip
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    replies = list(refl.ServerReflectionInfo(iter([
        reflection_pb2.ServerReflectionRequest(list_services=""),
        reflection_pb2.ServerReflectionRequest(file_containing_symbol="speechmesh.v1.Animator"),
    ]), timeout=10))  # fmt: skip
    names = {s.name for s in replies[0].list_services_response.service}
    assert {"speechmesh.v1.Animator", "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"} <= names
    files = replies[1].file_descriptor_response.file_descriptor_proto
    assert files and files[0] == pb2.DESCRIPTOR.serialized_pb
    metrics = client.get("/metrics").text
    assert 'route="/speechmesh.v1.Animator/Animate"' in metrics and 'status="INVALID_ARGUMENT"' in metrics


# --- API keys, a full queue, shutting down --------------------------------------------------------------------------


def test_api_key(tmp_path):
    with grpc_app(api_keys=[KEY]) as (_, channel):
        stub = pb2_grpc.AnimatorStub(channel)
        request = pb2.AnimateRequest(audio=SHORT[0].read_bytes(), content=pb2.CONTENT_WEIGHTS, transcribe=False)
        for metadata in (None, (("authorization", "Bearer wrong-key"),), (("authorization", KEY),)):
            err = rpc_error(lambda m=metadata: stub.Animate(request, metadata=m, timeout=30))
            assert err.code() == grpc.StatusCode.UNAUTHENTICATED
            assert "authorization: Bearer <key>" in err.details()
        err = rpc_error(lambda: list(stub.StreamAnimate(iter([]), timeout=30)))
        assert err.code() == grpc.StatusCode.UNAUTHENTICATED
        ok = stub.Animate(request, metadata=(("authorization", f"Bearer {KEY}"),), timeout=60)
        assert ok.info.frame_count == round(SHORT[2] * 25)
        health = health_pb2_grpc.HealthStub(channel)  # public, as /healthz
        assert (
            health.Check(health_pb2.HealthCheckRequest(), timeout=10).status == health_pb2.HealthCheckResponse.SERVING
        )
    # keys from a file protect gRPC as they protect REST; an over-long transcript is refused before it queues
    keys_file = tmp_path / "keys"
    keys_file.write_text("# operators' keys\nfile-key-1\n")
    with grpc_app(api_keys=[], api_keys_file=keys_file, max_text_chars=20) as (_, channel):
        stub = pb2_grpc.AnimatorStub(channel)
        request = pb2.AnimateRequest(audio=SHORT[0].read_bytes(), content=pb2.CONTENT_WEIGHTS, transcribe=False)
        assert rpc_error(lambda: stub.Animate(request, timeout=30)).code() == grpc.StatusCode.UNAUTHENTICATED
        auth = (("authorization", "Bearer file-key-1"),)
        assert stub.Animate(request, metadata=auth, timeout=60).info.frame_count == round(SHORT[2] * 25)
        long = pb2.AnimateRequest(audio=SHORT[0].read_bytes(), text="word " * 10, content=pb2.CONTENT_WEIGHTS)
        err = rpc_error(lambda: stub.Animate(long, metadata=auth, timeout=30))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "over this server's limit of 20" in err.details()
        assert dict(err.trailing_metadata())["speechmesh-kind"] == "invalid-text"


def test_queue_full_and_shutdown():
    """queue_length 1: a second request while one is in flight is RESOURCE_EXHAUSTED; after stop, NOT_SERVING."""
    from speechmesh.server.grpc_server import start_grpc_server
    from speechmesh.server.metrics import Metrics
    from speechmesh.server.pool import WorkerPool

    settings = server_settings(grpc_port=0, queue_length=1, workers=1)
    metrics = Metrics()
    pool = WorkerPool(settings.pipeline_settings(), settings.pool_settings(), observer=metrics)
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        pool.start()
        server = asyncio.run_coroutine_threadsafe(start_grpc_server(pool, settings, metrics), loop).result(30)
        with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
            stub = pb2_grpc.AnimatorStub(channel)
            slow = pb2.AnimateRequest(audio=CLIPS[-1][0].read_bytes(), text=CLIPS[-1][1], content=pb2.CONTENT_WEIGHTS)
            first = stub.Animate.future(slow, timeout=120)
            deadline = time.monotonic() + 30
            while pool.depths()["pending"] < 1 and time.monotonic() < deadline:  # until the first is admitted
                time.sleep(0.005)
            err = rpc_error(
                lambda: stub.Animate(pb2.AnimateRequest(audio=SHORT[0].read_bytes(), transcribe=False), timeout=60)
            )
            assert err is not None and err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "the server is busy" in err.details() and "retry in" in err.details()
            assert first.result().info.frame_count > 0
            watch = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest(), timeout=30)
            assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
            stopping = asyncio.run_coroutine_threadsafe(server.stop(2), loop)
            assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING  # balancers see it at once
            stopping.result(30)
    finally:
        pool.close(5)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)


def test_closed_pool_is_unavailable():
    from speechmesh.server.grpc_server import start_grpc_server
    from speechmesh.server.metrics import Metrics
    from speechmesh.server.pool import WorkerPool

    settings = server_settings(grpc_port=0, workers=1)
    metrics = Metrics()
    pool = WorkerPool(settings.pipeline_settings(), settings.pool_settings(), observer=metrics)
    pool.start()

    async def run():
        server = await start_grpc_server(pool, settings, metrics)
        pool.close(5)
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
                stub = pb2_grpc.AnimatorStub(channel)
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await stub.Animate(pb2.AnimateRequest(audio=SHORT[0].read_bytes(), transcribe=False), timeout=30)
                return info.value
        finally:
            await server.stop(1)

    err = asyncio.run(run())
    assert err.code() == grpc.StatusCode.UNAVAILABLE and "send the request again" in err.details()
