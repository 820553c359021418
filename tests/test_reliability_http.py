"""Property-based tests of the REST API (hypothesis) on the real app and pipeline, with real clips of ../shared/speech:
malformed multipart bodies, truncated and mislabelled audio, wrong content types, huge headers, transcripts that
are not UTF-8, bad words and style JSON. Whatever comes in, the answer is a 4xx problem+json (or a 200 when the
input happens to be valid), never a 5xx; TestClient would raise on a hang past the pool's deadline."""

from __future__ import annotations

import base64
import contextlib
import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from starlette.testclient import TestClient

from speechmesh.server.app import create_app
from test_server_support import server_settings, speech_clips

CLIPS = speech_clips()
SHORT = CLIPS[0]  # 1.1 s
WAV = SHORT[0].read_bytes()
FLAC = (SHORT[0].parents[1] / "corpus").glob("*.flac")
EXAMPLES = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                    HealthCheck.function_scoped_fixture])  # fmt: skip
CHEAP = {"transcribe": "false", "format": "json", "content": "weights"}  # audio-only: no alignment to wait for


@pytest.fixture(scope="module")
def client():
    app = create_app(server_settings(max_upload_bytes=2_000_000, max_batch_wait=0.0, request_timeout=60))
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def no_5xx(r, *, allow_ok: bool = True) -> dict | None:
    """The response is a 4xx problem (or, where the input may be valid, a 200); returns the problem."""
    assert r.status_code < 500, (r.status_code, r.text[:500])
    if r.status_code == 200 and allow_ok:
        return None
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:300])
    assert r.headers["content-type"] == "application/problem+json", r.headers
    body = r.json()
    assert body["status"] == r.status_code and body["detail"] and body["request_id"]
    return body


def multipart_body(parts: list[tuple[str, bytes, str | None]], boundary: str = "xyzzy") -> bytes:
    out = b""
    for name, value, filename in parts:
        disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out += f"--{boundary}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + value + b"\r\n"
    return out + f"--{boundary}--\r\n".encode()


GOOD = multipart_body([("audio", WAV, "a.wav"), *((k, v.encode(), None) for k, v in CHEAP.items())])


@EXAMPLES
@given(body=st.binary(max_size=3000), boundary=st.text(st.characters(codec="ascii"), max_size=80))
def test_random_multipart_bodies_are_4xx(client, body, boundary):
    r = client.post("/v1/animate", content=body, headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    no_5xx(r, allow_ok=False)


@EXAMPLES
@given(cut=st.integers(0, len(GOOD)), flips=st.lists(st.tuples(st.integers(0, len(GOOD) - 1), st.integers(0, 255)),
                                                      max_size=4))  # fmt: skip
def test_cut_or_corrupted_multipart_bodies_are_4xx_or_still_work(client, cut, flips):
    body = bytearray(GOOD[:cut])
    for i, value in flips:
        if i < len(body):
            body[i] = value
    no_5xx(client.post("/v1/animate", content=bytes(body),
                       headers={"content-type": "multipart/form-data; boundary=xyzzy"}))  # fmt: skip


@EXAMPLES
@given(cut=st.floats(0, 1), ctype=st.sampled_from(["audio/wav", "audio/mpeg", "image/png", "text/plain", "", "x/y"]),
       name=st.sampled_from(["a.wav", "a.mp3", "a.flac", "noext", "../../etc/passwd", "é.ogg"]),
       clip=st.sampled_from([c[0] for c in CLIPS[:3]] + sorted(FLAC)[:2]))  # fmt: skip
def test_truncated_and_mislabelled_real_audio(client, cut, ctype, name, clip):
    data = clip.read_bytes()
    data = data[: int(len(data) * cut)]
    r = client.post("/v1/animate", files={"audio": (name, data, ctype)}, data=CHEAP)
    body = no_5xx(r)
    if body is not None:
        assert body["kind"] in {"missing-audio", "unreadable-audio", "audio-too-short", "audio-too-long"}, body


@EXAMPLES
@given(ctype=st.one_of(st.sampled_from(["text/plain", "application/xml", "application/x-www-form-urlencoded",
                                        "multipart/mixed; boundary=x", "application/octet-stream", "audio/wav"]),
                       st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=60)),
       body=st.binary(max_size=500))  # fmt: skip
