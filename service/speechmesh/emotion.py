"""Emotion as a request input: Audio2Face-3D's ten names, each 0–1, as one mix or a time-coded track.

A caller sends one of:

* ``"auto"`` (the default of every front end): read from the voice and the words (``emotion_auto``);
* ``"neutral"``, or a name such as ``"joy"`` (that emotion at 1.0);
* a mix, as a mapping or its JSON text: ``{"joy": 0.6, "amazement": 0.3}``;
* a time-coded list, as a sequence or its JSON text: ``[{"time": 0.0, "emotion": {"joy": 0.8}},
  {"time": 2.5, "emotion": "sadness"}]``, linearly interpolated between time codes and held before the first
  and after the last (so a single time code is a constant mix).

Every form becomes an ``EmotionTrack``; ``strength`` (0–1) scales all of it, as A2F-3D's emotion strength does.
``neutral`` is the absence of the other ten: its weight is accepted in a mix and adds nothing.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .errors import SpeechmeshError

# Audio2Face-3D's emotion names (its EmotionPostProcessingParameters and A2F-3D's emotion inputs), in its order.
EMOTIONS: tuple[str, ...] = (
    "amazement", "anger", "cheekiness", "disgust", "fear", "grief", "joy", "outofbreath", "pain", "sadness",
)  # fmt: skip
NEUTRAL = "neutral"
AUTO = "auto"
EMOTION_NAMES: tuple[str, ...] = (*EMOTIONS, NEUTRAL)  # what a mix may name
N_EMOTIONS = len(EMOTIONS)

EmotionSpec = str | Mapping[str, Any] | Sequence[Mapping[str, Any]] | None
EmotionSource = Literal["auto", "request", "neutral"]


class InvalidEmotionError(SpeechmeshError):
    """An emotion, mix, time code or strength that the service cannot use."""

    kind = "invalid-emotion"


@dataclass(frozen=True)
class EmotionTrack:
    """Time codes (K, seconds, increasing) and the emotion vector at each (K × 10, ``EMOTIONS`` order, 0–1)."""

    times: np.ndarray
    values: np.ndarray

    @classmethod
    def constant(cls, vector: np.ndarray | Sequence[float]) -> EmotionTrack:
        return cls(np.zeros(1), np.asarray(vector, np.float64).reshape(1, N_EMOTIONS))

    @classmethod
    def neutral(cls) -> EmotionTrack:
        return cls.constant(np.zeros(N_EMOTIONS))

    @property
    def is_neutral(self) -> bool:
        return not bool(np.any(self.values > 0))

    def at(self, times: np.ndarray) -> np.ndarray:
        """The vector at each time (N × 10): linear between time codes, held outside them."""
        t = np.asarray(times, np.float64)
        if len(self.times) == 1:
            return np.repeat(self.values, len(t), axis=0)
        return np.stack([np.interp(t, self.times, self.values[:, k]) for k in range(N_EMOTIONS)], axis=1)

    def frames(self, n_frames: int, fps: float, strength: float = 1.0, offset_s: float = 0.0) -> np.ndarray:
        """n_frames × 10 float32 at frame centres (frame i covers [i/fps, (i+1)/fps) after ``offset_s``), scaled."""
        centres = offset_s + (np.arange(n_frames) + 0.5) / fps
        return (self.at(centres) * strength).astype(np.float32)

    def to_json(self, digits: int = 3) -> list[dict[str, Any]]:
        """The time-coded form a caller can send back (zero weights left out; ``{}`` is neutral)."""
        return [
            {"time": round(float(t), 3), "emotion": emotion_mix(row, digits)}
            for t, row in zip(self.times, self.values, strict=True)
        ]


def parse_emotion(spec: EmotionSpec, duration: float | None = None) -> EmotionTrack | Literal["auto"]:
    """A caller's emotion as a track, or ``"auto"``; ``None`` and ``""`` are ``"auto"``.

    ``duration`` (seconds; None while streaming): time codes past it are refused. Raises InvalidEmotionError
    with what to change.
    """
    if spec is None:
        return AUTO
    if isinstance(spec, str):
        text = spec.strip()
        if not text or text.lower() == AUTO:
            return AUTO
        if text[0] in "{[":
            try:
                spec = json.loads(text)
            except (ValueError, RecursionError) as exc:
                raise InvalidEmotionError(
                    f'emotion is not valid JSON ({exc}); send a name, a mix such as {{"joy": 0.6}} or a list '
                    'of time codes such as [{"time": 0.0, "emotion": {"joy": 0.8}}].'
                ) from None
        else:
            return EmotionTrack.constant(emotion_vector(text))
    if isinstance(spec, Mapping):
        return EmotionTrack.constant(emotion_vector(spec))
    if isinstance(spec, Sequence) and not isinstance(spec, (str, bytes)):
        return _time_coded(spec, duration)
    raise InvalidEmotionError(
        f"emotion must be a name, a mix (object of name → weight) or a list of time codes, got {type(spec).__name__}."
    )


def emotion_mix(vector: np.ndarray, digits: int = 3) -> dict[str, float]:
    """A 10-vector as a mix of its non-zero emotions (``{}``: neutral), rounded to ``digits``."""
    rounded = [(n, round(float(v), digits)) for n, v in zip(EMOTIONS, vector, strict=True)]
    return {n: v for n, v in rounded if v > 0}


def emotion_vector(spec: str | Mapping[str, Any]) -> np.ndarray:
    """One name (at 1.0) or a mix as a 10-vector; each weight 0–1, names case-insensitive."""
    if isinstance(spec, str):
        spec = {spec: 1.0}
    if not isinstance(spec, Mapping):
        raise InvalidEmotionError(f"an emotion mix must be an object of name → weight, got {type(spec).__name__}.")
    vec = np.zeros(N_EMOTIONS)
    for name, weight in spec.items():
        key = str(name).strip().lower()
        if key not in EMOTION_NAMES:
            raise InvalidEmotionError(
                f"unknown emotion {str(name)!r:.60}; valid emotions are: {', '.join(EMOTION_NAMES)} (or 'auto')."
            )
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not _finite(weight):
            raise InvalidEmotionError(f"emotion weight for {key!r} must be a number from 0 to 1, got {weight!r:.40}.")
        if not 0.0 <= weight <= 1.0:
            raise InvalidEmotionError(f"emotion weight for {key!r} is {weight}; weights must be from 0 to 1.")
        if key != NEUTRAL:
            vec[EMOTIONS.index(key)] = float(weight)
    return vec


def check_strength(strength: object) -> float:
    """The emotion strength as a float in [0, 1], or InvalidEmotionError."""
    if isinstance(strength, bool) or not isinstance(strength, (int, float)) or not _finite(strength):
        raise InvalidEmotionError(f"emotion_strength must be a number from 0 to 1, got {strength!r:.40}.")
    if not 0.0 <= strength <= 1.0:
        raise InvalidEmotionError(f"emotion_strength is {strength}; it must be from 0 to 1.")
    return float(strength)


def _time_coded(keys: Sequence[Any], duration: float | None) -> EmotionTrack:
    if not keys:
        raise InvalidEmotionError(
            'an emotion list needs at least one time code, e.g. [{"time": 0.0, "emotion": "joy"}].'
        )
    times, values = [], []
    for i, key in enumerate(keys):
        if not isinstance(key, Mapping) or "time" not in key or "emotion" not in key:
            raise InvalidEmotionError(f'emotion time code {i} must be an object {{"time": seconds, "emotion": ...}}.')
        t = key["time"]
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not _finite(t) or t < 0:
            raise InvalidEmotionError(f"emotion time code {i}: time must be a number of seconds ≥ 0, got {t!r:.40}.")
        if times and t <= times[-1]:
            raise InvalidEmotionError(
                f"emotion time code {i} ({t} s) is not after the one before it ({times[-1]} s); "
                "time codes must be in increasing order."
            )
        if duration is not None and t > duration:
            raise InvalidEmotionError(f"emotion time code {i} ({t} s) is past the end of the audio ({duration:.3f} s).")
        times.append(float(t))
        values.append(emotion_vector(key["emotion"]))
    return EmotionTrack(np.array(times), np.stack(values))


def _finite(value: float) -> bool:
    try:
        return math.isfinite(float(value))
    except OverflowError:  # an integer too large for a float
        return False
