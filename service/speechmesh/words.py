"""Timed words and phones: the shared currency of alignment, text features and the teacher rig."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

from .errors import InvalidWordsError

# The phones that shut the lips (ARPAbet, no stress digits). The one definition: the teacher's closures, the
# network's closure loss, the lip-sync metrics and the closure constraint all read this set.
BILABIALS: frozenset[str] = frozenset({"P", "B", "M"})


@dataclass(frozen=True)
class Word:
    """A spoken word with its start and end time in seconds."""

    word: str
    start: float
    end: float


@dataclass(frozen=True)
class Phone:
    """A phone (ARPAbet, without stress digits) with its times in seconds, and the index of its word."""

    phone: str
    start: float
    end: float
    word_index: int = -1


def words_to_json(words: Iterable[Word]) -> list[dict]:
    return [asdict(w) for w in words]


def phones_to_json(phones: Iterable[Phone]) -> list[dict]:
    return [asdict(p) for p in phones]


def phones_from_json(items: Iterable[dict]) -> list[Phone]:
    return [Phone(str(p["phone"]), float(p["start"]), float(p["end"]), int(p.get("word_index", -1))) for p in items]


# Timestamps from TTS engines and aligners are rounded; allow this much overshoot past the audio's end.
END_TOLERANCE_S = 0.05


def parse_words(value: str | bytes | Sequence[dict], duration: float | None = None) -> list[Word]:
    """Parse and validate caller-supplied word timestamps (JSON text or already-decoded list).

    Rules: a non-empty list of objects with a non-empty ``word`` and numeric ``start`` < ``end`` in seconds,
    starts non-decreasing, every time inside the audio when ``duration`` is given.
    """
    if isinstance(value, (str, bytes)):
        try:
            value = json.loads(value)
        except (ValueError, RecursionError) as exc:  # also not UTF-8, nested too deep, an integer of 4300+ digits
            raise InvalidWordsError(
                f'`words` is not valid JSON ({exc}); send a list like [{{"word": "hello", "start": 0.1, "end": 0.4}}].'
            ) from None
    if not isinstance(value, list):
        raise InvalidWordsError(
            f"`words` must be a JSON list of {{word, start, end}} objects, got {type(value).__name__}."
        )
    if not value:
        raise InvalidWordsError("`words` is an empty list; send at least one word, or omit `words`.")
    words: list[Word] = []
    for i, item in enumerate(value):
        if not isinstance(item, dict):
            raise InvalidWordsError(f"words[{i}] must be an object with word, start and end, got {item!r:.80}.")
        missing = [k for k in ("word", "start", "end") if k not in item]
        if missing:
            raise InvalidWordsError(f"words[{i}] lacks {', '.join(missing)}; each word needs word, start and end.")
        text = item["word"]
        if not isinstance(text, str) or not text.strip():
            raise InvalidWordsError(f"words[{i}].word must be a non-empty string.")
        # JSON numbers only: float() would also take the strings "1.5" or " 2 ", and True is an int to Python
        if not all(isinstance(item[k], numbers.Real) and not isinstance(item[k], bool) for k in ("start", "end")):
            raise InvalidWordsError(f"words[{i}] start and end must be numbers of seconds.")
        try:
            start, end = float(item["start"]), float(item["end"])
        except OverflowError:  # an integer too large for a float
            raise InvalidWordsError(f"words[{i}] start and end must be numbers of seconds.") from None
        if not (math.isfinite(start) and math.isfinite(end)):
            raise InvalidWordsError(f"words[{i}] ({text!r}) has a start or end that is not a finite number.")
        if start < 0:
            raise InvalidWordsError(f"words[{i}] ({text!r}) starts before 0 s (start={start}).")
        if start >= end:
            raise InvalidWordsError(
                f"words[{i}] ({text!r}) has start {start} ≥ end {end}; every word must end after it starts."
            )
        if words and start < words[-1].start:
            raise InvalidWordsError(
                f"words[{i}] ({text!r}) starts at {start} s, before words[{i - 1}] ({words[-1].word!r}) "
                f"at {words[-1].start} s; list words in time order."
            )
        if duration is not None and start >= duration:
            raise InvalidWordsError(
                f"words[{i}] ({text!r}) starts at {start} s, at or after the audio ends ({duration:.3f} s); "
                "times are in seconds from the start of the audio."
            )
        if duration is not None and end > duration + END_TOLERANCE_S:
            raise InvalidWordsError(
                f"words[{i}] ({text!r}) ends at {end} s, after the audio ends ({duration:.3f} s); "
                "times are in seconds from the start of the audio."
            )
        words.append(Word(text.strip(), start, min(end, duration) if duration is not None else end))
    return words
