"""Caller-supplied word timestamps: what parse_words accepts, and the message for each kind of bad input."""

from __future__ import annotations

import json

import pytest

from speechmesh.errors import InvalidWordsError
from speechmesh.words import END_TOLERANCE_S, Phone, Word, parse_words, phones_from_json, phones_to_json, words_to_json

GOOD = [{"word": "go", "start": 0.46, "end": 0.64}, {"word": "forward", "start": 0.64, "end": 1.17}]


def test_parses_json_text_bytes_and_lists_alike():
    expected = [Word("go", 0.46, 0.64), Word("forward", 0.64, 1.17)]
    assert parse_words(GOOD) == expected
    assert parse_words(json.dumps(GOOD)) == expected
    assert parse_words(json.dumps(GOOD).encode()) == expected


def test_strips_word_text_and_accepts_integer_seconds_and_overlaps():
    words = parse_words([{"word": "  hi ", "start": 0, "end": 1}, {"word": "there", "start": 0.5, "end": 2}])
    assert words == [Word("hi", 0.0, 1.0), Word("there", 0.5, 2.0)]


def test_end_slightly_past_the_audio_is_clamped_to_its_end():
    words = parse_words([{"word": "end", "start": 1.0, "end": 2.0 + END_TOLERANCE_S / 2}], duration=2.0)
    assert words == [Word("end", 1.0, 2.0)]


@pytest.mark.parametrize(
    ("value", "duration", "fragment"),
    [
        ("{not json", None, "not valid JSON"),
        (b"\xff\xfe", None, "not valid JSON"),
        ({"word": "go", "start": 0, "end": 1}, None, "must be a JSON list"),
        ('"go"', None, "must be a JSON list"),
        ([], None, "empty list"),
        (["go"], None, "words[0] must be an object"),
        ([{"start": 0, "end": 1}], None, "words[0] lacks word"),
        ([{"word": "go", "end": 1}], None, "words[0] lacks start"),
        ([{"word": "go"}], None, "lacks start, end"),
        ([{"word": "   ", "start": 0, "end": 1}], None, "non-empty string"),
        ([{"word": 7, "start": 0, "end": 1}], None, "non-empty string"),
        ([{"word": "go", "start": "soon", "end": 1}], None, "must be numbers of seconds"),
        ([{"word": "go", "start": None, "end": 1}], None, "must be numbers of seconds"),
        ([{"word": "go", "start": True, "end": 2}], None, "must be numbers of seconds"),
        ([{"word": "go", "start": float("nan"), "end": 1}], None, "not a finite number"),
        ([{"word": "go", "start": 0, "end": float("inf")}], None, "not a finite number"),
        ('[{"word": "go", "start": NaN, "end": 1}]', None, "not a finite number"),
        ([{"word": "go", "start": -0.5, "end": 1}], None, "starts before 0 s"),
        ([{"word": "go", "start": 1.0, "end": 1.0}], None, "start 1.0 ≥ end 1.0"),
        ([{"word": "go", "start": 1.5, "end": 1.0}], None, "every word must end after it starts"),
        (GOOD[::-1], None, "list words in time order"),
        ([{"word": "go", "start": 0.5, "end": 3.0}], 2.0, "after the audio ends (2.000 s)"),
        ([{"word": "go", "start": 2.01, "end": 2.04}], 2.0, "at or after the audio ends"),
    ],
)
def test_each_kind_of_bad_input_names_the_problem(value, duration, fragment):
    with pytest.raises(InvalidWordsError) as info:
        parse_words(value, duration)
    assert fragment in info.value.detail
    assert info.value.http_status == 400


def test_the_message_points_at_the_offending_word():
    words = [*GOOD, {"word": "ten", "start": 0.3, "end": 1.5}]
    with pytest.raises(
        InvalidWordsError, match=r"words\[2\] \('ten'\) starts at 0.3 s, before words\[1\] \('forward'\)"
    ):
        parse_words(words)


def test_json_round_trip_of_words_and_phones():
    words = parse_words(GOOD)
    assert parse_words(words_to_json(words)) == words
    phones = [Phone("G", 0.46, 0.54, 0), Phone("OW", 0.54, 0.64, 0)]
    assert phones_from_json(json.loads(json.dumps(phones_to_json(phones)))) == phones
