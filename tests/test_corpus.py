"""Training corpora: sentence variety, both speech engines, augmentation SNR, a tiny synthetic corpus (manifest,
resuming, determinism across workers) and pseudo-labelled real speech with attribution."""

from __future__ import annotations

import csv
import hashlib
import json
import re
import shutil
from collections import Counter
from pathlib import Path

import librosa
import numpy as np
import pytest
import soundfile as sf

from shared_data import SHARED
from speechmesh.audio import SAMPLE_RATE, decode_audio, frame_count
from speechmesh.corpus.augment import SNR_RANGE_DB, augment, reverberate, room_impulse_response
from speechmesh.corpus.real import (
    TSV_COLUMNS,
    VAL_SPLIT,
    plan_clips,
    pseudo_label_real,
    read_corpus_tsv,
)
from speechmesh.corpus.sentences import EMOTIONS, KINDS, generate_sentences
from speechmesh.corpus.synth import BLOCK_SIZE, held_out_variants, synth_corpus
from speechmesh.corpus.voices import APT_PACKAGES, SynthesisError, Voice, available_voices, speak
from speechmesh.datasets import load_dataset, load_target
from speechmesh.errors import DatasetError
from speechmesh.teacher.styles import TEACHER_STYLES

CORPUS = SHARED / "corpus"
needs_corpus = pytest.mark.skipif(not (CORPUS / "manifest.tsv").is_file(), reason=f"no real corpus at {CORPUS}")
needs_espeak = pytest.mark.skipif(shutil.which("espeak-ng") is None, reason="espeak-ng is not installed")
needs_festival = pytest.mark.skipif(shutil.which("text2wave") is None, reason="festival is not installed")
needs_engines = pytest.mark.skipif(
    shutil.which("espeak-ng") is None or shutil.which("text2wave") is None, reason="espeak-ng / festival missing"
)

SENTENCE = "Wait, did Maya really pay twelve dollars for that umbrella?"


def tree_digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# --------------------------------------------------------------------------------------------- sentences


def test_sentences_are_varied_distinct_and_deterministic():
    sentences = generate_sentences(5000, seed=0)
    assert len(sentences) == 5000
    assert len({s.text for s in sentences}) == 5000  # thousands of distinct sentences
    assert {s.kind for s in sentences} == set(KINDS)
    assert {s.emotion for s in sentences} == set(EMOTIONS)
    # Every emotion appears in every kind, and no combination dominates.
    combos = Counter((s.emotion, s.kind) for s in sentences)
    assert len(combos) == len(KINDS) * len(EMOTIONS) and min(combos.values()) > 120
    # Punctuation matches the kind, so engines give questions and exclamations their intonation.
    ends = {"statement": ".", "question": "?", "exclamation": "!"}
    assert all(s.text.endswith(ends[s.kind]) and s.spoken.endswith(ends[s.kind]) for s in sentences)
    # Names and numbers appear; the spoken form has every number as words.
    with_digits = [s for s in sentences if re.search(r"\d", s.text)]
    assert len(with_digits) > 500
    assert not any(re.search(r"\d", s.spoken) for s in sentences)
    assert sum(bool(re.search(r"\b(Maya|Liam|Olivia|Kwame|Priya|Diego|Yuki)\b", s.text)) for s in sentences) > 100
    money = next(s for s in with_digits if "$" in s.text)
    assert "dollar" in money.spoken
    # Deterministic under the seed, different across seeds, and prefix-stable (a corpus can grow).
    assert generate_sentences(5000, seed=0) == sentences
    assert generate_sentences(300, seed=0) == sentences[:300]
    assert [s.text for s in generate_sentences(300, seed=1)] != [s.text for s in sentences[:300]]


def test_sentence_count_is_validated():
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_sentences(-1)
    assert generate_sentences(0) == []


# --------------------------------------------------------------------------------------------- voices


