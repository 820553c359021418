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
from test_server_support import STYLES, server_settings, speech_clips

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


REQUEST_ID_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._:-")


@EXAMPLES
@given(name=st.sampled_from(["x-request-id", "authorization", "content-type", "content-length", "x-pad", "origin",
                             "accept"]), value=HEADER_TEXT)  # fmt: skip
def test_huge_and_odd_headers_never_give_5xx(client, name, value):
    r = client.post("/v1/animate", content=GOOD, headers={"content-type": "multipart/form-data; boundary=xyzzy",
                                                          name: value})  # fmt: skip
    no_5xx(r)
    echoed = r.headers["x-request-id"]
    if name == "x-request-id" and len(value) <= 128 and set(value) <= REQUEST_ID_CHARS:
        assert echoed == value  # a usable id of the caller's comes back as it was
    else:  # anything else gets a fresh id of the server's, never the odd value echoed into a header
        assert len(echoed) == 20 and all(c in "0123456789abcdef" for c in echoed) and echoed != value, echoed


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
DURATION = SHORT[2]


def _absent(text: str) -> bool:
    """Text that means "no value" in one of the bodies: blank, or JSON for null or a blank string."""
    try:
        value = json.loads(text)
    except (ValueError, RecursionError):
        value = text
    return not text.strip() or value is None or (isinstance(value, str) and not value.strip())


NOT_A_NUMBER = st.one_of(
    st.none(), st.booleans(), st.text(max_size=8), st.just("0.5"), st.lists(st.integers(), max_size=2)
)
# what one word of a list can have wrong (parse_words' rules); the rest of the list is valid
DEFECTS = {
    "not an object": st.one_of(st.integers(), st.text(max_size=8), st.lists(st.integers(), max_size=2)),
    "no word": st.just({"start": 0.1, "end": 0.2}),
    "no start": st.just({"word": "a", "end": 0.2}),
    "no end": st.just({"word": "a", "start": 0.1}),
    "blank word": st.sampled_from(["", " ", "\t"]).map(lambda w: {"word": w, "start": 0.1, "end": 0.2}),
    "word not text": st.one_of(st.integers(), st.none(), st.lists(st.text(max_size=2), max_size=2)).map(
        lambda w: {"word": w, "start": 0.1, "end": 0.2}),
    "start not a number": NOT_A_NUMBER.map(lambda v: {"word": "a", "start": v, "end": 0.2}),
    "end not a number": NOT_A_NUMBER.map(lambda v: {"word": "a", "start": 0.1, "end": v}),
    "negative start": st.floats(-1e6, -1e-3).map(lambda v: {"word": "a", "start": v, "end": 0.2}),
    "end not after start": st.floats(0, 0.2).map(lambda v: {"word": "a", "start": 0.2, "end": v}),
    "after the audio": st.floats(DURATION + 0.1, 1e6).map(lambda v: {"word": "a", "start": v, "end": v + 1}),
    "huge number": st.just({"word": "a", "start": 10**400, "end": 10**401}),
}  # fmt: skip


@st.composite
def bad_word_lists(draw) -> list:
    """A list of word timestamps with exactly one defect, anywhere in it (earlier items are valid)."""
    n = draw(st.integers(0, 3))
    good = [{"word": draw(st.text("abc", min_size=1, max_size=5)), "start": 0.05 * i, "end": 0.05 * i + 0.04}
            for i in range(n)]  # fmt: skip
    bad = draw(st.one_of(*DEFECTS.values()))
    return [*good, bad]


