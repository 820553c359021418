"""A stream's emotion: the config's from t = 0, emotion events from their time on, or auto mode read as it goes.

A stream's frames are final once sent, so its emotion can only change ahead of them:

* the config's emotion (any form ``emotion.parse_emotion`` takes) is the track from the stream's start;
* an event ``(time, mix, transition)`` keeps the track as it was before ``time`` and moves from its value there
  to ``mix`` over ``transition`` seconds, then holds it (``step``): a time code "from then on", as Audio2Face-3D's
  time-coded emotions are, rather than a key that the track would already be interpolating towards. Events come
  in increasing time; one whose time is already sent applies from the first frame not yet sent;
* ``auto``: offline auto mode reads each phrase with the whole clip in hand, which a stream never has. Here every
  ``AUTO_EVERY_S`` of audio the last ``AUTO_SPAN_S`` (its words and dictionary phones, its mel) go through the
  same ``emotion_auto.infer_emotion`` and the newest phrase's emotion becomes a step at the first unsent frame,
  held until the next read; the stream starts neutral. An event ends auto mode.

The track applied is reported (``info``), so sending it offline as ``emotion`` gives the streamed frames' emotion.
Pure state, no I/O: the gRPC server drives it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .audio import Audio
from .emotion import AUTO, EmotionSource, EmotionTrack, InvalidEmotionError, check_strength, emotion_vector
from .emotion import parse_emotion as parse
from .words import Phone, Word

DEFAULT_TRANSITION_S = 0.2  # an event's move to its mix: about an expression's onset
MAX_TRANSITION_S = 10.0
# a step needs two distinct time codes, still distinct when reported to the millisecond; 2 ms is a step at any fps
MIN_TRANSITION_S = 2e-3
AUTO_EVERY_S = 2.0  # seconds of audio between auto reads
AUTO_SPAN_S = 4.0  # seconds of audio each read sees (about a phrase or two)
AUTO_TRANSITION_S = 0.5  # auto changes drift in, as a mood does


def step(track: EmotionTrack, time: float, vector: np.ndarray, transition: float) -> EmotionTrack:
    """``track`` before ``time``; from there a linear move to ``vector`` over ``transition`` s, then ``vector``."""
    keep = track.times < time
    ramp = max(float(transition), MIN_TRANSITION_S)
    times = np.concatenate([track.times[keep], [time, time + ramp]])
    values = np.concatenate([track.values[keep], track.at(np.array([time])), np.asarray(vector)[None]])
    return EmotionTrack(times, values)


def check_event(time: float, transition: float | None, after: float | None) -> float:
    """An event's transition (seconds), or InvalidEmotionError naming what to change."""
    if not math.isfinite(time) or time < 0:
        raise InvalidEmotionError(f"an emotion event's time is {time}; send seconds ≥ 0 from the stream's start.")
    if after is not None and time <= after:
        raise InvalidEmotionError(f"an emotion event at {time:g} s is not after the one before it ({after:g} s); "
                                  "send emotion events in increasing time.")  # fmt: skip
    ramp = DEFAULT_TRANSITION_S if transition is None else transition
    if not math.isfinite(ramp) or not 0 <= ramp <= MAX_TRANSITION_S:
        raise InvalidEmotionError(f"an emotion event's transition_seconds is {transition}; send 0 to "
                                  f"{MAX_TRANSITION_S:g} (unset: {DEFAULT_TRANSITION_S:g} s).")  # fmt: skip
    return float(ramp)


