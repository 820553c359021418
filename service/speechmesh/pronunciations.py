"""Pronunciations: every variant the bundled CMU dictionary gives a word, and a guess for words it lacks.

The dictionary is the one inside the pocketsphinx wheel (``cmudict-en-us.dict``, 134k entries with their
variants such as "the(2)"); it is read once per process. Words it lacks get a pronunciation guessed from a
possessive/contraction of a known word, from two known words ("moonbase"), or from English letter-to-sound
rules (``guess_pronunciation``).
"""

from __future__ import annotations

import bisect
import re
from functools import cache, lru_cache

import numpy as np

from .acoustic import model_dir

PHONE_SET = frozenset(
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW V W Y Z ZH".split()
)
VOWEL_PHONES = frozenset("AA AE AH AO AW AY EH ER EY IH IY OW OY UH UW".split())


@cache
def _dictionary() -> tuple[bytes, list[int]]:
    """The dictionary file and the offset of each of its lines. Its words are sorted (bytewise) with each word's
    variants right after it, so a lookup is a binary search: nothing is parsed until a word is asked for, which
    keeps a cold start from reading 134k entries."""
    data = (model_dir() / "cmudict-en-us.dict").read_bytes()
    starts = np.r_[0, np.flatnonzero(np.frombuffer(data, np.uint8) == ord("\n")) + 1]
    return data, starts[starts < len(data)].tolist()


def _entry(data: bytes, start: int) -> tuple[bytes, bytes]:
    """(word without its variant number, phones) of the line at ``start``."""
    end = data.find(b"\n", start)
    word, _, phones = data[start : end if end >= 0 else None].partition(b" ")
    if word.endswith(b")"):
        word = word[: word.rindex(b"(")]
    return word, phones


@lru_cache(maxsize=1 << 16)  # bounded: request words are open-ended
def variants(word: str) -> tuple[tuple[str, ...], ...]:
    """Every dictionary pronunciation of a normalised (lower-case) word, the main one first; () if none."""
    data, starts = _dictionary()
    key = word.encode("utf-8")
    i = bisect.bisect_left(range(len(starts)), key, key=lambda k: _entry(data, starts[k])[0])
    found = []
    while i < len(starts):
        entry, phones = _entry(data, starts[i])
        if entry != key:
            break
        found.append(tuple(phones.decode("ascii").split()))
        i += 1
    return tuple(found)


def lookup(word: str) -> list[str] | None:
    """The main dictionary pronunciation of ``word``, or None."""
    found = variants(word)
    return list(found[0]) if found else None


def pronunciations(word: str) -> tuple[tuple[tuple[str, ...], ...], bool]:
    """(pronunciations, guessed) of a normalised word: the dictionary's variants, else one guessed; none when the
    word has no Latin letters."""
    found = variants(word)
    if found:
        return found, False
    guess = guess_pronunciation(word, lookup)
    return ((tuple(guess),), True) if guess else ((), False)


def pronounce(word: str) -> list[str]:
    """The main pronunciation of a normalised word (``pronunciations``' first), [] if it has none."""
    found, _ = pronunciations(word)
    return list(found[0]) if found else []


_CLITICS = {"s": None, "ll": ["L"], "re": ["R"], "ve": ["V"], "d": ["D"], "m": ["M"], "t": ["T"]}


def guess_pronunciation(word: str, lookup=None) -> list[str] | None:
    """ARPAbet phones for a lower-case word the dictionary lacks, or None when it has no Latin letters.

    Tries, in order: a clitic on a known word ("zorblax's", "bob'll"), two known words ("moonbase"), then
    letter-to-sound rules. ``lookup`` maps a word to its dictionary phones or None.
    """
    lookup = lookup or (lambda _w: None)
    word = word.lower()
    if not re.fullmatch(r"[a-z']*[a-z][a-z']*", word):
        return None
    if "'" in word:
        base, _, clitic = word.rpartition("'")
        if base and clitic in _CLITICS and re.fullmatch(r"[a-z]+", base):
            base_pron = lookup(base) or guess_pronunciation(base, lookup)
            if base_pron:
                return base_pron + (_plural_s(base_pron) if clitic == "s" else _CLITICS[clitic])
        word = word.replace("'", "")
    if len(word) >= 6:
        for cut in range(len(word) - 3, 2, -1):
            head, tail = lookup(word[:cut]), lookup(word[cut:])
            if head and tail:
                return head + tail
    phones = _letters_to_phones(word)
    return phones if phones and all(p in PHONE_SET for p in phones) else None


