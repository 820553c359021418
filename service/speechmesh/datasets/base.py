"""The one dataset type every trainer and evaluator reads, and the time resampling of its targets.

A dataset is a list of examples (audio, subject, split, a T × D target array) plus what is needed to read the
targets: the output space (vertex offsets or blendshape weights), the subjects' neutral templates when the
targets hold absolute vertices, and the target frame rate. The readers (faceformer.py, manifest.py) build on
this module; ``speechmesh.datasets.load_dataset`` picks the reader from the spec.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DatasetError
from ..words import Phone, Word

OutputSpace = Literal["offsets", "weights"]
OUTPUT_SPACES: tuple[str, ...] = ("offsets", "weights")


@dataclass
class Example:
    """One utterance: its audio, who speaks it, which split it is in, and where its target frames are."""

    id: str  # unique within the dataset
    audio_path: Path
    subject: str  # the speaking style / identity label
    split: str  # "train", "val", "test_a", "test_b", ... (free-form names allowed)
    target_path: Path  # .npy T × D float array: offsets or absolute vertices (T × 3V), or weights (T × K)
    target_fps: float  # frame rate of the stored target
    transcript: str | None = None
    words: list[Word] | None = None
    phones: list[Phone] | None = None


@dataclass
class Dataset:
    """Examples plus what is needed to read their targets (see ``load_target``)."""

    kind: str  # "faceformer" | "manifest"
    root: Path
    examples: list[Example]
    output_space: OutputSpace
    output_dim: int  # D
    basis_names: list[str]  # for weights (e.g. the 52 ARKit names); [] for offsets
    templates: dict[str, np.ndarray]  # subject -> V × 3 neutral (offsets datasets); {} if none
    template_ref: str | None  # for weights datasets: "default" (speechmesh's head) or a path
    # Vertex index sets for metrics: "lips" (LVE) and "upper_face" (FDD), when the dataset ships them.
    regions: dict[str, np.ndarray] = field(default_factory=dict)
    # True when target files hold absolute vertices; load_target then subtracts the subject's template.
    absolute_targets: bool = False
    # Which naming convention assigned the splits: "biwi", "vocaset", "generic" (faceformer) or "manifest".
    layout: str = ""

    def split(self, name: str) -> list[Example]:
        """The examples of one split, in the dataset's (sorted, deterministic) order."""
        return [e for e in self.examples if e.split == name]

    def split_names(self) -> list[str]:
        return sorted({e.split for e in self.examples})

    def subjects(self, split: str = "train") -> list[str]:
        """Sorted subjects that speak in ``split``; the order is the style index a model is trained with."""
        return sorted({e.subject for e in self.examples if e.split == split})

    def example(self, example_id: str) -> Example:
        for e in self.examples:
            if e.id == example_id:
                return e
        raise DatasetError(f"dataset {self.root} has no example with id {example_id!r}.")


def resample_frames(x: np.ndarray, src_fps: float, dst_fps: float, n_out: int | None = None) -> np.ndarray:
    """Resample T × ... frames from ``src_fps`` to ``dst_fps`` by linear interpolation in time.

    Output frame i sits at time i / dst_fps, source frame j at j / src_fps; times past the last source frame
    hold it. ``n_out`` defaults to round(T * dst_fps / src_fps), i.e. the same duration at the new rate.
    Floating input keeps its dtype; anything else comes back as float32.
    """
    if not (math.isfinite(src_fps) and math.isfinite(dst_fps)) or src_fps <= 0 or dst_fps <= 0:
        raise ValueError(f"frame rates must be positive, got src_fps={src_fps}, dst_fps={dst_fps}")
    x = np.asarray(x)
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.dtype(np.float32)
    n_src = x.shape[0]
    if n_out is None:
        n_out = round(n_src * dst_fps / src_fps)
    if n_out < 0:
        raise ValueError(f"n_out must be ≥ 0, got {n_out}")
    if n_src == 0:
        if n_out:
            raise ValueError("cannot resample an empty sequence to a non-empty one")
        return np.zeros(x.shape, dtype=dtype)
    if src_fps == dst_fps and n_out <= n_src:
        return x[:n_out].astype(dtype, copy=True)
    pos = np.arange(n_out, dtype=np.float64) * (src_fps / dst_fps)
    pos = np.clip(pos, 0.0, n_src - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n_src - 1)
    frac = (pos - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    xf = x.astype(np.float64, copy=False)
    out = xf[lo] * (1.0 - frac) + xf[hi] * frac
    return out.astype(dtype, copy=False)


def n_frames_at(n_src: int, src_fps: float, dst_fps: float) -> int:
    """Frames that cover the same duration (n_src / src_fps seconds) at ``dst_fps``."""
    return round(n_src / src_fps * dst_fps)


def read_json_object(path: Path, example: str) -> dict:
    """A JSON file holding one object (``{}`` when the file is absent); ``example`` shows a valid one."""
    import json

    if not path.is_file():
        return {}
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path} is not valid JSON ({exc}).") from None
    if not isinstance(value, dict):
        raise DatasetError(f"{path} must hold a JSON object like {example}.")
    return value


