"""The Python client (clients/python) against a live ``speechmesh serve``, on real speech from ../shared/speech."""

from __future__ import annotations

import asyncio
import io
import json
import subprocess
import sys

import httpx2 as httpx
import numpy as np
import pytest
import soundfile as sf

from client_live_server import ensure_client_importable, live_server
from test_server_support import server_settings, speech_clips

ensure_client_importable()

from speechmesh_client import (  # noqa: E402
    AnimationResult,
    ApiError,
    AsyncRestClient,
    AuthenticationError,
    InvalidRequestError,
    RestClient,
    TransportError,
    read_wav,
)
from speechmesh_client.audio import chunks  # noqa: E402

CLIPS = speech_clips()
SHORT = CLIPS[0]  # "ten of clubs", 1.1 s
SECOND = CLIPS[1]


@pytest.fixture(scope="module")
def server():
    return live_server()


@pytest.fixture(scope="module")
def rest(server):
    with RestClient(server.url) as client:
        yield client


@pytest.fixture(scope="module")
def reference(rest) -> AnimationResult:
    """The short clip with its transcript, every array (npz): what the other calls are compared with."""
    path, text, _ = SHORT
    return rest.animate(path, text=text)


def test_rest_result_carries_arrays_names_words_and_metadata(reference):
    path, text, duration = SHORT
    r = reference
    assert r.fps == 25.0 and r.frame_count == round(duration * r.fps)
    assert r.weights.shape == (r.frame_count, 52) and r.weights.dtype == np.float32
    assert len(r.blendshape_names) == 52 and "jawOpen" in r.blendshape_names
    assert r.offsets.shape == (r.frame_count, r.vertex_count, 3) and r.vertex_count > 100
    assert r.vertices.shape == r.offsets.shape
    assert [w.word for w in r.words] == text.split()
    assert all(0 <= w.start < w.end <= duration + 1e-6 for w in r.words)
    assert r.word_source == "alignment" and r.backend == "model" and r.model_id == "server-test"
    assert r.request_id and r.file is None and r.format == "npz"
    assert np.isfinite(r.weights).all() and "template_vertices" in r.extra
    assert "model" in r.timings


def test_the_engine_formats_decode_to_the_same_weights(rest, reference):
    """Live Link Face CSV and Audio2Face's JSON by name over REST: the client reads the weights back, and keeps the
    file's bytes to save as they are."""
    path, text, _ = SHORT
    csv_result = rest.animate(path, text=text, format="csv", content="weights")
    np.testing.assert_array_equal(csv_result.weights, reference.weights)  # 9 digits: float32 exactly
    assert csv_result.blendshape_names == reference.blendshape_names and csv_result.media_type == "text/csv"
    assert csv_result.file.startswith(b"Timecode,BlendShapeCount,EyeBlinkLeft,")
    a2f = rest.animate(path, text=text, format="a2f.json", content="weights")
    np.testing.assert_allclose(a2f.weights, reference.weights, atol=6e-7)
    assert a2f.blendshape_names == reference.blendshape_names and a2f.fps == 25.0
    assert json.loads(a2f.file)["facsNames"][17] == "JawOpen"


def test_async_rest_gives_the_same_numbers(server, reference):
    path, text, _ = SHORT

    async def run():
        async with AsyncRestClient(server.url) as client:
            return await asyncio.gather(client.animate(path, text=text), client.animate(path.read_bytes(), text=text))

    for r in asyncio.run(run()):
        np.testing.assert_array_equal(r.weights, reference.weights)
        np.testing.assert_array_equal(r.offsets, reference.offsets)
        assert r.blendshape_names == reference.blendshape_names and r.words == reference.words


def test_every_array_format_decodes_to_the_same_weights(rest, reference):
    path, text, _ = SHORT
    with path.open("rb") as f:  # a file object works as well as a path
        as_json = rest.animate(f, text=text, format="json")
    np.testing.assert_allclose(as_json.weights, reference.weights, atol=6e-7)  # json rounds to 6 decimals
    assert as_json.blendshape_names == reference.blendshape_names and as_json.words == reference.words
    assert as_json.media_type == "application/json" and json.loads(as_json.file)["schema"] == "speechmesh.weights/1"
    for fmt in ("f32", "npy"):
        r = rest.animate(path, text=text, format=fmt, content="weights")
        np.testing.assert_array_equal(r.weights, reference.weights)
        assert r.offsets is None and r.file and r.frame_count == reference.frame_count
    offsets = rest.animate(path, text=text, format="f32", content="offsets")
    np.testing.assert_array_equal(offsets.offsets, reference.offsets)
    glb = rest.animate(path, text=text, format="glb")
    assert glb.file[:4] == b"glTF" and glb.media_type == "model/gltf-binary" and glb.weights is None
    assert glb.frame_count == reference.frame_count and glb.blendshape_names == reference.blendshape_names


