"""What every exporter shares: the result type, the two request errors, content selection and the clip's keys."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..animation import Animation
from ..errors import SpeechmeshError
from ..words import words_to_json

FORMATS = ("npz", "npy", "f32", "json", "glb", "usda", "usdc", "usdz", "csv", "a2f.json")
CONTENTS = ("offsets", "vertices", "weights", "all")

# Registered types where IANA has one (model/gltf-binary, model/vnd.usda, model/vnd.usdz+zip); numpy files and
# raw floats and binary USD have none, so they go as application/octet-stream.
MEDIA_TYPES: dict[str, str] = {
    "npz": "application/octet-stream",
    "npy": "application/octet-stream",
    "f32": "application/octet-stream",
    "json": "application/json",
    "glb": "model/gltf-binary",
    "usda": "model/vnd.usda",
    "usdc": "application/octet-stream",
    "usdz": "model/vnd.usdz+zip",
    "csv": "text/csv",
    "a2f.json": "application/json",
}


class UnknownFormatError(SpeechmeshError):
    """The requested output format is not one the service writes."""

    kind = "unknown-format"


class UnsupportedContentError(SpeechmeshError):
    """The requested content cannot be written in the requested format, or the animation lacks it."""

    kind = "unsupported-content"


@dataclass
class Encoded:
    """An encoded animation: the bytes, how to serve them, and facts for response headers or a JSON envelope."""

    data: bytes
    media_type: str
    extension: str
    metadata: dict[str, Any] = field(default_factory=dict)


def check_content(content: str) -> None:
    if content not in CONTENTS:
        raise UnsupportedContentError(f"unknown content {content!r}; choose one of {', '.join(CONTENTS)}.")


def require_weights(animation: Animation, fmt: str) -> np.ndarray:
    if animation.weights is None:
        raise UnsupportedContentError(
            f"this animation has no blendshape weights (its model predicts vertex offsets), so {fmt} cannot carry "
            "weights; ask for content 'offsets' or 'vertices', or fit weights to a blendshape basis first."
        )
    return np.asarray(animation.weights, dtype=np.float32)


def weights_only(animation: Animation, content: str, fmt: str) -> np.ndarray:
    """The weights of a format that carries nothing else (json, csv, a2f.json), or the error that says where
    offsets and vertices go instead."""
    check_content(content)
    if content in ("offsets", "vertices"):
        raise UnsupportedContentError(
            f"{fmt} carries blendshape weights only; for {content} choose npz, npy, f32, glb or a USD format."
        )
    return require_weights(animation, fmt)


def weight_names(animation: Animation) -> list[str]:
    """Channel names; the template's basis names, or ``w0, w1, ...``, when the animation names none."""
    k = 0 if animation.weights is None else int(animation.weights.shape[1])
    if len(animation.weight_names) == k:
        return list(animation.weight_names)
    if len(animation.template.basis_names) == k:
        return list(animation.template.basis_names)
    return [f"w{i}" for i in range(k)]


def content_arrays(animation: Animation, content: str, fmt: str) -> dict[str, np.ndarray]:
    """The arrays a content names, in a fixed order: offsets, vertices, weights (``all``: those available)."""
    check_content(content)
    if content == "weights":
        return {"weights": require_weights(animation, fmt)}
    if content == "offsets":
        return {"offsets": np.asarray(animation.offsets, dtype=np.float32)}
    if content == "vertices":
        return {"vertices": np.asarray(animation.vertices, dtype=np.float32)}
    arrays = {"offsets": np.asarray(animation.offsets, dtype=np.float32)}
    arrays["vertices"] = np.asarray(animation.vertices, dtype=np.float32)
    if animation.weights is not None:
        arrays["weights"] = np.asarray(animation.weights, dtype=np.float32)
    return arrays


def check_animation(animation: Animation) -> None:
    """Internal consistency; a failure here is a pipeline bug, not a caller's mistake."""
    if not (animation.fps > 0 and np.isfinite(animation.fps)):
        raise ValueError(f"animation fps must be positive, got {animation.fps}")
    if not (animation.duration > 0 and np.isfinite(animation.duration)):
        raise ValueError(f"animation duration must be positive, got {animation.duration}")
    if animation.weights is None and animation.offsets_ is None:
        raise ValueError("animation has neither weights nor offsets")
    if animation.n_frames < 1:
        raise ValueError("animation has no frames")
    if animation.offsets_ is not None and animation.offsets_.shape[1:] != animation.template.vertices.shape:
        raise ValueError(
            f"offsets are {animation.offsets_.shape[1:]} per frame but the template has {animation.template.vertices.shape}"
        )


def base_metadata(animation: Animation) -> dict[str, Any]:
    return {
        "fps": float(animation.fps),
        "duration": float(animation.duration),
        "frame_count": animation.n_frames,
        "model": animation.model_id,
    }


def words_json(animation: Animation) -> str:
    return json.dumps(words_to_json(animation.words))


@dataclass(frozen=True)
class ClipKeys:
    """Key times of a clip that lasts exactly the audio, and how each key's value mixes two frames.

    Frame i sits at i / fps. Frames at or after the duration are dropped and a last key at the duration is
    interpolated between its neighbours, or holds the last frame when the frames end earlier.
    """

    times: np.ndarray  # n float32, strictly increasing, last == duration
    lo: np.ndarray  # n int: frame below
    hi: np.ndarray  # n int: frame above
    alpha: np.ndarray  # n float64: weight of ``hi``

    def mix(self, frames: np.ndarray) -> np.ndarray:
        """Per-key values of a per-frame array (T × ...)."""
        a = self.alpha.reshape((-1,) + (1,) * (frames.ndim - 1))
        return ((1.0 - a) * frames[self.lo] + a * frames[self.hi]).astype(np.float32)


def clip_keys(n_frames: int, fps: float, duration: float, min_gap: float = 1e-4) -> ClipKeys:
    t = np.arange(n_frames, dtype=np.float64) / fps
    keep = max(int(np.searchsorted(t, duration - min_gap, side="left")), 1)  # frames clearly before the end
    end = duration * fps  # where the end falls, in frames
    f0 = int(np.floor(end + min_gap * fps))
    if f0 >= n_frames - 1:  # the frames stop before the audio does: hold the last one
        f0 = f1 = n_frames - 1
        frac = 0.0
    elif end - f0 <= min_gap * fps:  # the end is (within rounding) on a frame
        f1, frac = f0, 0.0
    else:
        f1, frac = f0 + 1, end - f0
    lo = np.append(np.arange(keep), f0)
    hi = np.append(np.arange(keep), f1)
    alpha = np.append(np.zeros(keep), frac)
    times = np.append(t[:keep], duration).astype(np.float32)
    return ClipKeys(times, lo, hi, alpha)