def _plural_s(pron: list[str]) -> list[str]:
    last = pron[-1]
    if last in ("S", "Z", "SH", "ZH", "CH", "JH"):
        return ["IH", "Z"]
    return ["S"] if last in ("P", "T", "K", "F", "TH") else ["Z"]


def _letters_to_phones(w: str) -> list[str]:
    """English letter-to-sound rules: a rough guess, good enough to give the aligner the right number and kind
    of phones. Rules are tried in order at each position; the first whose letters and context match wins."""
    out: list[str] = []
    i = 0
    while i < len(w):
        if i > 0 and w[i] == w[i - 1] and w[i] not in "aeiouy" and w[i] != "c":
            i += 1  # doubled consonants are one sound ("ll", "tt")
            continue
        for letters, phones, cond in _RULES:
            j = i + len(letters)
            if w.startswith(letters, i) and (cond is None or cond(w, i, j)):
                out.extend(phones.split())
                i = j
                break
        else:
            i += 1
    return [p for k, p in enumerate(out) if k == 0 or p != out[k - 1] or p in VOWEL_PHONES]


def _ch(w: str, k: int) -> str:
    return w[k] if 0 <= k < len(w) else ""


def _is_v(c: str) -> bool:
    return c != "" and c in "aeiouy"


def _start(w: str, i: int, j: int) -> bool:
    return i == 0


def _end(w: str, i: int, j: int) -> bool:
    return j == len(w)


def _front(w: str, i: int, j: int) -> bool:
    return _ch(w, j) in ("e", "i", "y")


def _before_v(w: str, i: int, j: int) -> bool:
    return _is_v(_ch(w, j))


def _not_before_v(w: str, i: int, j: int) -> bool:
    return not _is_v(_ch(w, j))


def _after_v(w: str, i: int, j: int) -> bool:
    return _is_v(_ch(w, i - 1))


def _earlier_vowel(w: str, i: int, j: int) -> bool:
    return any(c in "aeiouy" for c in w[:i])


def _magic_e(w: str, i: int, j: int) -> bool:
    # vowel + one consonant + "e" at the end (or before -s, -d, -ly ...): "make", "hoped", "lately"
    c, e = _ch(w, j), _ch(w, j + 1)
    return c != "" and not _is_v(c) and c not in "wx" and e == "e" and w[j + 2 :] in ("", "s", "d", "ly", "ment", "ful")


def _final_ed(voicing: str):
    def cond(w: str, i: int, j: int) -> bool:
        if j != len(w) or i < 2:
            return False
        prev = w[i - 1]
        if voicing == "id":
            return prev in "td"
        if voicing == "t":
            voiceless_s = prev == "s" and not _is_v(w[i - 2])  # "passed", but "raised" is voiced
            return prev in "pkfxc" or voiceless_s or w[i - 2 : i] in ("sh", "ch")
        return True

    return cond


def _sibilant_es(w: str, i: int, j: int) -> bool:
    return j == len(w) and i >= 2 and (w[i - 1] in "sxz" or w[i - 2 : i] in ("ch", "sh"))


def _consonant_le(w: str, i: int, j: int) -> bool:
    return j == len(w) and i >= 2 and not _is_v(w[i - 1])


def _s_voiced(w: str, i: int, j: int) -> bool:
    # final -s after a voiced sound, or s between vowels ("dogs", "rose")
    prev = _ch(w, i - 1)
    return (j == len(w) and i > 0 and prev not in "ptkfhs") or (_is_v(prev) and _is_v(_ch(w, j)) and i > 1)


