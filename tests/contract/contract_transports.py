"""Each transport of the contract tests: one function per way of calling the service, each returning a ``Result``
(the numbers and metadata) or a ``Failure`` (the error), so that test_contract.py compares them field by field.

REST at the wire level is curl (a subprocess); gRPC is grpcio with the service's generated stubs; the Python client
(REST and gRPC), the TypeScript client (a node script) and grpcurl (reflection, no proto files) are the others.
"""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from contract_cases import REPO, Case

CURL = shutil.which("curl")
NODE = shutil.which("node")
TS_SCRIPT = Path(__file__).with_name("ts_client.mjs")
TS_DIST = REPO / "clients" / "typescript" / "dist" / "index.js"
GRPCURL = REPO / ".cache" / "bin" / "grpcurl"
# the proto's WordSource as REST's X-Word-Source names (the meaning the proto documents for each)
WORD_SOURCES = {"WORD_SOURCE_GIVEN": "caller", "WORD_SOURCE_ALIGNED": "alignment",
                "WORD_SOURCE_TRANSCRIBED": "transcription", "WORD_SOURCE_NONE": "none", "WORD_SOURCE_UNSPECIFIED": ""}  # fmt: skip
ARRAYS = ("weights", "offsets")
TIMEOUT = 120


@dataclass
class Result:
    fps: float
    frame_count: int
    duration: float
    names: list[str]
    words: list[tuple[str, float, float]]
    word_source: str
    backend: str
    model_id: str
    notes: list[str]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # weights and/or offsets, float32


@dataclass
class Failure:
    detail: str
    kind: str | None
    status: int | None = None  # HTTP status (REST, and the Python client on either transport)
    code: str | None = None  # gRPC code name (gRPC, and the Python client on either transport)


Outcome = Result | Failure


def _words(items: Any) -> list[tuple[str, float, float]]:
    return [(str(w["word"]), float(w.get("start", 0.0)), float(w.get("end", 0.0))) for w in items or []]


# --- REST, at the wire: curl ------------------------------------------------------------------------------------


def rest_fields(case: Case) -> dict[str, str]:
    """The multipart text fields of a case (every REST transport sends these)."""
    fields = {"format": case.format or "npz", "content": case.content}
    if case.transcribe is not None:
        fields["transcribe"] = str(case.transcribe).lower()
    if case.text is not None:
        fields["text"] = case.text
    if case.words is not None:
        fields["words"] = json.dumps(case.words)
    if case.style is not None:
        fields["style"] = case.style if isinstance(case.style, str) else json.dumps(case.style)
    if case.backend is not None:
        fields["backend"] = case.backend
    return fields


def _last_header_block(raw: str) -> tuple[int, dict[str, str]]:
    """The final response's status and headers from curl -D (a 100 Continue may come first)."""
    blocks = [b for b in re.split(r"\r?\n\r?\n", raw.strip()) if b.startswith("HTTP/")]
    lines = blocks[-1].splitlines()
    status = int(lines[0].split()[1])
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    return status, headers


def _npz(body: bytes) -> dict[str, Any]:
    with np.load(io.BytesIO(body), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def rest_result(headers: dict[str, str], body: bytes) -> Result:
    """A REST answer (npz body, metadata headers) as a Result; the headers must agree with the body."""
    z = _npz(body)
    meta = json.loads(str(z["metadata"]))
    words = _words(json.loads(str(z["words"])))
    arrays = {k: z[k] for k in ARRAYS if k in z}
    result = Result(fps=float(z["fps"]), frame_count=int(headers["x-frame-count"]), duration=float(z["duration"]),
                    names=[str(n) for n in z.get("blendshape_names", [])], words=words,
                    word_source=headers["x-word-source"], backend=headers["x-backend"], model_id=headers["x-model"],
                    notes=json.loads(headers["x-notes"]), arrays=arrays)  # fmt: skip
    # one answer, two carriers: the headers say what the body holds
    assert float(headers["x-fps"]) == result.fps
    assert headers.get("x-blendshape-names", "").split(",") == result.names
    assert _words(json.loads(headers["x-words"])) == words
    assert (meta["word_source"], meta["backend"], meta["notes"]) == (result.word_source, result.backend, result.notes)
    assert str(z["model"]) == result.model_id
    for name, array in arrays.items():
        assert array.shape[0] == result.frame_count, (
            f"{name} has {array.shape[0]} frames, X-Frame-Count says {result.frame_count}"
        )
    return result


def rest_curl(case: Case, url: str) -> Outcome:
    with tempfile.TemporaryDirectory(prefix="speechmesh-contract-") as tmp:
        audio = case.audio_path()
        if audio is None:
            audio = Path(tmp) / "audio.bin"
            audio.write_bytes(case.audio_bytes())
        head, body = Path(tmp) / "headers", Path(tmp) / "body"
        cmd = [str(CURL), "-sS", "--max-time", str(TIMEOUT), "-D", str(head), "-o", str(body),
               "-F", f"audio=@{audio};type=application/octet-stream"]  # fmt: skip
        for name, value in rest_fields(case).items():
            cmd += ["--form-string", f"{name}={value}"]  # --form-string: no @file or <file interpretation
        cmd.append(f"{url}/v1/animate")
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT + 10)
        assert done.returncode == 0, f"curl failed ({done.returncode}): {done.stderr}"
        status, headers = _last_header_block(head.read_text(errors="replace"))
        data = body.read_bytes()
    if status != 200:
        assert headers.get("content-type", "").startswith("application/problem+json"), headers
        problem = json.loads(data)
        assert problem["status"] == status, problem
        return Failure(detail=problem["detail"], kind=problem.get("kind"), status=status)
    return rest_result(headers, data)


