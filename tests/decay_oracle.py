"""The test oracle of the decay image: a second, straightforward implementation of the paper's S.

``S(u, v) <- S(u, v) exp(-(t_end - t_last)/tau) + sum_i exp(-(t_end - t_i)/tau) [u_i, v_i]``, stored as a
time-scaled accumulator with ``S = A * exp(-(t_end - t_ref)/tau)`` over an explicit list of active pixels
(:class:`DecayState`, :func:`accumulate`, :func:`decay_stats`, the fused :func:`decay_window`), and the
threshold and segmentation of a :class:`~evperiscope.perception.decay.DecaySnapshot` (:func:`segment`).
The pipeline's incremental :class:`~evperiscope.perception.fastdecay.FastDecay` is checked against it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from evperiscope.events import EVENT_DTYPE
from evperiscope.perception.decay import RENORM_TAUS, DecaySnapshot
from evperiscope.perception.segment import PEAK_FRACTION, Segmentation, clean_roi, roi_margin


@njit(cache=True, nogil=True)
def _scatter(acc, flag, active, n_active, x, y, t, t0, lut, base, utab, vtab, wtab, use_tab, width, height):
    """Add the weights of one window's events; returns the new number of active pixels."""
    n = x.shape[0]
    nl = lut.shape[0]
    for i in range(n):
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi >= width or yi >= height:
            continue
        if use_tab:
            u = np.int64(utab[yi, xi])
            if u < 0:
                continue
            v = np.int64(vtab[yi, xi])
        else:
            u = xi
            v = yi
        k = t[i] - t0
        if k < 0:
            k = 0
        elif k >= nl:
            k = nl - 1
        j = v * width + u
        if use_tab:
            acc[j] += base * lut[k] * wtab[yi, xi]
        else:
            acc[j] += base * lut[k]
        if flag[j] == 0:
            flag[j] = 1
            active[n_active] = j
            n_active += 1
    return n_active


@njit(cache=True, nogil=True)
def _stats_compact(acc, flag, active, n_active, scale, floor, out_idx, out_val):
    """Scaled values of the active pixels; drops those at or below the floor.

    Returns (n_kept, sum, sum of squares, max); ``out_idx/out_val[:n_kept]`` hold the kept pixels.
    """
    m = 0
    s = 0.0
    s2 = 0.0
    vmax = 0.0
    for q in range(n_active):
        j = active[q]
        val = acc[j] * scale
        if val > floor:
            active[m] = j
            out_idx[m] = j
            out_val[m] = val
            s += val
            s2 += val * val
            if val > vmax:
                vmax = val
            m += 1
        else:
            acc[j] = 0.0
            flag[j] = 0
    return m, s, s2, vmax


@njit(cache=True, nogil=True)
def _rescale(acc, active, n_active, factor):
    for q in range(n_active):
        j = active[q]
        acc[j] *= factor


@njit(cache=True, nogil=True)
def _window_kernel(acc, flag, active, n_active, ev, t0, lut, base, ridx, wtab, use_tab, width, height,
                   scale, floor, k_std, peak_frac, margin, out_idx, out_val):
    """One window in one call: scatter, drop decayed pixels, statistics, threshold, ROI mask.

    Returns (n_active, n_kept, mean, std, vmax, thr, n_above, x0, y0, roi).
    """
    nl = lut.shape[0]
    for i in range(ev.shape[0]):
        xi = np.int64(ev[i].x)
        yi = np.int64(ev[i].y)
        if xi >= width or yi >= height:
            continue
        if use_tab:
            j = np.int64(ridx[yi * width + xi])
            if j < 0:
                continue
            wgt = np.float32(wtab[yi * width + xi])
        else:
            j = yi * width + xi
            wgt = np.float32(1.0)
        kk = ev[i].t - t0
        if kk < 0:
            kk = 0
        elif kk >= nl:
            kk = nl - 1
        acc[j] += np.float32(base * lut[kk]) * wgt
        if flag[j] == 0:
            flag[j] = 1
            active[n_active] = j
            n_active += 1
    m = 0
    s = 0.0
    s2 = 0.0
    vmax = 0.0
    npix = width * height
    if n_active * 8 > npix:
        # many active pixels: one sequential scan beats random access (and leaves the list sorted)
        for j in range(npix):
            if flag[j] == 0:
                continue
            val = acc[j] * scale
            if val > floor:
                active[m] = j
                out_idx[m] = j
                out_val[m] = val
                s += val
                s2 += val * val
                if val > vmax:
                    vmax = val
                m += 1
            else:
                acc[j] = 0.0
                flag[j] = 0
    else:
        m, s, s2, vmax = _stats_compact(acc, flag, active, n_active, scale, floor, out_idx, out_val)
    n_active = m
    if m == 0:
        return n_active, m, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, np.zeros((0, 0), dtype=np.uint8)
    mean = s / m
    var = s2 / m - mean * mean
    std = np.sqrt(var) if var > 0 else 0.0
    thr = mean + k_std * std
    if vmax > 0 and thr > peak_frac * vmax:
        thr = peak_frac * vmax
    n = 0
    u0 = width
    v0 = height
    u1 = -1
    v1 = -1
    for q in range(m):
        if out_val[q] > thr:
            j = out_idx[q]
            v = j // width
            u = j - v * width
            u0 = min(u0, u)
            u1 = max(u1, u)
            v0 = min(v0, v)
            v1 = max(v1, v)
            n += 1
    if n == 0:
        return n_active, m, mean, std, vmax, thr, 0, 0, 0, np.zeros((0, 0), dtype=np.uint8)
    x0 = max(0, u0 - margin)
    y0 = max(0, v0 - margin)
    x1 = min(width, u1 + margin + 1)
    y1 = min(height, v1 + margin + 1)
    roi = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    for q in range(m):
        if out_val[q] > thr:
            j = out_idx[q]
            v = j // width
            u = j - v * width
            roi[v - y0, u - x0] = 255
    return n_active, m, mean, std, vmax, thr, n, x0, y0, roi