@needs_engines
def test_available_voices_cover_both_engines_and_map_to_teacher_styles():
    voices = available_voices()
    by_engine = Counter(v.engine for v in voices)
    assert by_engine["festival"] >= 1 and by_engine["espeak-ng"] >= 50
    names = {v.name for v in voices}
    assert {"en-us", "en-gb", "en-us+f3", "en-gb-scotland+m3"} <= names
    assert not any("whisper" in n or n.startswith("mb-") for n in names)
    assert {v.style for v in voices} <= set(TEACHER_STYLES)
    assert len({v.style for v in voices}) >= 8  # the model learns at least eight teacher styles
    # The mapping is a property of the voice, not of what else is installed.
    subset = available_voices(sorted(TEACHER_STYLES))
    assert [v.style for v in subset] == [v.style for v in voices]
    assert len({v.id for v in voices}) == len(voices)


def _f0(path: Path) -> float:
    """Median fundamental frequency over the loud (voiced) frames."""
    y = decode_audio(path).samples
    f0 = librosa.yin(y, fmin=60, fmax=500, sr=SAMPLE_RATE, frame_length=1024, hop_length=256)
    rms = librosa.feature.rms(y=y, frame_length=1024, hop_length=256)[0][: len(f0)]
    return float(np.median(f0[: len(rms)][rms > 0.5 * rms.max()]))


def _check_wav(path: Path) -> float:
    info = sf.info(path)
    assert (info.format, info.subtype, info.samplerate, info.channels) == ("WAV", "PCM_16", SAMPLE_RATE, 1)
    audio = decode_audio(path)
    rms = float(np.sqrt(np.mean(audio.samples.astype(np.float64) ** 2)))
    assert rms > 0.01, "the engine wrote (near) silence"
    return audio.duration


@needs_espeak
def test_espeak_speaks_to_16k_wav_with_rate_and_pitch(tmp_path):
    voice = Voice("espeak-ng", "en-gb-scotland+f2", "neutral")
    normal = _check_wav(speak(SENTENCE, voice, tmp_path / "normal.wav"))
    assert 1.5 < normal < 8.0
    slow = _check_wav(speak(SENTENCE, voice, tmp_path / "slow.wav", rate=110))
    fast = _check_wav(speak(SENTENCE, voice, tmp_path / "fast.wav", rate=260))
    assert slow > 1.6 * fast
    low, high = (
        speak(SENTENCE, voice, tmp_path / "low.wav", pitch=20),
        speak(SENTENCE, voice, tmp_path / "hi.wav", pitch=80),
    )
    assert _f0(high) > 1.15 * _f0(low)


@needs_festival
@pytest.mark.parametrize("name", ["kal_diphone", "ked_diphone", "cmu_us_slt_arctic_hts"])
def test_festival_voices_speak_to_16k_wav_with_rate_and_pitch(tmp_path, name):
    voices = {v.name: v for v in available_voices() if v.engine == "festival"}
    if name not in voices:
        pytest.skip(f"festival voice {name} is not installed ({APT_PACKAGES[name]})")
    voice = voices[name]
    normal = _check_wav(speak(SENTENCE, voice, tmp_path / "normal.wav"))
    fast = _check_wav(speak(SENTENCE, voice, tmp_path / "fast.wav", rate=250))
    assert 1.5 < normal < 8.0 and fast < 0.85 * normal
    # pitch 75 is +3 semitones: the median f0 rises by about 19 %.
    ratio = _f0(speak(SENTENCE, voice, tmp_path / "hi.wav", pitch=75)) / _f0(tmp_path / "normal.wav")
    assert 1.1 < ratio < 1.3


