"""atheris: the REST body reader (app.read_animate) on arbitrary bodies, as multipart/form-data (boundary "b"),
as JSON, or with another content type (the first byte picks). A typed SpeechmeshError (which the app answers
as a 4xx problem) is a correct answer; anything else would be a 500.

    python fuzz/fuzz_multipart.py CORPUS_DIR -atheris_runs=5000 -max_total_time=30
"""

import asyncio
import sys

import atheris

with atheris.instrument_imports(include=["speechmesh"]):
    from starlette.requests import Request

    from speechmesh.errors import SpeechmeshError
    from speechmesh.server.routes.animation import read_animate

CTYPES = [b"multipart/form-data; boundary=b", b"application/json", b"text/plain"]


def request_of(ctype: bytes, body: bytes) -> Request:
    chunks = [body[i : i + 997] for i in range(0, len(body), 997)] or [b""]  # several receives, odd sizes

    async def receive():
        chunk = chunks.pop(0) if chunks else b""
        return {"type": "http.request", "body": chunk, "more_body": bool(chunks)}

    scope = {"type": "http", "method": "POST", "path": "/v1/animate", "headers": [(b"content-type", ctype)],
             "query_string": b"", "app": object()}  # fmt: skip
    return Request(scope, receive)


async def read(ctype: bytes, body: bytes) -> None:
    upload = await read_animate(request_of(ctype, body), 1_000_000, body_timeout=5.0)
    assert upload.audio


def test_one_input(data: bytes) -> None:
    if not data:
        return
    try:
        asyncio.run(read(CTYPES[data[0] % 3], data[1:]))
    except SpeechmeshError:
        return


if __name__ == "__main__":
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
