"""What both front ends (REST in app.py, gRPC in grpc_server.py) check the same way: API keys, request ids,
the backend a request asks for, and the transcript's length. Nothing here knows FastAPI or grpc."""

from __future__ import annotations

import hashlib
import hmac
import re
import uuid

from ..errors import InvalidTextError
from ..pipeline import BACKENDS, UnknownBackendError
from .problems import ModelUnavailableError

REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


def request_id(incoming: object) -> str:
    """The caller's request id when it is a short token of safe characters; otherwise a fresh one."""
    return incoming if isinstance(incoming, str) and REQUEST_ID.match(incoming) else uuid.uuid4().hex[:20]


def key_matches(token: bytes, keys: list[bytes]) -> bool:
    """Whether ``token`` is one of ``keys``, in time that depends on neither which key matched nor their lengths:
    every key is compared (no early exit), as SHA-256 digests of equal length."""
    digest = hashlib.sha256(token).digest()
    ok = 0
    for key in keys:
        ok |= hmac.compare_digest(digest, hashlib.sha256(key).digest())
    return bool(ok) and bool(token)


def bearer_matches(authorization: bytes | str | None, keys: list[bytes]) -> bool:
    """Whether an ``Authorization`` value (``Bearer <key>``, the scheme in any case) carries one of ``keys``."""
    value = authorization.encode() if isinstance(authorization, str) else bytes(authorization or b"")
    scheme, _, token = value.partition(b" ")
    return key_matches(token.strip(), keys) and scheme.lower() == b"bearer"


def resolve_backend(name: str | None, default: str, has_model: bool) -> str:
    """The backend a request asked for (or the server's default), checked."""
    backend = default if name is None else name
    if backend not in BACKENDS:
        err = UnknownBackendError(f"unknown backend {backend!r}; choose one of: {', '.join(BACKENDS)}.")
        err.valid = list(BACKENDS)  # type: ignore[attr-defined]
        raise err
    if backend == "model" and not has_model:
        raise ModelUnavailableError("this server has no model loaded; send backend 'procedural', or start it with "
                                    "a model directory (--model-dir).")  # fmt: skip
    return backend


def check_text_length(text: str | None, max_chars: int) -> None:
    """Refuse an over-long transcript before it takes a place in the queue."""
    if text is not None and len(text) > max_chars:
        raise InvalidTextError(f"the transcript is {len(text)} characters long, over this server's limit of "
                               f"{max_chars}; shorten it, or split the audio and transcript into parts.")  # fmt: skip
