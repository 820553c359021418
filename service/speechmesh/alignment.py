"""Forced alignment of a transcript to speech with pocketsphinx: word and phone times.

The transcript is normalised to spoken words (``text.normalise_transcript``), each word is looked up in the
bundled CMU pronouncing dictionary, and pocketsphinx's US-English acoustic model aligns the word sequence to
the audio in two passes (words, then phones and states). Words the dictionary lacks get a pronunciation
guessed from a possessive/contraction of a known word, from two known words ("moonbase"), or from
English letter-to-sound rules; only words with no Latin letters at all are left out and reported.

A word with a guessed pronunciation may not have been spoken at all, so a first pass with a grammar that may
skip such words decides which of them are in the audio; the others are left out and reported in
``unaligned`` rather than forced in, where they would pull their neighbours' times off. That pass is the word
pass of the alignment too (``REUSE_WORD_SEARCH``).

Caller word timestamps (``phones_for_words``) are aligned ``CALLER_GROUP_WORDS`` words at a time, each group over
its own span, and the phones fitted into the caller's words, whose times are kept.

A forced aligner always finds *some* path, so the result is checked: the per-frame acoustic score of the
alignment is compared with that of an unconstrained phone loop over the same audio (a goodness-of-
pronunciation measure that does not depend on the recording level or noise floor). Text that does not match
the audio, and silence, give ``ok=False`` with a message rather than an exception, so callers can go on
audio-only. Decoding starts from a fresh feature state for every utterance, so results do not depend on
what was aligned before.

Decoders are slow to create and not thread-safe, so each thread keeps its own (``threading.local``).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field

import numpy as np

from .audio import SAMPLE_RATE, Audio, resample_16k
from .errors import InvalidTextError
from .text import normalise_transcript, validate_transcript
from .words import Phone, Word

FRAME_S = 0.01  # pocketsphinx's default frame rate is 100 frames per second
MIN_FRAMES_PER_PHONE = 3  # each phone HMM has three emitting states and no skips
# Mean per-frame gap (in pocketsphinx log units) between the forced alignment and a free phone loop below which
# the transcript is taken not to match the audio. Matching speech, clean or noisy, scores about -5 to -25;
# unrelated text -40 and lower.
MIN_FIT_PER_FRAME = -32.0
_LOOP_MARGIN = 5.0
# The first try: pocketsphinx's default beams and the best 2 Gaussians of each mixture (default 4). On real
# speech they take about 20 % less CPU than the fallback below, with phone boundaries within 10 ms at the 95th
# percentile (a quarter of an animation frame) and no clip lost (benchmarks/alignment_settings.py); alignment is
# most of a request's cost.
_FAST = {"topn": 2}
# The second try, when the first lost the path (some noisy audio, slightly loose transcripts): wide beams and
# every Gaussian pocketsphinx scores by default.
_WIDE_BEAMS = {"beam": 1e-80, "wbeam": 1e-60, "pbeam": 1e-80}
# Caller word timestamps are aligned this many words at a time, each group over just its own span of the audio
# rather than the whole clip: pocketsphinx's phone/state pass keeps every phone it has entered active to the end,
# so its cost grows faster than the length aligned at once. Groups of 16 keep the phone boundaries inside words
# within about 10 ms of whole-clip alignment at the 95th percentile and save a quarter of the CPU on a 25 s clip
# (less on short ones); groups of 8 save a little more but move boundaries twice as far, as each group's cepstral
# mean comes from less audio (benchmarks/alignment_cost.py). No margin around a group: a neighbour's sounds in it
# would be taken into the group's first or last word.
CALLER_GROUP_WORDS = 16
# A transcript with guessed words is first searched with a grammar that may skip them (``spoken_subset``); that
# search is the word-level pass of the alignment too, so the aligner goes straight on to the phone pass. False
# searches again, as before (benchmarks/alignment_cost.py compares the two).
REUSE_WORD_SEARCH = True
# Prior probability that a word with a guessed pronunciation is not in the audio (see _Decoders.spoken_subset).
_SKIP_PROB = 0.5
# A decoder's dictionary grows with guessed words; start a fresh one past this many so memory stays bounded.
_MAX_ADDED_WORDS = 5000
_NON_WORDS = ("<", "[", "+", "(")  # <s>, </s>, <sil>, [NOISE], +NSN+, (NULL) ...
_VARIANT = re.compile(r"\(\d+\)$")
_PHONE_SET = frozenset(
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW V W Y Z ZH".split()
)
_VOWEL_PHONES = frozenset("AA AE AH AO AW AY EH ER EY IH IY OW OY UH UW".split())


@dataclass
class Alignment:
    """Timed words and phones for a transcript; ``Phone.word_index`` points into ``words``."""

    words: list[Word] = field(default_factory=list)
    phones: list[Phone] = field(default_factory=list)
    unaligned: list[str] = field(default_factory=list)  # transcript words left out (no pronunciation)
    ok: bool = True  # False: nothing usable was aligned; ``message`` says why
    message: str = ""
    guessed: list[str] = field(default_factory=list)  # aligned with a guessed pronunciation (not in the dictionary)
    fit: float | None = None  # mean per-frame score gap to the best free phone sequence; see MIN_FIT_PER_FRAME


# ---------------------------------------------------------------- public API


def align(audio: Audio, transcript: str) -> Alignment:
    """Force-align ``transcript`` to ``audio``. Never raises for text that does not fit the audio: see ``ok``.

    Raises InvalidTextError only for a transcript that is not usable text at all (see validate_transcript).
    """
    tokens = normalise_transcript(validate_transcript(transcript))
    result, _ = _align_tokens(audio, tokens)
    return result


def phones_for_words(audio: Audio, words: list[Word], *, group_words: int | None = None) -> list[Phone]:
    """Phones inside caller-supplied word timings; ``Phone.word_index`` indexes ``words``.

    The caller's times are kept as given. The words are aligned a few at a time (``group_words``, default
    ``CALLER_GROUP_WORDS``; 0 aligns them all over the whole audio, as this did before), each group over its own
    span of the audio, and each word's phones are mapped from our aligned span of that word
    onto the caller's span, keeping their relative durations. Where a group's alignment fails, a word's
    dictionary (or guessed) phones share its span in proportion to typical phone durations. Words with no
    pronunciation get no phones.
    """
    group_words = CALLER_GROUP_WORDS if group_words is None else group_words
    per_word = [normalise_transcript(w.word) for w in words]
    samples, n_frames = _pcm16(audio)
    aligned: dict[int, list[tuple[Word, list[Phone]]]] = {}  # caller word -> (aligned word, its phones) per token
    for first, last in _groups(words, group_words):
        # The audio before the first word and after the last goes with the first and last groups, as it does
        # when the whole clip is aligned (the cepstral mean sees the same silence).
        start = 0.0 if first == 0 else words[first].start
        end = np.inf if last == len(words) - 1 else words[last].end
        a, b = _span_frames(start, end, n_frames)
        tokens = [t for i in range(first, last + 1) for t in per_word[i]]
        owner = [i for i in range(first, last + 1) for _ in per_word[i]]
        if not tokens:
            continue
        hop = int(SAMPLE_RATE * FRAME_S)
        try:
            result, token_index = _align_pcm(samples[a * hop : b * hop if b < n_frames else None], b - a, tokens)
        except InvalidTextError:
            continue
        if not result.ok:
            continue
        shift = a * FRAME_S
        for k, (w, ti) in enumerate(zip(result.words, token_index, strict=True)):
            ps = [
                Phone(p.phone, p.start + shift, p.end + shift, p.word_index) for p in result.phones if p.word_index == k
            ]
            aligned.setdefault(owner[ti], []).append((Word(w.word, w.start + shift, w.end + shift), ps))
    dec = _decoders()
    phones: list[Phone] = []
    for i, word in enumerate(words):
        mine = aligned.get(i, [])
        if mine and len(mine) == len(per_word[i]):
            phones.extend(_rescale(mine, word, i))
        else:
            pron = [p for tok in per_word[i] for p in (dec.pronunciation(tok) or [])]
            phones.extend(_spread(pron, word, i))
    return phones


def _groups(words: list[Word], size: int) -> list[tuple[int, int]]:
    """(first, last) word indices of consecutive groups of at most ``size`` words; one group when ``size`` <= 0."""
    if not words:
        return []
    step = size if size > 0 else len(words)
    return [(i, min(i + step, len(words)) - 1) for i in range(0, len(words), step)]


def _span_frames(start: float, end: float, n_frames: int) -> tuple[int, int]:
    """The frames that cover [start, end], inside the audio."""
    a = max(0, int(np.floor(start / FRAME_S + 1e-6)))
    b = n_frames if end == np.inf else min(n_frames, int(np.ceil(end / FRAME_S - 1e-6)))
    return a, max(a, b)


# ---------------------------------------------------------------- alignment proper


def _align_tokens(audio: Audio, tokens: list[str]) -> tuple[Alignment, list[int]]:
    """Align normalised tokens; also return, for each aligned word, the index of its token."""
    samples, n_frames = _pcm16(audio)
    return _align_pcm(samples, n_frames, tokens)


def _align_pcm(samples: np.ndarray, n_frames: int, tokens: list[str]) -> tuple[Alignment, list[int]]:
    """``_align_tokens`` on 16 kHz int16 samples (from ``_pcm16``) of ``n_frames`` frames."""
    duration = len(samples) / SAMPLE_RATE
    if not tokens:
        return Alignment(ok=False, message="the transcript has no words that can be spoken"), []
    dec = _decoders()
    dec.make_room(len(set(tokens)))
    kept: list[int] = []
    missing: list[str] = []  # no pronunciation at all
    guessed: list[str] = []
    for i, tok in enumerate(tokens):
        status = dec.ensure_word(tok)
        if status == "missing":
            missing.append(tok)
            continue
        if status == "guessed" and tok not in guessed:
            guessed.append(tok)
        kept.append(i)
    unaligned, notes = list(missing), _notes(missing, [], guessed)
    if not kept:
        return Alignment(ok=False, unaligned=unaligned, message="; ".join(notes)), []

    if n_frames == 0 or not samples.any():
        return _failed("the audio is silent", unaligned, notes), []
    pcm = samples.tobytes()
    needed = MIN_FRAMES_PER_PHONE * sum(len(dec.pronunciation(tokens[i]) or ()) for i in kept)
    if needed > n_frames:
        return _failed(
            f"the audio ({duration:.2f} s) is too short to hold the {len(kept)} transcript words "
            f"(they need at least {needed * FRAME_S:.2f} s)",
            unaligned,
            notes,
        ), []
    optional = {k for k, i in enumerate(kept) if tokens[i] in guessed}
    searched = False  # whether the decoder's last search is the word-level alignment of tokens[kept]
    if optional:
        spoken = dec.spoken_subset(pcm, [tokens[i] for i in kept], optional)
        searched = spoken is not None and REUSE_WORD_SEARCH
        if spoken is not None and len(spoken) < len(kept):
            passed = [tokens[kept[k]] for k in range(len(kept)) if k not in set(spoken)]
            kept = [kept[k] for k in spoken]
            guessed = [g for g in guessed if any(tokens[i] == g for i in kept)]
            unaligned = [tokens[i] for i in range(len(tokens)) if i not in set(kept)]
            notes = _notes(missing, passed, guessed)
        if not kept:
            return _failed("no transcript word was found in the audio", unaligned, notes), []
    entries = dec.force_align(pcm, [tokens[i] for i in kept], n_frames, searched=searched)
    if entries is None:
        return _failed("the transcript does not match the audio (no alignment path)", unaligned, notes), []
    # pocketsphinx scores each frame relative to its best-matching senone, so a path's raw score is already close
    # to the phone loop's on clean speech (which is within a few units of 0); the loop, which costs as much as
    # the alignment, is run only when the raw score is near or below the threshold (noisy audio, poor match).
    fit = _fit(entries, np.zeros(n_frames))
    if fit < MIN_FIT_PER_FRAME + _LOOP_MARGIN:
        fit = _fit(entries, dec.phone_loop_scores(pcm, n_frames))
    if fit < MIN_FIT_PER_FRAME:
        return _failed(
            f"the transcript does not match the audio (fit {fit:.1f} per frame, below {MIN_FIT_PER_FRAME:g})",
            unaligned,
            notes,
        ), []

    words, phones = _to_words_and_phones(entries.words, [tokens[i] for i in kept], duration)
    if len(words) != len(kept):
        return _failed("the aligner returned a different number of words than it was given", unaligned, notes), []
    return Alignment(words, phones, unaligned, True, "; ".join(notes), guessed, fit), kept


def _notes(missing: list[str], passed: list[str], guessed: list[str]) -> list[str]:
    notes = []
    if missing:
        notes.append(f"left out {len(missing)} word(s) with no known or guessable pronunciation: {', '.join(missing)}")
    if passed:
        notes.append(
            f"left out {len(passed)} word(s) not in the dictionary and not found in the audio: {', '.join(passed)}"
        )
    if guessed:
        notes.append(f"guessed the pronunciation of word(s) not in the dictionary: {', '.join(guessed)}")
    return notes


def _failed(reason: str, unaligned: list[str], notes: list[str]) -> Alignment:
    return Alignment(ok=False, unaligned=unaligned, message="; ".join([reason, *notes]))


@dataclass
class _Entries:
    words: list[tuple[str, int, int, list[tuple[str, int, int]]]]  # (name, start frame, frames, phones)
    frame_scores: np.ndarray  # acoustic score of each frame along the aligned path
    word_frames: np.ndarray  # True where the path is inside a word rather than silence or noise


def _fit(entries: _Entries, loop: np.ndarray) -> float:
    """How well the transcript explains the audio: the worse of the mean per-frame gap to the free phone loop
    over the whole clip (silence standing in for untranscribed speech scores badly) and over the frames the
    words cover (catches a few words placed in noise, where silence explains the rest)."""
    gap = entries.frame_scores - loop
    if not entries.word_frames.any():
        return -np.inf
    return min(float(gap.mean()), float(gap[entries.word_frames].mean()))


def _frame_scores(segments, n_frames: int, logmath) -> tuple[np.ndarray, np.ndarray]:
    """Spread each segment's acoustic score evenly over its frames; also mark the frames inside words."""
    scores = np.zeros(n_frames)
    words = np.zeros(n_frames, dtype=bool)
    for seg in segments:
        a, b = max(int(seg.start_frame), 0), min(int(seg.end_frame), n_frames - 1)
        if b < a:
            continue
        scores[a : b + 1] = logmath.log(seg.ascore) / (b - a + 1)
        words[a : b + 1] = bool(seg.word) and not seg.word.startswith(_NON_WORDS) and seg.word != "SIL"
    return scores, words


