"""Upper face and affect from text and prosody: brows, eyes, cheeks, smile and frown.

Two sources, both turned into smooth envelopes (onset before the cause, slower decay after it):

* **Valence per word** from the VADER sentiment lexicon (bundled by vaderSentiment): a word's mean rating
  (−4..4) scaled to −1..1, flipped and damped after a negation within the three words before it, and
  strengthened after a booster ("very", "extremely"), as VADER itself does. Positive words raise a smile
  with cheek and eye squint (a Duchenne smile), negative ones a frown with lowered brows when aroused and
  raised inner brows when not (anger vs. sadness). Each word's effect decays in two stages, so an emotional
  word leaves a faint lingering mood.
* **Prosodic emphasis**: words whose pitch (YIN, in semitones above the speaker's median) and loudness peak
  stand out from the clip's other words, with a bonus for content words, raise the brows (inner and outer)
  and widen the eyes a little at the peak; brows also follow rising pitch a little throughout.

Arousal (how strongly negative affect turns into anger rather than sadness, and how wide the eyes get) comes
from the slow loudness level and the affective words.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..audio import Audio
from ..words import Phone, Word
from .pitch import yin
from .visemes import VOICED, normalise_phone

# Pitch analysis: YIN on 10 ms hops; speech f0 lies in 65-400 Hz for nearly all adult and child voices.
F0_MIN, F0_MAX = 65.0, 400.0
PITCH_HOP_S = 0.01
# Voiced frames this far from the median are octave errors of the tracker, not intonation.
MAX_SEMITONES = 10.0
# Envelopes (seconds): affect builds up before the word and fades slowly after it; emphasis is quicker.
VALENCE_ATTACK, VALENCE_DECAY, MOOD_DECAY, MOOD_SHARE = 0.25, 0.8, 4.0, 0.35
EMPHASIS_ATTACK, EMPHASIS_DECAY = 0.15, 0.35
# A word is emphasised when its prominence score (robust z-units) passes this; events closer than the spacing
# are merged into the stronger one (brows do not flick at syllable rate).
EMPHASIS_THRESHOLD = 0.6
EMPHASIS_MIN_SPACING_S = 0.35
# A pause this long between words ends an intonational phrase.
PHRASE_PAUSE_S = 0.25

FUNCTION_WORDS: frozenset[str] = frozenset(
    """a an the and or but if of to in on at by for with from as is am are was were be been being it its this
    that these those he she they we you i me him her them us my your his our their there here then than so
    not no do does did have has had will would shall should can could may might must just up out into over
    about what which who whom whose when where why how all any some each such very too also only own same
    mister missus miss""".split()
)  # fmt: skip


@dataclass(frozen=True)
class Affect:
    """Per-frame tracks in [0, 1]: positive and negative affect, emphasis, pitch rise and arousal."""

    positive: np.ndarray
    negative: np.ndarray
    emphasis: np.ndarray
    pitch_rise: np.ndarray
    arousal: np.ndarray


# ---------------------------------------------------------------- text: valence


@lru_cache(maxsize=1)
def _vader():
    from vaderSentiment import vaderSentiment as vs

    return vs, vs.SentimentIntensityAnalyzer().lexicon


_TOKEN = re.compile(r"[^a-z']+")


def _token(word: str) -> str:
    return _TOKEN.sub("", word.lower()).strip("'")


def word_valences(words: Sequence[Word]) -> np.ndarray:
    """Valence of each word in −1..1 from the VADER lexicon, with VADER's negation and booster rules."""
    vs, lexicon = _vader()
    tokens = [_token(w.word) for w in words]
    out = np.zeros(len(tokens))
    for i, tok in enumerate(tokens):
        score = lexicon.get(tok, 0.0)
        if score == 0.0:
            continue
        prev = tokens[max(0, i - 3) : i]
        if prev and prev[-1] in vs.BOOSTER_DICT:  # boosters push away from 0, dampeners towards it
            score += np.sign(score) * vs.BOOSTER_DICT[prev[-1]]
        if prev and vs.negated(prev):
            score *= vs.N_SCALAR
        out[i] = np.clip(score / 4.0, -1.0, 1.0)
    return out


# ---------------------------------------------------------------- audio: pitch and prominence


