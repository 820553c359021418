"""What a call returns: ``AnimationResult`` (numpy arrays + metadata), stream frames, and the REST decoders.

Both transports fill the same fields, so the same request over REST and gRPC compares field by field.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ARRAY_FORMATS = ("npz", "npy", "f32", "json")  # formats whose bodies decode to arrays
FILE_FORMATS = ("glb", "gltf", "usda", "usdc", "usdz", "csv", "a2f.json")  # kept as bytes too, for save()
CONTENT_KEYS = ("offsets", "vertices", "weights")


@dataclass(frozen=True)
class Word:
    """A word and where it is spoken, in seconds from the start of the audio."""

    word: str
    start: float
    end: float

    def to_json(self) -> dict[str, Any]:
        return {"word": self.word, "start": self.start, "end": self.end}


def as_words(items: Any) -> list[Word]:
    """Words from ``Word``s, ``{word, start, end}`` dicts or ``(word, start, end)`` tuples."""
    out = []
    for w in items or []:
        if isinstance(w, Word):
            out.append(w)
        elif isinstance(w, Mapping):
            out.append(Word(str(w["word"]), float(w["start"]), float(w["end"])))
        else:
            word, start, end = w
            out.append(Word(str(word), float(start), float(end)))
    return out


@dataclass
class AnimationResult:
    """One animation. Arrays are float32: ``weights`` frames x blendshapes (columns ``blendshape_names``),
    ``offsets`` / ``vertices`` frames x vertices x 3. ``file``/``media_type``: the encoded bytes when a file format
    was asked for (glb, usdz, ... and also json/npz/npy/f32, which are decoded into the arrays as well)."""

    fps: float
    frame_count: int
    duration: float
    blendshape_names: list[str] = field(default_factory=list)
    weights: np.ndarray | None = None
    offsets: np.ndarray | None = None
    vertices: np.ndarray | None = None
    words: list[Word] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    # notes the server left out of ``notes`` (its X-Notes header holds only whole notes, up to a size); 0 when
    # ``notes`` is complete, which json and npz bodies always are
    notes_omitted: int = 0
    bilabials_closed: int = 0  # bilabials (P, B, M) the server's lip-closure constraint shut the lips over
    model_id: str = ""
    backend: str = ""
    word_source: str = ""  # caller, alignment, transcription or none
    request_id: str = ""
    template_id: str = ""
    vertex_count: int = 0
    format: str | None = None
    file: bytes | None = None
    media_type: str | None = None
    timings: dict[str, float] = field(default_factory=dict)  # seconds per server stage, when the server says
    # the emotion the server used: {source: auto|request|neutral, strength, track: [{time, emotion}], applied_by};
    # ``track`` is what ``emotion=`` takes, to send it back changed. None: the server did not say.
    emotion: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # anything else the format carried (template, faces, ...)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.frame_count, dtype=np.float64) / self.fps

    def save(self, path: str) -> None:
        """Write the encoded file as it came from the server."""
        if self.file is None:
            raise ValueError("this result holds arrays only; ask for a file format (e.g. format='glb') to save one")
        with open(path, "wb") as f:
            f.write(self.file)


@dataclass(frozen=True)
class StreamHeader:
    fps: float
    blendshape_names: list[str]
    vertex_count: int
    template_id: str
    model_id: str
    backend: str
    lookahead_seconds: float
    request_id: str


@dataclass(frozen=True)
class Frame:
    """One final frame of a stream; ``received`` is the client's monotonic clock when it arrived."""

    index: int
    time: float
    weights: np.ndarray | None
    offsets: np.ndarray | None
    received: float = 0.0


@dataclass(frozen=True)
class StreamStatus:
    frame_count: int
    audio_seconds: float
    processing_seconds: float
    first_frame_latency: float
    windows: int
    words: list[Word]
    notes: list[str]
    bilabials_closed: int = 0  # bilabials the server's lip-closure constraint shut the lips over, in the frames sent
    emotion: dict[str, Any] | None = None  # the emotion the frames were animated with (as AnimationResult.emotion)


