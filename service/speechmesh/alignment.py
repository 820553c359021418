"""Forced alignment of a transcript to speech: word and phone times.

The transcript is normalised to spoken words (``text.normalise_transcript``) and each word given every
pronunciation the bundled CMU dictionary lists, or a guessed one (``pronunciations.py``); only words with no
Latin letters at all are left out and reported. The words become a chain of HMMs with optional pauses between
them (``alignment_graph.py``), scored with pocketsphinx's US-English acoustic model evaluated in numpy
(``acoustic.py``) and searched exactly (``viterbi.py``): one search picks the pronunciations, the pauses and
every phone's and state's frames, where pocketsphinx needed a word pass and then a state pass.

Most frames cannot hold most words, so the search runs in two stages: a coarse one at every third frame with
one state per phone (the best of its three states' scores, each codebook's best Gaussian), which finds roughly
where each word lies, then the exact one (three states per phone, each mixture's top two Gaussians as
pocketsphinx scores them), whose states may only use frames within ``BAND_FRAMES`` of where the coarse stage put
their word (and across a pause next to it). Only those frames of each senone are scored. Should the exact path
run into the band, or find none inside it, the exact stage runs again unbanded.

A word with a guessed pronunciation may not have been spoken at all (or not like that): the chain lets the
search pass it by, and such words are left out and reported in ``unaligned`` rather than forced in, where they
would pull their neighbours' times off.

Caller word timestamps (``phones_for_words``) are the band: each word's states may only use the caller's span
of that word (widened by ``CALLER_SLACK_FRAMES``); the phones found are then fitted into the caller's words,
whose times are kept.

A forced aligner always finds *some* path, so the result is checked: the per-frame acoustic score of the coarse
path is compared with that of the best context-independent phone state at each frame (a goodness-of-pronunciation
measure that does not depend on the recording level or noise floor). Text that does not match the audio, and
silence, give ``ok=False`` with a message rather than an exception, so callers can go on audio-only.

Everything here is numpy: it keeps no per-thread state and releases the GIL inside its matrix products.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import acoustic
from . import alignment_graph as graphs
from .audio import SAMPLE_RATE, Audio, resample_16k
from .pronunciations import VOWEL_PHONES, pronounce, pronunciations
from .text import normalise_transcript, validate_transcript
from .viterbi import viterbi
from .words import Phone, Word

FRAME_S = 0.01  # the acoustic model's frame rate is 100 frames per second
MIN_FRAMES_PER_PHONE = 3  # each phone HMM has three emitting states and no skips
COARSE_STEP = 3  # the coarse stage scores every third frame
# How far (frames) the exact stage may put a word's states outside the span the coarse stage gave the word.
# Coarse spans are within a coarse frame or two of the exact ones; 150 ms leaves room for a word the coarse
# stage misplaced by a syllable (benchmarks/alignment_cost.py compares banded with unbanded results).
BAND_FRAMES = 15
# An exact search over more than this many frames × states (160 MB of float64 scores) is banded instead.
MAX_SEARCH_CELLS = 20_000_000
COARSE_BAND_CELLS = 2_000_000  # a coarse search larger than this first tries a steady-pace band
CALLER_SLACK_FRAMES = 3  # caller word spans are widened by 30 ms each side: their edges are rarely exact
# Mean per-frame gap (natural log) between the coarse path and the best context-independent phone state below which
# the transcript is taken not to match the audio. On real clips their own transcripts score -2.5 and higher (median
# -0.7), another clip's -4.9 and lower (median -6.9) (benchmarks/alignment_cost.py); silence and noise lower still.
MIN_FIT_PER_FRAME = -4.5


@dataclass
class Alignment:
    """Timed words and phones for a transcript; ``Phone.word_index`` points into ``words``."""

    words: list[Word] = field(default_factory=list)
    phones: list[Phone] = field(default_factory=list)
    unaligned: list[str] = field(default_factory=list)  # transcript words left out (no pronunciation)
    ok: bool = True  # False: nothing usable was aligned; ``message`` says why
    message: str = ""
    guessed: list[str] = field(default_factory=list)  # aligned with a guessed pronunciation (not in the dictionary)
    fit: float | None = None  # mean per-frame score gap to the best free phone state; see MIN_FIT_PER_FRAME


# ---------------------------------------------------------------- public API


def align(audio: Audio, transcript: str) -> Alignment:
    """Force-align ``transcript`` to ``audio``. Never raises for text that does not fit the audio: see ``ok``.

    Raises InvalidTextError only for a transcript that is not usable text at all (see validate_transcript).
    """
    tokens = normalise_transcript(validate_transcript(transcript))
    return _align_tokens(audio, tokens)


def phones_for_words(audio: Audio, words: list[Word]) -> list[Phone]:
    """Phones inside caller-supplied word timings; ``Phone.word_index`` indexes ``words``.

    The caller's times are kept as given: each word's states may only use frames within its span (widened by
    ``CALLER_SLACK_FRAMES``, and to the three frames a phone needs), and its phones are mapped from our aligned
    span of the word onto the caller's span, keeping their relative durations. Where the search finds no path or
    the words do not fit the audio (``MIN_FIT_PER_FRAME``), a word's dictionary (or guessed) phones share its
    span in proportion to typical phone durations. Words with no pronunciation get no phones.
    """
    per_word = [normalise_transcript(w.word) for w in words]
    tokens = [t for toks in per_word for t in toks]
    owner = [i for i, toks in enumerate(per_word) for _ in toks]
    prons = [pronunciations(t) for t in tokens]
    samples = _pcm16(audio)
    n_frames = acoustic.n_frames(len(samples))
    duration = len(samples) / SAMPLE_RATE
    # tokens to align: those with a pronunciation whose word lies (at least partly) inside the audio
    spoken = [k for k, p in enumerate(prons) if p[0] and words[owner[k]].start < duration and words[owner[k]].end > 0]
    aligned: dict[int, list[tuple[Word, list[Phone]]]] = {}
    if spoken and samples.any():
        slots = graphs.chain([prons[k][0] for k in spoken])
        spans = [(words[owner[k]].start, words[owner[k]].end, len(min(prons[k][0], key=len))) for k in spoken]
        windows = _caller_windows(spans, n_frames)
        found = _search(acoustic.features(acoustic.mfcc(samples)), slots, windows)
        if found is not None and found[1] >= MIN_FIT_PER_FRAME:
            got_words, got_phones = _to_words_and_phones(found[0], [tokens[k] for k in spoken], duration)
            for j, w in enumerate(got_words):
                ps = [p for p in got_phones if p.word_index == j]
                aligned.setdefault(owner[spoken[j]], []).append((w, ps))
    expected = {i: sum(1 for k in spoken if owner[k] == i) for i in range(len(words))}
    phones: list[Phone] = []
    for i, word in enumerate(words):
        mine = aligned.get(i, [])
        if mine and len(mine) == expected[i]:
            phones.extend(_rescale(mine, word, i))
        else:
            phones.extend(_spread([p for tok in per_word[i] for p in pronounce(tok)], word, i))
    return phones


# ---------------------------------------------------------------- alignment proper


def _align_tokens(audio: Audio, tokens: list[str]) -> Alignment:
    """Align normalised tokens."""
    samples = _pcm16(audio)
    duration = len(samples) / SAMPLE_RATE
    n_frames = acoustic.n_frames(len(samples))
    if not tokens:
        return Alignment(ok=False, message="the transcript has no words that can be spoken")
    kept: list[int] = []
    missing: list[str] = []  # no pronunciation at all
    guessed: list[str] = []
    prons: list[tuple[tuple[str, ...], ...]] = []
    for i, tok in enumerate(tokens):
        found, was_guessed = pronunciations(tok)
        if not found:
            missing.append(tok)
            continue
        if was_guessed and tok not in guessed:
            guessed.append(tok)
        kept.append(i)
        prons.append(found)
    unaligned, notes = list(missing), _notes(missing, [], guessed)
    if not kept:
        return Alignment(ok=False, unaligned=unaligned, message="; ".join(notes))
    if not samples.any():
        return _failed("the audio is silent", unaligned, notes)
    optional = {k for k, i in enumerate(kept) if tokens[i] in guessed}
    required = [k for k in range(len(kept)) if k not in optional] or list(range(len(kept)))
    needed = MIN_FRAMES_PER_PHONE * sum(len(min(prons[k], key=len)) for k in required)
    if needed > n_frames:
        return _failed(
            f"the audio ({duration:.3f} s) is too short to hold the {len(required)} transcript word(s) "
            f"(they need at least {needed * FRAME_S:.2f} s)",
            unaligned,
            notes,
        )
    slots = graphs.chain(list(prons), optional)
    found = _search(acoustic.features(acoustic.mfcc(samples)), slots, None)
    if found is None:
        return _failed("the transcript does not match the audio (no alignment path)", unaligned, notes)
    entries, fit = found
    spoken = [slots[e.slot].token for e in entries if not slots[e.slot].is_pause]
    if len(spoken) < len(kept):
        passed = [tokens[kept[k]] for k in range(len(kept)) if k not in set(spoken)]
        kept = [kept[k] for k in spoken]
        guessed = [g for g in guessed if any(tokens[i] == g for i in kept)]
        unaligned = [tokens[i] for i in range(len(tokens)) if i not in set(kept)]
        notes = _notes(missing, passed, guessed)
    if not kept or not np.isfinite(fit):
        return _failed("no transcript word was found in the audio", unaligned, notes)
    if fit < MIN_FIT_PER_FRAME:
        return _failed(
            f"the transcript does not match the audio (fit {fit:.1f} per frame, below {MIN_FIT_PER_FRAME:g})",
            unaligned,
            notes,
        )
    words, phones = _to_words_and_phones(entries, [tokens[i] for i in kept], duration)
    return Alignment(words, phones, unaligned, True, "; ".join(notes), guessed, fit)


@dataclass
class _Segment:
    """A slot the path went through: its frames and its phones' (name, start frame, frames)."""

    slot: int
    name: str  # the token, or "<sil>" for a pause
    start: int
    frames: int
    phones: list[tuple[str, int, int]]  # (name, start frame, frames) of each phone


