"""The teacher rig: audio + timed words + timed phones → the 52 ARKit weights per frame.

It makes the training targets of the default model and is served as the ``procedural`` backend.

* Lower face (``lower_face``): Cohen–Massaro blending of per-phone visemes. Jaw opening follows vowel openness
  scaled by the loudness envelope; lips close over the jaw at bilabials and in pauses (ARKit's mouthClose is
  relative to jawOpen: mouthClose = jawOpen shuts the lips whatever the jaw does), with mouthPress at
  bilabials; the lip-opening shapes are withheld while the lips are shut; silences relax every mouth shape.
* Upper face (``upper_face``): word valence and prosodic emphasis drive brows, eyes, cheeks, smile and frown.
* Style (``styles``): gains and biases on both.

Blinks are not part of the output (they are not predictable from speech): see ``blinks.add_blinks``.
Frame i covers [i / fps, (i + 1) / fps) and is evaluated at its centre, as the audio features are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..audio import TARGET_RMS, Audio, frame_count, loudness_envelope
from ..errors import InvalidWordsError
from ..face.arkit import ARKIT_BLENDSHAPES
from ..words import Phone, Word
from .constraints import shut_lips
from .expressions import apply_emotion
from .lower_face import frame_times, lower_face
from .styles import TeacherStyle, resolve_style
from .upper_face import affect_tracks, upper_face_weights

# Jaw gain from loudness: sqrt of the envelope relative to a typical vowel peak (about +3 dB over the active
# speech level), floored so that quiet vowels still move the jaw and capped so that shouts do not overshoot.
VOWEL_PEAK_RATIO = 1.4
LOUDNESS_FLOOR = 0.3
LOUDNESS_CAP = 1.15
# The RMS envelope flickers from pitch period to period; the jaw is slower than that.
LOUDNESS_SMOOTH_S = 0.02
# Without phones, stretches at least this loud (dB re active speech level) and this long are taken as speech.
FALLBACK_SPEECH_DB = -15.0
FALLBACK_MIN_S = 0.06

_INDEX = {name: i for i, name in enumerate(ARKIT_BLENDSHAPES)}


def teacher_weights(
    audio: Audio,
    words: Sequence[Word],
    phones: Sequence[Phone],
    fps: float = 25.0,
    style: str | TeacherStyle = "neutral",
    emotion: np.ndarray | None = None,
) -> np.ndarray:
    """T × 52 float32 ARKit weights in [0, 1] (``ARKIT_BLENDSHAPES`` order), T = frame_count(audio.duration, fps).

    ``phones`` (ARPAbet, stress digits allowed) drive the mouth; ``words`` drive affect and emphasis. Either may
    be empty: without phones the mouth follows loudness alone (an open-vowel shape on loud stretches).
    ``emotion`` (T × 10, ``emotion.EMOTIONS``, 0–1; None: neutral) adds each emotion's expression
    (``expressions.apply_emotion``), the speech's lip closures kept.
    Raises InvalidWordsError for words or phones with non-finite or reversed times, UnknownStyleError for an
    unknown style and ValueError for a non-positive fps.
    """
    st = resolve_style(style)
    n_frames = frame_count(audio.duration, fps)
    words = _checked(words, Word, "words")
    phones = _checked(phones, Phone, "phones")
    times = frame_times(n_frames, fps)
    envelope = loudness_envelope(audio, fps, window_s=0.04).astype(np.float64)
    level_db = 20.0 * np.log10(np.maximum(envelope, 1e-7) / TARGET_RMS)
    if not phones:
        phones = loudness_phones(level_db, fps)

    out = np.zeros((n_frames, len(ARKIT_BLENDSHAPES)), dtype=np.float64)
    _lower(out, phones, audio.duration, fps, st, envelope)
    _upper(out, audio, words, phones, times, level_db, fps, st)
    weights = np.clip(out, 0.0, 1.0).astype(np.float32)
    return weights if emotion is None else apply_emotion(weights, ARKIT_BLENDSHAPES, emotion)


def loudness_gain(envelope: np.ndarray) -> np.ndarray:
    """Per-frame factor on jaw opening (and lower-lip drop) from the normalised RMS envelope."""
    g = np.clip(np.sqrt(np.maximum(envelope, 0.0) / (VOWEL_PEAK_RATIO * TARGET_RMS)), 0.0, LOUDNESS_CAP)
    return LOUDNESS_FLOOR + (1.0 - LOUDNESS_FLOOR) * g


def loudness_phones(level_db: np.ndarray, fps: float) -> list[Phone]:
    """Stand-in phones for audio without phones: an open vowel over each loud stretch."""
    loud = np.concatenate([[False], level_db > FALLBACK_SPEECH_DB, [False]])
    edges = np.flatnonzero(np.diff(loud.astype(np.int8)))
    phones = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if (b - a) / fps >= FALLBACK_MIN_S:
            phones.append(Phone("AH", a / fps, b / fps, -1))
    return phones


def _lower(out: np.ndarray, phones: list[Phone], duration: float, fps: float, st: TeacherStyle,
           envelope: np.ndarray) -> None:  # fmt: skip
    lf = lower_face(phones, duration, fps, st.coarticulation)
    ch = lf.channels
    gain = gaussian_filter1d(loudness_gain(envelope), sigma=LOUDNESS_SMOOTH_S * fps, mode="nearest")
    shut = lf.closure
    art, tension = st.articulation, st.lip_tension
    jaw = np.clip(ch["jaw"] * st.jaw_range * gain, 0.0, 1.0)
    _set(out, "jawOpen", jaw)
    _set(out, "jawForward", ch["jawForward"])
    _set(out, "tongueOut", ch["tongueOut"])
    _set(out, "mouthFunnel", ch["funnel"] * art * (1.0 - 0.3 * tension))
    _set(out, "mouthPucker", ch["pucker"] * art * (1.0 - 0.2 * tension))
    _set_pair(out, "mouthStretch", ch["stretch"] * art * (1.0 + 0.6 * tension))
    _set_pair(out, "mouthSmile", ch["smile"] * art)
    _set_pair(out, "mouthLowerDown", ch["lowerDown"] * art * (1.0 - 0.5 * tension) * gain)
    _set_pair(out, "mouthUpperUp", ch["upperUp"] * art * (1.0 - 0.3 * tension))
    _set(out, "mouthRollLower", ch["rollLower"] * art)
    _set(out, "mouthRollUpper", ch["rollUpper"] * art)
    _set(out, "mouthShrugLower", ch["shrugLower"] * art)
    _set(out, "mouthShrugUpper", ch["shrugUpper"] * art)
    _set_pair(out, "mouthPress", lf.bilabial * (0.15 + 0.5 * tension))
    # mouthClose = shut × jawOpen (never above it), the lip-opening shapes withheld: the constraint's own closure
    shut_lips(out, _INDEX, shut)


def _upper(out: np.ndarray, audio: Audio, words: list[Word], phones: list[Phone], times: np.ndarray,
           level_db: np.ndarray, fps: float, st: TeacherStyle) -> None:  # fmt: skip
    affect = affect_tracks(audio, words, phones, times, level_db, fps)
    shapes = upper_face_weights(affect, st.brow_activity, st.expressivity, st.smile_bias, st.brow_bias)
    for base, values in shapes.items():
        if base in _INDEX:
            out[:, _INDEX[base]] += values
        else:
            _add_pair(out, base, values)


def _set(out: np.ndarray, name: str, values: np.ndarray) -> None:
    out[:, _INDEX[name]] = values


def _set_pair(out: np.ndarray, base: str, values: np.ndarray) -> None:
    out[:, _INDEX[base + "Left"]] = values
    out[:, _INDEX[base + "Right"]] = values


def _add_pair(out: np.ndarray, base: str, values: np.ndarray) -> None:
    out[:, _INDEX[base + "Left"]] += values
    out[:, _INDEX[base + "Right"]] += values


def _checked(items: Sequence, kind: type, what: str) -> list:
    """The items as a list, refusing other types and non-finite or reversed times (they would poison every frame)."""
    result = list(items or [])
    for i, item in enumerate(result):
        if not isinstance(item, kind):
            raise InvalidWordsError(f"{what}[{i}] must be a {kind.__name__}, got {type(item).__name__}.")
        if not (math.isfinite(item.start) and math.isfinite(item.end)):
            raise InvalidWordsError(f"{what}[{i}] has a start or end that is not a finite number of seconds.")
        if item.end < item.start:
            raise InvalidWordsError(
                f"{what}[{i}] ends ({item.end} s) before it starts ({item.start} s); times are in seconds."
            )
    return result
