"""Transcript front end: validation, and normalisation to the spoken words a forced aligner expects.

``normalise_transcript`` turns written English into lower-case words as they would be spoken: numbers,
ordinals, years, decimals, percentages, money and clock times become words (num2words), common title
abbreviations are expanded, punctuation is dropped (apostrophes inside words are kept: "don't",
"john's"), hyphenated words are split, typographic quotes and dashes are folded to ASCII and accents
are removed from Latin letters ("café" -> "cafe"), because the pronouncing dictionary is plain ASCII.
"""

from __future__ import annotations

import re
import unicodedata

from .errors import InvalidTextError

MAX_TRANSCRIPT_CHARS = 5000

# Numbers longer than this are read digit by digit (phone numbers, IDs), which is also how people say them.
_MAX_CARDINAL_DIGITS = 12

_QUOTES = str.maketrans(
    {
        "\u2018": "'", "\u2019": "'", "\u201a": "'", "\u201b": "'", "\u2032": "'", "\u02bc": "'", "\u0060": "'",
        "\u00b4": "'", "\u201c": '"', "\u201d": '"', "\u201e": '"', "\u201f": '"', "\u00ab": '"', "\u00bb": '"',
        "\u2033": '"', "\u2010": "-", "\u2011": "-", "\u2012": " - ", "\u2013": " - ", "\u2014": " - ",
        "\u2015": " - ", "\u2212": "-", "\u00a0": " ", "\u2026": " ... ",
    }
)  # fmt: skip
# Latin letters that NFKD does not decompose into an ASCII base letter.
_LATIN_EXTRA = str.maketrans({"ß": "ss", "æ": "ae", "Æ": "AE", "ø": "o", "Ø": "O", "œ": "oe", "Œ": "OE",
                              "ł": "l", "Ł": "L", "đ": "d", "Đ": "D", "þ": "th", "Þ": "TH", "ð": "dh", "Ð": "DH",
                              "ı": "i"})  # fmt: skip

_ABBREVIATIONS = {
    "mr": "mister", "mrs": "missus", "dr": "doctor", "prof": "professor", "jr": "junior",
    "sr": "senior", "vs": "versus", "etc": "et cetera", "approx": "approximately", "dept": "department",
    "mt": "mount", "ft": "feet", "lb": "pounds", "lbs": "pounds", "oz": "ounces", "km": "kilometers",
    "kg": "kilograms", "cm": "centimeters", "mm": "millimeters",
}  # fmt: skip
# Expanded only when written with a full stop ("Dr."), so that e.g. "ms" or "ft" as plain words stay as they are.
_ABBREV_RE = re.compile(r"\b(" + "|".join(_ABBREVIATIONS) + r")\.", re.IGNORECASE)
# "St." is "saint" before a name and "street" after one.
_SAINT_RE = re.compile(r"\bSt\.?(?=\s+[A-Z])")
_STREET_RE = re.compile(r"(?<=[a-z])\s+St\b\.?", re.IGNORECASE)

_CURRENCY = {"$": ("dollar", "dollars", "cent", "cents"), "£": ("pound", "pounds", "penny", "pence"),
             "€": ("euro", "euros", "cent", "cents"), "¥": ("yen", "yen", "sen", "sen")}  # fmt: skip
_SCALES = {"k": "thousand", "thousand": "thousand", "m": "million", "mn": "million", "million": "million",
           "bn": "billion", "b": "billion", "billion": "billion", "trillion": "trillion"}  # fmt: skip
_NUM = r"\d[\d,]*(?:\.\d+)?"
_MONEY_RE = re.compile(
    r"([$£€¥])\s?(" + _NUM + r")(?:\s?(thousand|million|billion|trillion|bn|mn|k|m|b)\b)?", re.IGNORECASE
)
_PERCENT_RE = re.compile(r"(" + _NUM + r")\s?%")
_ORDINAL_RE = re.compile(r"\b(\d+)(st|nd|rd|th)\b", re.IGNORECASE)
_DECADE_RE = re.compile(r"(?<![\d.,])(\d{2,4})'?s\b")
_TIME_RE = re.compile(r"\b(\d{1,2}):(\d{2})\b(?:\s?([ap])\.?m\b\.?)?", re.IGNORECASE)
_NEGATIVE_RE = re.compile(r"(?<![\w.])-(?=\d)")
_NUMBER_RE = re.compile(_NUM)
# A four-digit number reads as a year ("nineteen ninety-nine") after these words or when nothing follows it.
_YEAR_CUES = frozenset(
    "in since from until till by of year years circa around before after during to the early late mid summer "
    "winter spring autumn fall january february march april may june july august september october november "
    "december born died".split()
)