def _to_words_and_phones(
    entries: list[tuple[str, int, int, list[tuple[str, int, int]]]], tokens: list[str], duration: float
) -> tuple[list[Word], list[Phone]]:
    words: list[Word] = []
    phones: list[Phone] = []
    for name, start, length, entry_phones in entries:
        if name.startswith(_NON_WORDS):
            continue
        k = len(words)
        token = tokens[k] if k < len(tokens) else _VARIANT.sub("", name)
        w_start, w_end = _clip(start * FRAME_S, (start + length) * FRAME_S, duration)
        words.append(Word(token, w_start, w_end))
        for phone, p_start, p_len in entry_phones:
            phone = re.sub(r"\d", "", phone)
            if phone == "SIL" or phone.startswith("+"):
                continue
            ps, pe = _clip(p_start * FRAME_S, (p_start + p_len) * FRAME_S, w_end)
            phones.append(Phone(phone, max(ps, w_start), pe, k))
    return words, phones


def _clip(start: float, end: float, limit: float) -> tuple[float, float]:
    """Round to the 10 ms grid's precision and keep start < end <= limit."""
    end = round(min(end, limit), 6)
    start = round(min(start, end - 1e-3), 6)
    return max(start, 0.0), end


def _rescale(mine: list[tuple[Word, list[Phone]]], word: Word, index: int) -> list[Phone]:
    """Map phones from our aligned span of a word's tokens onto the caller's [start, end]."""
    a0, a1 = mine[0][0].start, mine[-1][0].end
    scale = (word.end - word.start) / max(a1 - a0, 1e-6)
    out = []
    for _, ps in mine:
        for p in ps:
            s = word.start + (p.start - a0) * scale
            e = word.start + (p.end - a0) * scale
            s, e = max(word.start, min(s, word.end)), max(word.start, min(e, word.end))
            if e > s:
                out.append(Phone(p.phone, round(s, 6), round(e, 6), index))
    return out