BAD_WORDS = st.one_of(
    JSON_VALUES.filter(lambda v: v is not None and not isinstance(v, (list, str))).map(json.dumps),  # not a list
    st.just("[]"),
    bad_word_lists().map(json.dumps),
    st.text(min_size=1, max_size=60).filter(lambda t: not _absent(t) and not t.strip().startswith("[")),
    st.just("[" * 5000),
    st.just('[{"word": "a", "start": 1' + "0" * 400 + ', "end": 2}]'),
)
BAD_STYLES = st.one_of(
    st.text(max_size=30).filter(
        lambda t: t.strip() and t.strip().lower() not in STYLES and t.strip()[:1] not in '{["n'
    ),
    st.dictionaries(st.text(max_size=8), JSON_VALUES, max_size=4)
    .filter(lambda d: not d or any(k.strip().lower() not in STYLES for k in d))
    .map(json.dumps),  # empty, unknown
    st.fixed_dictionaries({STYLES[0]: st.floats(-10, 10).filter(lambda w: abs(w - 1) > 0.01)}).map(json.dumps),
    st.dictionaries(st.sampled_from(STYLES), NOT_A_NUMBER, min_size=1).map(json.dumps),
    st.just('{"calm": 1' + "0" * 400 + "}"),
)
OK_WORDS = st.one_of(st.none(), st.just(""), st.just(json.dumps([{"word": "ten", "start": 0.1, "end": 0.4}])))
OK_STYLES = st.one_of(st.none(), st.sampled_from(STYLES), st.just(json.dumps({s: 1 / len(STYLES) for s in STYLES})))


@EXAMPLES
@given(fields=st.one_of(st.tuples(BAD_WORDS, OK_STYLES | BAD_STYLES), st.tuples(OK_WORDS, BAD_STYLES)),
       as_json=st.booleans())  # fmt: skip
def test_bad_words_and_styles_are_4xx(client, fields, as_json):
    words, style = fields
    fields = {**({"words": words} if words is not None else {}), **({"style": style} if style is not None else {}),
              **CHEAP}  # fmt: skip
    if as_json:  # the JSON body: words and style as JSON values where they parse
        doc = {**fields, "audio": base64.b64encode(WAV).decode(), "transcribe": False}
        for key in ("words", "style"):
            if key in doc:
                with contextlib.suppress(ValueError, RecursionError):  # then it goes in as the text it is
                    doc[key] = json.loads(doc[key])
        r = client.post("/v1/animate", content=json.dumps(doc), headers={"content-type": "application/json"})
    else:
        r = client.post("/v1/animate", files={"audio": ("a.wav", WAV, "audio/wav")}, data=fields)
    problem = no_5xx(r, allow_ok=False)
    assert r.status_code == 400 and problem["kind"] in {"invalid-words", "unknown-style"}, problem


def _as_json_body(value: str):
    """What the JSON-body case sends for a text: the JSON value it parses as, else the text."""
    try:
        return json.loads(value)
    except (ValueError, RecursionError):
        return value


@EXAMPLES
@given(words=BAD_WORDS, style=BAD_STYLES)
def test_the_bad_values_are_bad_in_either_body(words, style):
    """The strategies' own check, without a server: every bad value breaks its parser, as text and as JSON."""
    from speechmesh.errors import InvalidWordsError, UnknownStyleError
    from speechmesh.pipeline import Pipeline
    from speechmesh.styles import style_vector

    for value in (words, _as_json_body(words)):
        with pytest.raises(InvalidWordsError):
            Pipeline._words(value, DURATION)
    for value in (style, _as_json_body(style)):
        with pytest.raises(UnknownStyleError):
            style_vector(STYLES, value)


def test_the_good_values_are_good():
    from speechmesh.pipeline import Pipeline
    from speechmesh.styles import style_vector

    for words in ("", None, json.dumps([{"word": "ten", "start": 0.1, "end": 0.4}])):
        Pipeline._words(words, DURATION)
    for style in (None, *STYLES, json.dumps({s: 1 / len(STYLES) for s in STYLES})):
        style_vector(STYLES, style)


def test_deeply_nested_and_huge_number_json_bodies_are_4xx(client):
    for body in ("[" * 100_000, '{"audio": "UklG", "seed": 1' + "0" * 5000 + "}", '{"audio": ' + "[" * 3000):
        r = client.post("/v1/animate", content=body, headers={"content-type": "application/json"})
        assert no_5xx(r, allow_ok=False)["kind"] in {"invalid-field", "missing-audio"}
