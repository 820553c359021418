"""REST endpoints on the real pipeline with the real clips of ../shared/speech, through FastAPI's TestClient."""

from __future__ import annotations

import base64
import io
import json
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from starlette.testclient import TestClient

from speechmesh.animation import Animation
from speechmesh.exporters import FORMATS, MEDIA_TYPES, encode
from speechmesh.exporters.arrays import decode_f32, decode_npy, decode_npz
from speechmesh.exporters.glb import read_glb
from speechmesh.face.template import Template
from speechmesh.server.app import create_app
from test_server_support import STYLES, server_settings, speech_clips

MAX_AUDIO_SECONDS = 6.5  # below the longest clip (7.1 s), so the too-long error is tested on real speech
MAX_UPLOAD = 1_000_000
CLIPS = speech_clips()
SHORT = CLIPS[0]  # cmusphinx_cards_001, 1.1 s: "ten of clubs"
GOFORWARD = next(c for c in CLIPS if c[0].name == "cmusphinx_goforward.wav")


# Built at import: schemathesis reads the app's schema when the module is collected.
APP = create_app(server_settings(max_audio_seconds=MAX_AUDIO_SECONDS, max_upload_bytes=MAX_UPLOAD, max_batch_wait=0.0))


@pytest.fixture(scope="module")
def client():
    with TestClient(APP) as c:  # starts the pool
        yield c


def post(client, clip=SHORT, files=None, **data):
    path, text, _ = clip
    data.setdefault("text", text)
    return client.post("/v1/animate", files=files or {"audio": (path.name, path.read_bytes(), "audio/wav")},
                       data={k: v for k, v in data.items() if v is not None})  # fmt: skip


def frames(duration: float) -> int:
    return round(duration * 25)


# --- every format, each on a different real clip ----------------------------------------------------------------

# (format, content): USD and the arrays are asked for the weights, which keeps them small; glb and npz carry all
FORMAT_CASES = [("json", "weights"), ("npy", "weights"), ("f32", "weights"), ("npz", "all"), ("glb", "all"),
                ("usda", "weights"), ("usdc", "weights"), ("usdz", "weights")]  # fmt: skip
ACCEPTED_CLIPS = [c for c in CLIPS if c[2] <= MAX_AUDIO_SECONDS]


@pytest.mark.parametrize("index", range(len(FORMAT_CASES)), ids=[f for f, _ in FORMAT_CASES])
def test_every_format_on_real_speech(client, index):
    fmt, content = FORMAT_CASES[index]
    clip = ACCEPTED_CLIPS[index % len(ACCEPTED_CLIPS)]
    r = post(client, clip, format=fmt, content=content)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].split(";")[0] == MEDIA_TYPES[fmt]
    n = frames(clip[2])
    assert int(r.headers["x-frame-count"]) == n and r.headers["x-fps"] == "25"
    assert abs(float(r.headers["x-duration"]) - clip[2]) < 0.01
    names = r.headers["x-blendshape-names"].split(",")
    assert len(names) == 52 and "jawOpen" in names
    assert f"weights={n},52" in r.headers["x-shape"]
    assert r.headers["x-word-source"] == "alignment" and r.headers["x-text-used"] == "true"
    words = json.loads(r.headers["x-words"])
    assert len(words) >= len(clip[1].split()) - 1 and all(0 <= w["start"] < w["end"] <= clip[2] for w in words)
    assert len(r.headers["x-request-id"]) >= 8
    assert f'.{fmt}"' in r.headers["content-disposition"]
    stages = dict(part.strip().split(";dur=") for part in r.headers["server-timing"].split(","))
    assert {"decode", "mel", "alignment", "text_model", "model", "encode"} <= set(stages)
    body = r.content
    if fmt == "json":
        doc = json.loads(body)
        assert doc["names"] == names and np.array(doc["weights"]).shape == (n, 52)
        assert (
            doc["metadata"]["word_source"] == "alignment" and doc["metadata"]["request_id"] == r.headers["x-request-id"]
        )
    elif fmt == "npy":
        assert decode_npy(body).shape == (n, 52)
    elif fmt == "f32":
        weights = decode_f32(body, (n, 52))
        assert weights.min() >= 0 and weights.max() <= 1
    elif fmt == "npz":
        data = decode_npz(body)
        assert data["weights"].shape == (n, 52) and data["offsets"].shape[0] == n
        meta = json.loads(str(np.load(io.BytesIO(body))["metadata"]))
        assert meta["transcript"] == clip[1] and meta["text_used"] is True
    elif fmt == "glb":
        doc, binary = read_glb(body)
        assert doc["asset"]["version"] == "2.0" and binary and doc["animations"]
        assert struct.unpack("<4sII", body[:12])[2] == len(body)
    elif fmt == "usda":
        assert body.startswith(b"#usda 1.0")
    elif fmt == "usdc":
        assert body.startswith(b"PXR-USDC")
    else:
        assert zipfile.ZipFile(io.BytesIO(body)).namelist()[0].endswith(".usdc")