def pitch_semitones(
    audio: Audio, phones: Sequence[Phone], times: np.ndarray, level_db: np.ndarray, fps: float
) -> np.ndarray:
    """Pitch at each frame time in semitones relative to the clip's median voiced f0; NaN where unvoiced.

    YIN has no voicing decision, so frames count as voiced inside voiced phones (or, without phones, where
    the frame is within 20 dB of the active speech level) and where the tracked f0 is not an octave error.
    """
    sr = int(audio.sample_rate)
    hop = max(1, round(PITCH_HOP_S * sr))
    frame_length = 1 << int(np.ceil(np.log2(2.5 * sr / F0_MIN)))
    x = audio.samples
    if len(x) < frame_length:
        return np.full(len(times), np.nan)
    f0 = yin(x, fmin=F0_MIN, fmax=F0_MAX, sr=sr, frame_length=frame_length, hop_length=hop, center=True)
    f0_times = np.arange(len(f0)) * hop / sr
    owner = np.clip(np.floor(f0_times * fps).astype(np.int64), 0, len(times) - 1)  # animation frame of each
    voiced = _voiced_frames(phones, times, level_db)[owner] & np.isfinite(f0)
    if voiced.sum() < 3:
        return np.full(len(times), np.nan)
    st = 12.0 * np.log2(f0 / np.median(f0[voiced]))
    voiced &= np.abs(st) <= MAX_SEMITONES
    # Each animation frame takes the median of the voiced pitch frames in its interval.
    out = np.full(len(times), np.nan)
    keep = np.flatnonzero(voiced)  # owner is non-decreasing, so each frame's pitch frames are contiguous here
    frames, first = np.unique(owner[keep], return_index=True)
    for i, chunk in zip(frames, np.split(st[keep], first[1:]), strict=True):
        out[i] = float(np.median(chunk))
    return out


def _voiced_frames(phones: Sequence[Phone], times: np.ndarray, level_db: np.ndarray) -> np.ndarray:
    loud = level_db > -20.0
    if not phones:
        return loud
    voiced = np.zeros(len(times), dtype=bool)
    for p in phones:
        if normalise_phone(p.phone) in VOICED:
            voiced |= (times >= p.start) & (times < p.end)
    return voiced & (level_db > -30.0)


def _robust_z(x: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x)
    if ok.sum() < 4:
        return np.where(ok, 0.0, np.nan)
    med = np.median(x[ok])
    mad = 1.4826 * np.median(np.abs(x[ok] - med))
    return (x - med) / max(mad, 1e-6)