def validate_transcript(text: object) -> str:
    """Check a caller's transcript and return it cleaned (NFC, control characters removed, stripped).

    Raises InvalidTextError when it is not text, is over MAX_TRANSCRIPT_CHARS characters, or holds no word.
    """
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            raise InvalidTextError("the transcript is not UTF-8 text; send it as UTF-8.") from None
    if not isinstance(text, str):
        raise InvalidTextError(f"the transcript must be a string, got {type(text).__name__}.")
    if len(text) > MAX_TRANSCRIPT_CHARS:
        raise InvalidTextError(
            f"the transcript is {len(text)} characters long, over the limit of {MAX_TRANSCRIPT_CHARS}; "
            "shorten it or split the audio and transcript into parts."
        )
    cleaned = "".join(" " if _is_control(ch) else ch for ch in unicodedata.normalize("NFC", text))
    cleaned = re.sub(r"\s+", " ", cleaned).strip()
    if not any(ch.isalnum() for ch in cleaned):
        what = "is empty" if not cleaned and not text else "holds no letters or digits"
        raise InvalidTextError(
            f"the transcript {what}; send the words spoken in the audio, or omit the transcript to have "
            "the speech recognised."
        )
    return cleaned


def normalise_transcript(text: str) -> list[str]:
    """Written text to the list of lower-case spoken words, e.g. "Dr. Smith paid $5 on the 21st!" ->
    ["doctor", "smith", "paid", "five", "dollars", "on", "the", "twenty", "first"]."""
    text = unicodedata.normalize("NFKC", text).translate(_QUOTES)
    text = "".join(" " if _is_control(ch) else ch for ch in text)
    text = _fold_accents(text)
    text = _expand_abbreviations(text)
    text = _expand_numbers(text)
    text = text.replace("&", " and ").replace("@", " at ").replace("+", " plus ").replace("=", " equals ")
    text = text.lower()
    # Keep an apostrophe only between two letters ("don't"); quote marks and trailing ones ("students'") go.
    text = re.sub(r"(?<![^\W\d_])'|'(?![^\W\d_])", " ", text)
    # Everything that is neither a letter nor an in-word apostrophe separates words (this splits hyphens).
    text = re.sub(r"[^\w']|[\d_]", " ", text)
    return text.split()


def _is_control(ch: str) -> bool:
    return unicodedata.category(ch) in ("Cc", "Cf", "Cs", "Co", "Cn") or ch in "\u2028\u2029"


def _fold_accents(text: str) -> str:
    text = text.translate(_LATIN_EXTRA)
    decomposed = unicodedata.normalize("NFKD", text)
    # Drop combining marks from letters only when the base is ASCII; other scripts are left intact.
    out: list[str] = []
    for ch in decomposed:
        if unicodedata.combining(ch) and out and out[-1].isascii():
            continue
        out.append(ch)
    return unicodedata.normalize("NFC", "".join(out))


def _expand_abbreviations(text: str) -> str:
    text = _SAINT_RE.sub("saint", text)
    text = _STREET_RE.sub(" street", text)
    return _ABBREV_RE.sub(lambda m: _ABBREVIATIONS[m.group(1).lower()], text)


def _words(n: int, **kwargs: object) -> str:
    from num2words import num2words  # loads every language (0.1 s): only transcripts with numbers need it

    return num2words(n, lang="en", **kwargs)


def _cardinal(digits: str) -> str:
    """An integer (no sign, no commas) in words; very long numbers digit by digit."""
    if len(digits) > _MAX_CARDINAL_DIGITS:
        return _digits(digits)
    return _words(int(digits))


