"""The emotion input on REST (POST /v1/animate's ``emotion`` and ``emotion_strength``), the batching pool and the
``speechmesh animate`` CLI: each form on a real clip with its effect in the returned weights, the metadata reported,
and each error as a problem that names the field and what to fix.

The server runs the test model (tests/test_server_support.py), which has no emotion input of its own, so the rig
draws the requested expression on its output (``applied_by: rig``); the procedural backend draws it too.
"""

from __future__ import annotations

import base64
import io
import json
import zipfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from starlette.testclient import TestClient

from shared_data import SPEECH
from speechmesh.cli import main as cli_main
from speechmesh.emotion import EMOTION_NAMES, EMOTIONS
from speechmesh.face.arkit import ARKIT_BLENDSHAPES
from speechmesh.pipeline import AnimateRequest, Pipeline, PipelineSettings
from speechmesh.server.app import create_app
from speechmesh.server.pool import warm_up
from speechmesh.teacher.expressions import signature_channels
from test_server_support import server_settings, shared_model_dir

CLIP = SPEECH / "cmusphinx_goforward.wav"  # 2.8 s, "go forward ten meters"
TEXT = "go forward ten meters"
DURATION = 2.786
JOY_SAD = [{"time": 0.0, "emotion": {"joy": 1.0}}, {"time": 2.5, "emotion": {"sadness": 1.0}}]


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(server_settings(max_batch_wait=0.0))) as c:
        yield c


def post(client, **fields):
    """POST a multipart request of the clip; json/weights unless asked otherwise."""
    data = {"text": TEXT, "format": "json", "content": "weights", **fields}
    return client.post("/v1/animate", files={"audio": (CLIP.name, CLIP.read_bytes(), "audio/wav")},
                       data={k: v for k, v in data.items() if v is not None})  # fmt: skip


def post_json(client, **fields):
    doc = {"audio": base64.b64encode(CLIP.read_bytes()).decode(), "text": TEXT, "format": "json",
           "content": "weights", **fields}  # fmt: skip
    return client.post("/v1/animate", json=doc)


def weights_of(response) -> tuple[np.ndarray, list[str]]:
    assert response.status_code == 200, response.text
    doc = response.json()
    return np.asarray(doc["weights"], np.float64), list(doc["names"])


def signature(weights: np.ndarray, names: list[str], emotion: str) -> np.ndarray:
    """Per frame: the mean of an emotion's signature channels."""
    return weights[:, signature_channels(emotion, names)].mean(axis=1)


@pytest.fixture(scope="module")
def neutral(client):
    return weights_of(post(client, emotion="neutral"))


# --- each form, and its effect in the numbers ------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["model", "procedural"])
def test_a_name_at_full_strength_shows_its_signature_over_neutral(client, backend):
    base, names = weights_of(post(client, emotion="neutral", backend=backend))
    for emotion in ("joy", "sadness", "anger"):
        w, _ = weights_of(post(client, emotion=emotion, backend=backend))
        assert signature(w, names, emotion).mean() >= 3 * signature(base, names, emotion).mean() + 0.05, emotion
    joy, _ = weights_of(post(client, emotion="joy", backend=backend))
    for channel in ("mouthSmileLeft", "mouthSmileRight", "cheekSquintLeft", "cheekSquintRight"):
        i = names.index(channel)
        assert joy[:, i].mean() > base[:, i].mean() + 0.2, channel


def test_a_mix_and_the_strength_scale_the_expression(client, neutral):
    base, names = neutral
    full, _ = weights_of(post(client, emotion="joy"))
    half_mix, _ = weights_of(post(client, emotion='{"joy": 0.5}'))
    half_strength, _ = weights_of(post(client, emotion="joy", emotion_strength="0.5"))
    lo, mid, hi = (signature(w, names, "joy").mean() for w in (base, half_mix, full))
    assert lo + 0.05 < mid < hi - 0.05
    np.testing.assert_allclose(half_strength, half_mix, atol=1e-6)  # strength scales the weights of the mix
    zero, _ = weights_of(post(client, emotion="joy", emotion_strength="0"))
    np.testing.assert_allclose(zero, base, atol=1e-6)
    mixed, _ = weights_of(post(client, emotion='{"joy": 0.6, "amazement": 0.6}'))
    assert signature(mixed, names, "amazement").mean() > signature(base, names, "amazement").mean() + 0.05
    assert signature(mixed, names, "joy").mean() > signature(base, names, "joy").mean() + 0.05