def _search(
    feats: np.ndarray, slots: list[graphs.Slot], windows: np.ndarray | None
) -> tuple[list[_Segment], float] | None:
    """The best path through ``slots`` as segments, and its fit (``MIN_FIT_PER_FRAME``), or None when no path
    fits the frames. ``windows``: (slots, 2) frame ranges the caller's word times allow each slot; None: the
    coarse stage's band, and where the exact path runs into it, no band at all. The coarse stage runs either way:
    the fit is measured on it."""
    model = acoustic.default_model()
    alignment_graph = graphs.build(model, slots)
    caller_windows = windows is not None
    coarse = _coarse_stage(model, alignment_graph, feats)
    if coarse is None:
        return None
    coarse_path, fit = coarse
    if windows is None:
        windows = _windows_from_path(alignment_graph.slot_of_state[coarse_path * 3], slots, len(feats), COARSE_STEP)
    path = _exact_stage(model, alignment_graph, feats, windows)
    if caller_windows or (path is not None and not _held_by_band(alignment_graph.slot_of_state[path], windows)):
        return None if path is None else (_segments(alignment_graph, slots, path), fit)
    # The band was wrong: search everywhere, or where that would hold too many scores, in a band eight times wider.
    wide = None
    if len(feats) * alignment_graph.graph.n_states > MAX_SEARCH_CELLS:
        wide = np.stack([windows[:, 0] - 7 * BAND_FRAMES, windows[:, 1] + 7 * BAND_FRAMES], axis=1)
        wide = np.clip(wide, 0, len(feats))
    path = _exact_stage(model, alignment_graph, feats, wide)
    return None if path is None else (_segments(alignment_graph, slots, path), fit)


