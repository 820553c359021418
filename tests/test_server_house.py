"""Issue #16 on the server layer: one finishing path for offline and streamed frames, the lip-closure count in
every response, whole-JSON X-Notes (and a client that says when notes were left out), FastAPI's own idioms."""

from __future__ import annotations

import json
import warnings

import httpx2 as httpx
import numpy as np

from speechmesh.animation import Animation
from speechmesh.exporters import encode
from speechmesh.server.routes.animation import MAX_HEADER_NOTES, notes_header, result_headers

# --- X-Notes: whole notes, never JSON cut in the middle -------------------------------------------------------


def _animation(notes: list[str]) -> Animation:
    from speechmesh.face.default import default_template

    template = default_template()
    weights = np.zeros((3, 2), np.float32)
    return Animation(fps=25.0, duration=0.12, template=template, weights=weights, weight_names=["jawOpen", "mouthClose"],
                     metadata={"notes": notes, "backend": "model", "bilabials_closed": 2, "timings": {}})  # fmt: skip


def test_long_notes_keep_their_json_whole_and_say_how_many_were_left_out():
    notes = [f"note {i}: " + "x" * 90 for i in range(100)]  # about 10 000 characters of JSON
    text, omitted = notes_header(notes)
    kept = json.loads(text)  # the old header was cut at 4000 characters in the middle of a string
    assert len(text) <= MAX_HEADER_NOTES and kept == notes[: len(kept)] and omitted == len(notes) - len(kept) > 0
    assert notes_header(["short"]) == ('["short"]', 0)
    assert notes_header(["y" * 5000]) == ("[]", 1)  # one note too long for any header: counted, not cut

    anim = _animation(notes)
    headers = result_headers(anim, encode(anim, "json", "weights"), "weights", "rid")
    assert json.loads(headers["X-Notes"]) == kept and headers["X-Notes-Omitted"] == str(omitted)
    assert headers["X-Bilabials-Closed"] == "2"
    short = result_headers(_animation(["one"]), encode(anim, "json", "weights"), "weights", "rid")
    assert "X-Notes-Omitted" not in short and json.loads(short["X-Notes"]) == ["one"]


def test_an_avatar_s_long_name_lists_stay_whole_json_too():
    from speechmesh.exporters.base import Encoded

    anim = _animation([])
    unmatched = [f"Character1_Head_Blendshape_{i:03d}_with_a_long_name" for i in range(200)]  # ~9 000 characters
    encoded = Encoded(b"glTF", "model/gltf-binary", "glb",
                      {"space": "avatar", "unmatched_targets": unmatched, "missing_channels": ["tongueOut"]})  # fmt: skip
    headers = result_headers(anim, encoded, "all", "rid")
    kept = json.loads(headers["X-Avatar-Unmatched"])  # was cut at 4000 characters mid-JSON
    assert kept == unmatched[: len(kept)] and int(headers["X-Avatar-Unmatched-Omitted"]) == len(unmatched) - len(kept)
    assert json.loads(headers["X-Avatar-Missing"]) == ["tongueOut"] and "X-Avatar-Missing-Omitted" not in headers


def _client_result(headers: dict[str, str]):
    from speechmesh_client import NotesOmittedWarning
    from speechmesh_client.rest import build_animate, read_animate

    call = build_animate(b"RIFF", format="glb")
    base = {"x-fps": "25", "x-frame-count": "3", "x-shape": "weights=3,2", "content-type": "model/gltf-binary"}
    response = httpx.Response(200, headers={**base, **headers}, content=b"glTF")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = read_animate(call, response)
    return result, [w for w in caught if issubclass(w.category, NotesOmittedWarning)]


def test_the_python_client_says_when_notes_were_left_out():
    result, warned = _client_result({"x-notes": '["a","b"]', "x-notes-omitted": "3", "x-bilabials-closed": "4"})
    assert result.notes == ["a", "b"] and result.notes_omitted == 3 and result.bilabials_closed == 4
    assert len(warned) == 1 and "3 notes" in str(warned[0].message) and warned[0].message.omitted == 3

    result, warned = _client_result({"x-notes": '["a","b'})  # an older server cut the JSON: no longer silent
    assert result.notes == [] and result.notes_omitted == -1 and len(warned) == 1

    result, warned = _client_result({"x-notes": '["a"]'})
    assert result.notes == ["a"] and result.notes_omitted == 0 and not warned


