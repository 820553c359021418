"""Signed distance primitives and smooth booleans for the procedural head (negative inside, metres).

All functions take an N × 3 float64 array of points and return N distances. The ellipsoid and round-cone
distances are the usual bounded approximations: exact on the surface, close to it nearby, which is all that
marching cubes needs.
"""

from __future__ import annotations

import numpy as np


def ellipsoid(p: np.ndarray, center: tuple[float, float, float], radii: tuple[float, float, float]) -> np.ndarray:
    q = (p - np.asarray(center)) / np.asarray(radii)
    k0 = np.linalg.norm(q, axis=1)
    k1 = np.linalg.norm(q / np.asarray(radii), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def sphere(p: np.ndarray, center: np.ndarray | tuple[float, float, float], radius: float) -> np.ndarray:
    return np.linalg.norm(p - np.asarray(center), axis=1) - radius


def round_cone(
    p: np.ndarray,
    a: tuple[float, float, float],
    b: tuple[float, float, float],
    ra: float,
    rb: float,
) -> np.ndarray:
    """Capsule from ``a`` to ``b`` whose radius goes linearly from ``ra`` to ``rb``."""
    a_ = np.asarray(a)
    ab = np.asarray(b) - a_
    t = np.clip(((p - a_) @ ab) / float(ab @ ab), 0.0, 1.0)
    closest = a_ + t[:, None] * ab
    return np.linalg.norm(p - closest, axis=1) - (ra + t * (rb - ra))


def polyline(p: np.ndarray, points: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Union of round cones along a polyline (a tube whose radius varies per point)."""
    d = np.full(p.shape[0], np.inf)
    for i in range(len(points) - 1):
        seg = round_cone(p, tuple(points[i]), tuple(points[i + 1]), float(radii[i]), float(radii[i + 1]))
        d = np.minimum(d, seg)
    return d


def smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (smooth union) with blend radius ``k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Smooth maximum (smooth intersection / subtraction with ``-b``)."""
    return -smin(-a, -b, k)


def rotate_y(p: np.ndarray, center: tuple[float, float, float], angle: float) -> np.ndarray:
    """Points rotated about a vertical axis through ``center`` (used to angle the ears)."""
    c, s = np.cos(angle), np.sin(angle)
    q = p - np.asarray(center)
    x = c * q[:, 0] + s * q[:, 2]
    z = -s * q[:, 0] + c * q[:, 2]
    return np.stack([x, q[:, 1], z], axis=1) + np.asarray(center)
