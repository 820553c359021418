"""Model inputs for one clip: the mel frames, the timed words and the frame-aligned word vectors.

The single path from (audio, transcript or words) to features, used by training, evaluation and serving, so
that a model sees at inference exactly what it saw in training. Word timings come from the caller, from forced
alignment of a transcript, or from offline recognition followed by alignment; when none can be had the clip
goes on audio-only and ``notes`` says why.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .audio import Audio, frame_count, mel_features
from .words import Phone, Word, phones_from_json, phones_to_json, words_to_json


@dataclass
class ClipFeatures:
    mel: np.ndarray  # T × 128 dB
    text: np.ndarray  # T × D, zero where no word is spoken
    words: list[Word]
    phones: list[Phone]
    text_present: bool  # False: the text branch is blanked (audio-only)
    transcript: str | None = None
    word_source: str = "none"  # "caller", "alignment", "transcription" or "none"
    unaligned: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage: mel, alignment, text_model

    @property
    def n_frames(self) -> int:
        return int(self.mel.shape[0])


def resolve_words(
    audio: Audio,
    *,
    text: str | None = None,
    words: Sequence[Word] | None = None,
    phones: Sequence[Phone] | None = None,
    transcribe_missing: bool = True,
) -> tuple[list[Word], list[Phone], str | None, str, list[str], list[str]]:
    """Timed words and phones for a clip: (words, phones, transcript, source, unaligned, notes)."""
    from . import alignment

    notes: list[str] = []
    if words:
        words = list(words)
        transcript = text if text else " ".join(w.word for w in words)
        if phones is None:
            phones = alignment.phones_for_words(audio, words)
        return words, list(phones), transcript, "caller", [], notes
    source = "alignment"
    if not (text and text.strip()):
        if not transcribe_missing:
            return [], [], None, "none", [], ["no transcript or words given: audio-only"]
        from .transcribe import transcribe

        recognised = transcribe(audio)
        text, source = recognised.text, "transcription"
        notes.append(f"no transcript given; recognised offline: {text!r}")
        if not text.strip():
            return [], [], "", "none", [], [*notes, "no speech recognised: audio-only"]
    result = alignment.align(audio, text)
    if not result.ok:
        return [], [], text, "none", result.unaligned, [*notes, f"alignment failed ({result.message}): audio-only"]
    if result.unaligned:
        notes.append(f"words not aligned: {', '.join(result.unaligned)}")
    return result.words, result.phones, text, source, result.unaligned, notes


def extract_features(
    audio: Audio,
    *,
    fps: float,
    text: str | None = None,
    words: Sequence[Word] | None = None,
    phones: Sequence[Phone] | None = None,
    text_model: str | None = None,
    transcribe_missing: bool = True,
    word_vectors: bool = True,
    phone_features: bool = False,
) -> ClipFeatures:
    """Features of one clip; ``word_vectors=False`` skips the language model (the procedural backend);
    ``phone_features`` appends each frame's phone shares (``text_features.phone_frame_features``) to the word
    vectors, for models trained with them."""
    from .text_features import PHONES, phone_frame_features, text_frame_features, text_model_info

    t0 = time.perf_counter()
    mel = mel_features(audio, fps)
    n = frame_count(audio.duration, fps)
    t1 = time.perf_counter()
    words_, phones_, transcript, source, unaligned, notes = resolve_words(
        audio, text=text, words=words, phones=phones, transcribe_missing=transcribe_missing
    )
    t2 = time.perf_counter()
    if not word_vectors:
        text_frames = np.zeros((n, 0), dtype=np.float32)
    elif words_:
        text_frames = text_frame_features(words_, n, fps, model=text_model)
        if phone_features:
            text_frames = np.concatenate([text_frames, phone_frame_features(phones_, n, fps)], axis=1)
    else:
        width = text_model_info(text_model).dim + (len(PHONES) if phone_features else 0)
        text_frames = np.zeros((n, width), dtype=np.float32)
    t3 = time.perf_counter()
    return ClipFeatures(
        mel=mel,
        text=text_frames,
        words=words_,
        phones=phones_,
        text_present=bool(words_),
        transcript=transcript,
        word_source=source,
        unaligned=unaligned,
        notes=notes,
        timings={"mel": t1 - t0, "alignment": t2 - t1, "text_model": t3 - t2},
    )


# --- an on-disk cache for training: alignment and the language model dominate feature time ---------------


def cache_key(*parts: object) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:20]


def save_features(path: Path, f: ClipFeatures) -> None:
    meta = {
        "words": words_to_json(f.words),
        "phones": phones_to_json(f.phones),
        "text_present": f.text_present,
        "transcript": f.transcript,
        "word_source": f.word_source,
        "unaligned": f.unaligned,
        "notes": f.notes,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, mel=f.mel, text=f.text, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    tmp.replace(path)  # atomic, so an interrupted run never leaves a half-written cache entry


def load_features(path: Path) -> ClipFeatures:
    data = np.load(path)
    meta = json.loads(bytes(data["meta"]).decode())
    return ClipFeatures(
        mel=data["mel"],
        text=data["text"].astype(np.float32),
        words=[Word(w["word"], w["start"], w["end"]) for w in meta["words"]],
        phones=phones_from_json(meta["phones"]),
        text_present=meta["text_present"],
        transcript=meta["transcript"],
        word_source=meta["word_source"],
        unaligned=meta["unaligned"],
        notes=meta["notes"],
    )