# --- one finishing path: offline and streamed frames, and the closures they report ---------------------------


def test_the_bilabial_constraint_is_called_from_one_place_only():
    """Offline requests and stream windows both finish through Pipeline.finish_frames; nothing else calls the
    constraint (the gRPC front end had its own copy of the finishing step)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "service" / "speechmesh"
    callers = sorted(str(p.relative_to(root)) for p in root.rglob("*.py")
                     if "close_lips_at_bilabials(" in p.read_text() and p.name != "constraints.py")  # fmt: skip
    assert callers == ["pipeline.py"]
    grpc_source = (root / "server" / "grpc_server.py").read_text()
    assert "finish_frames(" in grpc_source and "np.clip(" not in grpc_source


def test_rest_grpc_and_streams_report_the_closures(monkeypatch):
    from speechmesh.pipeline import Pipeline
    from speechmesh.streaming import dictionary_phones
    from speechmesh.teacher.visemes import closes_lips
    from speechmesh.words import Word
    from test_grpc_server import SHORT, grpc_app, pb2, pb2_grpc
    from test_grpc_streaming import GOFORWARD, collect, pcm, requests

    calls = []
    original = Pipeline.finish_frames

    def spy(self, output, **kwargs):
        calls.append(kwargs.get("count_span"))
        return original(self, output, **kwargs)

    monkeypatch.setattr(Pipeline, "finish_frames", spy)
    words = [{"word": "go", "start": 0.45, "end": 0.8}, {"word": "forward", "start": 0.8, "end": 1.5},
             {"word": "ten", "start": 1.6, "end": 1.9}, {"word": "meters", "start": 1.9, "end": 2.6}]  # fmt: skip
    expected = sum(1 for p in dictionary_phones([Word(**w) for w in words]) if closes_lips(p.phone))
    assert expected == 1  # the M of "meters"
    path, text, _ = SHORT  # "ten of clubs": the B of "clubs"
    with grpc_app(max_batch_wait=0.0) as (client, channel):
        r = client.post("/v1/animate", files={"audio": (path.name, path.read_bytes(), "audio/wav")},
                        data={"text": text, "format": "json", "content": "weights"})  # fmt: skip
        assert r.status_code == 200, r.text
        assert r.headers["x-bilabials-closed"] == "1" and r.json()["metadata"]["bilabials_closed"] == 1
        assert calls == [None]  # the offline request finished through finish_frames
        stub = pb2_grpc.AnimatorStub(channel)
        info = stub.Animate(pb2.AnimateRequest(audio=path.read_bytes(), text=text), timeout=60).info
        assert info.bilabials_closed == 1

        calls.clear()
        audio, rate = pcm(GOFORWARD[0])
        _, frames, status = collect(stub.StreamAnimate(requests(audio, rate, words=[pb2.Word(**w) for w in words]),
                                                       timeout=60))  # fmt: skip
        assert len(calls) == status.windows > 1  # every window finished through the same step
        assert status.bilabials_closed == expected  # counted once, though windows overlap
        _, _, status = collect(stub.StreamAnimate(requests(audio, rate), timeout=60))
        assert status.bilabials_closed == 0  # no words, no phones, no closures


# --- FastAPI idioms: routers per area, Depends, a security scheme, a schema made from the code --------------------


def _app(**overrides):
    from speechmesh.server.app import create_app
    from test_server_support import server_settings

    return create_app(server_settings(**overrides))


def test_one_router_per_area_and_no_route_defined_inside_create_app():
    from fastapi import APIRouter
    from fastapi.routing import APIRoute

    from speechmesh.server.routes import animation, model, operations

    areas = {"animation": animation, "model": model, "operations": operations}
    routes = []
    for name, module in areas.items():
        assert isinstance(module.router, APIRouter) and module.router.routes, name
        routes += [r for r in module.router.routes if isinstance(r, APIRoute)]
    assert {r.path for r in routes} >= {"/v1/animate", "/v1/model", "/v1/styles", "/healthz", "/readyz", "/metrics",
                                       "/problems/{kind}", "/openapi.json", "/docs"}  # fmt: skip
    for r in routes:
        assert "<locals>" not in r.endpoint.__qualname__, r.path  # a module-level handler, not a closure
        assert r.endpoint.__module__.startswith("speechmesh.server.routes."), r.path
    served = set(_app().openapi()["paths"])
    assert served == {r.path for r in routes if r.include_in_schema}  # the app serves the routers' routes


def test_settings_and_pool_are_dependencies_that_tests_override():
    from starlette.testclient import TestClient

    from speechmesh.server.deps import get_pool, get_settings
    from test_server_support import server_settings

    app = _app()

    class FakePipeline:
        has_model = False

        def styles(self, backend):
            return ["only-fake"]

    class FakePool:
        ready, pipeline = True, FakePipeline()

        def depths(self):
            return {"pending": 0}

    app.dependency_overrides[get_pool] = FakePool
    app.dependency_overrides[get_settings] = lambda: server_settings(backend="procedural", max_text_chars=7)
    client = TestClient(app)  # no lifespan: the real pool never starts
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["backends"] == ["procedural"], ready.text
    assert client.get("/v1/styles").json()["styles"] == ["only-fake"]
    r = client.post("/v1/animate", files={"audio": ("a.wav", b"RIFF....", "audio/wav")}, data={"text": "eight ch"})
    assert r.status_code == 400 and r.json()["kind"] == "invalid-text" and "limit of 7" in r.json()["detail"]
    app.dependency_overrides.clear()
    assert TestClient(app).get("/readyz").status_code == 503  # the real pool, not started


def test_api_keys_are_a_security_scheme_in_the_schema():
    from starlette.testclient import TestClient

    app = _app(api_keys="k-1")
    client = TestClient(app)
    assert client.get("/openapi.json").status_code == 401 and client.get("/docs").status_code == 401
    auth = {"authorization": "Bearer k-1"}
    spec = client.get("/openapi.json", headers=auth).json()
    schemes = spec["components"]["securitySchemes"]
    ((name, scheme),) = schemes.items()
    assert scheme["type"] == "http" and scheme["scheme"] == "bearer"
    for path in ("/v1/animate", "/v1/model", "/v1/styles", "/metrics", "/problems/{kind}"):
        (op,) = spec["paths"][path].values()
        assert op["security"] == [{name: []}], path
    from speechmesh.server.routes.operations import PUBLIC_PATHS

    assert {"/healthz", "/readyz"} == PUBLIC_PATHS
    for path in PUBLIC_PATHS:
        assert "security" not in spec["paths"][path]["get"], path
        assert client.get(path).status_code != 401
    docs = client.get("/docs", headers=auth)
    assert docs.status_code == 200 and "swagger-ui" in docs.text  # Swagger UI shows Authorize for the scheme
    assert client.get("/v2/nothing").status_code == 401  # what no route serves stays behind the key
    assert client.get("/v2/nothing", headers=auth).status_code == 404


def test_the_animate_schema_is_made_from_the_models():
    from pathlib import Path

    from starlette.testclient import TestClient

    from speechmesh.server import app as app_module
    from speechmesh.server.routes import animation

    for path in (animation.__file__, app_module.__file__):
        text = Path(path).read_text()
        assert '"properties"' not in text and "MULTIPART_SCHEMA" not in text, path  # no hand-written schema
    spec = TestClient(_app()).get("/openapi.json").json()
    body = spec["paths"]["/v1/animate"]["post"]["requestBody"]["content"]
    multipart, js = body["multipart/form-data"]["schema"], body["application/json"]["schema"]
    assert set(multipart["properties"]) == set(animation.AnimateForm.model_fields) == set(animation.FORM_FIELDS)
    assert set(js["properties"]) == set(animation.AnimateJSON.model_fields)
    assert multipart["required"] == ["audio"] and js["required"] == ["audio"]
    assert multipart["properties"]["audio"]["format"] == "binary"
