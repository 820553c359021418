"""The HMM state graph of a transcript: its words' phones, in order, with optional pauses between them.

A transcript becomes a chain of *slots*: an optional pause, the first word, an optional pause, the second word,
... an optional pause. A word slot holds every dictionary pronunciation of the word as parallel branches; a word
whose pronunciation was guessed may be passed by (it may not have been said). Each phone is a three-state
left-to-right HMM of pocketsphinx's model with its transition matrix; phones are context-dependent triphones,
and across words the context depends on what the path does next (a pause or the next word's first phone,
whichever pronunciation it takes), so a word's first and last phones get one HMM per context that can reach
them. This is the state graph pocketsphinx's word search and its state alignment search walk in two passes,
built once and searched exactly (``viterbi.py``).

Penalties are pocketsphinx's, in natural-log units: a pause costs ``lw·ln(silprob)``, a word ``lw·ln(wip)``.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from .acoustic import AcousticModel
from .viterbi import StateGraph

LANGUAGE_WEIGHT = 6.5  # pocketsphinx's -lw: grammar scores are scaled by it against acoustic scores
PAUSE_PENALTY = LANGUAGE_WEIGHT * math.log(0.005)  # -silprob 0.005: a pause between words
WORD_PENALTY = LANGUAGE_WEIGHT * math.log(0.65)  # -wip 0.65: every word entered
SILENCE = "SIL"
COARSE_STAY = math.log(0.5)  # a collapsed phone's self-loop: staying and leaving alike


@dataclass(frozen=True)
class Slot:
    """One position of the chain: a pause, or a word with its pronunciations."""

    pronunciations: tuple[tuple[str, ...], ...]
    optional: bool
    token: int = -1  # index of the transcript token, -1 for a pause

    @property
    def is_pause(self) -> bool:
        return self.token < 0


def chain(
    pronunciations: list[list[tuple[str, ...]]], optional_words: set[int] | frozenset = frozenset()
) -> list[Slot]:
    """Slots for tokens with the given pronunciations: pause, word, pause, word, ..., pause."""
    pause = Slot(((SILENCE,),), True)
    slots = [pause]
    for i, prons in enumerate(pronunciations):
        slots += [Slot(tuple(prons), i in optional_words, i), pause]
    return slots


@dataclass(frozen=True)
class StateLabel:
    slot: int
    variant: int  # which pronunciation
    phone: int  # index in that pronunciation


@dataclass
class CoarseGraph:
    """One state per phone HMM, for a first look at every third frame: it emits the best of its phone's three
    states' scores (so it matches the phone's start, middle and end alike)."""

    graph: StateGraph  # state k emits column k of the per-phone scores built from ``phone_columns``
    senones: np.ndarray  # (columns,) the senones to score
    phone_columns: np.ndarray  # (states, 3) the columns of each phone's three states
    is_pause: np.ndarray  # (states,) bool


@dataclass
class AlignmentGraph:
    graph: StateGraph
    senones: np.ndarray  # (columns,) the senone each score column holds
    labels: list[StateLabel]  # per state
    slot_of_state: np.ndarray  # (states,) non-decreasing: states are numbered slot by slot
    is_pause: np.ndarray  # (states,) bool

    @functools.cached_property
    def slot_starts(self) -> np.ndarray:
        """(slots + 1,) the first state of each slot, then the number of states."""
        return np.searchsorted(self.slot_of_state, np.arange(int(self.slot_of_state[-1]) + 2))

    def coarse(self, step: int) -> CoarseGraph:
        """Each phone HMM (states 3k, 3k+1, 3k+2) collapsed to one state, for frames ``step`` apart: a phone can
        then last one coarse frame. Edges between HMMs are kept, their weights (pause and word
        penalties) scaled by 1/``step`` as the acoustic evidence they are weighed against is."""
        g = self.graph
        node_src, node_dst = g.src // 3, g.dst // 3
        between = node_src != node_dst
        n_nodes = g.n_states // 3
        columns, column_of_state = np.unique(g.column, return_inverse=True)
        edges = [
            (int(a), int(b), float(p) / step)
            for a, b, p in zip(node_src[between], node_dst[between], g.logp[between], strict=True)
        ]
        edges += [(k, k, COARSE_STAY) for k in range(n_nodes)]
        start = {int(k) // 3: float(g.start[k]) / step for k in np.flatnonzero(np.isfinite(g.start))}
        end = {int(k) // 3: float(g.end[k]) / step for k in np.flatnonzero(np.isfinite(g.end))}
        graph = StateGraph.build(list(range(n_nodes)), edges, start, end)
        return CoarseGraph(graph, self.senones[columns], column_of_state.reshape(n_nodes, 3), self.is_pause[::3])


class _Builder:
    def __init__(self, model: AcousticModel) -> None:
        self.model = model
        self.ci = {p: i for i, p in enumerate(model.mdef.ciphones)}
        self.columns: dict[int, int] = {}
        self.states: list[int] = []
        self.labels: list[StateLabel] = []
        self.edges: list[tuple[int, int, float]] = []

    def column(self, senone: int) -> int:
        return self.columns.setdefault(senone, len(self.columns))

    def hmm(self, phone_id: int, label: StateLabel) -> tuple[int, int, float]:
        """Three states of ``phone_id``: (first state, last state, log-probability of leaving the last)."""
        tmat = self.model.log_tmat[self.model.mdef.tmat[phone_id]]
        first = len(self.states)
        for k, senone in enumerate(self.model.mdef.senones[phone_id]):
            self.states.append(self.column(int(senone)))
            self.labels.append(label)
            self.edges.append((first + k, first + k, tmat[k, k]))
            if k:
                self.edges.append((first + k - 1, first + k, tmat[k - 1, k]))
        return first, first + 2, float(tmat[2, 3])

    def triphone(self, phones: tuple[str, ...], i: int, left: str, right: str) -> int:
        n = len(phones)
        position = "s" if n == 1 else "b" if i == 0 else "e" if i == n - 1 else "i"
        return self.model.mdef.triphone(self.ci[phones[i]], self.ci[left], self.ci[right], position)


class _Branch:
    """One pronunciation in one slot: HMMs for its first phone per left context, its last per right context, and
    the phones between, shared (a one-phone word: one HMM per pair of contexts)."""

    def __init__(self, builder: _Builder, slot_index: int, variant: int, phones: tuple[str, ...], pause: bool):
        self.b, self.slot, self.variant, self.phones, self.pause = builder, slot_index, variant, phones, pause
        self.entries: dict[str, int] = {}  # left context -> first state
        self.exits: dict[str, tuple[int, float]] = {}  # right context -> (last state, exit log-probability)
        self.pairs: dict[tuple[str, str], tuple[int, int, float]] = {}  # one-phone words
        self.middle: tuple[int, int, float] | None = None

    @property
    def first(self) -> str:
        return self.phones[0]

    @property
    def last(self) -> str:
        return self.phones[-1]

    def label(self, i: int) -> StateLabel:
        return StateLabel(self.slot, self.variant, i)

    def build(self, lefts: set[str], rights: set[str]) -> None:
        b, phones = self.b, self.phones
        if self.pause:
            pid = b.ci[SILENCE]
            first, last, out = b.hmm(pid, self.label(0))
            self.entries = dict.fromkeys(lefts, first)
            self.exits = dict.fromkeys(rights, (last, out))
            return
        if len(phones) == 1:
            for left in lefts:
                for right in rights:
                    self.pairs[(left, right)] = b.hmm(b.triphone(phones, 0, left, right), self.label(0))
            return
        if len(phones) > 2:  # the phones between the first and the last, one chain
            chain = [
                b.hmm(b.triphone(phones, i, phones[i - 1], phones[i + 1]), self.label(i))
                for i in range(1, len(phones) - 1)
            ]
            b.edges += [(last, first, out) for (_, last, out), (first, _, _) in itertools.pairwise(chain)]
            self.middle = (chain[0][0], chain[-1][1], chain[-1][2])
        heads = {}
        for left in lefts:
            first, last, out = b.hmm(b.triphone(phones, 0, left, phones[1]), self.label(0))
            self.entries[left] = first
            heads[left] = (last, out)
        tails = {}
        n = len(phones)
        for right in rights:
            first, last, out = b.hmm(b.triphone(phones, n - 1, phones[n - 2], right), self.label(n - 1))
            self.exits[right] = (last, out)
            tails[right] = first
        for last, out in heads.values():
            if self.middle is None:
                for first in tails.values():
                    b.edges.append((last, first, out))
            else:
                b.edges.append((last, self.middle[0], out))
        if self.middle is not None:
            for first in tails.values():
                b.edges.append((self.middle[1], first, self.middle[2]))

    def entry_states(self, left: str) -> list[int]:
        if self.pairs:
            return [first for (lc, _), (first, _, _) in self.pairs.items() if lc == left]
        return [self.entries[left]]

    def exit_states(self, right: str) -> list[tuple[int, float]]:
        if self.pairs:
            return [(last, out) for (_, rc), (_, last, out) in self.pairs.items() if rc == right]
        return [self.exits[right]]


def build(model: AcousticModel, slots: list[Slot]) -> AlignmentGraph:
    """The state graph of ``slots``: a path may start in any slot the optional ones before it let it reach, and
    end after any slot from which only optional ones follow."""
    b = _Builder(model)
    n = len(slots)
    branches = [
        [_Branch(b, i, v, prons, slot.is_pause) for v, prons in enumerate(slot.pronunciations)]
        for i, slot in enumerate(slots)
    ]

    def reachable(i: int) -> tuple[list[int], bool]:
        """Slots a path can enter next after slot ``i`` (-1: the start), and whether it can end there."""
        out, j = [], i + 1
        while j < n:
            out.append(j)
            if not slots[j].optional:
                return out, False
            j += 1
        return out, True

    def penalty(j: int) -> float:
        return PAUSE_PENALTY if slots[j].is_pause else WORD_PENALTY

    after = [reachable(i) for i in range(n)]
    # which contexts each branch's first and last phones need
    lefts = [[set() for _ in row] for row in branches]
    rights = [[set() for _ in row] for row in branches]
    starts, _ = reachable(-1)
    for j in starts:
        for v in range(len(branches[j])):
            lefts[j][v].add(SILENCE)
    for i in range(n):
        nexts, can_end = after[i]
        for br in branches[i]:
            for j in nexts:
                for nb in branches[j]:
                    rights[i][br.variant].add(nb.first)
                    lefts[j][nb.variant].add(br.last)
            if can_end:
                rights[i][br.variant].add(SILENCE)
    for i in range(n):
        for br in branches[i]:
            br.build(lefts[i][br.variant], rights[i][br.variant])

    start: dict[int, float] = {}
    for j in starts:
        for nb in branches[j]:
            for state in nb.entry_states(SILENCE):
                start[state] = penalty(j)
    end: dict[int, float] = {}
    for i in range(n):
        nexts, can_end = after[i]
        for br in branches[i]:
            for j in nexts:
                for nb in branches[j]:
                    for last, out in br.exit_states(nb.first):
                        for first in nb.entry_states(br.last):
                            b.edges.append((last, first, out + penalty(j)))
            if can_end:
                for last, out in br.exit_states(SILENCE):
                    end[last] = out
    senones = np.empty(len(b.columns), dtype=np.int64)
    for senone, col in b.columns.items():
        senones[col] = senone
    # columns grouped by codebook, the order the scorer works in (it then needs no reordering copy)
    order = np.argsort(model.senone_codebook[senones], kind="stable")
    renumber = np.empty_like(order)
    renumber[order] = np.arange(len(order))
    senones = senones[order]
    graph = StateGraph.build(renumber[b.states].tolist(), b.edges, start, end)
    slot_of_state = np.array([lab.slot for lab in b.labels], dtype=np.int64)
    is_pause = np.array([slots[lab.slot].is_pause for lab in b.labels], dtype=bool)
    return AlignmentGraph(graph, senones, b.labels, slot_of_state, is_pause)
