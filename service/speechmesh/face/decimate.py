"""Quadric-error mesh decimation in batches, in plain numpy (no compiled mesh library needed).

Each pass scores every edge by its quadric error (Garland & Heckbert) plus a small length term, picks a set of
edges that are the cheapest within their 2-ring (so no two collapses touch the same triangle), rejects collapses
that would break the manifold (link condition), flip a triangle or make a sliver, and collapses the rest at once.
Deterministic: ties are broken by edge index, and nothing depends on hash order or threads.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix


def _edges(faces: np.ndarray, n: int) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def _face_geometry(v: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    area2 = np.linalg.norm(fn, axis=1)
    return fn, area2


def _quality(v: np.ndarray, faces: np.ndarray, pos: np.ndarray | None = None) -> np.ndarray:
    """4√3·area / Σ edge²: 1 for an equilateral triangle, 0 for a degenerate one."""
    p = v[faces] if pos is None else pos
    a2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    l2 = ((p[:, 1] - p[:, 0]) ** 2).sum(1) + ((p[:, 2] - p[:, 1]) ** 2).sum(1) + ((p[:, 0] - p[:, 2]) ** 2).sum(1)
    return 2.0 * np.sqrt(3.0) * a2 / np.maximum(l2, 1e-30)


def _independent_edges(a: np.ndarray, b: np.ndarray, rank: np.ndarray, n: int, big: np.int64, rounds: int = 8):
    """Edges no two of which share a triangle: repeated rounds of 'cheapest within its 2-ring' (Luby style)."""
    rank = rank.copy()
    chosen = []
    for _ in range(rounds):
        m1 = np.full(n, big)
        np.minimum.at(m1, a, rank)
        np.minimum.at(m1, b, rank)
        m2 = m1.copy()
        np.minimum.at(m2, a, m1[b])
        np.minimum.at(m2, b, m1[a])
        sel = np.flatnonzero((rank < big) & (rank == m2[a]) & (rank == m2[b]))
        if len(sel) == 0:
            break
        chosen.append(sel)
        blocked = np.zeros(n, dtype=bool)
        blocked[a[sel]] = True
        blocked[b[sel]] = True
        near = blocked[a] | blocked[b]  # edges touching a chosen endpoint: their other end is a neighbour
        blocked[a[near]] = True
        blocked[b[near]] = True
        rank[blocked[a] | blocked[b]] = big
    return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)


def decimate(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_vertices: int,
    importance: np.ndarray | None = None,
    length_weight: float = 0.002,
    max_passes: int = 60,
    attributes: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Collapse edges of a closed manifold triangle mesh until about ``target_vertices`` remain.

    ``importance`` (one value ≥ 0 per vertex) multiplies the cost of collapsing edges there, so features keep
    their density. ``attributes`` are per-vertex arrays carried along (the surviving endpoint's value is kept).
    """
    v = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64).copy()
    imp = np.ones(len(v)) if importance is None else np.asarray(importance, dtype=np.float64).copy()
    attrs = {k: np.asarray(a).copy() for k, a in (attributes or {}).items()}
    for _ in range(max_passes):
        n = len(v)
        if n <= target_vertices:
            break
        fn, area2 = _face_geometry(v, f)
        unit = fn / np.maximum(area2, 1e-30)[:, None]
        plane = np.concatenate([unit, -(unit * v[f[:, 0]]).sum(1, keepdims=True)], axis=1)
        kf = (plane[:, :, None] * plane[:, None, :]).reshape(-1, 16)
        inc = coo_matrix((np.ones(3 * len(f)), (f.T.ravel(), np.tile(np.arange(len(f)), 3))), shape=(n, len(f)))
        q = (inc.tocsr() @ kf).reshape(n, 4, 4)
        edges = _edges(f, n)
        a, b = edges[:, 0], edges[:, 1]
        qe = q[a] + q[b]
        cand = np.stack([v[a], v[b], 0.5 * (v[a] + v[b])], axis=1)  # E × 3 × 3
        h = np.concatenate([cand, np.ones(cand.shape[:2] + (1,))], axis=2)
        err = np.einsum("eci,eij,ecj->ec", h, qe, h)
        best = np.argmin(err, axis=1)
        pos = cand[np.arange(len(edges)), best]
        length2 = ((v[a] - v[b]) ** 2).sum(1)
        cost = (np.maximum(err[np.arange(len(edges)), best], 0.0) + length_weight * length2) * np.maximum(
            imp[a], imp[b]
        )

        # link condition: an interior edge of a closed manifold may collapse only if its ends share exactly 2 neighbours
        adj = csr_matrix((np.ones(2 * len(edges)), (np.r_[a, b], np.r_[b, a])), shape=(n, n))
        common = np.asarray(adj[a].multiply(adj[b]).sum(axis=1)).ravel()
        degree = np.asarray(adj.sum(axis=1)).ravel()
        ok = (common == 2) & (degree[a] > 3) & (degree[b] > 3)
        if not ok.any():
            break
        order = np.lexsort((np.arange(len(edges)), cost))
        rank = np.empty(len(edges), dtype=np.int64)
        rank[order] = np.arange(len(edges))
        big = np.int64(len(edges) + 1)
        rank = np.where(ok, rank, big)
        sel = _independent_edges(a, b, rank, n, big)
        sel = sel[np.argsort(rank[sel])][: n - target_vertices]
        if len(sel) == 0:
            break

        # reject collapses that flip or crush a surviving triangle
        cid = np.full(n, -1)
        cid[a[sel]] = np.arange(len(sel))
        cid[b[sel]] = np.arange(len(sel))
        fc = cid[f]
        touched = (fc >= 0).any(axis=1)
        both = (fc >= 0).sum(axis=1) >= 2  # the two triangles on the edge, which disappear
        tf = np.flatnonzero(touched & ~both)
        k = fc[tf].max(axis=1)
        newp = v[f[tf]].copy()
        moved = fc[tf] >= 0
        newp[moved] = pos[sel][np.repeat(k, 3).reshape(-1, 3)[moved]]
        n_new = np.cross(newp[:, 1] - newp[:, 0], newp[:, 2] - newp[:, 0])
        cosang = (n_new * unit[tf]).sum(1) / np.maximum(np.linalg.norm(n_new, axis=1), 1e-30)
        q_old = _quality(v, f[tf])
        q_new = _quality(v, f[tf], newp)
        bad = (cosang < 0.3) | (q_new < np.minimum(0.12, 0.5 * q_old))
        reject = np.zeros(len(sel), dtype=bool)
        reject[k[bad]] = True
        # a refused edge would be picked again next pass and block its neighbourhood; make it dearer instead
        imp[a[sel[reject]]] *= 3.0
        imp[b[sel[reject]]] *= 3.0
        sel = sel[~reject]
        if len(sel) < max(1, n // 1000):  # stalled: what is left is locked by the flip and sliver guards
            break

        keep, drop = a[sel], b[sel]
        v[keep] = pos[sel]
        imp[keep] = np.maximum(imp[keep], imp[drop])
        remap = np.arange(n)
        remap[drop] = keep
        f = remap[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        alive = np.ones(n, dtype=bool)
        alive[drop] = False
        compact = np.cumsum(alive) - 1
        f = compact[f]
        v, imp = v[alive], imp[alive]
        attrs = {name: arr[alive] for name, arr in attrs.items()}
    return v, f, attrs
