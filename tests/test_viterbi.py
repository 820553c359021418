"""The exact Viterbi search: it finds the best path a brute-force search finds, and keeps to a band."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from speechmesh.viterbi import StateGraph, viterbi


def _random_graph(rng: np.random.Generator, n: int) -> StateGraph:
    edges = [(s, s, float(np.log(rng.uniform(0.2, 0.9)))) for s in range(n)]
    edges += [(s, s + 1, float(np.log(rng.uniform(0.1, 0.8)))) for s in range(n - 1)]
    edges += [(0, 2, -1.5), (1, n - 1, -2.0)]  # a skip and a long jump
    return StateGraph.build(list(range(n)), edges, {0: 0.0, 1: -0.5}, {n - 1: 0.0, n - 2: -1.0})


def _brute_force(graph: StateGraph, emit: np.ndarray) -> tuple[tuple[int, ...], float]:
    weight = {(int(a), int(b)): float(p) for a, b, p in zip(graph.src, graph.dst, graph.logp, strict=True)}
    best, best_path = -np.inf, ()
    for path in itertools.product(range(graph.n_states), repeat=len(emit)):
        score = graph.start[path[0]] + graph.end[path[-1]] + sum(emit[t, s] for t, s in enumerate(path))
        for a, b in itertools.pairwise(path):
            score += weight.get((a, b), -np.inf)
        if score > best:
            best, best_path = score, path
    return best_path, best


@pytest.mark.parametrize("seed", range(5))
def test_viterbi_finds_the_best_path(seed):
    rng = np.random.default_rng(seed)
    graph = _random_graph(rng, 5)
    emit = rng.normal(0, 2, (6, 5))
    path, score = viterbi(graph, emit)
    want_path, want_score = _brute_force(graph, emit)
    assert score == pytest.approx(want_score)
    assert tuple(path) == want_path


def test_a_band_keeps_the_path_inside_and_no_path_is_an_error():
    rng = np.random.default_rng(7)
    graph = _random_graph(rng, 5)
    emit = rng.normal(0, 2, (6, 5))
    band = np.array([[0, 2], [0, 3], [1, 4], [1, 4], [3, 5], [3, 5]])
    path, score = viterbi(graph, emit, active=band)
    assert all(lo <= s < hi for s, (lo, hi) in zip(path, band, strict=True))
    masked = emit.copy()
    for t, (lo, hi) in enumerate(band):
        masked[t, :lo] = masked[t, hi:] = -np.inf
    assert score == pytest.approx(_brute_force(graph, masked)[1])
    with pytest.raises(ValueError, match="no path"):
        viterbi(graph, emit[:1], active=np.array([[0, 1]]))  # cannot end in state 0


def test_every_state_needs_an_incoming_edge():
    with pytest.raises(ValueError, match="incoming edge"):
        StateGraph.build([0, 1], [(0, 0, 0.0), (0, 1, 0.0)][:1], {0: 0.0}, {1: 0.0})