def _held_by_band(slot_path: np.ndarray, windows: np.ndarray) -> bool:
    """Whether a banded path ran into its band: a word that starts at its window's first frame or ends at its
    last (where the audio goes on) would have gone further; the coarse stage misplaced it."""
    n = len(slot_path)
    for slot in np.unique(slot_path):
        at = np.flatnonzero(slot_path == slot)
        a, b = windows[slot]
        if (at[0] == a and a > 0) or (at[-1] == b - 1 and b < n):
            return True
    return False


def _coarse_stage(
    model: acoustic.AcousticModel, g: graphs.AlignmentGraph, feats: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """(coarse frames,) path over the one-state-per-phone graph at every ``COARSE_STEP``-th frame, and its fit;
    None when the phones do not fit in the frames."""
    coarse = g.coarse(COARSE_STEP)
    frames = feats[::COARSE_STEP]
    reference = model.ci_senones()
    senones = np.concatenate([coarse.senones, reference])
    n_frames, n_states = len(frames), coarse.graph.n_states
    band = None
    wanted = None
    if n_frames * n_states > COARSE_BAND_CELLS:  # a long clip with a long transcript: a steady-pace band first
        band = _steady_pace_band(n_frames, n_states)
        wanted = np.zeros((n_frames, len(senones)), dtype=bool)
        wanted[:, len(coarse.senones) :] = True
        for start in range(0, n_frames, 64):
            lo, hi = band[start : start + 64, 0].min(), band[start : start + 64, 1].max()
            wanted[start : start + 64, np.unique(coarse.phone_columns[lo:hi])] = True
    attempts = [(band, wanted)] if band is None else [(band, wanted), (None, None)]  # then, the band wrong: anywhere
    for band, wanted in attempts:
        scores = model.senone_scores(frames, senones, frames=wanted, topn=1)
        emit = scores[:, : len(coarse.senones)][:, coarse.phone_columns].max(axis=2)  # state k emits column k
        try:
            path, _ = viterbi(coarse.graph, emit, active=band)
            break
        except ValueError:
            continue
    else:
        return None
    best_ci = scores[:, len(coarse.senones) :].max(axis=1)
    gap = emit[np.arange(len(path)), path] - best_ci
    in_word = ~coarse.is_pause[path]
    fit = min(float(gap.mean()), float(gap[in_word].mean())) if in_word.any() else -np.inf
    return path, fit


def _steady_pace_band(n_frames: int, n_states: int) -> np.ndarray:
    """(frames, 2) state ranges around a path that goes through the states at an even pace, a fifth of the clip
    (at least 200 frames) either side."""
    half = max(n_frames // 5, 200)
    t = np.arange(n_frames)
    lo = np.clip((t - half) * n_states // max(n_frames, 1), 0, n_states)
    hi = np.clip((t + half) * n_states // max(n_frames, 1) + 1, 0, n_states)
    return np.stack([lo, hi], axis=1)


def _windows_from_path(slot_path: np.ndarray, slots: list[graphs.Slot], n_frames: int, step: int) -> np.ndarray:
    """(slots, 2) frame ranges from a path sampled every ``step`` frames.

    A word gets its span on the path widened by ``BAND_FRAMES`` (a word the path passed by: the point where it
    would have been, likewise widened). Where the path pauses between two words, each of them may also take the
    other's span: a coarse path can put a short word on the wrong side of a pause. A pause gets everything from
    the word before it to the word after it.
    """
    n_slots = len(slots)
    spans = np.empty((n_slots, 2), dtype=np.int64)
    next_start = n_frames
    for slot in range(n_slots - 1, -1, -1):
        at = np.flatnonzero(slot_path == slot)
        if len(at):
            spans[slot] = (at[0] * step, min(n_frames, (at[-1] + 1) * step))
            next_start = spans[slot, 0]
        else:
            spans[slot] = (next_start, next_start)
    windows = np.stack([spans[:, 0] - BAND_FRAMES, spans[:, 1] + BAND_FRAMES], axis=1)
    for slot in range(1, n_slots - 1):
        if slots[slot].is_pause and spans[slot, 1] > spans[slot, 0]:  # a pause the path took, between two words
            before, after = slot - 1, slot + 1
            windows[before, 1] = max(windows[before, 1], spans[after, 1] + BAND_FRAMES)
            windows[after, 0] = min(windows[after, 0], spans[before, 0] - BAND_FRAMES)
    for slot in range(n_slots):
        if slots[slot].is_pause:
            windows[slot, 0] = windows[slot - 1, 0] if slot > 0 else 0
            windows[slot, 1] = windows[slot + 1, 1] if slot + 1 < n_slots else n_frames
    return np.clip(windows, 0, n_frames)


def _caller_windows(spans: list[tuple[float, float, int]], n_frames: int) -> np.ndarray:
    """(slots, 2) frame ranges for the chain pause, word, pause, ..., pause of words the caller timed: each word
    gets its (start, end) widened by ``CALLER_SLACK_FRAMES`` and, if need be, to the frames its fewest phones
    need; each pause the frames between its neighbours' spans, with the same slack."""
    slack = CALLER_SLACK_FRAMES
    word_windows = []
    for start, end, n_phones in spans:
        a = int(np.floor(start / FRAME_S + 1e-6)) - slack
        b = int(np.ceil(end / FRAME_S - 1e-6)) + slack
        short = MIN_FRAMES_PER_PHONE * n_phones - (b - a)
        if short > 0:
            a, b = a - (short + 1) // 2, b + (short + 1) // 2
        if b > n_frames:  # moved back inside the audio rather than cut short
            a, b = a - (b - n_frames), n_frames
        if a < 0:
            a, b = 0, b - a
        word_windows.append((a, b))
    ends = [0] + [b for _, b in word_windows]
    starts = [a for a, _ in word_windows] + [n_frames]
    windows = []
    for k in range(len(word_windows) + 1):
        windows.append((ends[k] - 2 * slack if k else 0, starts[k] + 2 * slack if k < len(word_windows) else n_frames))
        if k < len(word_windows):
            windows.append(word_windows[k])
    return np.clip(np.array(windows, dtype=np.int64), 0, n_frames)


def _exact_stage(
    model: acoustic.AcousticModel, g: graphs.AlignmentGraph, feats: np.ndarray, windows: np.ndarray | None
) -> np.ndarray | None:
    """(frames,) best state path, each slot's states held to its ``windows`` (None: anywhere); None: no path."""
    n = len(feats)
    starts = g.slot_starts
    if windows is None:
        slot_frames = np.ones((n, len(starts) - 1), dtype=bool)
        wanted = None
    else:
        slot_frames = np.zeros((n, len(windows)), dtype=bool)
        wanted = np.zeros((n, len(g.senones)), dtype=bool)  # (T, columns): the frames each column is needed at
        for k, (a, b) in enumerate(windows.tolist()):
            slot_frames[a:b, k] = True
            if b > a:
                wanted[a:b, np.unique(g.graph.column[starts[k] : starts[k + 1]])] = True
    scores = model.senone_scores(feats, g.senones, frames=wanted, topn=2)
    # A state may use the frames its slot's window holds, and those of a column's other slots that lie within the
    # range of states active at the frame: a little looser than the band, never tighter.
    try:
        path, _ = viterbi(g.graph, scores, active=_state_ranges(slot_frames, starts))
    except ValueError:
        return None
    return path


def _state_ranges(slot_frames: np.ndarray, slot_starts: np.ndarray) -> np.ndarray:
    """(T, 2) [first, last+1) state of the slots active at each frame: states are numbered slot by slot, slot k's
    from ``slot_starts[k]`` to ``slot_starts[k + 1]``."""
    n_slots = slot_frames.shape[1]
    any_active = slot_frames.any(axis=1)
    lo_slot = np.argmax(slot_frames, axis=1)
    hi_slot = n_slots - 1 - np.argmax(slot_frames[:, ::-1], axis=1)
    ranges = np.stack([slot_starts[lo_slot], slot_starts[hi_slot + 1]], axis=1)
    ranges[~any_active] = 0
    return ranges


def _segments(g: graphs.AlignmentGraph, slots: list[graphs.Slot], path: np.ndarray) -> list[_Segment]:
    """The slots a state path goes through, with the frames of their phones."""
    segments: list[_Segment] = []
    runs: list[list] = []  # per segment: [phone index, start frame, frames] of each phone
    for t, lab in enumerate(g.labels[s] for s in path):
        if not segments or segments[-1].slot != lab.slot:  # a path visits a slot once, in one pronunciation
            slot = slots[lab.slot]
            segments.append(_Segment(lab.slot, "<sil>" if slot.is_pause else str(slot.token), t, 0, []))
            runs.append([])
        segments[-1].frames += 1
        if not runs[-1] or runs[-1][-1][0] != lab.phone:
            runs[-1].append([lab.phone, t, 0])
        runs[-1][-1][2] += 1
    for seg, phones in zip(segments, runs, strict=True):
        pron = slots[seg.slot].pronunciations[g.labels[path[seg.start]].variant]
        seg.phones = [(pron[i], a, d) for i, a, d in phones]
    return segments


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


def _to_words_and_phones(
    segments: list[_Segment], tokens: list[str], duration: float
) -> tuple[list[Word], list[Phone]]:
    """Words and phones in seconds from the path's segments; the k-th word segment is ``tokens[k]``."""
    words: list[Word] = []
    phones: list[Phone] = []
    for seg in segments:
        if seg.name.startswith("<"):
            continue
        k = len(words)
        w_start, w_end = _clip(seg.start * FRAME_S, (seg.start + seg.frames) * FRAME_S, duration)
        words.append(Word(tokens[k], w_start, w_end))
        for phone, p_start, p_len in seg.phones:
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
    weights = np.array([1.6 if p in VOWEL_PHONES else 1.0 for p in pron])
    edges = word.start + (word.end - word.start) * np.concatenate([[0.0], np.cumsum(weights) / weights.sum()])
    return [Phone(p, round(float(edges[j]), 6), round(float(edges[j + 1]), 6), index) for j, p in enumerate(pron)]


def _pcm16(audio: Audio) -> np.ndarray:
    """16 kHz signed 16-bit PCM, the scale the acoustic model was trained on.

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
    return pcm
