"""Emotions as facial expressions: FACS action units per emotion, as ARKit channel offsets over the speech.

Each of Audio2Face-3D's ten emotions is a prototypical expression from the FACS literature (Ekman and Friesen's
EMFACS prototypes for the six basic emotions; Prkachin and Solomon's pain expression; the rest composed from the
same action units), written as offsets on the ARKit channels that carry those units. ``apply_emotion`` adds
them, scaled by a per-frame emotion vector, to speech weights without undoing the speech: wherever the lips
are shut in the speech (bilabials, pauses) they stay shut, whatever the emotion does to the jaw or lips.

The one table (``EXPRESSIONS``) is what the teacher renders, what the network learns (training adds it to its
targets for a sampled emotion track, ``training.emotion_targets``), and what docs/emotion.md documents.
(``docs/emotion.md`` prints the table from it; a test keeps the two in step.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..emotion import EMOTIONS
from ..face.arkit import ARKIT_BLENDSHAPES
from .constraints import LIP_OPENERS


@dataclass(frozen=True)
class Expression:
    """One emotion's face: the action units it is made of, its ARKit offsets at full strength (a ``*`` name is
    both sides) and its signature: the upper-face and lip-corner channels that tell it apart (not the jaw or
    lip opening, which speech moves all the time)."""

    action_units: str
    channels: Mapping[str, float]
    signature: tuple[str, ...]


EXPRESSIONS: dict[str, Expression] = {
    "amazement": Expression(  # surprise
        "AU1 inner brow raise, AU2 outer brow raise, AU5 upper lid raise (AU26 jaw drop left to the speech)",
        {"browInnerUp": 0.45, "browOuterUp*": 0.75, "eyeWide*": 0.55},
        ("browInnerUp", "browOuterUp*", "eyeWide*"),
    ),
    "anger": Expression(
        "AU4 brow lowerer, AU5/AU7 lid raise and tighten, AU23 lip tightener (AU24 press), AU9 slight",
        {"browDown*": 0.7, "eyeSquint*": 0.45, "mouthPress*": 0.5, "noseSneer*": 0.2, "mouthRollUpper": 0.1},
        ("browDown*", "eyeSquint*", "mouthPress*"),
    ),
    "cheekiness": Expression(  # a playful, one-sided smirk
        "AU12 lip corner pull (left, unilateral), AU6 cheek raise (left), AU2 outer brow raise (left), AU14 dimple",
        {
            "mouthSmileLeft": 0.55,
            "mouthSmileRight": 0.12,
            "cheekSquintLeft": 0.35,
            "browOuterUpLeft": 0.45,
            "mouthDimpleLeft": 0.3,
            "eyeSquintLeft": 0.2,
            "mouthLeft": 0.12,
        },
        ("mouthSmileLeft", "cheekSquintLeft", "browOuterUpLeft", "mouthDimpleLeft"),
    ),  # fmt: skip
    "disgust": Expression(
        "AU9 nose wrinkle, AU10 upper lip raise, AU4 brow lowerer, AU15 lip corner depress",
        {"noseSneer*": 0.7, "mouthUpperUp*": 0.35, "browDown*": 0.3, "mouthFrown*": 0.25, "cheekSquint*": 0.25},
        ("noseSneer*", "browDown*", "mouthFrown*", "cheekSquint*"),
    ),
    "fear": Expression(
        "AU1 inner brow raise, AU2 outer brow raise, AU4 brow lowerer, AU5 upper lid raise, AU20 lip stretch",
        {"browInnerUp": 0.75, "browOuterUp*": 0.15, "browDown*": 0.35, "eyeWide*": 0.6, "mouthStretch*": 0.55},
        ("browInnerUp", "eyeWide*", "mouthStretch*"),
    ),
    "grief": Expression(  # sadness near tears
        "AU1 inner brow raise, AU4 brow lowerer, AU6/AU7 cheek raise and lid tighten, AU15 lip corner depress, AU17 chin raise, AU20 lip stretch",
        {
            "browInnerUp": 0.7,
            "browDown*": 0.45,
            "cheekSquint*": 0.45,
            "eyeSquint*": 0.45,
            "mouthFrown*": 0.55,
            "mouthShrugLower": 0.5,
            "mouthStretch*": 0.25,
        },
        ("browInnerUp", "cheekSquint*", "mouthFrown*", "mouthShrugLower"),
    ),  # fmt: skip
    "joy": Expression(  # the Duchenne smile
        "AU6 cheek raise, AU12 lip corner pull, AU25 lips part",
        {"cheekSquint*": 0.6, "mouthSmile*": 0.7, "eyeSquint*": 0.3, "mouthDimple*": 0.2},
        ("cheekSquint*", "mouthSmile*"),
    ),
    "outofbreath": Expression(  # breathless effort
        "AU38 nostril dilate, AU1 inner brow raise, AU43 eyes half shut, AU34 cheek puff (AU25, AU26 left to the speech)",
        {"noseSneer*": 0.35, "browInnerUp": 0.3, "eyeBlink*": 0.2, "cheekPuff": 0.2},  # fmt: skip
        ("noseSneer*", "browInnerUp", "eyeBlink*", "cheekPuff"),
    ),  # fmt: skip
    "pain": Expression(  # Prkachin and Solomon's pain expression
        "AU4 brow lowerer, AU6/AU7 orbit tightening, AU9/AU10 levator contraction, AU20 lip stretch, AU43 eyes shut",
        {
            "browDown*": 0.6,
            "cheekSquint*": 0.5,
            "eyeSquint*": 0.65,
            "noseSneer*": 0.45,
            "mouthUpperUp*": 0.2,
            "mouthStretch*": 0.35,
            "eyeBlink*": 0.25,
        },
        ("browDown*", "eyeSquint*", "noseSneer*", "mouthStretch*"),
    ),  # fmt: skip
    "sadness": Expression(
        "AU1 inner brow raise, AU4 brow lowerer, AU15 lip corner depress, gaze down",
        {"browInnerUp": 0.6, "browDown*": 0.1, "mouthFrown*": 0.45, "eyeLookDown*": 0.4, "mouthShrugLower": 0.1},
        ("browInnerUp", "mouthFrown*", "eyeLookDown*"),
    ),
}
assert tuple(EXPRESSIONS) == EMOTIONS


def expand(name: str) -> tuple[str, ...]:
    """A table name as ARKit names: ``mouthSmile*`` is both sides."""
    return (name[:-1] + "Left", name[:-1] + "Right") if name.endswith("*") else (name,)


def expression_matrix(names: Sequence[str] = ARKIT_BLENDSHAPES) -> np.ndarray:
    """10 × K: each emotion's offsets on the channels ``names`` (missing channels are left out)."""
    return _matrix(tuple(names))


