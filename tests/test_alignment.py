"""Forced alignment on the real speech clips in ../shared/speech, held to pocketsphinx's own where they can be compared."""

from __future__ import annotations

import csv
import threading
from itertools import pairwise

import librosa
import numpy as np
import pytest

from shared_data import SPEECH
from speechmesh.alignment import Alignment, align, phones_for_words
from speechmesh.audio import Audio, audio_from_array, decode_audio
from speechmesh.errors import InvalidTextError
from speechmesh.pronunciations import guess_pronunciation
from speechmesh.text import normalise_transcript
from speechmesh.words import Phone, Word

ARPABET = set(
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW V W Y Z ZH".split()
)


def _manifest() -> list[dict]:
    with open(SPEECH / "manifest.tsv", newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


CLIPS = _manifest()


@pytest.fixture(scope="module")
def audio_by_file() -> dict[str, Audio]:
    return {row["file"]: decode_audio(SPEECH / row["file"]) for row in CLIPS}


def _check_timing(result: Alignment, duration: float) -> None:
    """The invariants every successful alignment must hold."""
    assert result.ok, result.message
    previous_end = 0.0
    for w in result.words:
        assert 0.0 <= w.start < w.end <= duration + 1e-9, w
        assert w.start >= previous_end - 1e-9, (w, previous_end)  # in order, never overlapping
        previous_end = w.end
    assert result.phones, "no phones"
    for p in result.phones:
        word = result.words[p.word_index]
        assert word.start - 1e-9 <= p.start < p.end <= word.end + 1e-9, (p, word)
        assert p.phone in ARPABET, p  # stress digits stripped, no SIL or fillers
    for k in range(len(result.words)):
        assert any(p.word_index == k for p in result.phones), f"word {k} has no phones"


def test_manifest_lists_every_clip():
    assert len(CLIPS) == len(list(SPEECH.glob("*.wav"))) >= 8


@pytest.mark.parametrize("row", CLIPS, ids=[r["file"] for r in CLIPS])
def test_aligns_every_clip_with_its_transcript(row, audio_by_file):
    audio = audio_by_file[row["file"]]
    result = align(audio, row["transcript"])
    _check_timing(result, audio.duration)
    assert [w.word for w in result.words] == normalise_transcript(row["transcript"])
    assert result.unaligned == []
    # Words take up most of the speech: a read sentence is not mostly silence.
    spoken = sum(w.end - w.start for w in result.words)
    assert spoken > 0.5 * audio.duration
    # Words have plausible lengths (over 30 ms, under 1.5 s) and phones at least one 10 ms frame.
    assert all(0.03 <= w.end - w.start <= 1.5 for w in result.words), result.words
    assert all(p.end - p.start >= 0.0099 for p in result.phones)


def test_leading_silence_shifts_every_word_by_its_length(audio_by_file):
    row = CLIPS[0]
    audio = audio_by_file[row["file"]]
    base = align(audio, row["transcript"])
    pad = 0.75
    padded = audio_from_array(np.concatenate([np.zeros(int(pad * 16000), np.float32), audio.samples]), 16000)
    shifted = align(padded, row["transcript"])
    _check_timing(shifted, padded.duration)
    starts = np.array([w.start for w in shifted.words]) - np.array([w.start for w in base.words])
    assert np.median(np.abs(starts - pad)) <= 0.02
    assert np.max(np.abs(starts - pad)) <= 0.06


def test_a_word_not_in_the_dictionary_and_not_spoken_is_left_out_and_reported(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "cmusphinx_goforward.wav")
    audio = audio_by_file[row["file"]]
    reference = align(audio, row["transcript"])
    result = align(audio, "go zorblax forward ten meters")
    _check_timing(result, audio.duration)
    assert result.unaligned == ["zorblax"]
    assert "zorblax" in result.message
    assert [w.word for w in result.words] == ["go", "forward", "ten", "meters"]
    # The spoken words keep the times they have without the stray word.
    for got, want in zip(result.words, reference.words, strict=True):
        assert abs(got.start - want.start) <= 0.03 and abs(got.end - want.end) <= 0.03


def test_words_left_out_for_different_reasons_are_listed_in_transcript_order(audio_by_file):
    audio = audio_by_file["cmusphinx_goforward.wav"]
    result = align(audio, "go zorblax forward \u043c\u0438\u0440 ten meters")
    _check_timing(result, audio.duration)
    assert result.unaligned == ["zorblax", "\u043c\u0438\u0440"]
    assert "no known or guessable pronunciation: \u043c\u0438\u0440" in result.message
    assert "not found in the audio: zorblax" in result.message


def test_a_spoken_word_missing_from_the_dictionary_is_aligned_with_a_guessed_pronunciation(audio_by_file):
    row = next(r for r in CLIPS if "dashwood" in r["transcript"])
    audio = audio_by_file[row["file"]]
    reference = align(audio, row["transcript"])
    respelled = row["transcript"].replace("dashwood", "dashwud").replace("prudently", "proodentlee")
    result = align(audio, respelled)
    _check_timing(result, audio.duration)
    assert set(result.guessed) == {"dashwud", "proodentlee"}
    assert "guessed" in result.message and result.unaligned == []
    assert len(result.words) == len(reference.words)
    for got, want in zip(result.words, reference.words, strict=True):
        assert abs(got.start - want.start) <= 0.05, (got, want)


def test_text_that_does_not_match_the_audio_fails_softly(audio_by_file):
    for row in CLIPS[:3]:
        audio = audio_by_file[row["file"]]
        result = align(audio, "the quick brown fox jumps over the lazy dog")
        assert not result.ok
        assert result.words == [] and result.phones == []
        assert "does not match the audio" in result.message


def test_speech_played_backwards_does_not_align(audio_by_file):
    row = CLIPS[0]
    reversed_audio = audio_from_array(audio_by_file[row["file"]].samples[::-1].copy(), 16000)
    result = align(reversed_audio, row["transcript"])
    assert not result.ok and "does not match" in result.message


def test_silence_and_noise_fail_softly():
    silent = align(audio_from_array(np.zeros(32000, np.float32), 16000), "go forward ten meters")
    assert not silent.ok and "silent" in silent.message
    noise = np.random.default_rng(0).normal(0.0, 0.05, 32000).astype(np.float32)
    for text in ("go forward ten meters", "you"):
        result = align(audio_from_array(noise, 16000), text)
        assert not result.ok and "does not match the audio" in result.message


def test_audio_too_short_for_the_transcript_fails_softly():
    short = audio_from_array(np.random.default_rng(1).normal(0, 0.1, 1600).astype(np.float32), 16000)
    result = align(short, "and mister john dashwood had then leisure to consider")
    assert not result.ok and "too short" in result.message


def test_words_with_no_pronunciation_are_reported():
    audio = audio_from_array(np.random.default_rng(2).normal(0, 0.1, 16000).astype(np.float32), 16000)
    result = align(audio, "\u043f\u0440\u0438\u0432\u0435\u0442 \u043c\u0438\u0440")
    assert not result.ok
    assert result.unaligned == ["\u043f\u0440\u0438\u0432\u0435\u0442", "\u043c\u0438\u0440"]
    assert "no known or guessable pronunciation" in result.message


def test_invalid_transcripts_raise_typed_errors(audio_by_file):
    audio = audio_by_file[CLIPS[0]["file"]]
    with pytest.raises(InvalidTextError, match="over the limit"):
        align(audio, "word " * 2000)
    with pytest.raises(InvalidTextError, match="no letters or digits"):
        align(audio, "\x00\x01")


def test_written_numbers_align_as_spoken(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "cmusphinx_goforward.wav")
    result = align(audio_by_file[row["file"]], "Go forward 10 meters.")
    _check_timing(result, audio_by_file[row["file"]].duration)
    assert [w.word for w in result.words] == ["go", "forward", "ten", "meters"]


def test_audio_at_another_sample_rate_aligns_to_the_same_times(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "cmusphinx_cards_005.wav")
    audio = audio_by_file[row["file"]]
    at_22k = Audio(librosa.resample(audio.samples, orig_sr=16000, target_sr=22050).astype(np.float32), 22050)
    a, b = align(audio, row["transcript"]), align(at_22k, row["transcript"])
    _check_timing(b, at_22k.duration)
    assert max(abs(x.start - y.start) for x, y in zip(a.words, b.words, strict=True)) <= 0.03


def test_threads_aligning_at_once_get_the_same_answers(audio_by_file):
    rows = CLIPS[:4]
    serial = [align(audio_by_file[r["file"]], r["transcript"]).words for r in rows]
    results: dict[int, list[Word]] = {}
    errors: list[BaseException] = []

    def work(k: int) -> None:
        try:
            results[k] = align(audio_by_file[rows[k]["file"]], rows[k]["transcript"]).words
        except BaseException as exc:  # noqa: BLE001 - reported to the main thread below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(rows))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert [results[k] for k in range(len(rows))] == serial


# ---------------------------------------------------------------- phones inside caller-supplied word times


def test_phones_for_words_respects_the_callers_times(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "librivox_sense_sensibility_0880.wav")
    audio = audio_by_file[row["file"]]
    aligned = align(audio, row["transcript"])
    # A caller whose times are off by 40 ms and stretched: phones must still sit inside the caller's words.
    words = [
        Word(w.word.upper() + ",", round(w.start * 1.02 + 0.04, 3), round(w.end * 1.02 + 0.04, 3))
        for w in aligned.words
    ]
    phones = phones_for_words(audio, words)
    assert {p.word_index for p in phones} == set(range(len(words)))
    for p in phones:
        w = words[p.word_index]
        assert w.start <= p.start < p.end <= w.end, (p, w)
    # Each word gets the phones the aligner found for it, in the same order.
    for k in range(len(words)):
        assert [p.phone for p in phones if p.word_index == k] == [p.phone for p in aligned.phones if p.word_index == k]


def test_phones_for_words_with_the_aligners_own_times_reproduces_its_phones(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "cmusphinx_goforward.wav")
    audio = audio_by_file[row["file"]]
    aligned = align(audio, row["transcript"])
    # Held to the aligner's own word spans, the words get exactly the aligner's phones.
    phones = phones_for_words(audio, aligned.words)
    assert len(phones) == len(aligned.phones)
    for got, want in zip(phones, aligned.phones, strict=True):
        assert got.phone == want.phone and got.word_index == want.word_index
        assert abs(got.start - want.start) <= 1e-3 and abs(got.end - want.end) <= 1e-3


def _boundary_differences(got: list, want: list) -> tuple[np.ndarray, float]:
    """Start and end differences (s) of the phones of the words that got the same phones in both; and the share
    of words that did (a word may take another pronunciation variant: "to" as T UW or T AH)."""
    words = sorted({p.word_index for p in want})
    same = [
        k for k in words if [p.phone for p in got if p.word_index == k] == [p.phone for p in want if p.word_index == k]
    ]
    pairs = [
        (g, w)
        for k in same
        for g, w in zip([p for p in got if p.word_index == k], [p for p in want if p.word_index == k], strict=True)
    ]
    return np.abs([[g.start - w.start, g.end - w.end] for g, w in pairs]).ravel(), len(same) / len(words)


@pytest.mark.parametrize("file", ["librivox_sense_sensibility_0870.wav", "librivox_sense_sensibility_0920.wav"])
def test_phones_for_words_on_long_clips_keep_the_whole_clip_boundaries(file, audio_by_file):
    """On clips of 40+ words, caller words (here: the aligner's, shifted 20 ms) get the phones of the whole-clip
    alignment, their boundaries within a frame or two."""
    row = next(r for r in CLIPS if r["file"] == file)
    audio = audio_by_file[row["file"]]
    aligned = align(audio, row["transcript"])
    assert len(aligned.words) > 16
    shifted = [Word(w.word, round(w.start + 0.02, 3), round(w.end + 0.02, 3)) for w in aligned.words]
    got = [Phone(p.phone, p.start - 0.02, p.end - 0.02, p.word_index) for p in phones_for_words(audio, shifted)]
    diff, same = _boundary_differences(got, aligned.phones)
    assert same >= 0.8
    assert np.percentile(diff, 95) <= 0.0201 and np.median(diff) <= 0.0051, sorted(diff)[-5:]


def test_phones_for_words_tile_each_callers_word_in_order(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "librivox_sense_sensibility_0870.wav")
    audio = audio_by_file[row["file"]]
    # The caller's own times (here: the aligner's, shifted 30 ms later and rounded to 1 ms), a word the
    # dictionary lacks in place of "dashwood", and punctuation the caller left in.
    words = [
        Word("dashwud" if w.word == "dashwood" else w.word + ("," if k == 3 else ""), round(w.start + 0.03, 3),
             round(w.end + 0.03, 3))
        for k, w in enumerate(align(audio, row["transcript"]).words)
    ]  # fmt: skip
    phones = phones_for_words(audio, words)
    assert [p.word_index for p in phones] == sorted(p.word_index for p in phones)  # in word order
    for k, w in enumerate(words):
        mine = [p for p in phones if p.word_index == k]
        assert mine, f"{w.word!r} has no phones"
        assert mine[0].start == pytest.approx(w.start, abs=1e-6) and mine[-1].end == pytest.approx(w.end, abs=1e-6)
        assert all(p.start < p.end for p in mine) and all(a.end == pytest.approx(b.start) for a, b in pairwise(mine))
        assert {p.phone for p in mine} <= ARPABET
    dashwud = [p.phone for p in phones if words[p.word_index].word == "dashwud"]
    assert dashwud[:2] == ["D", "AE"] and dashwud[-1] == "D"


def test_a_guessed_word_that_was_said_is_aligned_where_the_dictionary_word_is(audio_by_file):
    """A misspelt word gets a guessed pronunciation and lands where its dictionary spelling does."""
    row = next(r for r in CLIPS if "dashwood" in r["transcript"])
    audio = audio_by_file[row["file"]]
    known, guessed = align(audio, row["transcript"]), align(audio, row["transcript"].replace("dashwood", "dashwud"))
    assert guessed.ok and guessed.guessed == ["dashwud"]
    k = [w.word for w in known.words].index("dashwood")
    assert [w.word for w in guessed.words][k] == "dashwud"
    assert abs(guessed.words[k].start - known.words[k].start) <= 0.03
    assert abs(guessed.words[k].end - known.words[k].end) <= 0.03


def test_phones_for_words_falls_back_to_dictionary_phones_when_alignment_fails():
    noise = audio_from_array(np.random.default_rng(3).normal(0, 0.05, 32000).astype(np.float32), 16000)
    words = [Word("hello", 0.1, 0.5), Word("42", 0.6, 1.2), Word("zorblax", 1.3, 1.8), Word("!!", 1.85, 1.9)]
    phones = phones_for_words(noise, words)
    by_word = {k: [p for p in phones if p.word_index == k] for k in range(len(words))}
    assert [p.phone for p in by_word[0]] == ["HH", "AH", "L", "OW"]
    assert [p.phone for p in by_word[1]][:4] == ["F", "AO", "R", "T"]  # "forty two"
    assert len(by_word[2]) >= 5 and by_word[3] == []
    for k, ps in by_word.items():
        if ps:  # the phones tile the caller's word exactly, vowels longer than consonants
            assert ps[0].start == pytest.approx(words[k].start) and ps[-1].end == pytest.approx(words[k].end)
            assert all(a.end == pytest.approx(b.start) for a, b in pairwise(ps))
    hello = by_word[0]
    assert hello[1].end - hello[1].start > hello[0].end - hello[0].start


# ---------------------------------------------------------------- pronunciation guesses


def test_guessed_pronunciations():
    lookup = {"moon": ["M", "UW", "N"], "base": ["B", "EY", "S"], "bob": ["B", "AA", "B"]}.get
    assert guess_pronunciation("moonbase", lookup) == ["M", "UW", "N", "B", "EY", "S"]
    assert guess_pronunciation("bob's", lookup) == ["B", "AA", "B", "Z"]
    assert guess_pronunciation("bob'll", lookup) == ["B", "AA", "B", "L"]
    zorblax = guess_pronunciation("zorblax", lookup)
    assert zorblax is not None and zorblax[0] == "Z" and zorblax[-2:] == ["K", "S"]
    assert guess_pronunciation("zorblax's", lookup) == [*zorblax, "IH", "Z"]
    assert guess_pronunciation("make") == ["M", "EY", "K"]
    assert guess_pronunciation("knight") == ["N", "AY", "T"]
    assert guess_pronunciation("\u043c\u0438\u0440") is None
    assert guess_pronunciation("'") is None


def test_results_do_not_depend_on_what_was_aligned_before(audio_by_file):
    first, other = CLIPS[1], CLIPS[0]
    before = align(audio_by_file[first["file"]], first["transcript"])
    align(audio_by_file[other["file"]], other["transcript"])
    after = align(audio_by_file[first["file"]], first["transcript"])
    assert after.words == before.words and after.phones == before.phones


# ---------------------------------------------------------------- against pocketsphinx's own aligner


def _pocketsphinx_alignment(audio: Audio, words: list[str]) -> list[tuple[str, int, int, list[tuple[str, int]]]]:
    """pocketsphinx's two-pass alignment (word search, then phones and states): the aligner this one replaced,
    on the same acoustic model. (word, start frame, frames, [(phone, start frame)]), pauses left out."""
    import pocketsphinx

    from speechmesh.alignment import _pcm16

    pocketsphinx.set_loglevel("FATAL")
    dec = pocketsphinx.Decoder(lm=None, bestpath=False, loglevel="FATAL", topn=2)
    pcm = _pcm16(audio).tobytes()
    dec.set_align_text(" ".join(words))
    for second in (False, True):
        if second:
            dec.set_alignment()
        dec.start_utt()
        dec.process_raw(pcm, full_utt=True)
        dec.end_utt()
    alignment = dec.get_alignment()  # its entries live as long as it does
    return [
        (w.name, int(w.start), int(w.duration), [(p.name, int(p.start)) for p in w])
        for w in alignment
        if not w.name.startswith("<")
    ]


def test_boundaries_stay_within_a_frame_of_pocketsphinxs_two_pass_alignment(audio_by_file):
    word_diffs, phone_diffs, same = [], [], 0
    for row in CLIPS:
        audio = audio_by_file[row["file"]]
        mine = align(audio, row["transcript"])
        ref = _pocketsphinx_alignment(audio, [w.word for w in mine.words])
        assert len(ref) == len(mine.words)
        for (_, start, frames, _), w in zip(ref, mine.words, strict=True):
            word_diffs += [abs(start * 0.01 - w.start), abs((start + frames) * 0.01 - w.end)]
        ref_phones = [p for *_, ps in ref for p in ps]
        if [p for p, _ in ref_phones] == [p.phone for p in mine.phones]:
            same += 1
            phone_diffs += [abs(a * 0.01 - p.start) for (_, a), p in zip(ref_phones, mine.phones, strict=True)]
    # Most clips get the very phones pocketsphinx chose (a clip may take another pronunciation of a word), their
    # boundaries within one 10 ms frame at the 95th percentile; word edges agree as closely.
    assert same >= 5
    assert np.percentile(phone_diffs, 95) <= 0.0101
    assert np.median(word_diffs) <= 0.0051 and np.percentile(word_diffs, 90) <= 0.0301


def test_phones_for_words_on_audio_too_short_for_its_words_spreads_them_instead_of_failing():
    audio = audio_from_array(np.random.default_rng(4).normal(0, 0.05, 1600).astype(np.float32), 16000)
    words = [Word("hello", 0.0, 0.05), Word("wonderful", 0.05, 0.1), Word("world", 0.1, 0.1)]
    phones = phones_for_words(audio, words)
    assert {p.word_index for p in phones} == {0, 1, 2}
    assert [p.phone for p in phones if p.word_index == 0] == ["HH", "AH", "L", "OW"]


def test_a_caller_word_past_the_end_of_the_audio_leaves_the_others_aligned(audio_by_file):
    row = next(r for r in CLIPS if r["file"] == "cmusphinx_goforward.wav")
    audio = audio_by_file[row["file"]]
    aligned = align(audio, row["transcript"])
    late = Word("again", audio.duration + 1.0, audio.duration + 1.5)
    phones = phones_for_words(audio, [*aligned.words, late])
    mine = [p for p in phones if p.word_index < len(aligned.words)]
    assert [(p.phone, p.word_index) for p in mine] == [(p.phone, p.word_index) for p in aligned.phones]
    assert max(abs(a.start - b.start) for a, b in zip(mine, aligned.phones, strict=True)) <= 1e-3
    assert [p.phone for p in phones if p.word_index == len(aligned.words)] == ["AH", "G", "EH", "N"]