def _digits(digits: str) -> str:
    return " ".join(_words(int(d)) for d in digits)


def _number(token: str) -> str:
    """Digits to words: "1,234.50" -> "one thousand, two hundred and thirty-four point five zero"."""
    whole, _, frac = token.replace(",", "").partition(".")
    spoken = _cardinal(whole or "0")
    return f"{spoken} point {_digits(frac)}" if frac else spoken


def _money(m: re.Match) -> str:
    one, many, sub_one, sub_many = _CURRENCY[m.group(1)]
    amount, scale = m.group(2).replace(",", ""), m.group(3)
    if scale:  # "$5 million" -> "five million dollars", "$2.5bn" -> "two point five billion dollars"
        return f" {_number(amount)} {_SCALES[scale.lower()]} {many} "
    whole, _, frac = amount.partition(".")
    spoken = f"{_cardinal(whole or '0')} {one if whole.lstrip('0') == '1' else many}"
    if frac and len(frac) == 2 and int(frac):
        spoken += f" and {_words(int(frac))} {sub_one if int(frac) == 1 else sub_many}"
    elif frac and len(frac) != 2:
        spoken = f"{_number(amount)} {many}"
    return f" {spoken} "


def _decade(m: re.Match) -> str:
    digits = m.group(1)
    if len(digits) == 4 and not (1000 <= int(digits) <= 2099):
        return m.group(0)
    spoken = _words(int(digits), to="year") if len(digits) == 4 else _words(int(digits))
    if len(digits) == 3 and spoken.startswith("one hundred"):
        spoken = spoken[len("one ") :]  # "100s" -> "hundreds"
    head, _, last = spoken.rpartition(" ")
    plural = last[:-1] + "ies" if last.endswith("y") else last + "s"  # "nineties", "hundreds", "thousands"
    return f" {head} {plural} " if head else f" {plural} "


def _clock(m: re.Match) -> str:
    hours, minutes, meridiem = int(m.group(1)), int(m.group(2)), m.group(3)
    if hours > 24 or minutes > 59:
        return f" {_words(hours)} {_words(minutes)} "
    if minutes == 0:
        spoken = f"{_words(hours)} o'clock" if not meridiem else _words(hours)
    elif minutes < 10:
        spoken = f"{_words(hours)} oh {_words(minutes)}"
    else:
        spoken = f"{_words(hours)} {_words(minutes)}"
    return f" {spoken} {meridiem.lower() + ' m' if meridiem else ''} "


def _plain_number(m: re.Match, text: str) -> str:
    token = m.group(0).rstrip(",")
    tail = m.group(0)[len(token) :]
    if re.fullmatch(r"\d{4}", token) and 1100 <= int(token) <= 2099:
        before = re.findall(r"[A-Za-z]+", text[max(0, m.start() - 20) : m.start()])
        after = text[m.end() :].lstrip()
        if (before and before[-1].lower() in _YEAR_CUES) or not after or not after[0].isalpha():
            return f" {_words(int(token), to='year')} {tail}"
    if "," in token and not re.fullmatch(r"\d{1,3}(,\d{3})+(\.\d+)?", token):
        # "1,2,3" is a list, not a number with thousands separators.
        return " , ".join(_number(part) for part in token.split(",") if part) + tail
    return f" {_number(token)} {tail}"


def _expand_numbers(text: str) -> str:
    text = _MONEY_RE.sub(_money, text)
    text = _PERCENT_RE.sub(lambda m: f" {_number(m.group(1))} percent ", text)
    text = _TIME_RE.sub(_clock, text)
    text = _ORDINAL_RE.sub(lambda m: f" {_words(int(m.group(1)), to='ordinal')} ", text)
    text = _DECADE_RE.sub(_decade, text)
    text = _NEGATIVE_RE.sub(" minus ", text)
    text = re.sub(r"#\s?(?=\d)", " number ", text)
    # Digits glued to letters ("mp3", "covid19") are read apart.
    text = re.sub(r"(?<=[^\W\d_])(?=\d)|(?<=\d)(?=[^\W\d_])", " ", text)
    return _NUMBER_RE.sub(lambda m: _plain_number(m, text), text)