def signature_channels(emotion: str, names: Sequence[str] = ARKIT_BLENDSHAPES) -> list[int]:
    """Column indices in ``names`` of an emotion's signature channels."""
    index = {n: i for i, n in enumerate(names)}
    return [index[n] for s in EXPRESSIONS[emotion].signature for n in expand(s) if n in index]


@lru_cache(maxsize=8)
def _matrix(names: tuple[str, ...]) -> np.ndarray:
    index = {n: i for i, n in enumerate(names)}
    out = np.zeros((len(EMOTIONS), len(names)))
    for e, emotion in enumerate(EMOTIONS):
        for name, weight in EXPRESSIONS[emotion].channels.items():
            for channel in expand(name):
                if channel in index:
                    out[e, index[channel]] = weight
    out.setflags(write=False)
    return out


# A frame whose jaw is this nearly shut has its lips together whatever mouthClose says (a pause at rest).
REST_JAW = 0.02


def lips_shut(weights: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(T,) 0–1: how far each frame's lips are shut in ARKit's terms (mouthClose as a share of jawOpen)."""
    index = {n: i for i, n in enumerate(names)}
    jaw = weights[:, index["jawOpen"]].astype(np.float64)
    close = weights[:, index["mouthClose"]].astype(np.float64)
    share = np.clip(close / np.maximum(jaw, 1e-6), 0.0, 1.0)
    return np.where(jaw < REST_JAW, 1.0, share)


def apply_emotion(weights: np.ndarray, names: Sequence[str], emotion: np.ndarray) -> np.ndarray:
    """Speech weights (T × K, ARKit-named columns, 0–1) with the expression of ``emotion`` (T × 10) added.

    The lips keep the speech's closures: on a frame whose lips are shut by a share s, the emotion's jaw opening
    is followed by mouthClose (× s) and its lip-parting shapes are scaled by 1 − s. Weights stay in [0, 1].
    Weights without ``jawOpen`` and ``mouthClose`` (another rig) get the offsets with no closure kept.
    """
    if emotion.shape != (weights.shape[0], len(EMOTIONS)):
        raise ValueError(f"emotion must be {weights.shape[0]} × {len(EMOTIONS)}, got {emotion.shape}")
    offsets = emotion.astype(np.float64) @ expression_matrix(names)  # T × K
    out = weights.astype(np.float64) + offsets
    index = {n: i for i, n in enumerate(names)}
    if "jawOpen" in index and "mouthClose" in index:
        shut = lips_shut(weights, names)
        for name in LIP_OPENERS:
            if name in index:
                i = index[name]
                out[:, i] = weights[:, i] + offsets[:, i] * (1.0 - shut)
        jaw, close = index["jawOpen"], index["mouthClose"]
        out[:, close] = weights[:, close] + offsets[:, jaw] * shut
        out = np.clip(out, 0.0, 1.0)
        out[:, close] = np.minimum(out[:, close], out[:, jaw])
    return np.clip(out, 0.0, 1.0).astype(weights.dtype, copy=False)