def word_prominence(
    words: Sequence[Word], phones: Sequence[Phone], times: np.ndarray, level_db: np.ndarray, pitch: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Prominence score of each word and the time of its peak.

    The score mixes the word's loudness peak, pitch peak and duration per phone, each as a robust z-score
    against the clip's other words (so it does not depend on the speaker's voice or level), plus a bonus for
    content words, which carry stress in English.
    """
    n = len(words)
    energy = np.full(n, np.nan)
    peak_pitch = np.full(n, np.nan)
    per_phone = np.full(n, np.nan)
    peak_time = np.array([0.5 * (w.start + w.end) for w in words])
    counts = np.zeros(n)
    for p in phones:
        if 0 <= p.word_index < n:
            counts[p.word_index] += 1
    for i, w in enumerate(words):
        inside = (times >= w.start) & (times < w.end)
        if not inside.any():
            continue
        idx = np.flatnonzero(inside)
        energy[i] = level_db[idx].max()
        per_phone[i] = (w.end - w.start) / max(counts[i], 1.0)
        p = pitch[idx]
        if np.isfinite(p).any():
            peak_pitch[i] = np.nanmax(p)
            peak_time[i] = times[idx[int(np.nanargmax(p))]]
        else:
            peak_time[i] = times[idx[int(np.argmax(level_db[idx]))]]
    if n >= 4:
        z_e, z_p, z_d = _robust_z(energy), _robust_z(peak_pitch), _robust_z(per_phone)
    else:  # too few words to compare: absolute scales (6 dB over the active level, 3 semitones over the median)
        z_e, z_p, z_d = energy / 6.0, peak_pitch / 3.0, np.zeros(n)
    content = np.array([_token(w.word) not in FUNCTION_WORDS for w in words])
    score = 0.5 * np.nan_to_num(z_e) + 0.6 * np.nan_to_num(z_p) + 0.25 * np.nan_to_num(np.clip(z_d, -2, 2))
    score = score + np.where(content, 0.3, -0.8)
    score[~np.isfinite(energy)] = -np.inf
    return score, peak_time


def phrase_ids(words: Sequence[Word], min_pause: float = PHRASE_PAUSE_S) -> np.ndarray:
    """Index of the intonational phrase of each word: a new phrase starts after a pause of ``min_pause``."""
    ids = np.zeros(len(words), dtype=np.int64)
    for i in range(1, len(words)):
        ids[i] = ids[i - 1] + (words[i].start - words[i - 1].end >= min_pause)
    return ids


def emphasis_events(
    score: np.ndarray, peak_time: np.ndarray, phrases: np.ndarray | None = None
) -> list[tuple[float, float]]:
    """(time, amplitude) of emphasised words, the stronger kept when two are closer than the minimum spacing.

    Words above EMPHASIS_THRESHOLD are emphasised, and so is the most prominent word of every phrase (each
    intonational phrase carries a nuclear accent, however flat the clip is overall).
    """
    phrases = np.zeros(len(score), dtype=np.int64) if phrases is None else phrases
    nuclear = {int(max(np.flatnonzero(phrases == ph), key=lambda i: score[i])) for ph in np.unique(phrases)}
    chosen: list[tuple[float, float]] = []
    for i in np.argsort(-score, kind="stable"):
        if not np.isfinite(score[i]) or not (score[i] > EMPHASIS_THRESHOLD or i in nuclear):
            continue
        t = float(peak_time[i])
        if all(abs(t - c) >= EMPHASIS_MIN_SPACING_S for c, _ in chosen):
            chosen.append((t, float(np.clip(0.5 + 0.25 * (score[i] - EMPHASIS_THRESHOLD), 0.5, 1.0))))
    return sorted(chosen)


# ---------------------------------------------------------------- envelopes and tracks


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def envelope(times: np.ndarray, start: float, end: float, attack: float, decay: float, linger: float = 0.0,
             linger_decay: float = 1.0) -> np.ndarray:  # fmt: skip
    """0 → 1 over ``attack`` before ``start``, 1 until ``end``, then exp decay (plus an optional slow ``linger`` share)."""
    rise = _smoothstep((times - (start - attack)) / max(attack, 1e-6))
    after = np.maximum(times - end, 0.0)
    fall = (1.0 - linger) * np.exp(-after / decay) + linger * np.exp(-after / linger_decay)
    return np.where(times <= end, rise, fall)


def _union(envs: list[np.ndarray], n: int) -> np.ndarray:
    """Probabilistic OR: overlapping events add up without exceeding 1."""
    out = np.ones(n)
    for e in envs:
        out *= 1.0 - np.clip(e, 0.0, 1.0)
    return 1.0 - out


def affect_tracks(
    audio: Audio, words: Sequence[Word], phones: Sequence[Phone], times: np.ndarray, level_db: np.ndarray, fps: float
) -> Affect:
    """Per-frame affect tracks from the words' valence and the audio's prosody."""
    from scipy.ndimage import gaussian_filter1d  # here: auto emotion reads this module's lexicon without scipy.ndimage

    n = len(times)
    valence = word_valences(words) if words else np.zeros(0)
    pos_envs, neg_envs = [], []
    for w, v in zip(words, valence, strict=True):
        if v == 0.0:
            continue
        e = abs(v) * envelope(times, w.start, w.end, VALENCE_ATTACK, VALENCE_DECAY, MOOD_SHARE, MOOD_DECAY)
        (pos_envs if v > 0 else neg_envs).append(e)
    positive, negative = _union(pos_envs, n), _union(neg_envs, n)

    pitch = pitch_semitones(audio, phones, times, level_db, fps)
    emphasis = np.zeros(n)
    if words:
        score, peak_time = word_prominence(words, phones, times, level_db, pitch)
        events = [
            a * envelope(times, t, t, EMPHASIS_ATTACK, EMPHASIS_DECAY)
            for t, a in emphasis_events(score, peak_time, phrase_ids(words))
        ]
        emphasis = _union(events, n)
    rise = np.clip(np.nan_to_num(pitch, nan=0.0) / 6.0, 0.0, 1.0)
    rise = gaussian_filter1d(rise, sigma=max(0.08 * fps, 0.5), mode="nearest")
    # Slow loudness level (about 0.4 s), 0 at 20 dB under the active speech level, 1 at it.
    slow = gaussian_filter1d(np.clip((level_db + 20.0) / 20.0, 0.0, 1.0), sigma=max(0.4 * fps, 0.5), mode="nearest")
    arousal = np.clip(0.5 * slow + 0.6 * np.maximum(positive, negative) + 0.3 * emphasis, 0.0, 1.0)
    return Affect(positive, negative, emphasis, rise, arousal)


def upper_face_weights(
    affect: Affect, brow_activity: float, expressivity: float, smile_bias: float, brow_bias: float
) -> dict[str, np.ndarray]:
    """ARKit weights for affect and emphasis (brows, eyes, cheeks, nose, smile, frown, dimples), before clipping."""
    pos, neg, emph, rise, aro = affect.positive, affect.negative, affect.emphasis, affect.pitch_rise, affect.arousal
    smile_emotion = expressivity * 0.6 * pos
    smile = smile_emotion + max(smile_bias, 0.0)
    frown = expressivity * 0.5 * neg + max(-smile_bias, 0.0)
    inner_up = brow_activity * (0.45 * emph + 0.2 * rise) + expressivity * 0.45 * neg * (1.0 - aro) + max(brow_bias, 0)
    outer_up = brow_activity * (0.4 * emph + 0.15 * rise) + 0.6 * max(brow_bias, 0.0)
    brow_down = expressivity * 0.5 * neg * aro + max(-brow_bias, 0.0)
    out = {
        "mouthSmile": smile,
        "mouthFrown": frown,
        "mouthDimple": 0.2 * smile,
        "cheekSquint": 0.55 * smile_emotion + 0.3 * max(smile_bias, 0.0),
        "eyeSquint": 0.35 * smile_emotion + 0.15 * max(smile_bias, 0.0) + 0.3 * brow_down,
        "eyeWide": brow_activity * 0.3 * emph * aro,
        "browOuterUp": outer_up,
        "browDown": brow_down,
        "noseSneer": expressivity * 0.3 * neg * aro**2,
    }
    out["browInnerUp"] = inner_up
    return out