def _spread(pron: list[str], word: Word, index: int) -> list[Phone]:
    """Share a word's span among its phones, vowels taking longer (they do in speech, roughly 1.6×)."""
    if not pron:
        return []
    weights = np.array([1.6 if p in _VOWEL_PHONES else 1.0 for p in pron])
    edges = word.start + (word.end - word.start) * np.concatenate([[0.0], np.cumsum(weights) / weights.sum()])
    return [Phone(p, round(float(edges[j]), 6), round(float(edges[j + 1]), 6), index) for j, p in enumerate(pron)]


def _pcm16(audio: Audio) -> tuple[np.ndarray, int]:
    """16 kHz signed 16-bit PCM for pocketsphinx, and its number of 10 ms frames.

    Quiet recordings are brought up to a 0.9 peak (at most +40 dB) so that int16 keeps their detail; the
    aligner's cepstral mean normalisation makes it otherwise insensitive to level.
    """
    x = audio.samples
    if audio.sample_rate != SAMPLE_RATE:
        x = resample_16k(x, int(audio.sample_rate))
    x = np.asarray(x, dtype=np.float64)
    peak = float(np.max(np.abs(x))) if x.size else 0.0
    if peak > 0:
        x = x * min(0.9 / peak, 100.0)
    # Digital silence (exact zeros between words, as TTS engines write) leaves the acoustic model no path
    # through the pause; a fixed-seed dither at about −66 dBFS fixes that and keeps results deterministic.
    if peak > 0:
        x = x + np.random.default_rng(0).standard_normal(x.shape) * 5e-4
    pcm = np.clip(np.round(x * 32767.0), -32768, 32767).astype("<i2")
    return pcm, len(pcm) // int(SAMPLE_RATE * FRAME_S)


