"""Transcript normalisation to spoken words, and transcript validation."""

from __future__ import annotations

import pytest

from speechmesh.errors import InvalidTextError
from speechmesh.text import MAX_TRANSCRIPT_CHARS, normalise_transcript, validate_transcript


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("Hello, World!", "hello world"),
        ("Don't touch John's car.", "don't touch john's car"),
        ("The students' books", "the students books"),
        ("He said 'hello' twice", "he said hello twice"),
        ("It is 42.", "it is forty two"),
        ("In 1999 we met", "in nineteen ninety nine we met"),
        ("It was 1999.", "it was nineteen ninety nine"),
        ("1999 people came", "one thousand nine hundred and ninety nine people came"),
        ("pi is about 3.14", "pi is about three point one four"),
        ("3.50", "three point five zero"),
        ("10% off", "ten percent off"),
        ("2.5 %", "two point five percent"),
        ("It cost $5.", "it cost five dollars"),
        ("$1.01", "one dollar and one cent"),
        ("£3.50", "three pounds and fifty pence"),
        ("$2.5 million", "two point five million dollars"),
        ("the 21st century", "the twenty first century"),
        ("2nd and 3rd and 100th", "second and third and one hundredth"),
        ("the 1990s and 80s", "the nineteen nineties and eighties"),
        ("at 10:30 or 7:05 or 3:00", "at ten thirty or seven oh five or three o'clock"),
        ("1,000,000 stars", "one million stars"),
        ("-5 degrees", "minus five degrees"),
        ("room #4", "room number four"),
        ("mp3 files", "mp three files"),
        ("well-known e-mail", "well known e mail"),
        ("R&D @ home", "r and d at home"),
        ("\u201cSmart\u201d quotes \u2014 and \u2018single\u2019 ones", "smart quotes and single ones"),
        ("It\u2019s fine", "it's fine"),
        ("Caf\u00e9 na\u00efve Stra\u00dfe", "cafe naive strasse"),
        ("  lots \t of\n\nspace  ", "lots of space"),
        ("Dr. Smith met Mr. Jones on Baker St.", "doctor smith met mister jones on baker street"),
        ("St. Louis", "saint louis"),
        ("\uff21\uff22\uff23", "abc"),  # full-width letters
        ("...", ""),
    ],
)
def test_normalise_transcript(text, words):
    assert normalise_transcript(text) == words.split()


def test_very_long_digit_strings_are_read_digit_by_digit():
    assert normalise_transcript("call 0123456789012345") == ["call"] + (
        "zero one two three four five six seven eight nine zero one two three four five".split()
    )


def test_non_latin_words_are_kept_for_the_aligner_to_report():
    assert normalise_transcript("\u043f\u0440\u0438\u0432\u0435\u0442 world") == [
        "\u043f\u0440\u0438\u0432\u0435\u0442",
        "world",
    ]


def test_validate_returns_cleaned_text():
    assert validate_transcript("  Hello\x00 world\u200b!\n") == "Hello world !"
    assert validate_transcript(b"caf\xc3\xa9") == "café"
    assert validate_transcript("x" * MAX_TRANSCRIPT_CHARS) == "x" * MAX_TRANSCRIPT_CHARS


@pytest.mark.parametrize(
    ("value", "fragment"),
    [
        ("x" * (MAX_TRANSCRIPT_CHARS + 1), f"over the limit of {MAX_TRANSCRIPT_CHARS}"),
        ("\x00\x01\x02\x7f", "holds no letters or digits"),
        ("?!... --", "holds no letters or digits"),
        ("", "is empty"),
        (b"\xff\xfe\x00", "not UTF-8"),
        (42, "must be a string, got int"),
        (None, "must be a string, got NoneType"),
    ],
)
def test_validate_refuses_unusable_transcripts(value, fragment):
    with pytest.raises(InvalidTextError) as info:
        validate_transcript(value)
    assert fragment in info.value.detail
    assert info.value.http_status == 400