# --- REST bodies and headers ------------------------------------------------------------------------------------


def _json_header(headers: Mapping[str, str], name: str, default: Any) -> Any:
    text = headers.get(name)
    if not text:
        return default
    try:
        return json.loads(text)
    except json.JSONDecodeError:  # older servers cut long values at 4000 characters
        return _CUT


_CUT: Any = object()  # a header whose JSON was cut short


def _int_header(headers: Mapping[str, str], name: str) -> int:
    text = headers.get(name, "").strip()
    return int(text) if text.isdigit() else 0


def _header_notes(headers: Mapping[str, str]) -> tuple[list[str], int]:
    """X-Notes, and how many notes it lacks: X-Notes-Omitted, or -1 when an older server cut its JSON short."""
    notes = _json_header(headers, "x-notes", [])
    if notes is _CUT or not isinstance(notes, list):
        return [], -1
    return [str(n) for n in notes], _int_header(headers, "x-notes-omitted")


def _or(value: Any, default: Any) -> Any:
    return default if value is _CUT else value


def parse_shapes(text: str) -> dict[str, tuple[int, ...]]:
    """``weights=70,52;offsets=70,1220,3`` -> ``{"weights": (70, 52), "offsets": (70, 1220, 3)}``."""
    shapes = {}
    for part in filter(None, (p.strip() for p in (text or "").split(";"))):
        name, _, dims = part.partition("=")
        shapes[name.strip()] = tuple(int(d) for d in dims.split(",") if d.strip())
    return shapes


def parse_server_timing(text: str) -> dict[str, float]:
    """``queue;dur=1.2, model;dur=30.0`` -> seconds per stage."""
    out = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        name, *params = (s.strip() for s in part.split(";"))
        for p in params:
            if p.startswith("dur="):
                out[name] = float(p[4:]) / 1000.0
    return out


def result_from_headers(headers: Mapping[str, str]) -> AnimationResult:
    """The metadata every REST answer carries in its headers, whatever the format."""
    names = headers.get("x-blendshape-names", "")
    shapes = parse_shapes(headers.get("x-shape", ""))
    vertex_count = next((s[1] for k, s in shapes.items() if k in ("offsets", "vertices") and len(s) == 3), 0)
    notes, omitted = _header_notes(headers)
    return AnimationResult(
        fps=float(headers.get("x-fps", "0") or 0),
        frame_count=int(headers.get("x-frame-count", "0") or 0),
        duration=float(headers.get("x-duration", "0") or 0),
        blendshape_names=[n for n in names.split(",") if n],
        words=as_words(_or(_json_header(headers, "x-words", []), [])),
        notes=notes,
        notes_omitted=omitted,
        bilabials_closed=_int_header(headers, "x-bilabials-closed"),
        model_id=headers.get("x-model", ""),
        backend=headers.get("x-backend", ""),
        word_source=headers.get("x-word-source", ""),
        request_id=headers.get("x-request-id", ""),
        vertex_count=int(vertex_count),
        timings=parse_server_timing(headers.get("server-timing", "")),
        emotion=_or(_json_header(headers, "x-emotion", None), None),
        extra={
            "shapes": shapes,
            "content": headers.get("x-content", ""),
            "text_used": headers.get("x-text-used") == "true",
            **(
                {"avatar_unmatched": _or(_json_header(headers, "x-avatar-unmatched", []), [])}
                if "x-avatar-unmatched" in headers
                else {}
            ),
        },  # fmt: skip
    )


def _f32(value: Any) -> np.ndarray:
    return np.ascontiguousarray(value, dtype=np.float32)


