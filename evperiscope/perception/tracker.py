"""Detection stability and loss: the field rule, kept as an explicit cross-window state.

A window's detection is *valid* when the mask has at least ``min_mask_pixels``
foreground pixels and every cluster received pixels. It is *consistent* with
the previous ones when each pairwise centroid distance stays within
``stable_tolerance`` (50 %) of that pair's mean over the run of windows. The
detection is *stable* after ``stable_windows`` (5) consecutive consistent valid
windows. After ``lost_windows`` windows without a valid, consistent detection
the warm start is dropped (k-means++ again): the track is lost.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numba import njit


_TRIU: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def pairwise_distances(c: np.ndarray) -> np.ndarray:
    """Upper-triangle pairwise distances of (k, 2) points."""
    k = c.shape[0]
    if k not in _TRIU:
        _TRIU[k] = np.triu_indices(k, 1)
    i, j = _TRIU[k]
    d = c[i] - c[j]
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


@njit(cache=True, nogil=True)
def _valid_pairs(centroids, counts):
    """(every count > 0 and every centroid finite, upper-triangle pairwise distances) in one pass.

    The same arithmetic as :func:`pairwise_distances` (``sqrt(dx * dx + dy * dy)``, no fused ops), so
    the distances are bit-identical; far less overhead than the numpy calls on 4 points.
    """
    k = centroids.shape[0]
    ok = True
    for i in range(counts.shape[0]):
        if not counts[i] > 0:
            ok = False
    for i in range(k):
        if not (np.isfinite(centroids[i, 0]) and np.isfinite(centroids[i, 1])):
            ok = False
    d = np.empty(k * (k - 1) // 2)
    q = 0
    for i in range(k):
        for j in range(i + 1, k):
            dx = centroids[i, 0] - centroids[j, 0]
            dy = centroids[i, 1] - centroids[j, 1]
            d[q] = np.sqrt(dx * dx + dy * dy)
            q += 1
    return ok, d


@njit(cache=True, nogil=True)
def _drop_front(D, tol):
    """Rows to drop from the front of the history ``D`` (n, p) until the rest is consistent (at most n - 1):
    every distance within ``tol`` (relative) of its column mean, the mean a sequential row sum over the count
    (as numpy's ``mean(axis=0)`` for fewer than 8 rows, so the default 5-window history decides exactly as
    ``np.mean`` would)."""
    n, p = D.shape
    s = 0
    while n - s > 1:
        cnt = n - s
        ok = True
        for j in range(p):
            acc = D[s, j]
            for i in range(s + 1, n):
                acc = acc + D[i, j]
            m = acc / cnt
            lim = tol * (m if m > 1e-9 else 1e-9)
            for i in range(s, n):
                if not abs(D[i, j] - m) <= lim:
                    ok = False
            if not ok:
                break
        if ok:
            break
        s += 1
    return s


class TrackerState:
    """Run of consistent windows, stability, misses."""

    def __init__(self, stable_windows: int = 5) -> None:
        self.history: deque[np.ndarray] = deque(maxlen=max(1, int(stable_windows)))
        self.stable = False
        self.ever_stable = False
        self.misses = 0  # consecutive windows without a valid detection
        self.unstable = 0  # consecutive windows without stability
        self.centroids: np.ndarray | None = None  # warm start for the next window
        self.lost = False

    def reset(self) -> None:
        self.history.clear()
        self.stable = False
        self.misses = 0
        self.unstable = 0
        self.centroids = None
        self.lost = False


def update_tracker(state: TrackerState, centroids: np.ndarray, counts: np.ndarray, n_foreground: int,
                   stable_windows: int, stable_tolerance: float, lost_windows: int,
                   min_mask_pixels: int) -> bool:
    """Advance the tracker by one window; returns whether this window's detection is valid."""
    if state.history.maxlen != max(1, int(stable_windows)):
        state.history = deque(state.history, maxlen=max(1, int(stable_windows)))
    k = centroids.shape[0]
    valid = n_foreground >= min_mask_pixels and counts.shape[0] == k
    d = None
    if valid:
        ok, d = _valid_pairs(np.ascontiguousarray(centroids, dtype=np.float64), counts)
        valid = bool(ok)
    if valid:
        state.misses = 0
        state.lost = False
        if k >= 2:
            hist = state.history
            hist.append(d)
            for _ in range(int(_drop_front(np.array(hist), float(stable_tolerance)))):
                hist.popleft()
        else:
            state.history.append(np.zeros(0))
        state.centroids = centroids.copy()
    else:
        state.misses += 1
        state.history.clear()
    state.stable = len(state.history) >= state.history.maxlen
    state.ever_stable |= state.stable
    state.unstable = 0 if state.stable else state.unstable + 1
    if state.misses >= lost_windows or state.unstable >= 4 * lost_windows:
        # drop the warm start: the next window seeds k-means++ again
        state.centroids = None
        state.history.clear()
        state.lost = state.ever_stable
        state.unstable = 0
        if state.misses >= lost_windows:
            state.misses = lost_windows  # saturate
    return valid


__all__ = ["TrackerState", "update_tracker", "pairwise_distances"]
