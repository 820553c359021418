"""Offline recognition (Whisper tiny.en via faster-whisper) followed by forced alignment, on one real clip."""

from __future__ import annotations

import csv
from itertools import pairwise

import numpy as np
import pytest

from shared_data import SPEECH
from speechmesh.audio import audio_from_array, decode_audio
from speechmesh.errors import ModelDirError
from speechmesh.text import normalise_transcript
from speechmesh.transcribe import MODEL_DIR_ENV, _clean_times, model_dir, transcribe, transcribe_and_align
from speechmesh.words import Word

CLIP = "librivox_sense_sensibility_0870.wav"  # 7 s of read speech: long enough for a meaningful error rate


def _reference(name: str) -> str:
    with open(SPEECH / "manifest.tsv", newline="") as f:
        return next(r["transcript"] for r in csv.DictReader(f, delimiter="\t") if r["file"] == name)


def word_error_rate(reference: list[str], hypothesis: list[str]) -> float:
    d = list(range(len(hypothesis) + 1))
    for i in range(1, len(reference) + 1):
        prev, d[0] = d[0], i
        for j in range(1, len(hypothesis) + 1):
            prev, d[j] = d[j], min(d[j] + 1, d[j - 1] + 1, prev + (reference[i - 1] != hypothesis[j - 1]))
    return d[-1] / max(len(reference), 1)


@pytest.fixture(scope="module")
def clip():
    return decode_audio(SPEECH / CLIP)


@pytest.fixture(scope="module")
def recognised(clip):
    return transcribe_and_align(clip)


def test_word_error_rate_helper():
    assert word_error_rate("a b c d".split(), "a x c".split()) == 0.5
    assert word_error_rate("a b".split(), "a b".split()) == 0.0


def test_recognises_real_speech_with_a_low_word_error_rate(recognised):
    transcription, _ = recognised
    wer = word_error_rate(normalise_transcript(_reference(CLIP)), normalise_transcript(transcription.text))
    assert wer <= 0.3, (wer, transcription.text)


def test_recognised_word_times_are_ordered_and_inside_the_audio(recognised, clip):
    transcription, _ = recognised
    assert len(transcription.words) >= 15
    for a, b in pairwise(transcription.words):
        assert a.start <= b.start
    assert all(0.0 <= w.start < w.end <= clip.duration for w in transcription.words)
    assert " ".join(w.word for w in transcription.words).split() == transcription.text.split()


def test_recognised_text_is_force_aligned(recognised, clip):
    transcription, alignment = recognised
    assert alignment.ok, alignment.message
    assert [w.word for w in alignment.words] == normalise_transcript(transcription.text)
    assert all(0.0 <= w.start < w.end <= clip.duration for w in alignment.words)
    assert all(a.end <= b.start + 1e-9 for a, b in pairwise(alignment.words))
    assert alignment.phones and all(
        alignment.words[p.word_index].start <= p.start < p.end <= alignment.words[p.word_index].end
        for p in alignment.phones
    )


def test_silence_is_not_sent_to_the_recogniser():
    silent = audio_from_array(np.zeros(16000, np.float32), 16000)
    transcription, alignment = transcribe_and_align(silent)
    assert transcription.text == "" and transcription.words == []
    assert not alignment.ok and "no speech" in alignment.message


def test_noise_yields_no_invented_words():
    noise = audio_from_array(np.random.default_rng(0).normal(0, 0.05, 32000).astype(np.float32), 16000)
    assert transcribe(noise).text == ""


def test_the_model_is_a_local_folder():
    path = model_dir()
    assert (path / "model.bin").is_file() and (path / "tokenizer.json").is_file()


def test_an_incomplete_model_folder_is_reported(tmp_path, monkeypatch):
    (tmp_path / "config.json").write_text("{}")
    monkeypatch.setenv(MODEL_DIR_ENV, str(tmp_path))
    with pytest.raises(ModelDirError, match="lacks model.bin, tokenizer.json") as info:
        model_dir()
    assert MODEL_DIR_ENV in info.value.detail


def test_whisper_times_are_cleaned_into_the_audio():
    raw = [("a", -0.2, 0.3), ("b", 0.25, 0.25), ("c", 0.1, 0.6), ("d", 1.9, 2.4)]
    assert _clean_times(raw, 2.0) == [
        Word("a", 0.0, 0.3),
        Word("b", 0.25, 0.26),
        Word("c", 0.25, 0.6),
        Word("d", 1.9, 2.0),
    ]