def decode_body(result: AnimationResult, fmt: str, body: bytes) -> AnimationResult:
    """Fill ``result``'s arrays from a json/npz/npy/f32/csv/a2f.json body (glb and USD stay bytes in
    ``result.file``; csv and a2f.json keep their bytes there too, for writing out as they are)."""
    content = result.extra.get("content") or "all"
    if fmt == "json":
        doc = json.loads(body)
        result.weights = _f32(doc["weights"]).reshape(len(doc["weights"]), len(doc["names"]))
        result.blendshape_names = list(doc["names"])
        result.fps, result.duration = float(doc["fps"]), float(doc["duration"])
        result.frame_count = int(doc["frame_count"])
        result.words = as_words(doc.get("words"))
        _apply_metadata(result, doc.get("metadata") or {})
    elif fmt == "npz":
        arrays = decode_npz(body)
        for key in CONTENT_KEYS:
            if key in arrays:
                setattr(result, key, _f32(arrays.pop(key)))
        result.fps = float(arrays.pop("fps", result.fps))
        result.duration = float(arrays.pop("duration", result.duration))
        result.blendshape_names = arrays.pop("blendshape_names", result.blendshape_names)
        result.words = as_words(arrays.pop("words", None)) or result.words
        result.model_id = str(arrays.pop("model", result.model_id))
        _apply_metadata(result, arrays.pop("metadata", {}) or {})
        arrays.pop("times", None)  # times = index / fps: the property recomputes them
        result.extra.update(arrays)
    elif fmt == "csv":  # a Live Link Face take: Timecode, BlendShapeCount, 52 capitalised shapes, head and eyes
        rows = [line.split(",") for line in body.decode("utf-8").splitlines() if line.strip()]
        header, shapes = rows[0], slice(2, 54)
        result.blendshape_names = [n[:1].lower() + n[1:] for n in header[shapes]]
        result.weights = _f32([[float(v) for v in row[shapes]] for row in rows[1:]])
    elif fmt == "a2f.json":  # Audio2Face's blendshape export
        doc = json.loads(body)
        result.weights = _f32(doc["weightMat"]).reshape(int(doc["numFrames"]), int(doc["numPoses"]))
        result.blendshape_names = [n[:1].lower() + n[1:] for n in doc["facsNames"]]
        result.fps = float(doc["exportFps"])
    elif fmt in ("npy", "f32"):
        if fmt == "npy":
            array = np.load(io.BytesIO(body), allow_pickle=False)
        else:
            array = np.frombuffer(body, dtype="<f4").reshape(result.extra["shapes"][content])
        setattr(result, content, _f32(array))
    if result.weights is not None:
        result.frame_count = int(result.weights.shape[0])
    for key in ("offsets", "vertices"):
        array = getattr(result, key)
        if array is not None:
            result.frame_count, result.vertex_count = int(array.shape[0]), int(array.shape[1])
    return result


def _apply_metadata(result: AnimationResult, meta: dict[str, Any]) -> None:
    """json/npz bodies carry the request's metadata too; they are never cut short like headers."""
    if meta.get("notes") is not None:
        result.notes = [str(n) for n in meta["notes"]]
        result.notes_omitted = 0
    if meta.get("bilabials_closed") is not None:
        result.bilabials_closed = int(meta["bilabials_closed"])
    for key in ("backend", "word_source", "request_id"):
        if meta.get(key):
            setattr(result, key, str(meta[key]))
    if meta.get("emotion") is not None:
        result.emotion = dict(meta["emotion"])
    if meta.get("timings"):
        result.timings = {k: float(v) for k, v in meta["timings"].items() if k != "batch_size"}
    for key in ("transcript", "text_used", "unaligned_words"):
        if key in meta:
            result.extra[key] = meta[key]


def decode_npz(data: bytes) -> dict[str, Any]:
    """Every member of the service's npz: arrays as numpy, strings as ``str``, JSON members parsed."""
    out: dict[str, Any] = {}
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        for member in zf.namelist():
            key = member.removesuffix(".npy")
            value = np.lib.format.read_array(io.BytesIO(zf.read(member)), allow_pickle=False)
            if value.dtype.kind == "U" and value.ndim == 0:
                text = str(value)
                out[key] = json.loads(text) if key in ("landmarks", "words", "metadata") else text
            elif key == "blendshape_names":
                out[key] = [str(v) for v in value]
            else:
                out[key] = value
    return out