_NO_RIDX = np.zeros(1, dtype=np.int32)
_NO_W1 = np.ones(1, dtype=np.float64)


def decay_window(state: "DecayState", events: np.ndarray, t0_us: int, t1_us: int, tau_ms: float,
                 lookup: tuple[np.ndarray, np.ndarray] | None, floor: float, threshold_k: float,
                 peak_fraction: float, margin_px: int):
    """Fused fast path of :func:`accumulate` + :func:`decay_stats` + the threshold of ``segment``.

    Returns ``(snapshot, mean, std, vmax, threshold, n_above, x0, y0, roi)`` where ``roi`` is the
    uint8 mask of the bounding box of the pixels above the threshold (plus ``margin_px``).
    """
    tau_us = float(tau_ms) * 1000.0
    _advance_ref(state, t0_us, t1_us, tau_us)
    w = max(1, int(t1_us - t0_us))
    lut = state.lut(w, tau_us)
    base = math.exp((t0_us - state.t_ref_us) / tau_us)
    scale = math.exp(-(t1_us - state.t_ref_us) / tau_us)
    if lookup is not None:
        ridx, wt = lookup
        use = True
    else:
        ridx, wt, use = _NO_RIDX, _NO_W1, False
    ev = events if events.shape[0] else _EMPTY_EV
    (state.n_active, m, mean, std, vmax, thr, n_above, x0, y0, roi) = _window_kernel(
        state.acc, state.flag, state.active, state.n_active, ev, np.int64(t0_us), lut, base, ridx, wt, use,
        state.width, state.height, scale, float(floor), float(threshold_k), float(peak_fraction),
        int(margin_px), state._out_idx, state._out_val)
    state.t_end_us = int(t1_us)
    snap = DecaySnapshot(state.width, state.height, state._out_idx[:m].copy(), state._out_val[:m].copy())
    return snap, mean, std, vmax, thr, n_above, x0, y0, roi


def _advance_ref(state: "DecayState", t0_us: int, t1_us: int, tau_us: float) -> None:
    if state.t_end_us is not None and t0_us < state.t_end_us:
        state.reset()  # time went backwards (seek): start a fresh image
    if state.t_ref_us is None:
        state.t_ref_us = int(t0_us)
    elif (t1_us - state.t_ref_us) > RENORM_TAUS * tau_us:
        f = math.exp(-(t0_us - state.t_ref_us) / tau_us)
        _rescale(state.acc, state.active, state.n_active, f)
        state.t_ref_us = int(t0_us)
        # keep the active list in memory order so that the per-window pass walks memory forward
        state.active[:state.n_active].sort()


_NO_TAB = np.zeros((1, 1), dtype=np.int16)
_NO_W = np.ones((1, 1), dtype=np.float64)
_EMPTY_EV = np.zeros(0, dtype=EVENT_DTYPE)


class DecayState:
    """Cross-window state of the decay image (explicit object; see module docstring)."""

    def __init__(self, width: int, height: int) -> None:
        self.width = int(width)
        self.height = int(height)
        n = self.width * self.height
        self.acc = np.zeros(n, dtype=np.float32)
        self.flag = np.zeros(n, dtype=np.uint8)
        self.active = np.zeros(n, dtype=np.int32)
        self.n_active = 0
        self.t_ref_us: int | None = None
        self.t_end_us: int | None = None
        self._lut_key: tuple[int, float] | None = None
        self._lut = np.ones(1)
        self._out_idx = np.zeros(n, dtype=np.int32)
        self._out_val = np.zeros(n, dtype=np.float32)

    def reset(self) -> None:
        if self.n_active:
            a = self.active[:self.n_active]
            self.acc[a] = 0.0
            self.flag[a] = 0
        self.n_active = 0
        self.t_ref_us = None
        self.t_end_us = None

    def lut(self, window_us: int, tau_us: float) -> np.ndarray:
        key = (int(window_us), float(tau_us))
        if key != self._lut_key:
            self._lut = np.exp(np.arange(int(window_us) + 1, dtype=np.float64) / float(tau_us))
            self._lut_key = key
        return self._lut

    def scale(self, tau_us: float) -> float:
        """Factor turning the accumulator into S at the end of the last window."""
        if self.t_ref_us is None or self.t_end_us is None:
            return 1.0
        return math.exp(-(self.t_end_us - self.t_ref_us) / tau_us)