def test_missing_engine_names_the_debian_package(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no program can be found
    with pytest.raises(SynthesisError, match=r"apt-get install espeak-ng"):
        speak("hello", Voice("espeak-ng", "en-us", "neutral"), tmp_path / "x.wav")
    with pytest.raises(SynthesisError, match=r"apt-get install festival"):
        speak("hello", Voice("festival", "kal_diphone", "neutral"), tmp_path / "x.wav")


@needs_festival
def test_unknown_festival_voice_is_a_clear_error(tmp_path):
    with pytest.raises(SynthesisError, match="cannot use voice 'no_such_voice'"):
        speak("hello there", Voice("festival", "no_such_voice", "neutral"), tmp_path / "x.wav")


def test_speak_refuses_bad_prosody(tmp_path):
    with pytest.raises(ValueError, match="rate must be"):
        speak("hello", Voice("espeak-ng", "en-us", "neutral"), tmp_path / "x.wav", rate=5)
    with pytest.raises(ValueError, match="pitch must be"):
        speak("hello", Voice("espeak-ng", "en-us", "neutral"), tmp_path / "x.wav", pitch=120)


# --------------------------------------------------------------------------------------------- augmentation


def _speechlike(seconds: float = 2.0) -> np.ndarray:
    """A real recording if available, else a voiced-like pulse train (the SNR check does not depend on it)."""
    clips = sorted((SHARED / "speech").glob("*.wav"))
    if clips:
        return decode_audio(clips[0]).samples[: int(seconds * SAMPLE_RATE)]
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    return (0.3 * np.sign(np.sin(2 * np.pi * 120 * t)) * (np.sin(2 * np.pi * 3 * t) > 0)).astype(np.float32)


def test_augmentation_snr_is_measured_within_the_requested_range():
    x = _speechlike()
    measured = []
    for seed in range(40):
        y, params = augment(x, SAMPLE_RATE, np.random.default_rng(seed))
        assert y.shape == x.shape and y.dtype == np.float32
        assert float(np.max(np.abs(y))) <= 0.99 + 1e-6
        # Rebuild the noise-free path from the reported parameters; what is left is the added noise.
        clean = x.astype(np.float64)
        if params["reverb"]:
            r = params["reverb"]
            assert 0.15 <= r["rt60_s"] <= 0.5
            clean = reverberate(clean, room_impulse_response(SAMPLE_RATE, r["rt60_s"], r["drr_db"],
                                                             np.random.default_rng(r["seed"])))  # fmt: skip
        gain = 10 ** (params["gain_db"] / 20)
        noise = y.astype(np.float64) / gain - clean
        if params["noise"] is None:
            assert float(np.max(np.abs(noise))) < 1e-4
            continue
        snr = 10 * np.log10(np.mean(clean**2) / np.mean(noise**2))
        assert snr == pytest.approx(params["noise"]["snr_db"], abs=0.05)
        measured.append(snr)
    assert len(measured) >= 25
    assert all(SNR_RANGE_DB[0] - 0.05 <= s <= SNR_RANGE_DB[1] + 0.05 for s in measured)
    assert min(measured) < 16 and max(measured) > 34  # the whole range is used


def test_augmentation_is_deterministic_and_reverb_is_mild():
    x = _speechlike()
    a, pa = augment(x, SAMPLE_RATE, np.random.default_rng(7))
    b, pb = augment(x, SAMPLE_RATE, np.random.default_rng(7))
    assert pa == pb and np.array_equal(a, b)
    ir = room_impulse_response(SAMPLE_RATE, 0.4, 10.0, np.random.default_rng(0))
    assert ir[0] == 1.0 and 10 * np.log10(1.0 / np.sum(ir[1:] ** 2)) == pytest.approx(10.0, abs=1e-6)
    with pytest.raises(ValueError, match="non-empty 1-D"):
        augment(np.zeros((10, 2)), SAMPLE_RATE, np.random.default_rng(0))


# --------------------------------------------------------------------------------------------- synthetic corpus


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    if shutil.which("espeak-ng") is None or shutil.which("text2wave") is None:
        pytest.skip("espeak-ng / festival missing")
    out = tmp_path_factory.mktemp("synth")
    summary = synth_corpus(0.01, out, seed=3, workers=1, progress=False)
    return out, summary


def test_tiny_synth_writes_a_loadable_manifest(tiny_corpus):
    out, summary = tiny_corpus
    assert summary.audio_seconds >= 36.0 and summary.items >= 5
    assert summary.written == summary.items and summary.resumed == 0
    assert summary.realtime_factor > 0  # measured and reported; speed targets live in benchmarks/, not tests
    ds = load_dataset(f"manifest:{out}")
    assert len(ds.examples) == summary.items
    assert ds.output_space == "weights" and ds.output_dim == 52 and ds.template_ref == "default"
    rows = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert {r["engine"] for r in rows} == {"espeak-ng", "festival"}
    for example, row in zip(ds.examples, rows, strict=True):
        audio = decode_audio(example.audio_path)
        assert example.subject in TEACHER_STYLES and example.subject == row["subject"]
        assert example.split in {"train", "val", "test_a", "test_b"}
        assert row["duration"] == pytest.approx(audio.duration, abs=1e-3)
        target = load_target(example, ds, 25.0)
        assert target.shape == (frame_count(audio.duration, 25.0), 52)
        assert np.isfinite(target).all() and target.min() >= 0.0 and target.max() <= 1.0
        assert example.words and example.phones and example.transcript == row["text"]
        assert all(0 <= w.start < w.end <= audio.duration + 0.05 for w in example.words)
        assert all(0 <= p.start < p.end <= audio.duration + 0.05 for p in example.phones)
        assert [w.word for w in example.words] == [w for w in re.findall(r"[a-z']+", row["spoken"].lower())]
    assert (out / "ATTRIBUTION.md").read_text().count("eSpeak NG") == 1


def test_rerun_resumes_without_redoing_and_repairs_a_lost_item(tiny_corpus):
    out, first = tiny_corpus
    # Item files (audio, targets, records) must not be touched; the manifest and dataset.json are derived.
    before = {p: p.stat().st_mtime_ns for sub in ("audio", "targets", "items") for p in (out / sub).rglob("*")}
    assert len(before) > 3 * first.items
    digest = tree_digest(out)
    again = synth_corpus(0.01, out, seed=3, workers=1, progress=False)
    assert (again.written, again.resumed, again.items) == (0, first.items, first.items)
    assert {p: p.stat().st_mtime_ns for p in before} == before  # nothing was rewritten
    assert tree_digest(out) == digest
    # An interrupted run: one item's record is missing, so its block is made again, identically.
    lost = sorted((out / "items").rglob("*.json"))[1]
    lost.unlink()
    repaired = synth_corpus(0.01, out, seed=3, workers=1, progress=False)
    assert 0 < repaired.written <= BLOCK_SIZE and repaired.items == first.items
    assert tree_digest(out) == digest


def test_same_seed_same_corpus_whatever_the_workers(tiny_corpus, tmp_path):
    out, first = tiny_corpus
    two = synth_corpus(0.01, tmp_path / "two", seed=3, workers=2, progress=False)
    assert two.items == first.items
    assert tree_digest(tmp_path / "two") == tree_digest(out)


def test_held_out_voices_are_whole_variants():
    voices = [Voice("espeak-ng", f"{lang}+v{i}", "neutral") for lang in ("en-us", "en-gb") for i in range(50)]
    held = held_out_variants(voices, seed=0)
    assert len(held) == 3 and held == held_out_variants(voices, seed=0) and held != held_out_variants(voices, seed=1)


def test_synth_refuses_bad_hours(tmp_path):
    with pytest.raises(ValueError, match="hours must be a positive number"):
        synth_corpus(0, tmp_path)


# --------------------------------------------------------------------------------------------- real speech


@needs_corpus
def test_real_splits_hold_out_whole_test_other_speakers():
    rows = read_corpus_tsv(CORPUS)
    clips = plan_clips(rows, 25.0, sorted(TEACHER_STYLES))
    val = [c for c in clips if c.split == VAL_SPLIT]
    assert len(val) == 100 and all("test-other" in c.source and c.transcript_source == "ground_truth" for c in val)
    assert not {c.speaker for c in val} & {c.speaker for c in clips if c.split == "train"}
    styles = {c.speaker: c.style for c in clips}
    assert all(styles[c.speaker] == c.style for c in clips)  # one style per speaker
    assert set(styles.values()) <= {"neutral", "calm", "soft", "warm"} and len(set(styles.values())) >= 2


@needs_corpus
def test_pseudo_label_three_real_clips(tmp_path):
    rows = {r["file"]: r for r in read_corpus_tsv(CORPUS)}
    picks = [
        next(f for f, r in rows.items() if "test-other" in r["source"]),
        next(f for f in rows if f.startswith("vctk/")),
        next(f for f in rows if f.startswith("ljspeech/")),
    ]
    summary = pseudo_label_real(CORPUS, tmp_path, files=picks, workers=1, progress=False)
    assert summary.clips + summary.dropped == 3 and summary.clips >= 2
    ds = load_dataset(f"manifest:{tmp_path}")
    lines = [json.loads(line) for line in (tmp_path / "manifest.jsonl").read_text().splitlines()]
    for example, line in zip(ds.examples, lines, strict=True):
        source = rows[line["file"]]
        assert line["license"] == source["license"] and line["source"] == source["source"]
        assert line["transcript_source"] == source["transcript_source"] and line["speaker"] == source["speaker"]
        assert line["text"] == source["transcript"]
        assert example.split == (VAL_SPLIT if line["file"] == picks[0] else "train")
        audio = decode_audio(example.audio_path)
        assert audio.duration == pytest.approx(float(source["duration_s"]), abs=0.02)
        target = load_target(example, ds, 25.0)
        assert target.shape == (frame_count(audio.duration, 25.0), 52) and np.isfinite(target).all()
        assert target[:, 17].max() > 0.1  # jawOpen moves: the clip was labelled as speech
    attribution = (tmp_path / "ATTRIBUTION.md").read_text()
    for corpus in {line["corpus"] for line in lines}:
        assert f"| {corpus} |" in attribution
    assert "Panayotov" in attribution or "librispeech" not in {line["corpus"] for line in lines}
    info = json.loads((tmp_path / "dataset.json").read_text())
    assert info["attribution"] == "ATTRIBUTION.md" and info["output_space"] == "weights"


@needs_corpus
def test_unreadable_and_mismatched_clips_are_dropped_and_counted(tmp_path):
    corpus = tmp_path / "corpus"
    (corpus / "mine").mkdir(parents=True)
    shutil.copy(CORPUS / "ljspeech" / "LJ001-0001.flac", corpus / "mine" / "good.flac")
    shutil.copy(CORPUS / "ljspeech" / "LJ001-0001.flac", corpus / "mine" / "wrong.flac")
    (corpus / "mine" / "broken.flac").write_bytes(b"not audio at all")
    truth = next(r for r in read_corpus_tsv(CORPUS) if r["file"] == "ljspeech/LJ001-0001.flac")
    with (corpus / "manifest.tsv").open("w", newline="") as f:
        writer = csv.DictWriter(f, TSV_COLUMNS, delimiter="\t")
        writer.writeheader()
        for name, text in [
            ("good", truth["transcript"]),
            ("wrong", "Seven purple elephants juggle frozen pineapples on the moon while singing opera loudly."),
            ("broken", "nothing here"),
        ]:
            writer.writerow({**truth, "file": f"mine/{name}.flac", "transcript": text, "speaker": name})
    summary = pseudo_label_real(corpus, tmp_path / "out", workers=1, progress=False)
    assert summary.clips == 1 and summary.dropped == 2
    assert summary.dropped_by_reason == {"alignment": 1, "audio": 1}
    assert "2 clips dropped" in (tmp_path / "out" / "ATTRIBUTION.md").read_text()


def test_corpus_tsv_must_name_its_columns(tmp_path):
    (tmp_path / "manifest.tsv").write_text("file\ttranscript\nx.flac\thello\n")
    with pytest.raises(DatasetError, match="lacks the column"):
        read_corpus_tsv(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        read_corpus_tsv(tmp_path / "nowhere")