# --- gRPC: grpcio with the service's generated stubs -------------------------------------------------------------


def grpc_request(case: Case, pb2: Any) -> Any:
    style = None
    if isinstance(case.style, str):
        style = pb2.Style(name=case.style)
    elif case.style is not None:
        style = pb2.Style(mix=pb2.StyleMix(weights=case.style))
    request = pb2.AnimateRequest(
        audio=case.audio_bytes(), text=case.text or "", words=[pb2.Word(**w) for w in case.words or []], style=style,
        content=pb2.Content.Value(case.content_enum), format=case.format or "", backend=case.backend_number,
    )  # fmt: skip
    if case.transcribe is not None:
        request.transcribe = case.transcribe
    return request


def _float_array(fa: Any) -> np.ndarray:
    return np.frombuffer(fa.data, dtype="<f4").reshape(tuple(fa.shape))


def grpc_raw(case: Case, target: str) -> Outcome:
    import grpc

    from speechmesh.server.proto import load

    pb2, pb2_grpc = load()
    options = [("grpc.max_receive_message_length", 256 << 20), ("grpc.max_send_message_length", 256 << 20)]
    with grpc.insecure_channel(target, options=options) as channel:
        try:
            response = pb2_grpc.AnimatorStub(channel).Animate(grpc_request(case, pb2), timeout=TIMEOUT)
        except grpc.RpcError as exc:
            trailing = dict(exc.trailing_metadata() or ())  # type: ignore[attr-defined]
            return Failure(detail=exc.details(), kind=trailing.get("speechmesh-kind"), code=exc.code().name)  # type: ignore[attr-defined]
    info = response.info
    return Result(fps=info.fps, frame_count=info.frame_count, duration=info.duration,
                  names=list(info.blendshape_names), words=[(w.word, w.start, w.end) for w in info.words],
                  word_source=WORD_SOURCES[pb2.WordSource.Name(info.word_source)], backend=info.backend,
                  model_id=info.model_id, notes=list(info.notes),
                  arrays={k: _float_array(getattr(response, k)) for k in ARRAYS if response.HasField(k)})  # fmt: skip


# --- the Python client (speechmesh_client), both transports -------------------------------------------------------


def _client_result(r: Any) -> Result:
    arrays = {k: getattr(r, k) for k in ARRAYS if getattr(r, k) is not None}
    return Result(fps=r.fps, frame_count=r.frame_count, duration=r.duration, names=list(r.blendshape_names),
                  words=[(w.word, w.start, w.end) for w in r.words], word_source=r.word_source, backend=r.backend,
                  model_id=r.model_id, notes=list(r.notes), arrays=arrays)  # fmt: skip


def _client_call(client: Any, case: Case, fmt: str | None) -> Outcome:
    from speechmesh_client import ApiError

    try:
        r = client.animate(case.audio_bytes(), text=case.text, words=case.words, style=case.style, format=fmt,
                           content=case.content, backend=case.backend, transcribe=case.transcribe)  # fmt: skip
    except ApiError as exc:
        return Failure(detail=exc.detail, kind=exc.kind, status=exc.status, code=exc.code)
    return _client_result(r)


def python_rest(case: Case, url: str) -> Outcome:
    from speechmesh_client import RestClient

    with RestClient(url, timeout=TIMEOUT) as client:
        return _client_call(client, case, case.format or "npz")


def python_grpc(case: Case, target: str) -> Outcome:
    from speechmesh_client import GrpcClient

    with GrpcClient(target, timeout=TIMEOUT) as client:
        return _client_call(client, case, case.format)  # None: the raw arrays


# --- the TypeScript client: one node process runs every case ------------------------------------------------------


def ts_case(case: Case) -> dict[str, Any]:
    doc: dict[str, Any] = {"id": case.id, "audio_b64": base64.b64encode(case.audio_bytes()).decode(),
                           "format": case.format or "npz", "content": case.content}  # fmt: skip
    for name in ("text", "words", "style", "backend", "transcribe"):
        if getattr(case, name) is not None:
            doc[name] = getattr(case, name)
    return doc