def test_json_body_with_base64_audio_equals_multipart(client):
    path, text, _ = GOFORWARD
    multipart = post(client, GOFORWARD, format="npy", content="weights", style="lively")
    audio = base64.b64encode(path.read_bytes()).decode()
    for encoded in (audio, "data:audio/wav;base64," + audio):
        r = client.post("/v1/animate", json={"audio": encoded, "text": text, "format": "npy", "content": "weights",
                                             "style": {"lively": 1.0}})  # fmt: skip
        assert r.status_code == 200, r.text
        assert np.array_equal(decode_npy(r.content), decode_npy(multipart.content))


def test_word_timestamps_instead_of_a_transcript(client):
    words = [{"word": "ten", "start": 0.05, "end": 0.35}, {"word": "of", "start": 0.35, "end": 0.5},
             {"word": "clubs", "start": 0.5, "end": 1.0}]  # fmt: skip
    r = post(client, text=None, words=json.dumps(words), format="json", content="weights")
    assert r.status_code == 200, r.text
    assert r.headers["x-word-source"] == "caller"
    assert json.loads(r.headers["x-words"]) == words
    assert json.loads(r.content)["words"] == words


def test_a_transcript_that_does_not_fit_goes_audio_only_and_says_so(client):
    r = post(client, GOFORWARD, text="purple elephants are dancing quietly in the moonlight tomorrow", format="json",
             content="weights")  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.headers["x-text-used"] == "false" and r.headers["x-word-source"] == "none"
    notes = json.loads(r.headers["x-notes"])
    assert any("audio-only" in note for note in notes)
    assert json.loads(r.content)["metadata"]["notes"] == notes


def test_audio_only_and_procedural_backend_with_blinks(client):
    r = post(client, text=None, transcribe="false", backend="procedural", blinks="true", format="json",
             content="weights")  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.headers["x-backend"] == "procedural" and r.headers["x-model"] == "procedural"
    assert r.headers["x-text-used"] == "false"
    assert json.loads(r.headers["x-notes"]) == ["no transcript or words given: audio-only"]


# --- errors: problem+json that says what to fix, never a 5xx ------------------------------------------------------