def test_json_body_equals_multipart_and_word_timestamps_are_used(server, reference):
    path, text, _ = SHORT
    with RestClient(server.url, body="json") as client:
        r = client.animate(path, text=text)
        np.testing.assert_array_equal(r.weights, reference.weights)
        given = client.animate(path, words=reference.words, format="json")
    assert given.word_source == "caller" and given.words == reference.words


def test_errors_are_typed_with_the_servers_detail(server, rest):
    path, text, _ = SHORT
    with pytest.raises(InvalidRequestError) as e:
        rest.animate(path, text=text, style="grumpy")
    err = e.value
    assert (err.status, err.code, err.kind, err.transport) == (400, "INVALID_ARGUMENT", "unknown-style", "rest")
    assert "grumpy" in err.detail and err.valid == ["calm", "lively"] and err.request_id

    cases = [  # (call arguments, status, kind, words the detail must contain)
        (dict(audio=b"this is not audio", transcribe=False), 415, "unreadable-audio", ""),
        (dict(audio=path, words=[{"word": "x", "start": 0.5, "end": 0.2}]), 400, "invalid-words", "start"),
        (dict(audio=path, text=text, format="obj"), 400, "unknown-format", "glb"),
        (dict(audio=path, text=text, format="json", content="offsets"), 400, "unsupported-content", "weights"),
        (dict(audio=path, text=text, backend="magic"), 400, "unknown-backend", "procedural"),
    ]

    async def async_errors():
        out = []
        async with AsyncRestClient(server.url) as client:
            for kw, *_ in cases:
                try:
                    await client.animate(**kw)
                except ApiError as exc:
                    out.append(exc)
        return out

    async_errs = asyncio.run(async_errors())
    assert len(async_errs) == len(cases)
    for (kw, status, kind, says), aerr in zip(cases, async_errs, strict=True):
        with pytest.raises(ApiError) as e:
            rest.animate(**kw)
        for err in (e.value, aerr):
            assert (err.status, err.kind) == (status, kind), err
            assert says in err.detail and str(err) == err.detail
            assert isinstance(err, InvalidRequestError)
        assert e.value.detail == aerr.detail


def test_api_key_and_unreachable_server():
    from speechmesh.server.app import create_app

    app = create_app(server_settings(api_keys=["sesame"]))
    transport = httpx.ASGITransport(app=app)  # the key check answers before any worker is needed

    async def run(key):
        http = httpx.AsyncClient(transport=transport, base_url="http://test",
                                 headers={"Authorization": f"Bearer {key}"})  # fmt: skip
        async with AsyncRestClient("http://test", http=http) as client:
            await client.styles()

    with pytest.raises(AuthenticationError) as e:
        asyncio.run(run("wrong"))
    assert (e.value.status, e.value.code, e.value.kind) == (401, "UNAUTHENTICATED", "unauthorized")
    assert "Authorization: Bearer" in e.value.detail
    with pytest.raises(TransportError, match="cannot reach"), RestClient("http://127.0.0.1:9", timeout=2) as c:
        c.styles()


def test_styles_model_and_readiness(rest):
    assert rest.styles() == ["calm", "lively"]
    assert rest.model()["id"] == "server-test"
    assert rest.ready()["status"] == "ready"


