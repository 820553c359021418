"""REST clients: ``RestClient`` (blocking) and ``AsyncRestClient`` (asyncio), over httpx.

Both build the same request (``build_animate``) and read the same answer (``read_animate``), so their results
are identical for the same input; only the I/O differs.
"""

from __future__ import annotations

import base64
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

try:
    import httpx2 as httpx  # the project's pinned HTTP client
except ImportError:  # pragma: no cover - httpx and httpx2 share the API used here
    import httpx  # type: ignore[no-redef]

from .errors import TransportError, from_problem
from .results import FILE_FORMATS, AnimationResult, Word, as_words, decode_body, result_from_headers

AudioInput = bytes | bytearray | str | os.PathLike | IO[bytes]
StyleInput = str | Mapping[str, float] | None
# "auto", "neutral", a name, a mix {"joy": 0.6}, or time codes [{"time": 0.0, "emotion": {"joy": 0.8}}, ...]
EmotionInput = str | Mapping[str, float] | Sequence[Mapping[str, Any]] | None
DEFAULT_URL = "http://127.0.0.1:8000"


def read_audio(audio: AudioInput) -> tuple[bytes, str]:
    """The bytes and a file name of an audio argument: bytes, a path, or a binary file object."""
    if isinstance(audio, (bytes, bytearray)):
        return bytes(audio), "audio"
    if isinstance(audio, (str, os.PathLike)):
        path = Path(audio)
        return path.read_bytes(), path.name
    if hasattr(audio, "read"):
        return audio.read(), Path(getattr(audio, "name", "audio") or "audio").name
    raise TypeError(f"audio must be bytes, a path or a binary file, not {type(audio).__name__}")


@dataclass(frozen=True)
class AnimateCall:
    """One POST /v1/animate, ready to send: multipart ``files``/``data`` or a ``json`` body."""

    format: str
    files: dict[str, Any] | None
    data: dict[str, str] | None
    json: dict[str, Any] | None
    headers: dict[str, str]
    keep_file: bool  # a format was named: the result keeps the body's bytes too


def build_animate(audio: AudioInput, *, text: str | None = None, words: Any = None, style: StyleInput = None,
                  format: str | None = None, content: str | None = None, backend: str | None = None,
                  transcribe: bool | None = None, blinks: bool | None = None, seed: int | None = None,
                  avatar: AudioInput | None = None, request_id: str | None = None, emotion: EmotionInput = None,
                  emotion_strength: float | None = None, body: str = "multipart") -> AnimateCall:  # fmt: skip
    """The request for an animation. ``format`` None asks for npz: every array, decoded into the result.

    ``emotion``: a name (or "auto", "neutral") as text; a mix (dict) or time codes (list) go as JSON, as text in a
    multipart body and as JSON values in a JSON one. ``emotion_strength``: 0–1. None leaves each to the server
    (auto, 1.0)."""
    fmt = (format or "npz").lower().lstrip(".")
    data, name = read_audio(audio)
    word_list = [w.to_json() for w in as_words(words)] if words is not None and not isinstance(words, str) else words
    fields: dict[str, Any] = {"text": text, "words": word_list, "style": style, "content": content, "format": fmt,
                              "backend": backend, "transcribe": transcribe, "blinks": blinks, "seed": seed,
                              "emotion": _emotion_value(emotion), "emotion_strength": emotion_strength}  # fmt: skip
    fields = {k: v for k, v in fields.items() if v is not None}
    headers = {"X-Request-ID": request_id} if request_id else {}
    avatar_bytes = read_audio(avatar)[0] if avatar is not None else None
    if body == "json":
        doc = {"audio": base64.b64encode(data).decode(), **fields}
        if avatar_bytes is not None:
            doc["avatar"] = base64.b64encode(avatar_bytes).decode()
        return AnimateCall(fmt, None, None, doc, headers, format is not None)
    if body != "multipart":
        raise ValueError(f"body must be 'multipart' or 'json', not {body!r}")
    form = {k: v if isinstance(v, str) else json.dumps(v) for k, v in fields.items()}  # bools -> true/false
    files: dict[str, Any] = {"audio": (name, data, "application/octet-stream")}
    if avatar_bytes is not None:
        files["avatar"] = ("avatar.glb", avatar_bytes, "model/gltf-binary")
    return AnimateCall(fmt, files, form, None, headers, format is not None)