def problem(r, status: int, kind: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["status"] == status and body["kind"] == kind and body["type"] == f"/problems/{kind}"
    assert body["request_id"] == r.headers["x-request-id"]
    return body


def test_no_audio(client):
    body = problem(client.post("/v1/animate", files={"text": (None, "hello")}), 400, "missing-audio")
    assert "field `audio`" in body["detail"]
    body = problem(client.post("/v1/animate", json={"text": "hello"}), 400, "missing-audio")
    assert "base64" in body["detail"]


def test_unreadable_audio(client):
    body = problem(post(client, files={"audio": ("a.wav", b"RIFF this is not a wave file at all" * 20)}), 415,
                   "unreadable-audio")  # fmt: skip
    assert "WAV" in body["detail"] and "FLAC" in body["detail"]


def test_audio_too_long(client):
    longest = CLIPS[-1]
    assert longest[2] > MAX_AUDIO_SECONDS
    body = problem(post(client, longest), 413, "audio-too-long")
    assert "6.5" in body["detail"]


def test_upload_too_large_by_length_and_while_streaming(client):
    big = b"\0" * (MAX_UPLOAD + 10)
    body = problem(post(client, files={"audio": ("big.wav", big)}), 413, "upload-too-large")
    assert str(MAX_UPLOAD) in body["detail"]

    def chunks():  # no Content-Length: the limit is enforced as the body streams in
        for _ in range(20):
            yield b"\0" * 100_000

    r = client.post("/v1/animate", content=chunks(), headers={"content-type": "multipart/form-data; boundary=x"})
    problem(r, 413, "upload-too-large")


@pytest.mark.parametrize(
    ("words", "says"),
    [
        ('{"word": "ten", "start": 0.1, "end": 0.3}', "must be a JSON list"),
        ('[{"word": "ten", "start": 0.4, "end": 0.3}]', "start"),
        ('[{"word": "ten", "start": 0.5, "end": 0.6}, {"word": "of", "start": 0.2, "end": 0.3}]', "time order"),
        ('[{"word": "ten", "start": 0.5, "end": 9.0}]', "audio"),
        ("[{not json", "not valid JSON"),
    ],
    ids=["not-a-list", "start-after-end", "decreasing", "outside-the-audio", "not-json"],
)
def test_bad_words(client, words, says):
    body = problem(post(client, text=None, words=words), 400, "invalid-words")
    assert says in body["detail"]


def test_unknown_style_lists_the_valid_ones(client):
    body = problem(post(client, style="grumpy"), 400, "unknown-style")
    assert body["valid"] == STYLES and "calm, lively" in body["detail"]
    body = problem(post(client, style='{"calm": 0.9}'), 400, "unknown-style")
    assert "sum" in body["detail"]


def test_unknown_format_content_and_backend(client):
    body = problem(post(client, format="fbx"), 400, "unknown-format")
    assert body["valid"] == list(FORMATS)
    body = problem(post(client, content="bones"), 400, "unsupported-content")
    assert "offsets, vertices, weights, all" in body["detail"]
    body = problem(post(client, backend="magic"), 400, "unknown-backend")
    assert body["valid"] == ["model", "procedural"]
    body = problem(post(client, format="json", content="offsets"), 400, "unsupported-content")
    assert "json carries blendshape weights only" in body["detail"]


def test_field_errors(client):
    body = problem(post(client, seed="abc"), 422, "invalid-field")
    assert body["errors"][0]["field"] == "seed"
    body = problem(post(client, styles="calm"), 422, "invalid-field")
    assert "unknown field 'styles'" in body["detail"]
    body = problem(client.post("/v1/animate", json={"audio": "%%% not base64 %%%"}), 422, "invalid-field")
    assert "base64" in body["detail"]
    body = problem(client.post("/v1/animate", content=b"audio", headers={"content-type": "audio/wav"}), 415,
                   "unsupported-media-type")  # fmt: skip
    assert "multipart/form-data" in body["detail"]


def test_unknown_route_is_a_problem_too(client):
    r = client.get("/v2/nothing")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["type"] == "about:blank"
    assert client.get("/problems/unknown-style").json()["status"] == 400


# --- the other routes -----------------------------------------------------------------------------------------


def test_model_styles_health_and_readiness(client):
    card = client.get("/v1/model").json()
    assert card["id"] == "server-test" and card["styles"] == STYLES and card["fps"] == 25.0
    assert len(card["basis_names"]) == 52 and card["output_space"] == "weights"
    assert client.get("/v1/styles").json()["styles"] == STYLES
    procedural = client.get("/v1/styles", params={"backend": "procedural"}).json()
    assert "neutral" in procedural["styles"] and procedural["default"] == "neutral"
    problem(client.get("/v1/styles", params={"backend": "x"}), 400, "unknown-backend")
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["model"] == "server-test"
    assert ready["limits"]["max_audio_seconds"] == MAX_AUDIO_SECONDS


def test_request_id_is_echoed_when_sane(client):
    assert client.get("/healthz", headers={"x-request-id": "trace-42.a"}).headers["x-request-id"] == "trace-42.a"
    replaced = client.get("/healthz", headers={"x-request-id": "no spaces allowed"}).headers["x-request-id"]
    assert replaced != "no spaces allowed" and len(replaced) == 20


def test_metrics_scrape(client):
    post(client, format="json", content="weights")
    families = {f.name: f for f in text_string_to_metric_families(client.get("/metrics").text)}
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in families.values() for s in f.samples}
    ok = ("speechmesh_requests_total", (("method", "POST"), ("route", "/v1/animate"), ("status", "200")))
    assert samples[ok] >= 1
    assert (
        samples[("speechmesh_requests_total", (("method", "POST"), ("route", "/v1/animate"), ("status", "415")))] >= 1
    )
    assert samples[("speechmesh_batch_size_count", ())] >= 1
    assert samples[("speechmesh_inference_seconds_count", ())] >= 1
    assert samples[("speechmesh_stage_seconds_count", (("stage", "alignment"),))] >= 1
    assert samples[("speechmesh_stage_seconds_count", (("stage", "encode"),))] >= 1
    assert samples[("speechmesh_audio_seconds_total", ())] >= SHORT[2]
    assert samples[("speechmesh_queue_depth", (("queue", "pending"),))] == 0
    assert samples[("speechmesh_request_seconds_count", (("route", "/v1/animate"),))] >= 1


def test_openapi_documents_both_bodies_with_examples(client):
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/v1/animate"]["post"]["requestBody"]["content"]
    multipart = body["multipart/form-data"]["schema"]["properties"]
    assert multipart["audio"]["format"] == "binary"
    assert set(multipart) == {"audio", "avatar", "text", "words", "style", "content", "format", "backend", "transcribe",
                              "blinks", "seed", "emotion", "emotion_strength"}  # fmt: skip
    for name, prop in multipart.items():
        assert name in ("audio", "avatar") or "example" in prop or "examples" in prop, name
    assert body["application/json"]["schema"]["properties"]["audio"]["contentEncoding"] == "base64"
    assert client.get("/docs").status_code == 200