def test_wrong_content_types_are_4xx(client, ctype, body):
    r = client.post("/v1/animate", content=body, headers={"content-type": ctype})
    no_5xx(r, allow_ok=False)


HEADER_TEXT = st.text(st.characters(min_codepoint=32, max_codepoint=126), min_size=1, max_size=8000)


@EXAMPLES
@given(name=st.sampled_from(["x-request-id", "authorization", "content-type", "content-length", "x-pad", "origin",
                             "accept"]), value=HEADER_TEXT)  # fmt: skip
def test_huge_and_odd_headers_never_give_5xx(client, name, value):
    r = client.post("/v1/animate", content=GOOD, headers={"content-type": "multipart/form-data; boundary=xyzzy",
                                                          name: value})  # fmt: skip
    no_5xx(r)
    assert r.headers["x-request-id"] == value if name == "x-request-id" and len(value) <= 128 and all(
        c.isalnum() or c in "._:-" for c in value) else True  # fmt: skip


@EXAMPLES
@given(prefix=st.text(max_size=30), bad=st.binary(min_size=1, max_size=20))
def test_transcripts_that_are_not_utf8_are_400_invalid_text(client, prefix, bad):
    raw = prefix.encode() + b"\xff" + bad  # 0xff never occurs in UTF-8
    body = multipart_body([("audio", WAV, "a.wav"), ("text", raw, None), ("format", b"json", None)])
    r = client.post("/v1/animate", content=body, headers={"content-type": "multipart/form-data; boundary=xyzzy"})
    problem = no_5xx(r, allow_ok=False)
    assert r.status_code == 400 and problem["kind"] == "invalid-text" and "not UTF-8" in problem["detail"]


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)
WORD_ITEMS = st.lists(st.fixed_dictionaries({"word": JSON_VALUES | st.text(max_size=8), "start": JSON_VALUES,
                                             "end": JSON_VALUES}), max_size=4)  # fmt: skip


@EXAMPLES
@given(words=st.one_of(JSON_VALUES.map(json.dumps), WORD_ITEMS.map(json.dumps), st.text(max_size=60),
                       st.just("[" * 5000), st.just('[{"word": "a", "start": 1' + "0" * 400 + ', "end": 2}]')),
       style=st.one_of(st.none(), JSON_VALUES.map(json.dumps), st.text(max_size=30),
                       st.just('{"calm": 1' + "0" * 400 + "}")),
       as_json=st.booleans())  # fmt: skip
def test_bad_words_and_styles_are_4xx(client, words, style, as_json):
    fields = {"words": words, **({"style": style} if style is not None else {}), **CHEAP}
    if as_json:  # the JSON body: words and style as JSON values where they parse
        doc = {**fields, "audio": base64.b64encode(WAV).decode(), "transcribe": False}
        for key in ("words", "style"):
            if key in doc:
                with contextlib.suppress(ValueError, RecursionError):  # then it goes in as the text it is
                    doc[key] = json.loads(doc[key])
        r = client.post("/v1/animate", content=json.dumps(doc), headers={"content-type": "application/json"})
    else:
        r = client.post("/v1/animate", files={"audio": ("a.wav", WAV, "audio/wav")}, data=fields)
    no_5xx(r)


def test_deeply_nested_and_huge_number_json_bodies_are_4xx(client):
    for body in ("[" * 100_000, '{"audio": "UklG", "seed": 1' + "0" * 5000 + "}", '{"audio": ' + "[" * 3000):
        r = client.post("/v1/animate", content=body, headers={"content-type": "application/json"})
        assert no_5xx(r, allow_ok=False)["kind"] in {"invalid-field", "missing-audio"}