def test_a_time_coded_list_moves_from_one_emotion_to_the_next(client):
    response = post(client, emotion=json.dumps(JOY_SAD))
    w, names = weights_of(response)
    n = len(w)
    early, late = slice(0, n // 4), slice(n - n // 6, n)  # before 0.7 s: mostly joy; after 2.3 s: mostly sadness
    joy, sad = signature(w, names, "joy"), signature(w, names, "sadness")
    assert joy[early].mean() > joy[late].mean() + 0.2
    assert sad[late].mean() > sad[early].mean() + 0.2
    assert response.json()["metadata"]["emotion"]["track"] == JOY_SAD


def test_auto_is_the_default_and_its_reported_track_can_be_sent_back(client):
    response = post(client)
    auto, names = weights_of(response)
    meta = response.json()["metadata"]["emotion"]
    assert meta["source"] == "auto" and meta["strength"] == 1.0 and meta["applied_by"] in ("rig", None)
    assert meta["track"] and all(set(k) == {"time", "emotion"} for k in meta["track"])
    assert all(set(k["emotion"]) <= set(EMOTIONS) for k in meta["track"])
    assert json.loads(response.headers["X-Emotion"]) == meta
    again = post(client, emotion=json.dumps(meta["track"]))  # what auto chose, sent back as a request
    sent_back, _ = weights_of(again)
    assert again.json()["metadata"]["emotion"]["source"] in ("request", "neutral")
    np.testing.assert_allclose(sent_back, auto, atol=5e-3)  # the report is rounded to 3 digits
    explicit, _ = weights_of(post(client, emotion="auto"))
    np.testing.assert_array_equal(explicit, auto)


def test_neutral_is_reported_as_applied_by_nobody(client, neutral):
    response = post(client, emotion="neutral")
    assert response.json()["metadata"]["emotion"] == {"source": "neutral", "strength": 1.0,
                                                      "track": [{"time": 0.0, "emotion": {}}], "applied_by": None}  # fmt: skip
    mix_neutral, _ = weights_of(post(client, emotion='{"neutral": 1.0}'))
    np.testing.assert_array_equal(mix_neutral, neutral[0])


def test_the_json_body_takes_mixes_and_lists_as_json_values_or_text(client):
    cases = [("joy", "joy"), ({"joy": 0.5}, '{"joy": 0.5}'), (JOY_SAD, json.dumps(JOY_SAD))]
    for value, text in cases:
        as_form, _ = weights_of(post(client, emotion=text, emotion_strength="0.8"))
        as_value = post_json(client, emotion=value, emotion_strength=0.8)
        as_text = post_json(client, emotion=text, emotion_strength=0.8)
        for response in (as_value, as_text):
            np.testing.assert_array_equal(weights_of(response)[0], as_form)
            assert response.json()["metadata"]["emotion"]["strength"] == 0.8


def test_the_emotion_metadata_reaches_every_format(client):
    want = {"source": "request", "strength": 0.7, "track": [{"time": 0.0, "emotion": {"anger": 1.0}}],
            "applied_by": "rig"}  # fmt: skip
    for fmt, content in (("glb", "all"), ("npz", "weights"), ("json", "weights"), ("usdz", "weights")):
        response = post(client, emotion="anger", emotion_strength="0.7", format=fmt, content=content)
        assert response.status_code == 200, response.text
        assert json.loads(response.headers["X-Emotion"]) == want, fmt
        if fmt == "npz":
            with zipfile.ZipFile(io.BytesIO(response.content)) as zf:
                text = np.lib.format.read_array(io.BytesIO(zf.read("metadata.npy")), allow_pickle=False)
            assert json.loads(str(text))["emotion"] == want
        if fmt == "json":
            assert response.json()["metadata"]["emotion"] == want


# --- errors -----------------------------------------------------------------------------------------------------

ERRORS = [  # (fields, status, kind, field, what the detail must say)
    ({"emotion": "grumpy"}, 400, "invalid-emotion", "emotion", "unknown emotion 'grumpy'; valid emotions are"),
    ({"emotion": '{"joy": 1.5}'}, 400, "invalid-emotion", "emotion", "weights must be from 0 to 1"),
    ({"emotion": '{"joy": -0.1}'}, 400, "invalid-emotion", "emotion", "weights must be from 0 to 1"),
    ({"emotion": '{"joy": "lots"}'}, 400, "invalid-emotion", "emotion", "must be a number from 0 to 1"),
    ({"emotion": '{"joy": 0.5'}, 400, "invalid-emotion", "emotion", "emotion is not valid JSON"),
    ({"emotion": "[]"}, 400, "invalid-emotion", "emotion", "needs at least one time code"),
    ({"emotion": '[{"time": 1.0, "emotion": "joy"}, {"time": 0.5, "emotion": "fear"}]'}, 400, "invalid-emotion",
     "emotion", "time codes must be in increasing order"),
    ({"emotion": '[{"time": 0.0, "emotion": "joy"}, {"time": 9.0, "emotion": "fear"}]'}, 400, "invalid-emotion",
     "emotion", "past the end of the audio (2.786 s)"),
    ({"emotion": '[{"time": 0.0}]'}, 400, "invalid-emotion", "emotion", '{"time": seconds, "emotion": ...}'),
    ({"emotion": "joy", "emotion_strength": "1.5"}, 400, "invalid-emotion", "emotion_strength", "must be from 0 to 1"),
    ({"emotion": "joy", "emotion_strength": "-1"}, 400, "invalid-emotion", "emotion_strength", "must be from 0 to 1"),
    ({"emotion_strength": "nan"}, 400, "invalid-emotion", "emotion_strength", "must be a number from 0 to 1"),
    ({"emotion_strength": "strong"}, 422, "invalid-field", "emotion_strength", "valid number"),
]  # fmt: skip


@pytest.mark.parametrize(("fields", "status", "kind", "field", "says"), ERRORS)
def test_bad_emotions_are_problems_that_name_the_field_and_the_fix(client, fields, status, kind, field, says):
    response = post(client, **fields)
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    problem = response.json()
    assert problem["kind"] == kind and problem["type"] == f"/problems/{kind}"
    assert says in problem["detail"], problem["detail"]
    assert problem["errors"][0]["field"] == field
    if kind == "invalid-emotion":
        assert problem["title"] == "Bad emotion"
        if field == "emotion":
            assert problem["valid"] == ["auto", *EMOTION_NAMES]
    assert post(client, emotion="joy").status_code == 200  # the server keeps serving


def test_the_json_body_refuses_the_same_and_a_wrong_type(client):
    response = post_json(client, emotion={"joy": 2})
    assert response.status_code == 400 and "weights must be from 0 to 1" in response.json()["detail"]
    response = post_json(client, emotion=3)
    assert response.status_code == 400 and "must be a name, a mix" in response.json()["detail"]
    response = post_json(client, emotion="joy", emotion_strength=1.2)
    assert response.status_code == 400 and response.json()["errors"][0]["field"] == "emotion_strength"


def test_the_schema_and_the_problem_page_describe_the_emotion(client):
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/v1/animate"]["post"]["requestBody"]["content"]
    for media in ("multipart/form-data", "application/json"):
        props = body[media]["schema"]["properties"]
        assert "amazement" in props["emotion"]["description"] and "time codes" in props["emotion"]["description"]
        assert props["emotion_strength"]["minimum"] == 0 and props["emotion_strength"]["maximum"] == 1
    json_emotion = body["application/json"]["schema"]["properties"]["emotion"]
    kinds = {s.get("type") for s in json_emotion["anyOf"]}
    assert {"string", "object", "array"} <= kinds
    headers = schema["paths"]["/v1/animate"]["post"]["responses"]["200"]["headers"]
    assert "X-Emotion" in headers
    page = client.get("/problems/invalid-emotion")
    assert page.status_code == 200 and "emotion_strength" in page.text


# --- the pool: worker processes and the batcher carry the emotion; warm-up warms auto mode ------------------------


def test_worker_processes_and_batches_carry_each_requests_emotion():
    cases = ["joy", json.dumps(JOY_SAD), "neutral", "auto", '{"fear": 0.7}', "sadness"]
    reference = Pipeline(PipelineSettings(model_dir=shared_model_dir()))
    settings = server_settings(prepare_mode="process", workers=2, max_batch_size=6, max_batch_wait=0.25)
    with TestClient(create_app(settings)) as c:
        with ThreadPoolExecutor(len(cases)) as ex:
            responses = list(ex.map(lambda e: post(c, emotion=e, emotion_strength="0.9"), cases))
        stats = c.app.state.pool.stats
        past_end = post(c, emotion='[{"time": 0.0, "emotion": "joy"}, {"time": 9.0, "emotion": "fear"}]')
    assert stats.completed == len(cases)
    assert past_end.status_code == 400 and "past the end of the audio" in past_end.json()["detail"]
    assert past_end.json()["errors"][0]["field"] == "emotion"  # raised in a worker process, named here
    for emotion, response in zip(cases, responses, strict=True):
        pooled, _ = weights_of(response)
        alone = reference.run(AnimateRequest(audio=CLIP.read_bytes(), text=TEXT, emotion=emotion, emotion_strength=0.9))
        assert np.abs(pooled - alone.weights).max() <= 1e-5, emotion
        assert response.json()["metadata"]["emotion"] == json.loads(json.dumps(alone.metadata["emotion"]))


def test_warm_up_loads_what_auto_mode_reads_the_words_with():
    from speechmesh.teacher import upper_face

    upper_face._vader.cache_clear()
    warm_up(Pipeline(PipelineSettings(model_dir=shared_model_dir())))
    assert upper_face._vader.cache_info().currsize == 1


# --- the CLI ----------------------------------------------------------------------------------------------------


def _cli(tmp_path, capsys, *flags: str) -> tuple[int, dict | str, np.ndarray | None]:
    out = tmp_path / "clip.npz"
    code = cli_main(["animate", str(CLIP), "--text", TEXT, "--backend", "procedural", "-o", str(out), *flags])
    captured = capsys.readouterr()
    if code != 0:
        return code, captured.err, None
    return code, json.loads(captured.out), np.load(out)["weights"]


def test_cli_emotion_flags(tmp_path, capsys):
    names = list(ARKIT_BLENDSHAPES)  # the procedural backend's channels
    _, summary, base = _cli(tmp_path, capsys, "--emotion", "neutral")
    assert summary["emotion"]["source"] == "neutral"
    code, summary, joy = _cli(tmp_path, capsys, "--emotion", "joy", "--emotion-strength", "0.8")
    assert code == 0 and summary["emotion"]["strength"] == 0.8 and summary["emotion"]["applied_by"] == "rig"
    assert summary["emotion"]["track"] == [{"time": 0.0, "emotion": {"joy": 1.0}}]
    assert signature(joy, names, "joy").mean() > signature(base, names, "joy").mean() + 0.2
    track = tmp_path / "track.json"
    track.write_text(json.dumps(JOY_SAD))
    _, from_file, w_file = _cli(tmp_path, capsys, "--emotion", str(track))
    _, from_text, w_text = _cli(tmp_path, capsys, "--emotion", json.dumps(JOY_SAD))
    assert from_file["emotion"]["track"] == from_text["emotion"]["track"] == JOY_SAD
    np.testing.assert_array_equal(w_file, w_text)
    _, auto, _ = _cli(tmp_path, capsys)
    assert auto["emotion"]["source"] == "auto"
    code, err, _ = _cli(tmp_path, capsys, "--emotion", "grumpy")
    assert code == 2 and "unknown emotion 'grumpy'" in err
    code, err, _ = _cli(tmp_path, capsys, "--emotion", "joy", "--emotion-strength", "2")
    assert code == 2 and "emotion_strength is 2.0" in err