def typescript_all(cases: list[Case], url: str) -> dict[str, Outcome]:
    with tempfile.TemporaryDirectory(prefix="speechmesh-contract-ts-") as tmp:
        spec = Path(tmp) / "cases.json"
        spec.write_text(json.dumps({"url": url, "cases": [ts_case(c) for c in cases]}))
        done = subprocess.run([str(NODE), str(TS_SCRIPT), str(TS_DIST), str(spec)], capture_output=True, text=True,
                              timeout=TIMEOUT * 2)  # fmt: skip
    assert done.returncode == 0, f"node {TS_SCRIPT.name} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return {cid: _ts_outcome(doc) for cid, doc in json.loads(done.stdout).items()}


def _ts_outcome(doc: dict[str, Any]) -> Outcome:
    if not doc["ok"]:
        assert "status" in doc, f"the TypeScript client did not raise an ApiError: {doc}"
        return Failure(detail=doc["detail"], kind=doc.get("kind"), status=doc["status"])
    arrays = {
        k: np.frombuffer(base64.b64decode(v["data"]), "<f4").reshape(v["shape"]) for k, v in doc["arrays"].items()
    }
    return Result(fps=doc["fps"], frame_count=doc["frameCount"], duration=doc["duration"], names=doc["names"],
                  words=_words(doc["words"]), word_source=doc["wordSource"], backend=doc["backend"],
                  model_id=doc["modelId"], notes=doc["notes"], arrays=arrays)  # fmt: skip


# --- grpcurl: a third-party client that learns the API from server reflection ---------------------------------------


def grpcurl_request(case: Case) -> dict[str, Any]:
    """The case as protobuf JSON, as a user of grpcurl would write it."""
    doc: dict[str, Any] = {"audio": base64.b64encode(case.audio_bytes()).decode(), "content": case.content_enum}
    if case.transcribe is not None:
        doc["transcribe"] = case.transcribe
    if case.text is not None:
        doc["text"] = case.text
    if case.words is not None:
        doc["words"] = case.words
    if isinstance(case.style, str):
        doc["style"] = {"name": case.style}
    elif case.style is not None:
        doc["style"] = {"mix": {"weights": case.style}}
    if case.format is not None:
        doc["format"] = case.format
    if case.backend is not None:
        doc["backend"] = case.backend_number  # protobuf JSON takes an enum's number too (the unknown-backend case)
    return doc


def _snake(key: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", key).lower()


def _snake_keys(value: Any) -> Any:
    """grpcurl prints proto field names or their JSON (camelCase) names depending on version: read both."""
    if isinstance(value, dict):
        return {_snake(k): _snake_keys(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_snake_keys(v) for v in value]
    return value


def _section(text: str, title: str) -> str:
    start = text.find(title)
    return "" if start < 0 else text[start + len(title) :]


def grpcurl(case: Case, target: str) -> Outcome:
    cmd = [str(GRPCURL), "-plaintext", "-v", "-emit-defaults", "-format-error", "-max-msg-sz", str(256 << 20),
           "-max-time", str(TIMEOUT), "-d", "@", target, "speechmesh.v1.Animator/Animate"]  # fmt: skip
    done = subprocess.run(cmd, input=json.dumps(grpcurl_request(case)), capture_output=True, text=True,
                          timeout=TIMEOUT + 10)  # fmt: skip
    trailers = {}
    for line in _section(done.stdout, "Response trailers received:\n").splitlines():
        if not line.strip():
            break
        name, _, value = line.partition(":")
        trailers[name.strip().lower()] = value.strip()
    if done.returncode != 0:
        # grpcurl exits 64 + the status code; -format-error prints the status as JSON {code, message}
        status = json.loads(done.stderr[done.stderr.index("{") :])
        import grpc

        code = next(c.name for c in grpc.StatusCode if c.value[0] == status["code"])
        assert done.returncode == 64 + status["code"], (done.returncode, done.stderr)
        return Failure(detail=status["message"], kind=trailers.get("speechmesh-kind"), code=code)
    body = _section(done.stdout, "Response contents:\n")
    doc = _snake_keys(json.JSONDecoder().raw_decode(body.lstrip())[0])
    info = doc["info"]
    arrays = {k: np.frombuffer(base64.b64decode(doc[k]["data"]), "<f4").reshape(doc[k]["shape"])
              for k in ARRAYS if (doc.get(k) or {}).get("shape")}  # fmt: skip
    return Result(fps=float(info["fps"]), frame_count=int(info["frame_count"]), duration=float(info["duration"]),
                  names=list(info["blendshape_names"]), words=_words(info["words"]),
                  word_source=WORD_SOURCES[info["word_source"]], backend=info["backend"], model_id=info["model_id"],
                  notes=list(info["notes"]), arrays=arrays)  # fmt: skip
