"""Solve blendshape weights from per-frame vertex offsets (bounded least squares, weights in [0, 1]).

This lets a vertex-space model drive ARKit avatars: offsets on a template with a basis become the weights of its
named shapes, which then retarget by name (``names.match_blendshapes``).

The normal equations are formed once per template (K × K, K ≈ 52), and each frame's problem is solved on the
Cholesky-reduced K × K system with scipy's bounded-variable least squares, so the cost per frame does not grow
with the vertex count. The residual ``‖B w − o‖`` comes from the same normal equations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.optimize import lsq_linear

from ..errors import TemplateError
from .template import Template


@dataclass
class FitResult:
    weights: np.ndarray  # T × K, each in [lower, upper]
    residual_rms: np.ndarray  # T: per-vertex RMS of the offsets the weights cannot explain (template units)
    offsets_rms: np.ndarray  # T: per-vertex RMS of the offsets themselves, to judge the residual against

    @property
    def rms(self) -> float:
        """Residual RMS over all frames."""
        return float(np.sqrt(np.mean(self.residual_rms**2)))


class BasisFitter:
    """Precomputed normal equations of one template's basis (optionally over a subset of vertices)."""

    def __init__(
        self,
        template: Template,
        vertices: np.ndarray | None = None,
        bounds: tuple[float, float] = (0.0, 1.0),
        axis_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
        ridge: float = 0.0,
    ):
        """``vertices``: fit on these only (repeats allowed); ``axis_weights`` scale each axis's residual (a
        monocular tracker's depth is weaker than its x and y); ``ridge``: L2 pull towards 0, relative to the
        mean squared norm of a shape, for noisy offsets."""
        if template.basis is None or len(template.basis) == 0:
            raise TemplateError(f"template {template.name!r} has no blendshape basis to fit weights to.")
        b = template.basis if vertices is None else template.basis[:, np.asarray(vertices)]
        self.axis_weights = np.asarray(axis_weights, dtype=np.float64)
        b = b * self.axis_weights
        self.vertex_index = None if vertices is None else np.asarray(vertices)
        self.n_vertices = b.shape[1]
        self.k = b.shape[0]
        self.names = list(template.basis_names)
        self.bounds = bounds
        flat = b.reshape(self.k, -1).astype(np.float64)  # K × 3V
        self._flat = flat
        gram = flat @ flat.T
        self._gram = gram.copy()  # the residual is measured without the ridge
        # a tiny ridge keeps the factorisation defined when two shapes coincide or one is empty
        gram += np.eye(self.k) * ((1e-12 + ridge) * max(np.trace(gram) / self.k, 1e-30))
        self._chol = cho_factor(gram, lower=False)[0]  # upper triangular U with UᵀU = gram

    def fit(self, offsets: np.ndarray, solver: str = "bvls", iterations: int = 300) -> FitResult:
        """Weights for T × V × 3 offsets (or V × 3 for one frame).

        ``solver="bvls"`` solves each frame exactly; ``"projected"`` runs accelerated projected gradient on all
        frames at once (FISTA, ``iterations`` steps from the clipped unconstrained solution): within a small
        tolerance of the exact box-constrained optimum at a fraction of the cost, for long tracked takes.
        """
        o = np.asarray(offsets, dtype=np.float64)
        if o.ndim == 2:
            o = o[None]
        if self.vertex_index is not None and o.shape[1] != self.n_vertices:
            o = o[:, self.vertex_index]
        if o.ndim != 3 or o.shape[1:] != (self.n_vertices, 3):
            raise TemplateError(f"offsets must be T × {self.n_vertices} × 3 for this template, got {tuple(o.shape)}.")
        flat = (o * self.axis_weights).reshape(len(o), -1)
        rhs = flat @ self._flat.T  # T × K, Bᵀo per frame
        u = np.triu(self._chol)
        c = solve_triangular(u, rhs.T, trans="T", lower=False).T  # ‖B w − o‖² = ‖U w − c‖² + const
        lo, hi = self.bounds
        unconstrained = solve_triangular(u, c.T, lower=False).T
        if solver == "projected":
            w = self._projected(unconstrained, rhs, iterations)
        else:
            w = np.empty_like(c)
            for t in range(len(c)):
                if np.all(unconstrained[t] >= lo) and np.all(unconstrained[t] <= hi):
                    w[t] = unconstrained[t]
                else:
                    w[t] = lsq_linear(u, c[t], bounds=(lo, hi), method="bvls", tol=1e-12).x
        w = np.clip(w, lo, hi)  # the solver may land a rounding error outside the box
        sq = (flat * flat).sum(1)
        res = sq - 2.0 * (w * rhs).sum(1) + np.einsum("tk,kj,tj->t", w, self._gram, w)
        return FitResult(
            weights=w.astype(np.float32),
            residual_rms=np.sqrt(np.maximum(res, 0.0) / self.n_vertices).astype(np.float32),
            offsets_rms=np.sqrt(sq / self.n_vertices).astype(np.float32),
        )

    def _projected(self, start: np.ndarray, rhs: np.ndarray, iterations: int) -> np.ndarray:
        """min ½ wᵀ(G + ridge)w − wᵀ Bᵀo over the box, for T frames at once (Beck and Teboulle 2009)."""
        lo, hi = self.bounds
        u = np.triu(self._chol)
        gram = u.T @ u
        step = 1.0 / max(float(np.linalg.eigvalsh(gram)[-1]), 1e-30)
        w = np.clip(start, lo, hi)
        y, momentum = w.copy(), 1.0
        for _ in range(iterations):
            w_next = np.clip(y - step * (y @ gram - rhs), lo, hi)
            m_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * momentum * momentum))
            y = w_next + ((momentum - 1.0) / m_next) * (w_next - w)
            w, momentum = w_next, m_next
        return w


def fit_weights(offsets: np.ndarray, template: Template, bounds: tuple[float, float] = (0.0, 1.0)) -> FitResult:
    """Bounded least-squares blendshape weights for T × V × 3 offsets on ``template``; see :class:`FitResult`."""
    return BasisFitter(template, bounds=bounds).fit(offsets)