# ---------------------------------------------------------------- per-thread decoders


class _Decoders:
    """One thread's pocketsphinx decoders: a forced aligner and a free phone loop, plus guessed words."""

    def __init__(self) -> None:
        import pocketsphinx

        pocketsphinx.set_loglevel("FATAL")  # "Final result does not match the grammar" is an expected outcome
        self._ps = pocketsphinx
        self._new_aligner()
        self._loop = None  # the phone loop, made on first need: only fits near the threshold are checked with it

    @property
    def logmath(self):
        """The current aligner's log tables (every decoder here uses the same base), asked for each time so that no
        reference outlives an aligner that ``make_room`` replaced."""
        return self.aligner.get_logmath()

    @property
    def loop(self):
        if self._loop is None:
            self._loop = self._ps.Decoder(
                lm=None,
                allphone=self._ps.get_model_path("en-us/en-us-phone.lm.bin"),
                bestpath=False,
                loglevel="FATAL",
            )
        return self._loop

    def _new_aligner(self) -> None:
        self.aligner = self._ps.Decoder(lm=None, bestpath=False, loglevel="FATAL", **_FAST)
        self._wide = None  # the wide-beam aligner, made on first need
        self.added: dict[str, list[str]] = {}

    def _wide_aligner(self):
        if self._wide is None:
            self._wide = self._ps.Decoder(lm=None, bestpath=False, loglevel="FATAL", **_WIDE_BEAMS)
            for word, pron in self.added.items():
                self._wide.add_word(word, " ".join(pron), True)
        return self._wide

    def make_room(self, n_words: int) -> None:
        """Start a fresh aligner (dropping guessed words) if ``n_words`` more might overfill the dictionary.

        Called before a request's words are added, so that none of them is dropped mid-request.
        """
        if self.added and len(self.added) + n_words > _MAX_ADDED_WORDS:
            self._new_aligner()

    def pronunciation(self, word: str) -> list[str] | None:
        if word in self.added:
            return self.added[word]
        found = self.aligner.lookup_word(word)
        return found.split() if found else None

    def ensure_word(self, word: str) -> str:
        """'known', 'guessed' (added with a guessed pronunciation) or 'missing'."""
        if word in self.added:
            return "guessed"
        if self.aligner.lookup_word(word):
            return "known"
        pron = guess_pronunciation(word, self._lookup)
        if not pron:
            return "missing"
        self.aligner.add_word(word, " ".join(pron), True)
        if self._wide is not None:
            self._wide.add_word(word, " ".join(pron), True)
        self.added[word] = pron
        return "guessed"

    def _lookup(self, word: str) -> list[str] | None:
        found = self.aligner.lookup_word(word)
        return found.split() if found else None

    def spoken_subset(self, pcm: bytes, tokens: list[str], optional: set[int]) -> list[int] | None:
        """Indices of the tokens a grammar that may skip the ``optional`` ones finds in the audio.

        A word with a guessed pronunciation may not have been spoken at all (or not like that); forcing it in
        would pull its neighbours' times off, so the recogniser is allowed to pass it by.
        """
        dec = self.aligner
        transitions = []
        for i, tok in enumerate(tokens):
            if i in optional:
                transitions += [(i, i + 1, 1.0 - _SKIP_PROB, tok), (i, i + 1, _SKIP_PROB)]
            else:
                transitions.append((i, i + 1, 1.0, tok))
        try:
            dec.add_fsg("optional-words", dec.create_fsg("optional-words", 0, len(tokens), transitions))
            dec.activate_search("optional-words")
            dec.reinit_feat()  # noise and CMN estimates carry over between utterances otherwise
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
            if dec.hyp() is None:
                return None
            found = [_VARIANT.sub("", s.word) for s in dec.seg() if s.word and not s.word.startswith(_NON_WORDS)]
        except RuntimeError:
            return None
        # The grammar is a chain, so the words found are the tokens in order, with some optional ones left out.
        kept, k = [], 0
        for i, tok in enumerate(tokens):
            if k < len(found) and found[k] == tok:
                kept.append(i)
                k += 1
        return kept if k == len(found) else None

    def force_align(self, pcm: bytes, tokens: list[str], n_frames: int, *, searched: bool = False) -> _Entries | None:
        """The default beams first, then (if they lost the path) wide ones.

        ``searched``: the aligner's last search (``spoken_subset``) already found ``tokens`` in this audio, so its
        word-level result is used as is instead of searching again.
        """
        found = None
        if searched:
            found = self._force_align_with(self.aligner, pcm, tokens, n_frames, searched=True)
        if found is None:
            found = self._force_align_with(self.aligner, pcm, tokens, n_frames)
        return found if found is not None else self._force_align_with(self._wide_aligner(), pcm, tokens, n_frames)

    def _force_align_with(
        self, dec, pcm: bytes, tokens: list[str], n_frames: int, searched: bool = False
    ) -> _Entries | None:
        """Two passes: the word-level search (unless ``searched``), then the phone/state alignment within it."""
        try:
            if not searched:
                dec.set_align_text(" ".join(tokens))
                dec.reinit_feat()
                dec.start_utt()
                dec.process_raw(pcm, full_utt=True)
                dec.end_utt()
            if dec.hyp() is None:
                return None
            frame_scores, word_frames = _frame_scores(dec.seg(), n_frames, self.logmath)
            dec.set_alignment()
            dec.reinit_feat()
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
            alignment = dec.get_alignment()
        except RuntimeError:
            return None
        if alignment is None:
            return None
        words = [
            (w.name, int(w.start), int(w.duration), [(p.name, int(p.start), int(p.duration)) for p in w])
            for w in alignment
        ]
        return _Entries(words, frame_scores, word_frames) if words else None

    def phone_loop_scores(self, pcm: bytes, n_frames: int) -> np.ndarray:
        """Per-frame acoustic score of the best free phone sequence: the reference for ``_fit``."""
        self.loop.reinit_feat()
        self.loop.start_utt()
        self.loop.process_raw(pcm, full_utt=True)
        self.loop.end_utt()
        return _frame_scores(self.loop.seg(), n_frames, self.logmath)[0]


_local = threading.local()


def _decoders() -> _Decoders:
    dec = getattr(_local, "decoders", None)
    if dec is None:
        dec = _local.decoders = _Decoders()
    return dec


# ---------------------------------------------------------------- pronunciations for unknown words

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
    return phones if phones and all(p in _PHONE_SET for p in phones) else None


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
    return [p for k, p in enumerate(out) if k == 0 or p != out[k - 1] or p in _VOWEL_PHONES]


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