# --- API keys and CORS ----------------------------------------------------------------------------------------


def test_api_keys_and_cors(tmp_path):
    settings = server_settings(model_dir=tmp_path / "no-model", backend="procedural", api_keys="alpha-key,beta-key",
                               cors_origins=["https://app.example"])  # fmt: skip
    with TestClient(create_app(settings)) as c:
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": "Basic alpha-key"}):
            r = c.get("/v1/styles", headers=headers)
            problem(r, 401, "unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer")
        assert c.get("/openapi.json").status_code == 401
        assert c.get("/v1/styles", headers={"authorization": "Bearer beta-key"}).json()["backend"] == "procedural"
        preflight = c.options("/v1/animate", headers={"origin": "https://app.example",
                                                      "access-control-request-method": "POST",
                                                      "access-control-request-headers": "authorization"})  # fmt: skip
        assert preflight.status_code == 200
        assert preflight.headers["access-control-allow-origin"] == "https://app.example"
        r = c.get("/healthz", headers={"origin": "https://app.example"})
        assert "x-request-id" in r.headers["access-control-expose-headers"].lower()
        assert (
            "access-control-allow-origin" not in c.get("/healthz", headers={"origin": "https://evil.example"}).headers
        )
        problem(c.get("/v1/model", headers={"authorization": "Bearer alpha-key"}), 503, "no-model")


# --- schemathesis: generated requests against /openapi.json: no 5xx, responses conform ----------------------------

try:
    import schemathesis
    from hypothesis import HealthCheck, settings
except ImportError:  # a dev dependency; CI installs it
    schemathesis = None

if schemathesis is not None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", APP)

    @schema.parametrize()
    @settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    def test_openapi_conformance(case, client):  # client: the pool is up while schemathesis calls the app
        # All default checks but positive_data_acceptance: a schema cannot say which bytes are speech, so schema-valid
        # random audio is rightly refused with a 4xx problem.
        from schemathesis.checks import positive_data_acceptance

        case.call_and_validate(excluded_checks=[positive_data_acceptance])

else:

    def test_openapi_conformance():
        pytest.skip("schemathesis is not installed")


# --- the caller's own avatar ------------------------------------------------------------------------------------

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "ict-facekit" / "face_f16.npz"


def test_an_uploaded_avatar_comes_back_animated_with_its_unmatched_names():
    """A third-party ARKit rig (ICT FaceKit, written as a glb here: 5 MB) is animated by the same result."""
    if not ICT.exists():
        pytest.skip(f"ICT FaceKit rig not found at {ICT}")
    d = np.load(ICT)
    names = [str(n) for n in d["names"]]
    tpl = Template(name="ict", vertices=d["neutral"].astype(np.float32), faces=d["triangles"].astype(np.int32),
                   basis=d["deltas"].astype(np.float32), basis_names=names, meters_per_unit=0.01, up_axis="Y")  # fmt: skip
    rest = Animation(fps=25.0, duration=0.04, template=tpl, weights=np.zeros((1, len(names)), np.float32),
                     weight_names=names)  # fmt: skip
    avatar = encode(rest, "glb", "weights").data
    path, text, duration = GOFORWARD
    files = {"audio": (path.name, path.read_bytes(), "audio/wav"), "avatar": ("ict.glb", avatar, "model/gltf-binary")}
    with TestClient(create_app(server_settings(max_upload_bytes=16_000_000))) as client:
        r = client.post("/v1/animate", files=files, data={"text": text, "format": "glb", "backend": "procedural"})
        bad = client.post("/v1/animate", files={"audio": files["audio"], "avatar": ("x.glb", b"not a glb", "model/gltf-binary")},
                          data={"text": text, "format": "glb"})  # fmt: skip
        wrong = client.post("/v1/animate", files=files, data={"text": text, "format": "usdz"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    assert json.loads(r.headers["x-avatar-missing"]) == ["tongueOut"]  # ICT has 53 shapes, but no tongue
    doc, binary = read_glb(r.content)
    assert [m["name"] for m in doc["animations"]][-1] == "speechmesh"
    assert doc["meshes"][0]["extras"]["targetNames"] == names  # the avatar's own targets, untouched
    # the clip drives the avatar's jaw (the rule rig opens it on every vowel)
    sampler = doc["animations"][-1]["samplers"][0]
    acc = doc["accessors"][sampler["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    values = np.frombuffer(binary, "<f4", acc["count"], view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    jaw = values.reshape(-1, len(names))[:, names.index("jawOpen")]
    assert jaw.max() > 0.1 and len(jaw) >= frames(duration)
    assert problem(bad, 400, "bad-template")["detail"].startswith("the avatar file")
    assert "send format glb" in problem(wrong, 422, "invalid-field")["detail"]