_RULES = [
    ("tion", "SH AH N", None),
    ("sion", "ZH AH N", _after_v),
    ("sion", "SH AH N", None),
    ("cial", "SH AH L", None),
    ("tial", "SH AH L", None),
    ("cious", "SH AH S", None),
    ("tious", "SH AH S", None),
    ("ture", "CH ER", None),
    ("ous", "AH S", _end),
    ("eigh", "EY", None),
    ("augh", "AO", None),
    ("ough", "AO", None),
    ("igh", "AY", None),
    ("tch", "CH", None),
    ("dge", "JH", None),
    ("sch", "S K", None),
    ("air", "EH R", None),
    ("are", "EH R", _end),
    ("ear", "IH R", None),
    ("eer", "IH R", None),
    ("ire", "AY ER", _end),
    ("ore", "AO R", _end),
    ("ure", "UH R", _end),
    ("ed", "IH D", _final_ed("id")),
    ("ed", "T", _final_ed("t")),
    ("ed", "D", _final_ed("d")),
    ("es", "IH Z", _sibilant_es),
    ("le", "AH L", _consonant_le),
    ("ph", "F", None),
    ("sh", "SH", None),
    ("ch", "CH", None),
    ("th", "TH", None),
    ("wh", "W", None),
    ("ck", "K", None),
    ("ng", "NG", None),
    ("nk", "NG K", None),
    ("qu", "K W", None),
    ("gh", "G", _start),
    ("gh", "", None),
    ("kn", "N", _start),
    ("wr", "R", _start),
    ("gn", "N", lambda w, i, j: i == 0 or j == len(w)),
    ("mb", "M", _end),
    ("ps", "S", _start),
    ("sc", "S", _front),
    ("cc", "K S", _front),
    ("cc", "K", None),
    ("ee", "IY", None),
    ("ea", "IY", None),
    ("ie", "IY", None),
    ("ei", "EY", None),
    ("ey", "IY", _end),
    ("ey", "EY", None),
    ("ai", "EY", None),
    ("ay", "EY", None),
    ("oa", "OW", None),
    ("oe", "OW", _end),
    ("oo", "UW", None),
    ("ou", "AW", None),
    ("ow", "OW", _end),
    ("ow", "AW", None),
    ("oi", "OY", None),
    ("oy", "OY", None),
    ("au", "AO", None),
    ("aw", "AO", None),
    ("ew", "UW", None),
    ("ue", "UW", None),
    ("ui", "UW", None),
    ("eu", "UW", None),
    ("ar", "AA R", _not_before_v),
    ("er", "ER", _not_before_v),
    ("ir", "ER", _not_before_v),
    ("ur", "ER", _not_before_v),
    ("yr", "ER", _not_before_v),
    ("or", "AO R", _not_before_v),
    ("a", "EY", _magic_e),
    ("e", "IY", _magic_e),
    ("i", "AY", _magic_e),
    ("o", "OW", _magic_e),
    ("u", "UW", _magic_e),
    ("e", "", lambda w, i, j: j == len(w) and _earlier_vowel(w, i, j)),
    ("e", "IY", _end),
    ("o", "OW", _end),
    ("a", "AH", _end),
    ("i", "IY", _end),
    ("u", "UW", _end),
    ("y", "Y", lambda w, i, j: i == 0 and _before_v(w, i, j)),
    ("y", "IY", lambda w, i, j: j == len(w) and _earlier_vowel(w, i, j)),
    ("y", "AY", _end),
    ("y", "IH", None),
    ("a", "AE", None),
    ("e", "EH", None),
    ("i", "IH", None),
    ("o", "AA", None),
    ("u", "AH", None),
    ("c", "S", _front),
    ("c", "K", None),
    ("g", "JH", _front),
    ("g", "G", None),
    ("s", "Z", _s_voiced),
    ("s", "S", None),
    ("x", "Z", _start),
    ("x", "K S", None),
    ("h", "HH", _before_v),
    ("h", "", None),
    ("j", "JH", None),
    ("q", "K", None),
    ("b", "B", None),
    ("d", "D", None),
    ("f", "F", None),
    ("k", "K", None),
    ("l", "L", None),
    ("m", "M", None),
    ("n", "N", None),
    ("p", "P", None),
    ("r", "R", None),
    ("t", "T", None),
    ("v", "V", None),
    ("w", "W", None),
    ("z", "Z", None),
]