def test_cli_animate_writes_the_format_of_the_suffix(server, tmp_path, reference):
    path, text, _ = SHORT
    out = tmp_path / "a.glb"
    cmd = [sys.executable, "-m", "speechmesh_client.cli", "animate", str(path), "--text", text, "-o", str(out),
           "--url", server.url]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert out.read_bytes()[:4] == b"glTF"
    summary = json.loads(done.stdout)
    assert summary["frames"] == reference.frame_count and summary["words"] == 3 and summary["out"] == str(out)
    bad = subprocess.run(cmd[:-4] + ["--style", "grumpy", "--url", server.url], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "unknown-style" in bad.stderr and "grumpy" in bad.stderr


def test_wav_reader_matches_soundfile_and_converts_wider_samples(tmp_path):
    path = SHORT[0]
    pcm = read_wav(path)
    ref, rate = sf.read(str(path), dtype="int16")
    assert (pcm.sample_rate, pcm.channels, pcm.encoding) == (rate, 1, "pcm16")
    np.testing.assert_array_equal(np.frombuffer(pcm.data, "<i2"), ref)
    assert abs(pcm.seconds - SHORT[2]) < 1e-3
    pieces = list(chunks(pcm, 0.02))
    assert b"".join(pieces) == pcm.data and len(pieces[0]) == 640  # 20 ms of 16 kHz PCM16
    stereo = np.stack([ref, -ref], axis=1).astype(np.float32) / 32768.0
    for subtype in ("FLOAT", "PCM_24", "PCM_32"):
        buf = io.BytesIO()
        sf.write(buf, stereo, rate, format="WAV", subtype=subtype)
        (tmp_path / f"{subtype}.wav").write_bytes(buf.getvalue())
        got = read_wav(tmp_path / f"{subtype}.wav")
        assert (got.encoding, got.channels) == ("float32", 2)
        np.testing.assert_allclose(np.frombuffer(got.data, "<f4").reshape(-1, 2), stereo, atol=1e-6)


# --- gRPC ---------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grpc_client(server):
    from speechmesh_client import GrpcClient

    with GrpcClient(server.grpc_target) as client:
        yield client


def test_grpc_animate_equals_rest(server, grpc_client, reference):
    from speechmesh_client import AsyncGrpcClient

    path, text, _ = SHORT
    r = grpc_client.animate(path, text=text)
    np.testing.assert_allclose(r.weights, reference.weights, atol=1e-6)
    np.testing.assert_allclose(r.offsets, reference.offsets, atol=1e-6)
    assert (r.fps, r.frame_count, r.blendshape_names) == (
        reference.fps,
        reference.frame_count,
        reference.blendshape_names,
    )
    assert r.words == reference.words and r.word_source == "alignment" and r.file is None
    as_npz = grpc_client.animate(path, text=text, format="npz")
    np.testing.assert_array_equal(as_npz.weights, r.weights)
    assert as_npz.file and as_npz.format == "npz"

    async def run():
        async with AsyncGrpcClient(server.grpc_target) as client:
            return await client.animate(path, text=text, format="json")

    np.testing.assert_allclose(asyncio.run(run()).weights, reference.weights, atol=6e-7)


def test_grpc_errors_match_rest(rest, grpc_client):
    path, text, _ = SHORT
    for kw in (dict(audio=path, text=text, style="grumpy"), dict(audio=b"this is not audio", transcribe=False),
               dict(audio=path, words=[{"word": "x", "start": 0.5, "end": 0.2}])):  # fmt: skip
        with pytest.raises(ApiError) as over_rest:
            rest.animate(**kw)
        with pytest.raises(ApiError) as over_grpc:
            grpc_client.animate(**kw)
        g, r = over_grpc.value, over_rest.value
        assert type(g) is type(r) and g.code == r.code == "INVALID_ARGUMENT" and g.transport == "grpc"
        assert g.detail == r.detail


def test_stream_a_wav_file_as_fast_as_possible(grpc_client, reference):
    path, text, _ = SHORT
    stream = grpc_client.stream_animate(path, text=text, chunk_seconds=0.05)
    header = stream.header
    assert header.fps == 25.0 and header.blendshape_names == reference.blendshape_names
    frames = list(stream)
    assert [f.index for f in frames] == list(range(len(frames)))
    assert abs(len(frames) - reference.frame_count) <= 1
    assert frames[-1].weights.shape == (52,) and stream.status.frame_count == len(frames)
    assert stream.status.audio_seconds == pytest.approx(SHORT[2], abs=0.02)


def test_async_stream_from_an_async_generator_at_real_time_pace(server):
    from speechmesh_client import AsyncGrpcClient

    pcm = read_wav(SHORT[0])

    async def mic():
        for piece in chunks(pcm, 0.1):
            yield piece

    async def run():
        async with AsyncGrpcClient(server.grpc_target) as client:
            stream = client.stream_animate(mic(), sample_rate=pcm.sample_rate, realtime=True, lookahead_seconds=0.2)
            frames = [f async for f in stream]
            return stream, frames

    stream, frames = asyncio.run(run())
    assert stream.header.lookahead_seconds == pytest.approx(0.2)
    assert len(frames) == stream.status.frame_count > 0
    # paced like a microphone: frames arrive while the audio is still being sent, not all at the end
    assert frames[-1].received - frames[0].received > 0.3


def test_grpc_emotion_arguments_and_emotion_events(grpc_client):
    from speechmesh_client import emotion_event

    path, text, _ = SHORT
    smile = [r for r, n in enumerate(grpc_client.animate(path, text=text).blendshape_names) if "Smile" in n]
    neutral = grpc_client.animate(path, text=text, emotion="neutral")
    joy = grpc_client.animate(path, text=text, emotion={"joy": 1.0}, emotion_strength=0.5)
    assert neutral.emotion["source"] == "neutral" and joy.emotion["strength"] == 0.5
    assert joy.emotion["track"] == [{"time": 0.0, "emotion": {"joy": 1.0}}] and joy.emotion["applied_by"] == "rig"
    assert joy.weights[:, smile].mean() > neutral.weights[:, smile].mean() + 0.05
    coded = grpc_client.animate(path, text=text, emotion=[{"time": 0.0, "emotion": "sadness"}])
    assert coded.emotion["track"] == [{"time": 0.0, "emotion": {"sadness": 1.0}}]

    pcm = read_wav(path)
    items = [emotion_event(0.6, {"joy": 0.8}, transition_seconds=0.1), *chunks(pcm, 0.05)]
    result = grpc_client.stream_animate(items, sample_rate=pcm.sample_rate, emotion="neutral").collect()
    assert [k["time"] for k in result.status.emotion["track"]] == pytest.approx([0.0, 0.6, 0.7])
    assert result.status.emotion["track"][-1]["emotion"] == pytest.approx({"joy": 0.8})
    with pytest.raises(InvalidRequestError, match="unknown emotion"):
        grpc_client.animate(path, text=text, emotion="rage")


def test_emotion_in_every_form_is_sent_and_what_the_server_used_comes_back(server, rest, reference):
    path, text, _ = SHORT
    smile = [reference.blendshape_names.index(n) for n in ("mouthSmileLeft", "mouthSmileRight")]
    neutral = rest.animate(path, text=text, emotion="neutral")
    assert neutral.emotion == {"source": "neutral", "strength": 1.0, "track": [{"time": 0.0, "emotion": {}}],
                               "applied_by": None}  # fmt: skip
    joy = rest.animate(path, text=text, emotion="joy", emotion_strength=0.8)  # npz: metadata from the body
    assert joy.emotion["source"] == "request" and joy.emotion["strength"] == 0.8
    assert joy.weights[:, smile].mean() > neutral.weights[:, smile].mean() + 0.2
    as_glb = rest.animate(path, text=text, emotion="joy", emotion_strength=0.8, format="glb")  # from X-Emotion
    assert as_glb.emotion == joy.emotion and as_glb.file[:4] == b"glTF"
    mix = {"joy": 0.5, "amazement": 0.25}
    track = [{"time": 0.0, "emotion": {"joy": 1.0}}, {"time": 0.8, "emotion": {"sadness": 1.0}}]
    with RestClient(server.url, body="json") as json_client:
        for value in (mix, track, tuple(track)):
            multipart = rest.animate(path, text=text, emotion=value)
            json_body = json_client.animate(path, text=text, emotion=value)
            np.testing.assert_array_equal(multipart.weights, json_body.weights)
            want = [{"time": 0.0, "emotion": mix}] if isinstance(value, dict) else track
            assert multipart.emotion["track"] == json_body.emotion["track"] == want
    auto = rest.animate(path, text=text)
    assert auto.emotion["source"] == "auto"
    sent_back = rest.animate(path, text=text, emotion=auto.emotion["track"])
    np.testing.assert_allclose(sent_back.weights, auto.weights, atol=5e-3)

    async def async_joy():
        async with AsyncRestClient(server.url) as client:
            return await client.animate(path, text=text, emotion="joy", emotion_strength=0.8)

    assert asyncio.run(async_joy()).emotion == joy.emotion
    with pytest.raises(InvalidRequestError) as e:
        rest.animate(path, text=text, emotion={"joy": 2.0})
    assert e.value.kind == "invalid-emotion" and "weights must be from 0 to 1" in e.value.detail
    with pytest.raises(InvalidRequestError) as e:
        rest.animate(path, text=text, emotion="grumpy")
    assert e.value.status == 400 and "grumpy" in e.value.detail and "joy" in e.value.valid
    with pytest.raises(InvalidRequestError) as e:
        rest.animate(path, text=text, emotion="joy", emotion_strength=1.5)
    assert "emotion_strength is 1.5" in e.value.detail


def test_cli_animate_sends_the_emotion_flags(server, tmp_path):
    path, text, _ = SHORT
    track = tmp_path / "track.json"
    track.write_text(json.dumps([{"time": 0.0, "emotion": "fear"}, {"time": 0.5, "emotion": {"joy": 0.4}}]))
    base = [sys.executable, "-m", "speechmesh_client.cli", "animate", str(path), "--text", text, "--url", server.url]
    for flags, want in ((["--emotion", "anger", "--emotion-strength", "0.5"], [{"time": 0.0, "emotion": {"anger": 1.0}}]),
                        (["--emotion", '{"pain": 0.3}'], [{"time": 0.0, "emotion": {"pain": 0.3}}]),
                        (["--emotion", str(track)], [{"time": 0.0, "emotion": {"fear": 1.0}},
                                                      {"time": 0.5, "emotion": {"joy": 0.4}}])):  # fmt: skip
        done = subprocess.run(base + flags, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)["emotion"]["track"] == want
    assert (
        json.loads(subprocess.run(base, capture_output=True, text=True, timeout=120).stdout)["emotion"]["source"]
        == "auto"
    )
    bad = subprocess.run(base + ["--emotion", "grumpy"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "invalid-emotion" in bad.stderr and "grumpy" in bad.stderr
