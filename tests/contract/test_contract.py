"""The API contract: every case of contract_cases.CASES through every transport against one live server.

Good inputs: the same numbers everywhere (weights/offsets within 1e-6, frame count, fps, names, words, word source,
backend, model, notes) as REST at the wire (curl). Bad inputs: the same error everywhere (problem kind and detail;
REST's HTTP status and gRPC's code as the case lists).
"""

from __future__ import annotations

import json
import math
import subprocess
import urllib.request
from collections.abc import Callable

import contract_transports as t
import numpy as np
import pytest
from contract_cases import BAD, BY_ID, GOOD, Case
from contract_transports import Failure, Outcome, Result

REFERENCE = "rest-curl"
OTHERS = ["grpc", "python-rest", "python-grpc", "typescript", "grpcurl"]
REST_FAMILY = {"rest-curl", "python-rest", "typescript"}
GRPC_FAMILY = {"grpc", "python-grpc", "grpcurl"}
PYTHON = {"python-rest", "python-grpc"}  # the Python client fills in both the HTTP status and the gRPC code
# where a transport is known to differ: strict, so the test says so once it is fixed
KNOWN: dict[tuple[str, str], str] = {}  # (case, transport) -> why that pair is expected to fail, until fixed
TOL = 1e-6


def params(cases: list[Case], transports: list[str]) -> list:
    out = []
    for case in cases:
        for name in transports:
            reason = KNOWN.get((case.id, name))
            marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
            out.append(pytest.param(case, name, id=f"{case.id}-{name}", marks=marks))
    return out


@pytest.fixture(scope="session")
def call(request: pytest.FixtureRequest, server) -> Callable[[str, Case], Outcome]:
    """``call(transport, case)``: the case's outcome on that transport, computed once per session."""
    cache: dict[tuple[str, str], Outcome] = {}

    def run(transport: str, case: Case) -> Outcome:
        key = (transport, case.id)
        if key in cache:
            return cache[key]
        if transport == "rest-curl":
            if t.CURL is None:
                pytest.skip("curl is not installed (apt-get install curl)")
            cache[key] = t.rest_curl(case, server.url)
        elif transport == "grpc":
            cache[key] = t.grpc_raw(case, server.grpc_target)
        elif transport in PYTHON:
            request.getfixturevalue("python_client")
            fn = t.python_rest if transport == "python-rest" else t.python_grpc
            cache[key] = fn(case, server.url if transport == "python-rest" else server.grpc_target)
        elif transport == "typescript":
            request.getfixturevalue("ts_client")
            cases = list(BY_ID.values())  # one node process for the whole table
            cache.update({("typescript", cid): o for cid, o in t.typescript_all(cases, server.url).items()})
        elif transport == "grpcurl":
            request.getfixturevalue("grpcurl_bin")
            cache[key] = t.grpcurl(case, server.grpc_target)
        else:
            raise ValueError(transport)
        return cache[key]

    return run


def _result(outcome: Outcome, where: str) -> Result:
    assert isinstance(outcome, Result), f"{where}: a good input failed: {outcome}"
    return outcome


def _failure(outcome: Outcome, where: str) -> Failure:
    assert isinstance(outcome, Failure), f"{where}: a bad input got an animation ({outcome.frame_count} frames)"
    return outcome


# --- good inputs ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def served_model(server) -> str:
    with urllib.request.urlopen(f"{server.url}/readyz", timeout=10) as response:
        return json.load(response)["model"]


@pytest.mark.parametrize("case", GOOD, ids=[c.id for c in GOOD])
def test_reference_answer_is_what_the_case_asks_for(case: Case, call, served_model: str) -> None:
    """REST's answer, the reference, describes this input: otherwise agreeing with it would prove nothing."""
    from speechmesh.face.arkit import ARKIT_BLENDSHAPES

    r = _result(call(REFERENCE, case), REFERENCE)
    assert r.names == list(ARKIT_BLENDSHAPES)
    assert r.fps > 0 and abs(r.frame_count - r.duration * r.fps) <= 1
    assert r.duration == pytest.approx(len_seconds(case), abs=1e-3)
    assert list(r.arrays) == [case.content]
    array = r.arrays[case.content]
    if case.content == "weights":
        assert array.shape == (r.frame_count, len(r.names))
    else:
        assert array.ndim == 3 and array.shape[0] == r.frame_count and array.shape[2] == 3
    assert np.isfinite(array).all() and np.abs(array).max() > 0
    assert r.word_source == case.word_source
    if case.word_source == "caller":
        assert r.words == [(w["word"], w["start"], w["end"]) for w in case.words or []]
    elif case.word_source == "alignment":
        assert [w for w, _, _ in r.words] == (case.text or "").split()
    elif case.word_source == "transcription":  # recognised: "go forward ten meters", give or take the recogniser
        assert "forward" in [w for w, _, _ in r.words]
    else:
        assert r.words == []
    assert r.backend == (case.backend or "model")
    assert r.model_id == ("procedural" if case.backend == "procedural" else served_model)


