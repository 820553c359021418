"""``emotion=auto``: an emotion per phrase, read from the voice (arousal) and the words (valence).

The voice gives arousal, the words valence (Russell's circumplex): for each intonational phrase (words split at
pauses, as the teacher's emphasis is) four cues of vocal arousal, each as a z-score against read speech
(``VOICE_NORMS``: medians and spreads over the phrases of the real corpus's read clips, measured by
``benchmarks/emotion_calibration.py``):

* pitch range: the 10th to 90th percentile of the phrase's f0 in semitones (YIN, as the teacher measures it);
* loudness range: the 10th to 90th percentile of its level in dB while speaking;
* vocal effort: how much of the voiced spectrum lies above 1 kHz (dB, from the request's own mel), since a
  raised voice tilts the spectrum up whatever the recording level;
* rate: vowels per second (only where there are phones).

Valence is the mean VADER rating of the phrase's words (the lexicon the teacher reads). Aroused speech becomes
joy (positive words), anger (negative) or amazement (neither), with fear where the pitch range leads over the
effort; calm speech becomes sadness, stronger with negative words. Weights are capped at ``MAX_WEIGHT``, and
below ``DEAD_ZONE`` of arousal and valence a phrase stays neutral: auto mode colours speech, it does not act it.
The phrases become time codes at their middles (held before the first and after the last), so the caller sees
in the response what was chosen and can send it back changed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .audio import TARGET_RMS, Audio, loudness_envelope, mel_centres
from .emotion import EMOTIONS, N_EMOTIONS, EmotionTrack
from .teacher.pitch import yin
from .teacher.upper_face import F0_MAX, F0_MIN, MAX_SEMITONES, PHRASE_PAUSE_S, word_valences
from .teacher.visemes import VOICED, normalise_phone
from .words import Phone, Word

# Read-speech norms of the four cues (median, robust spread), from benchmarks/emotion_calibration.py.
VOICE_NORMS: dict[str, tuple[float, float]] = {
    "pitch_range": (7.5, 3.1),  # semitones
    "loudness_range": (20.6, 3.9),  # dB
    "effort": (-17.6, 5.3),  # dB of the voiced spectrum above 1 kHz against below
    "rate": (4.5, 0.83),  # vowels per second
}
CUE_WEIGHTS: dict[str, float] = {"pitch_range": 0.3, "loudness_range": 0.2, "effort": 0.35, "rate": 0.15}
AROUSAL_SCALE = 1.5  # z-units of the weighted cues that make arousal ±0.76 (tanh)
DEAD_ZONE = 0.15  # |arousal| and |valence| below this leave a phrase neutral
MAX_WEIGHT = 0.8  # the most auto mode gives any emotion
CALM_SHARE = 0.6  # low arousal reads as sadness at this share of its strength (calm is not grief)
EFFORT_SPLIT_HZ = 1000.0
FPS = 50.0  # cue frames per second (20 ms: pitch and loudness ranges need no finer)


def infer_emotion(audio: Audio, words: Sequence[Word], phones: Sequence[Phone],
                  mel: np.ndarray | None = None, mel_fps: float = 25.0) -> EmotionTrack:  # fmt: skip
    """The emotion track auto mode reads from a clip (``mel``: the request's T × M dB mel, for vocal effort)."""
    spans = phrase_spans(words, audio.duration)
    if not spans:
        return EmotionTrack.neutral()
    voice = voice_cues(audio, phones, spans, mel, mel_fps)
    valence = phrase_valences(words, spans)
    times = np.array([(a + b) / 2 for a, b in spans])
    values = np.stack([emotion_for(arousal_of(cues), v, _z(cues, "pitch_range") > _z(cues, "effort"))
                       for cues, v in zip(voice, valence, strict=True)])  # fmt: skip
    return EmotionTrack(times, values)


def phrase_spans(words: Sequence[Word], duration: float) -> list[tuple[float, float]]:
    """(start, end) of each phrase: words split at pauses of ``PHRASE_PAUSE_S``; no words: the whole clip."""
    if not words:
        return [(0.0, duration)] if duration > 0 else []
    spans = [[words[0].start, words[0].end]]
    for w in words[1:]:
        if w.start - spans[-1][1] >= PHRASE_PAUSE_S:
            spans.append([w.start, w.end])
        else:
            spans[-1][1] = max(spans[-1][1], w.end)
    return [(float(a), float(b)) for a, b in spans if b > a]


def phrase_valences(words: Sequence[Word], spans: Sequence[tuple[float, float]]) -> np.ndarray:
    """Mean word valence (−1..1, VADER) of each phrase; 0 without words."""
    if not words:
        return np.zeros(len(spans))
    valence = word_valences(words)
    mids = np.array([(w.start + w.end) / 2 for w in words])
    out = np.zeros(len(spans))
    for i, (a, b) in enumerate(spans):
        inside = (mids >= a) & (mids <= b)
        rated = valence[inside][valence[inside] != 0]
        out[i] = float(rated.mean()) if rated.size else 0.0
    return out


def voice_cues(audio: Audio, phones: Sequence[Phone], spans: Sequence[tuple[float, float]],
               mel: np.ndarray | None, mel_fps: float) -> list[dict[str, float]]:  # fmt: skip
    """The arousal cues of each phrase (NaN where a cue cannot be measured, e.g. rate without phones)."""
    n = max(1, int(round(audio.duration * FPS)))
    times = (np.arange(n) + 0.5) / FPS
    level = 20.0 * np.log10(np.maximum(loudness_envelope(audio, FPS, window_s=0.04), 1e-7) / TARGET_RMS)
    pitch = semitones(audio, phones, times, level)
    if mel is not None:
        power = 10.0 ** (mel.astype(np.float64) / 10.0)  # the mel is in dB
        effort = _effort(power)
        effort_mid = (np.arange(len(effort)) + 0.5) / mel_fps
        effort = np.where(_loud_frames(power), effort, np.nan)
    vowels = np.array([(p.start + p.end) / 2 for p in phones if p.phone[:1] in "AEIOU"])
    out = []
    for a, b in spans:
        inside = (times >= a) & (times < b)
        speaking = inside & (level > -30.0)
        voiced = pitch[inside][np.isfinite(pitch[inside])]
        cues = {
            "pitch_range": _spread(voiced) if voiced.size >= 10 else np.nan,
            "loudness_range": _spread(level[speaking]) if speaking.sum() >= 10 else np.nan,
            "effort": np.nan,
            "rate": float(((vowels >= a) & (vowels < b)).sum() / (b - a)) if vowels.size and b - a > 0.3 else np.nan,
        }
        if mel is not None:
            sel = effort[(effort_mid >= a) & (effort_mid < b)]
            sel = sel[np.isfinite(sel)]
            cues["effort"] = float(np.median(sel)) if sel.size >= 3 else np.nan
        out.append(cues)
    return out


def semitones(audio: Audio, phones: Sequence[Phone], times: np.ndarray, level_db: np.ndarray) -> np.ndarray:
    """f0 at each cue frame (``FPS``) in semitones from the clip's median; NaN where unvoiced or an octave error.

    The teacher's YIN and its settings (``upper_face``), one pitch frame per cue frame (so no pooling): voiced
    where loud and, given phones, inside a voiced phone."""
    sr = int(audio.sample_rate)
    frame_length = 1 << int(np.ceil(np.log2(2.5 * sr / F0_MIN)))
    out = np.full(len(times), np.nan)
    if len(audio.samples) < frame_length:
        return out
    f0 = yin(audio.samples, fmin=F0_MIN, fmax=F0_MAX, sr=sr, frame_length=frame_length,
             hop_length=max(1, round(sr / FPS)), center=True)[: len(times)]  # fmt: skip
    voiced = level_db[: len(f0)] > -30.0
    if phones:
        inside = np.zeros(len(f0), dtype=bool)
        for p in phones:
            if normalise_phone(p.phone) in VOICED:
                inside |= (times[: len(f0)] >= p.start) & (times[: len(f0)] < p.end)
        voiced &= inside
    if voiced.sum() < 3:
        return out
    st = 12.0 * np.log2(f0 / np.median(f0[voiced]))
    voiced &= np.abs(st) <= MAX_SEMITONES
    out[: len(f0)] = np.where(voiced, st, np.nan)
    return out


def arousal_of(cues: dict[str, float]) -> float:
    """−1..1: the weighted z-scores of the cues that could be measured, squashed."""
    total, weight = 0.0, 0.0
    for name, value in cues.items():
        if np.isfinite(value):
            median, spread = VOICE_NORMS[name]
            total += CUE_WEIGHTS[name] * (value - median) / spread
            weight += CUE_WEIGHTS[name]
    return float(np.tanh(total / weight / AROUSAL_SCALE)) if weight else 0.0


def emotion_for(arousal: float, valence: float, pitch_led: bool = False) -> np.ndarray:
    """A 10-vector from arousal and valence (both −1..1): the circumplex read described in the module docstring."""
    vec = np.zeros(N_EMOTIONS)
    idx = {n: i for i, n in enumerate(EMOTIONS)}
    a, v = float(arousal), float(valence)
    if abs(a) < DEAD_ZONE and abs(v) < DEAD_ZONE:
        return vec
    if a >= DEAD_ZONE:
        if v > DEAD_ZONE:
            vec[idx["joy"]] = a + v
        elif v < -DEAD_ZONE:
            vec[idx["fear" if pitch_led else "anger"]] = a - v
        else:
            vec[idx["amazement"]] = 0.6 * a
            vec[idx["joy"]] = 0.4 * a
    elif a <= -DEAD_ZONE:
        vec[idx["sadness"]] = CALM_SHARE * (-a) + max(0.0, -v)
    elif v > DEAD_ZONE:
        vec[idx["joy"]] = 0.7 * v
    else:
        vec[idx["sadness"]] = 0.7 * -v
    return np.clip(vec, 0.0, MAX_WEIGHT)


def _z(cues: dict[str, float], name: str) -> float:
    median, spread = VOICE_NORMS[name]
    value = cues.get(name, np.nan)
    return float((value - median) / spread) if np.isfinite(value) else 0.0


def _spread(x: np.ndarray) -> float:
    lo, hi = np.percentile(x, [10, 90])
    return float(hi - lo)


def _effort(power: np.ndarray) -> np.ndarray:
    """Per frame of mel power (T × M): mean power above EFFORT_SPLIT_HZ against below, in dB."""
    centres = mel_centres(power.shape[1])
    high = centres >= EFFORT_SPLIT_HZ
    low = (centres >= 100.0) & ~high
    return 10.0 * np.log10(power[:, high].mean(axis=1) + 1e-10) - 10.0 * np.log10(power[:, low].mean(axis=1) + 1e-10)


def _loud_frames(power: np.ndarray) -> np.ndarray:
    """Frames of mel power within 20 dB of the clip's loudest tenth (speech, not the pauses between)."""
    energy = 10.0 * np.log10(power.sum(axis=1) + 1e-10)
    return energy > np.percentile(energy, 90) - 20.0
