"""Exact Viterbi search over a small HMM state graph: the best state for every frame.

A graph is a list of emitting states and the weighted edges between them (self-loops included). The search is
vectorised over states and loops over frames, so it costs a few microseconds per frame for the few hundred
states a sentence's phones make; nothing is pruned, so the path found is the best one the graph allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StateGraph:
    """States 0..n-1, each emitting one column of a score matrix; edges sorted by destination."""

    column: np.ndarray  # (n,) which score column each state emits
    src: np.ndarray  # (e,) edge sources
    dst: np.ndarray  # (e,) edge destinations, non-decreasing; every state has at least one incoming edge
    logp: np.ndarray  # (e,) edge log-probabilities
    start: np.ndarray  # (n,) log-probability of starting in each state (-inf: cannot start there)
    end: np.ndarray  # (n,) log-probability of ending in each state (-inf: cannot end there)

    @classmethod
    def build(
        cls,
        column: list[int],
        edges: list[tuple[int, int, float]],
        start: dict[int, float],
        end: dict[int, float],
    ) -> StateGraph:
        n = len(column)
        e = np.array(sorted(edges, key=lambda x: (x[1], x[0])), dtype=np.float64).reshape(-1, 3)
        src, dst = e[:, 0].astype(np.int64), e[:, 1].astype(np.int64)
        if n and (len(np.unique(dst)) != n):
            raise ValueError("every state needs an incoming edge (a self-loop will do)")
        s = np.full(n, -np.inf)
        s[list(start)] = list(start.values())
        f = np.full(n, -np.inf)
        f[list(end)] = list(end.values())
        return cls(np.asarray(column, dtype=np.int64), src, dst, e[:, 2].copy(), s, f)

    @property
    def n_states(self) -> int:
        return len(self.column)


def viterbi(graph: StateGraph, scores: np.ndarray, active: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(frames,) best state sequence and its total log score.

    ``scores``: (frames, columns), state s emitting column ``graph.column[s]`` (-inf: not at that frame).
    ``active``: optional (frames, 2) [first, last+1) range of the states a path may be in at each frame (a band
    around an earlier estimate); the others are not computed. Raises ValueError when no path fits (fewer frames
    than the shortest path through the graph, or none inside the band).
    """
    n_frames = len(scores)
    n_states = graph.n_states
    first = np.flatnonzero(np.r_[True, graph.dst[1:] != graph.dst[:-1]])  # each state's first incoming edge
    edge_at = np.r_[first, len(graph.dst)].tolist()
    if active is None:
        active = np.tile([0, n_states], (n_frames, 1))
    ranges = active.tolist()  # plain ints: this loop runs once per frame, and bands change slowly
    # Only each frame's band of scores is kept (memory ~ frames × band, not frames × states); the search reads
    # the previous frame from a full-length buffer whose band is reset once it is two frames old.
    rows: list[np.ndarray] = [np.empty(0)] * n_frames
    prev, cur = np.full(n_states, -np.inf), np.full(n_states, -np.inf)
    blocks: dict[tuple[int, int], tuple] = {}  # (lo, hi) -> the edges into those states, ready to use
    lo, hi = ranges[0]
    prev[lo:hi] = graph.start[lo:hi] + scores[0][graph.column[lo:hi]]
    rows[0] = prev[lo:hi].copy()
    for t in range(1, n_frames):
        if t >= 2:
            cur[ranges[t - 2][0] : ranges[t - 2][1]] = -np.inf
        lo, hi = ranges[t]
        if hi > lo:
            block = blocks.get((lo, hi))
            if block is None:
                a, b = edge_at[lo], edge_at[hi]
                block = blocks[(lo, hi)] = (graph.src[a:b], graph.logp[a:b], first[lo:hi] - a, graph.column[lo:hi])
            src, logp, starts, column = block
            candidates = prev[src]
            candidates += logp
            row = cur[lo:hi]
            np.maximum.reduceat(candidates, starts, out=row)
            row += scores[t][column]
            rows[t] = row.copy()
        prev, cur = cur, prev
    lo, hi = ranges[-1]
    final = np.full(n_states, -np.inf)
    final[lo:hi] = rows[-1] + graph.end[lo:hi] if hi > lo else -np.inf
    state = int(np.argmax(final))
    total = float(final[state])
    if not np.isfinite(total):
        raise ValueError("no path through the graph fits the frames")
    # Back through the frames with plain floats: each state has only a few incoming edges.
    incoming: list[list[tuple[int, float]]] = [[] for _ in range(n_states)]
    for a, b, p in zip(graph.src.tolist(), graph.dst.tolist(), graph.logp.tolist(), strict=True):
        incoming[b].append((a, p))
    path = [state] * n_frames
    for t in range(n_frames - 1, 0, -1):
        row, lo = rows[t - 1], ranges[t - 1][0]
        hi = lo + len(row)

        def score(edge: tuple[int, float], row=row, lo=lo, hi=hi) -> float:
            return row[edge[0] - lo] + edge[1] if lo <= edge[0] < hi else -np.inf

        state = max(incoming[state], key=score)[0]
        path[t - 1] = state
    return np.asarray(path, dtype=np.int64), total