@dataclass
class StreamEmotion:
    """The emotion track of one stream, as it stands; ``frames`` reads a window's rows from it."""

    track: EmotionTrack
    strength: float
    fps: float
    auto: bool
    source: EmotionSource
    last_event: float | None = None  # the previous event's time, as sent (for the order check)
    next_read: float = AUTO_EVERY_S  # auto: the audio duration at which the next read is due
    notes: list[str] = field(default_factory=list)

    @classmethod
    def from_config(cls, spec: str | None, strength: float | None, fps: float) -> StreamEmotion:
        """A config's emotion (None/"": auto) and strength (None: 1)."""
        strength = check_strength(1.0 if strength is None else strength)
        parsed = parse(spec, None)
        if parsed == AUTO:
            return cls(EmotionTrack.neutral(), strength, fps, auto=True, source="auto")
        source: EmotionSource = "neutral" if parsed.is_neutral else "request"
        return cls(parsed, strength, fps, auto=False, source=source)

    def event(self, time: float, mix: Mapping[str, float], transition: float | None, sent_s: float) -> None:
        """An emotion from ``time`` on; ``sent_s``: where the frames not yet sent begin (seconds)."""
        ramp = check_event(time, transition, self.last_event)
        vector = emotion_vector(dict(mix))
        self.last_event = time
        at = time
        if sent_s > time:
            at = sent_s
            self.notes.append(f"the emotion event at {time:.3f} s came after the frames up to {sent_s:.3f} s were "
                              f"sent; it applies from {sent_s:.3f} s")  # fmt: skip
        self.track = step(self.track, at, vector, ramp)
        self.auto = False
        self.source = "request"

    def frames(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of the emotion frames (× strength), as offline ``EmotionTrack.frames`` gives them."""
        return self.track.frames(stop - start, self.fps, self.strength, offset_s=start / self.fps)

    def read_due(self, duration: float, ended: bool) -> bool:
        """Whether auto mode should read the voice now (every ``AUTO_EVERY_S`` of audio, not after the end)."""
        return self.auto and not ended and duration >= self.next_read

    def read(self, vector: np.ndarray, duration: float, sent_s: float) -> None:
        """An auto read's emotion, from the first unsent frame on."""
        self.next_read = duration + AUTO_EVERY_S
        if not np.allclose(self.track.at(np.array([sent_s]))[0], vector, atol=1e-3):
            self.track = step(self.track, sent_s, vector, AUTO_TRANSITION_S)

    def info(self, applied_by: str | None, duration: float) -> dict:
        """What the stream reports, as the pipeline's emotion metadata; the track ends within the ``duration``
        (seconds of audio) so that it can be sent offline for the same audio."""
        track = within(self.track, duration)
        return {"source": self.source, "strength": self.strength, "track": track.to_json(),
                "applied_by": applied_by if self.strength > 0 and not track.is_neutral else None}  # fmt: skip


def within(track: EmotionTrack, duration: float) -> EmotionTrack:
    """The same emotion over [0, duration] with no time code past it, to the millisecond (an event or a move
    that the audio ended before, cut at the end: what the last frames had)."""
    end = math.floor(duration * 1000.0) / 1000.0
    keep = track.times < end - 5e-4  # still before the end once rounded to the millisecond
    if keep.all():
        return track
    times = np.concatenate([track.times[keep], [end]])
    return EmotionTrack(times, np.concatenate([track.values[keep], track.at(np.array([end]))]))


def auto_read(audio: Audio, words: Sequence[Word], phones: Sequence[Phone], mel: np.ndarray | None,
              fps: float, offset_s: float) -> np.ndarray:  # fmt: skip
    """The newest phrase's emotion in a stretch of a stream (its audio from ``offset_s``; words, phones and the
    mel of that stretch, in stream time): ``infer_emotion`` as offline, its last time code. Pure."""
    from .emotion_auto import infer_emotion

    end = offset_s + audio.duration  # words a TTS engine sent ahead of their audio are not read yet
    shift = [Word(w.word, max(0.0, w.start - offset_s), w.end - offset_s) for w in words
             if w.end > offset_s and w.start < end]  # fmt: skip
    moved = [Phone(p.phone, max(0.0, p.start - offset_s), p.end - offset_s, p.word_index) for p in phones
             if p.end > offset_s and p.start < end]  # fmt: skip
    return infer_emotion(audio, shift, moved, mel, fps).values[-1]