def read_npy_shape(path: Path) -> tuple[int, ...]:
    """The shape of a .npy file from its header, without reading the data."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"target file {path} does not exist.") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"target file {path} is not a readable .npy array ({exc}).") from None
    return tuple(arr.shape)


def load_target(example: Example, dataset: Dataset, fps: float) -> np.ndarray:
    """The example's target as T × D float32 at ``fps`` (T = round(duration of the target × fps)).

    Rows of NaN mark frames with no ground truth (a face the tracker lost); they stay NaN here, and so do the
    resampled frames that blend them, so that losses and metrics can leave them out.

    For datasets whose files hold absolute vertices (faceformer), the result is vertices − the subject's template,
    i.e. vertex offsets, so both output spaces come back as what a model predicts.
    """
    try:
        arr = np.load(example.target_path, allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"target file {example.target_path} (example {example.id!r}) does not exist.") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"target file {example.target_path} is not a readable .npy array ({exc}).") from None
    if arr.ndim == 3 and arr.shape[2] == 3:  # T × V × 3 vertices: flatten to the documented T × 3V
        arr = arr.reshape(arr.shape[0], -1)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise DatasetError(
            f"target file {example.target_path} has shape {arr.shape}; expected a non-empty T × D array."
        )
    if arr.shape[1] != dataset.output_dim:
        raise DatasetError(
            f"target file {example.target_path} has {arr.shape[1]} columns but the dataset's targets have "
            f"{dataset.output_dim}; regenerate it or fix the dataset."
        )
    if not np.issubdtype(arr.dtype, np.number):
        raise DatasetError(f"target file {example.target_path} holds {arr.dtype} values, not numbers.")
    x = arr.astype(np.float64)
    if dataset.absolute_targets:
        template = dataset.templates.get(example.subject)
        if template is None:
            raise DatasetError(
                f"no template for subject {example.subject!r} (needed by {example.target_path}); "
                "add it to the dataset's templates."
            )
        x = x - np.asarray(template, dtype=np.float64).reshape(1, -1)
    lost = np.isnan(x).all(axis=1)  # frames without a tracked face: kept as NaN rows, left out of every loss
    if np.isinf(x).any() or np.isnan(x[~lost]).any():
        raise DatasetError(
            f"target file {example.target_path} contains infinite values or rows that are only partly NaN; "
            "a frame without a face is a row of NaN, every other value must be finite."
        )
    n_out = n_frames_at(x.shape[0], example.target_fps, fps)
    return resample_frames(x, example.target_fps, fps, n_out).astype(np.float32)


def parse_spec(spec: str, allowed: tuple[str, ...]) -> tuple[Path, dict[str, str]]:
    """Split ``"PATH?key=value&..."`` into the path and its options, rejecting options the reader lacks."""
    from urllib.parse import parse_qsl

    path, _, query = spec.partition("?")
    if not path:
        raise DatasetError(f"dataset spec {spec!r} names no path; write KIND:PATH.")
    options: dict[str, str] = {}
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key not in allowed:
            raise DatasetError(
                f"unknown option {key!r} in dataset spec {spec!r}; allowed: {', '.join(allowed) or 'none'}."
            )
        options[key] = value
    return Path(path).expanduser(), options


def parse_fps(value: object, where: str) -> float:
    """A positive finite frame rate, or a DatasetError saying where the bad value came from."""
    try:
        fps = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DatasetError(f"fps in {where} must be a positive number, got {value!r}.") from None
    if isinstance(value, bool) or not math.isfinite(fps) or fps <= 0:
        raise DatasetError(f"fps in {where} must be a positive number, got {value!r}.")
    return fps