def _emotion_value(emotion: EmotionInput) -> Any:
    """A mix or time codes as plain JSON values (a Mapping or tuple need not be a dict or list); text as it is."""
    if emotion is None or isinstance(emotion, str):
        return emotion
    if isinstance(emotion, Mapping):
        return dict(emotion)
    return [dict(key) if isinstance(key, Mapping) else key for key in emotion]


def _body_json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        return None


def check(response: httpx.Response) -> httpx.Response:
    """The response, or its problem+json as a typed ``ApiError``."""
    if response.status_code >= 400:
        raise from_problem(response.status_code, _body_json(response), response.text, response.headers)
    return response


def read_animate(call: AnimateCall, response: httpx.Response) -> AnimationResult:
    check(response)
    result = result_from_headers(response.headers)
    result.format = call.format
    result.media_type = response.headers.get("content-type", "").split(";")[0] or None
    body = response.content
    if call.keep_file or call.format in FILE_FORMATS:
        result.file = body
    decode_body(result, call.format, body)
    if result.notes_omitted:
        warnings.warn(NotesOmittedWarning(result.notes_omitted), stacklevel=3)
    return result


class NotesOmittedWarning(UserWarning):
    """The server's notes did not all fit in its X-Notes header: ``AnimationResult.notes`` is incomplete
    (``notes_omitted`` says by how many, -1 when unknown). The json and npz formats carry every note."""

    def __init__(self, omitted: int) -> None:
        many = f"{omitted} notes" if omitted > 0 else "some notes"
        super().__init__(f"{many} did not fit in the X-Notes header and are missing from result.notes; ask for "
                         "format json or npz to get them all")  # fmt: skip
        self.omitted = omitted


def _auth(api_key: str | None) -> dict[str, str]:
    key = api_key if api_key is not None else os.environ.get("SPEECHMESH_API_KEY")
    return {"Authorization": f"Bearer {key}"} if key else {}


class _Base:
    def __init__(self, url: str | None = None, *, api_key: str | None = None, timeout: float = 120.0,
                 body: str = "multipart") -> None:  # fmt: skip
        self.url = (url or os.environ.get("SPEECHMESH_URL") or DEFAULT_URL).rstrip("/")
        self.headers = _auth(api_key)
        self.timeout = timeout
        self.body = body


