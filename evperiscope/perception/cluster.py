"""k-means on the foreground pixels: compiled Lloyd's, warm-started from the last centroids.

With previous centroids, pixels farther than ``outlier_radius_px`` from every
centroid are ignored (the field rule) and at most ``kmeans_max_iter`` Lloyd
iterations run. Without them (first window, after a loss) the centroids are
seeded by k-means++ (a few seeded restarts, the lowest inertia wins) and no
radius applies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _lloyd(pts, cent, radius, max_iter):
    """In-place Lloyd's iterations; returns (counts, inertia, iterations)."""
    n = pts.shape[0]
    k = cent.shape[0]
    r2 = radius * radius if radius > 0 else 1e300
    counts = np.zeros(k, dtype=np.int64)
    sx = np.zeros(k)
    sy = np.zeros(k)
    inertia = 0.0
    it = 0
    for it in range(max_iter):
        for c in range(k):
            counts[c] = 0
            sx[c] = 0.0
            sy[c] = 0.0
        inertia = 0.0
        for i in range(n):
            px = np.float64(pts[i, 0])
            py = np.float64(pts[i, 1])
            best = 1e300
            bc = -1
            for c in range(k):
                dx = px - cent[c, 0]
                dy = py - cent[c, 1]
                d = dx * dx + dy * dy
                if d < best:
                    best = d
                    bc = c
            if best > r2:
                continue
            counts[bc] += 1
            sx[bc] += px
            sy[bc] += py
            inertia += best
        moved = 0.0
        for c in range(k):
            if counts[c] > 0:
                nx = sx[c] / counts[c]
                ny = sy[c] / counts[c]
                moved = max(moved, abs(nx - cent[c, 0]) + abs(ny - cent[c, 1]))
                cent[c, 0] = nx
                cent[c, 1] = ny
        if moved < 1e-3:
            break
    return counts, inertia, it + 1


@njit(cache=True, nogil=True)
def _lloyd4(pts, cent, radius, max_iter):
    """:func:`_lloyd` for k = 4 (the quadrotor), same arithmetic in the same order: the centroids and
    the per-cluster sums stay in registers (no read-modify-write of ``counts[c]`` per pixel)."""
    n = pts.shape[0]
    r2 = radius * radius if radius > 0 else 1e300
    counts = np.zeros(4, dtype=np.int64)
    inertia = 0.0
    it = 0
    for it in range(max_iter):
        c0x = cent[0, 0]
        c0y = cent[0, 1]
        c1x = cent[1, 0]
        c1y = cent[1, 1]
        c2x = cent[2, 0]
        c2y = cent[2, 1]
        c3x = cent[3, 0]
        c3y = cent[3, 1]
        n0 = n1 = n2 = n3 = 0
        x0 = x1 = x2 = x3 = 0.0
        y0 = y1 = y2 = y3 = 0.0
        inertia = 0.0
        for i in range(n):
            px = np.float64(pts[i, 0])
            py = np.float64(pts[i, 1])
            best = 1e300
            bc = -1  # (as in _lloyd: none nearer than 1e300 counts as the last cluster, index -1)
            dx = px - c0x
            dy = py - c0y
            d = dx * dx + dy * dy
            if d < best:
                best = d
                bc = 0
            dx = px - c1x
            dy = py - c1y
            d = dx * dx + dy * dy
            if d < best:
                best = d
                bc = 1
            dx = px - c2x
            dy = py - c2y
            d = dx * dx + dy * dy
            if d < best:
                best = d
                bc = 2
            dx = px - c3x
            dy = py - c3y
            d = dx * dx + dy * dy
            if d < best:
                best = d
                bc = 3
            if best > r2:
                continue
            if bc == 0:
                n0 += 1
                x0 += px
                y0 += py
            elif bc == 1:
                n1 += 1
                x1 += px
                y1 += py
            elif bc == 2:
                n2 += 1
                x2 += px
                y2 += py
            else:
                n3 += 1
                x3 += px
                y3 += py
            inertia += best
        counts[0] = n0
        counts[1] = n1
        counts[2] = n2
        counts[3] = n3
        sx = (x0, x1, x2, x3)
        sy = (y0, y1, y2, y3)
        moved = 0.0
        for c in range(4):
            if counts[c] > 0:
                nx = sx[c] / counts[c]
                ny = sy[c] / counts[c]
                moved = max(moved, abs(nx - cent[c, 0]) + abs(ny - cent[c, 1]))
                cent[c, 0] = nx
                cent[c, 1] = ny
        if moved < 1e-3:
            break
    return counts, inertia, it + 1