def accumulate(state: DecayState, events: np.ndarray, t0_us: int, t1_us: int, tau_ms: float,
               undistort_table: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
    """Add one window ``[t0_us, t1_us)`` of raw events to the decay state (in place).

    ``undistort_table`` is :func:`undistort_lookup` of the camera ``(u_rect, v_rect,
    weight)``, or None to use the event pixels as they are (weight 1).
    """
    tau_us = float(tau_ms) * 1000.0
    _advance_ref(state, t0_us, t1_us, tau_us)
    n = events.shape[0]
    if n:
        w = max(1, int(t1_us - t0_us))
        lut = state.lut(w, tau_us)
        base = math.exp((t0_us - state.t_ref_us) / tau_us)
        if undistort_table is not None:
            utab, vtab, wtab = undistort_table
            use_tab = True
        else:
            utab = vtab = _NO_TAB
            wtab = _NO_W
            use_tab = False
        state.n_active = _scatter(state.acc, state.flag, state.active, state.n_active,
                                  events["x"], events["y"], events["t"], np.int64(t0_us), lut, base,
                                  utab, vtab, wtab, use_tab, state.width, state.height)
    state.t_end_us = int(t1_us)


def decay_stats(state: DecayState, tau_ms: float, floor: float) -> tuple[DecaySnapshot, float, float, float]:
    """Snapshot of the non-zero pixels of S (value > floor) and their mean, std and max.

    Pixels that have decayed to the floor leave the active set here.
    """
    scale = state.scale(float(tau_ms) * 1000.0)
    m, s, s2, vmax = _stats_compact(state.acc, state.flag, state.active, state.n_active, scale, float(floor),
                              state._out_idx, state._out_val)
    state.n_active = m
    snap = DecaySnapshot(state.width, state.height, state._out_idx[:m].copy(), state._out_val[:m].copy())
    if m == 0:
        return snap, 0.0, 0.0, 0.0
    mean = s / m
    var = max(s2 / m - mean * mean, 0.0)
    return snap, mean, math.sqrt(var), float(vmax)


@njit(cache=True, nogil=True)
def _fg_bbox(idx, val, thr, width):
    """Count and bounding box (u0, v0, u1, v1 inclusive) of the pixels above ``thr``."""
    n = 0
    u0 = width
    v0 = 1 << 30
    u1 = -1
    v1 = -1
    for q in range(idx.shape[0]):
        if val[q] > thr:
            j = idx[q]
            v = j // width
            u = j - v * width
            if u < u0:
                u0 = u
            if u > u1:
                u1 = u
            if v < v0:
                v0 = v
            if v > v1:
                v1 = v
            n += 1
    return n, u0, v0, u1, v1


@njit(cache=True, nogil=True)
def _fill_roi(roi, idx, val, thr, width, x0, y0):
    for q in range(idx.shape[0]):
        if val[q] > thr:
            j = idx[q]
            v = j // width
            u = j - v * width
            roi[v - y0, u - x0] = 255


def threshold(mean: float, std: float, vmax: float, threshold_k: float) -> float:
    """``mean + k std`` of the non-zero pixels, capped at 0.35 of the peak value.

    The cap matters at close range only: when the propeller discs make up most
    of the non-zero pixels, mean + std falls inside the discs' own brightness
    range and the dimmer discs (slower rotor, less contrast) are cut away.
    Elsewhere mean + std is far below that and the cap does nothing.
    """
    t = mean + threshold_k * std
    if vmax > 0:
        t = min(t, PEAK_FRACTION * vmax)
    return float(t)


def segment(snap: DecaySnapshot, mean: float, std: float, threshold_k: float,
            open_kernel_px: int, dilate_kernel_px: int, vmax: float = 0.0) -> Segmentation:
    """Threshold (:func:`threshold`), open (erode then dilate), dilate once more, list foreground pixels."""
    W, H = snap.width, snap.height
    empty = np.zeros((0, 2), dtype=np.int32)
    if snap.idx.shape[0] == 0:
        return Segmentation(W, H, 0.0, 0, empty)
    thr = threshold(mean, std, vmax, threshold_k)
    n, u0, v0, u1, v1 = _fg_bbox(snap.idx, snap.val, thr, W)
    if n == 0:
        return Segmentation(W, H, thr, 0, empty)
    margin = roi_margin(open_kernel_px, dilate_kernel_px)
    x0, y0 = max(0, u0 - margin), max(0, v0 - margin)
    x1, y1 = min(W, u1 + margin + 1), min(H, v1 + margin + 1)
    roi = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    _fill_roi(roi, snap.idx, snap.val, thr, W, x0, y0)
    return clean_roi(roi, x0, y0, thr, n, W, H, open_kernel_px, dilate_kernel_px)