class RestClient(_Base):
    """Blocking REST client. ``with RestClient(url) as c: c.animate("clip.wav", text="...", format="glb")``."""

    def __init__(self, url: str | None = None, *, api_key: str | None = None, timeout: float = 120.0,
                 body: str = "multipart", http: httpx.Client | None = None) -> None:  # fmt: skip
        super().__init__(url, api_key=api_key, timeout=timeout, body=body)
        self.http = http or httpx.Client(base_url=self.url, headers=self.headers, timeout=timeout)

    def __enter__(self) -> RestClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _send(self, method: str, path: str, **kw: Any) -> httpx.Response:
        try:
            return check(self.http.request(method, path, **kw))
        except httpx.TransportError as exc:
            raise TransportError(f"cannot reach {self.url}{path}: {exc}") from exc

    def animate(self, audio: AudioInput, *, text: str | None = None, words: list[Word] | list[dict] | None = None,
                style: StyleInput = None, format: str | None = None, content: str | None = None,
                backend: str | None = None, transcribe: bool | None = None, blinks: bool | None = None,
                seed: int | None = None, avatar: AudioInput | None = None, request_id: str | None = None,
                emotion: EmotionInput = None, emotion_strength: float | None = None) -> AnimationResult:  # fmt: skip
        """Animate one clip. ``format`` None: all arrays (npz) decoded; a file format also returns its bytes.
        ``emotion``/``emotion_strength``: see ``build_animate``; ``result.emotion`` is what the server used."""
        call = build_animate(audio, text=text, words=words, style=style, format=format, content=content,
                             backend=backend, transcribe=transcribe, blinks=blinks, seed=seed, avatar=avatar,
                             request_id=request_id, emotion=emotion, emotion_strength=emotion_strength,
                             body=self.body)  # fmt: skip
        try:
            response = self.http.post("/v1/animate", files=call.files, data=call.data, json=call.json,
                                      headers=call.headers)  # fmt: skip
        except httpx.TransportError as exc:
            raise TransportError(f"cannot reach {self.url}/v1/animate: {exc}") from exc
        return read_animate(call, response)

    def styles(self, backend: str | None = None) -> list[str]:
        params = {"backend": backend} if backend else None
        return list(self._send("GET", "/v1/styles", params=params).json()["styles"])

    def model(self) -> dict[str, Any]:
        return self._send("GET", "/v1/model").json()

    def ready(self) -> dict[str, Any]:
        return self._send("GET", "/readyz").json()

    def openapi(self) -> dict[str, Any]:
        return self._send("GET", "/openapi.json").json()


class AsyncRestClient(_Base):
    """asyncio REST client: ``async with AsyncRestClient(url) as c: await c.animate(...)``."""

    def __init__(self, url: str | None = None, *, api_key: str | None = None, timeout: float = 120.0,
                 body: str = "multipart", http: httpx.AsyncClient | None = None) -> None:  # fmt: skip
        super().__init__(url, api_key=api_key, timeout=timeout, body=body)
        self.http = http or httpx.AsyncClient(base_url=self.url, headers=self.headers, timeout=timeout)

    async def __aenter__(self) -> AsyncRestClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

    async def _send(self, method: str, path: str, **kw: Any) -> httpx.Response:
        try:
            return check(await self.http.request(method, path, **kw))
        except httpx.TransportError as exc:
            raise TransportError(f"cannot reach {self.url}{path}: {exc}") from exc

    async def animate(self, audio: AudioInput, *, text: str | None = None,
                      words: list[Word] | list[dict] | None = None, style: StyleInput = None,
                      format: str | None = None, content: str | None = None, backend: str | None = None,
                      transcribe: bool | None = None, blinks: bool | None = None, seed: int | None = None,
                      avatar: AudioInput | None = None, request_id: str | None = None, emotion: EmotionInput = None,
                      emotion_strength: float | None = None) -> AnimationResult:  # fmt: skip
        """As ``RestClient.animate``."""
        call = build_animate(audio, text=text, words=words, style=style, format=format, content=content,
                             backend=backend, transcribe=transcribe, blinks=blinks, seed=seed, avatar=avatar,
                             request_id=request_id, emotion=emotion, emotion_strength=emotion_strength,
                             body=self.body)  # fmt: skip
        try:
            response = await self.http.post("/v1/animate", files=call.files, data=call.data, json=call.json,
                                            headers=call.headers)  # fmt: skip
        except httpx.TransportError as exc:
            raise TransportError(f"cannot reach {self.url}/v1/animate: {exc}") from exc
        return read_animate(call, response)

    async def styles(self, backend: str | None = None) -> list[str]:
        params = {"backend": backend} if backend else None
        return list((await self._send("GET", "/v1/styles", params=params)).json()["styles"])

    async def model(self) -> dict[str, Any]:
        return (await self._send("GET", "/v1/model")).json()

    async def ready(self) -> dict[str, Any]:
        return (await self._send("GET", "/readyz")).json()