@njit(cache=True, nogil=True)
def _kmeanspp(pts, k, uniforms):
    """k-means++ seeding driven by pre-drawn uniforms (deterministic for a seeded RNG)."""
    n = pts.shape[0]
    cent = np.zeros((k, 2))
    j = min(int(uniforms[0] * n), n - 1)
    cent[0, 0] = pts[j, 0]
    cent[0, 1] = pts[j, 1]
    d2 = np.empty(n)
    for i in range(n):
        dx = pts[i, 0] - cent[0, 0]
        dy = pts[i, 1] - cent[0, 1]
        d2[i] = dx * dx + dy * dy
    for c in range(1, k):
        tot = 0.0
        for i in range(n):
            tot += d2[i]
        if tot <= 0:
            j = min(int(uniforms[c] * n), n - 1)
        else:
            target = uniforms[c] * tot
            acc = 0.0
            j = n - 1
            for i in range(n):
                acc += d2[i]
                if acc >= target:
                    j = i
                    break
        cent[c, 0] = pts[j, 0]
        cent[c, 1] = pts[j, 1]
        for i in range(n):
            dx = pts[i, 0] - cent[c, 0]
            dy = pts[i, 1] - cent[c, 1]
            d = dx * dx + dy * dy
            if d < d2[i]:
                d2[i] = d
    return cent


@dataclass(frozen=True)
class Clusters:
    """k-means result of one window (``counts[c] == 0``: cluster c got no pixel)."""

    centroids: np.ndarray = field(repr=False)  # (k, 2) float64 (u, v)
    counts: np.ndarray = field(repr=False)  # (k,) int64 pixels per cluster
    inertia: float = 0.0
    iterations: int = 0
    warm: bool = False


def kmeans(points: np.ndarray, k: int, init: np.ndarray | None, outlier_radius_px: float,
           max_iter: int, rng: np.random.Generator | None = None, restarts: int = 3) -> Clusters:
    """Cluster (N, 2) pixels into ``k`` groups, warm-started from ``init`` when given."""
    k = int(k)
    if points.shape[0] == 0:
        cent = np.full((k, 2), np.nan) if init is None else np.array(init, dtype=np.float64)
        return Clusters(cent, np.zeros(k, dtype=np.int64), 0.0, 0, init is not None)
    pts = np.ascontiguousarray(points)
    if init is not None and np.isfinite(init).all():
        cent = np.array(init, dtype=np.float64).reshape(k, 2)
        lloyd = _lloyd4 if k == 4 else _lloyd
        counts, inertia, it = lloyd(pts, cent, float(outlier_radius_px), int(max_iter))
        return Clusters(cent, counts, float(inertia), int(it), True)
    rng = rng if rng is not None else np.random.default_rng(0)
    best = None
    for _ in range(max(1, restarts)):
        cent = _kmeanspp(pts, k, rng.random(k))
        counts, inertia, it = (_lloyd4 if k == 4 else _lloyd)(pts, cent, 0.0, max(int(max_iter), 10))
        if best is None or inertia < best.inertia:
            best = Clusters(cent, counts, float(inertia), int(it), False)
    return best


__all__ = ["Clusters", "kmeans"]