def len_seconds(case: Case) -> float:
    import soundfile

    info = soundfile.info(str(case.audio_path()))
    return info.frames / info.samplerate


def test_style_reaches_the_numbers(call) -> None:
    """Same clip and words, another style: different weights (a transport that dropped the style would differ)."""
    calm = _result(call(REFERENCE, BY_ID["word_timestamps"]), "calm").arrays["weights"]
    mix = _result(call(REFERENCE, BY_ID["style_mix"]), "mix").arrays["weights"]
    assert calm.shape == mix.shape and np.abs(calm - mix).max() > 1e-3


@pytest.mark.parametrize(("case", "transport"), params(GOOD, OTHERS))
def test_good_input_gives_the_same_numbers(case: Case, transport: str, call) -> None:
    ref = _result(call(REFERENCE, case), REFERENCE)
    out = _result(call(transport, case), transport)
    assert (out.fps, out.frame_count) == (ref.fps, ref.frame_count)
    # the TypeScript client reads the duration from X-Duration (6 significant digits), the others from the body
    assert math.isclose(out.duration, ref.duration, rel_tol=1e-5 if transport == "typescript" else 1e-12)
    assert out.names == ref.names
    assert [w for w, _, _ in out.words] == [w for w, _, _ in ref.words]
    assert np.allclose([(s, e) for _, s, e in out.words], [(s, e) for _, s, e in ref.words], atol=TOL, rtol=0)
    assert (out.word_source, out.backend, out.model_id) == (ref.word_source, ref.backend, ref.model_id)
    assert out.notes == ref.notes
    assert sorted(out.arrays) == sorted(ref.arrays)
    for name, array in ref.arrays.items():
        assert out.arrays[name].dtype == np.float32 and out.arrays[name].shape == array.shape, name
        diff = float(np.abs(out.arrays[name].astype(np.float64) - array).max())
        assert diff <= TOL, f"{name} differs from REST's by up to {diff:.3g} over {transport}"


# --- bad inputs -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("case", "transport"), params(BAD, [REFERENCE, *OTHERS]))
def test_bad_input_gives_the_same_error(case: Case, transport: str, call) -> None:
    p = case.expect
    assert p is not None
    out = _failure(call(transport, case), transport)
    assert out.kind == p.kind, out
    assert p.says in out.detail, out.detail
    if transport in REST_FAMILY or transport in PYTHON:
        assert out.status == p.status, out
    if transport in GRPC_FAMILY or transport in PYTHON:
        assert out.code == p.code, out
    family = REFERENCE if transport in REST_FAMILY else "grpc"
    assert out.detail == _failure(call(family, case), family).detail
    if not p.per_transport_detail:
        assert out.detail == _failure(call(REFERENCE, case), REFERENCE).detail


# --- reflection -------------------------------------------------------------------------------------------------


def test_grpcurl_discovers_the_api_by_reflection(grpcurl_bin, server) -> None:
    """With no proto file, a third-party client finds the service, its methods and health."""

    def grpcurl(*args: str) -> str:
        done = subprocess.run([str(grpcurl_bin), "-plaintext", *args], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return done.stdout

    services = grpcurl(server.grpc_target, "list").split()
    assert {"speechmesh.v1.Animator", "grpc.health.v1.Health"} <= set(services)
    described = grpcurl(server.grpc_target, "describe", "speechmesh.v1.Animator")
    assert "rpc Animate ( .speechmesh.v1.AnimateRequest ) returns ( .speechmesh.v1.AnimateResponse )" in described
    assert "rpc StreamAnimate ( stream .speechmesh.v1.StreamAnimateRequest )" in described
    health = json.loads(grpcurl("-d", '{"service": "speechmesh.v1.Animator"}', server.grpc_target,
                                "grpc.health.v1.Health/Check"))  # fmt: skip
    assert health == {"status": "SERVING"}
