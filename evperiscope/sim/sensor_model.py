"""A DVXplorer-like event sensor: per-pixel change detection read out at ~5 kHz.

The sensor is driven by the log intensity ``L(t)`` of each pixel inside one
readout interval ``(a, b]`` (``b`` = the last readout tick of the current
5 ms window, ``a`` = the last tick of the previous one). A pixel's signal is

* a slow *ramp* from ``S0`` (at ``a``) to ``S1`` (at ``b``): sky, clouds, sun,
  silhouettes of the UAV frame and occluders, which change little in 5 ms;
* optionally a list of *override intervals* ``[t_s, t_e)`` with a constant
  level: a propeller blade (or an LED on it) covering the pixel. Their times
  come in closed form from :mod:`evperiscope.sim.propellers`.

Pixel model (:func:`scan_pixels`, numba):

1. The pixel latches an ON (OFF) event at the first time ``L(t) - L_ref >= C_on``
   (``<= -C_off``) after its refractory period has ended.
2. The latched event is reported at the next **readout tick** (frame-based
   readout, like the DVXplorer's Samsung sensor): timestamps lie on the
   readout clock and a pixel reports at most one event per readout frame.
3. On readout the pixel is reset: ``L_ref = L(tick)``; it is blind for
   ``refractory_us`` after the reset.
4. Leak: ``L_ref`` drifts down continuously by ``leak_rate * C_on`` per second,
   which makes occasional ON events (v2e's leak model). Internally references are
   kept in drift-compensated units (``L + leak * t``), so the drift costs nothing
   per window and leak events are spread in time like a real sensor's.

On top of the scene-driven events: shot noise (Poisson, random polarity),
hot pixels (a few pixels firing at tens of Hz with a fixed polarity), a
per-frame timestamp jitter of the readout clock (every event of a frame gets the
same, slightly late, timestamp), and a bus-rate cap that drops the excess of a
readout frame at random (libcaer's ``DVX_MUX_DROP_DVS_ON_TRANSFER_STALL``).

Parameter values and where they come from (see :class:`SensorParams`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from ..events import EVENT_DTYPE, empty_events


@dataclass(frozen=True)
class SensorParams:
    """Parameters of the event sensor; every default states its source."""

    c_on: float = 0.3
    """Mean ON contrast threshold (log units). v2e defaults to 0.2, IEBCS's example
    uses 0.3; DVXplorer at default biases sits in 0.2-0.4 (issue spec)."""
    c_off: float = 0.3
    """Mean OFF contrast threshold (log units); same sources."""
    c_sigma: float = 0.03
    """Pixel-to-pixel threshold mismatch (1 sigma, log units): v2e ``sigma_thres`` 0.03
    (IEBCS example: 0.05)."""
    c_min: float = 0.05
    """Lower clip of a pixel's threshold (avoids runaway pixels from the mismatch tail)."""
    refractory_us: float = 50.0
    """Refractory period after a reset: IEBCS example uses 50 us (v2e default 0)."""
    readout_hz: float = 5000.0
    """Frame-based readout rate: DVXplorer default ~5 kHz (facts.md)."""
    jitter_us: float = 3.0
    """Maximum per-frame timestamp jitter (uniform in [0, jitter_us)), applied to the
    frame's tick. Chosen small: the DVXplorer stamps whole frames; IEBCS models a
    50 us per-event jitter for asynchronous sensors, which a frame readout hides."""
    bus_rate_mevps: float = 165.0
    """Bus capacity (million events/s) above which a frame's excess is dropped.
    iniVation lists about 165 Mev/s for the DVXplorer (product page, not verified
    offline); libcaer drops DVS data on a transfer stall."""
    shot_noise_hz: float = 0.3
    """Shot-noise rate per pixel (ON+OFF), daylight: issue spec 0.1-1 Hz; v2e's
    'noisy' preset uses 5 Hz for dark scenes (used at night)."""
    leak_rate_hz: float = 0.1
    """Leak-event rate per pixel: v2e emulator default 0.1 Hz (CLI default 0.01)."""
    leak_jitter: float = 0.1
    """Relative pixel-to-pixel spread of the leak rate: v2e ``leak_jitter_fraction`` 0.1."""
    hot_pixel_fraction: float = 1e-4
    """Fraction of hot pixels (about 30 of 640x480). No simulator publishes one; a
    handful of hot pixels is what a real DVXplorer shows (chosen)."""
    hot_pixel_rate_hz: tuple[float, float] = (10.0, 100.0)
    """Log-uniform range of hot-pixel rates (chosen)."""

    @property
    def readout_period_us(self) -> float:
        return 1e6 / self.readout_hz

    def night(self) -> "SensorParams":
        """Low-light variant: v2e 'noisy' shot noise (5 Hz/pixel)."""
        return replace(self, shot_noise_hz=5.0)


class EventSensor:
    """Per-pixel state of the sensor and the per-window readout.

    ``origin_us`` is the absolute time of readout tick 0. Times inside the
    kernels are float64 microseconds relative to ``origin_us``.
    """

    RADIX_MAX_EVENTS = 40_000
    """Up to this many raw events per window the readout sorts them (radix); above, per-frame bitmaps."""

    def __init__(self, width: int, height: int, params: SensorParams | None = None, seed: int = 0,
                 origin_us: int = 0):
        self.width, self.height = int(width), int(height)
        self.params = params or SensorParams()
        self.origin_us = int(origin_us)
        n = self.width * self.height
        self.rng = np.random.default_rng(seed)
        p = self.params
        self.c_on = np.maximum(p.c_min, self.rng.normal(p.c_on, p.c_sigma, n)).astype(np.float32)
        self.c_off = np.maximum(p.c_min, self.rng.normal(p.c_off, p.c_sigma, n)).astype(np.float32)
        leak = p.leak_rate_hz * (1 + p.leak_jitter * self.rng.standard_normal(n))
        self.leak_per_us = (np.maximum(leak, 0.0) * p.c_on * 1e-6).astype(np.float32)
        self._leak_acc_us = 0.0
        self.l_ref = np.zeros(n, np.float32)
        self.t_ready = np.full(n, -1e18)
        # initial reference below the level by U(0, 1) C_on: the stationary state of a leaking pixel,
        # so leak events start at their steady rate instead of in a burst
        self._ref_offset = -self.rng.uniform(0.0, 1.0, n) * self.c_on
        n_hot = int(round(p.hot_pixel_fraction * n))
        self.hot_idx = self.rng.choice(n, size=n_hot, replace=False) if n_hot else np.zeros(0, np.int64)
        lo, hi = p.hot_pixel_rate_hz
        self.hot_rate_hz = np.exp(self.rng.uniform(np.log(lo), np.log(hi), n_hot)) if n_hot else np.zeros(0)
        self.hot_pol = self.rng.integers(0, 2, n_hot).astype(np.int8)
        self.stamp = np.zeros(n, dtype=np.int64)
        self._occ = self._polbm = self._summ = np.zeros(0, np.uint64)  # readout bitmaps, kept all zero
        self._keys = self._keys_tmp = np.zeros(0, np.int64)
        self._o_i, self._o_t, self._o_p = np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.int8)
        self.window_index = 0
        self.initialized = False
        self.last_tick = None  # float64 rel time of the last tick read out
        self.dropped = 0

    # ------------------------------------------------------------ clock
    def tick_index_range(self, t0_us: int, t1_us: int) -> np.ndarray:
        """Indices k of readout ticks whose (jittered) time falls in [t0, t1)."""
        T = self.params.readout_period_us
        r0 = (t0_us - self.origin_us) / T
        r1 = (t1_us - self.origin_us) / T
        ks = np.arange(int(np.floor(r0)) - 1, int(np.ceil(r1)) + 1, dtype=np.int64)
        tt = self.tick_times_rel(ks)
        ok = (tt >= t0_us - self.origin_us) & (tt < t1_us - self.origin_us)
        return ks[ok]

    def tick_times_rel(self, ks: np.ndarray) -> np.ndarray:
        """Integer-microsecond tick times (relative to origin) of tick indices ``ks``."""
        T = self.params.readout_period_us
        j = self.params.jitter_us
        # deterministic per-tick jitter (a hash of k), independent of window slicing
        h = (ks.astype(np.uint64) * np.uint64(2654435761) + np.uint64(97531)) % np.uint64(1 << 20)
        jit = np.floor(h.astype(np.float64) / float(1 << 20) * j) if j > 0 else 0.0
        return np.floor(ks * T) + jit

    def initialize(self, S: np.ndarray, t_rel_us: float = 0.0) -> None:
        """Set each pixel's reference to the first scene level (plus a random leak phase)."""
        self.l_ref[:] = (S.ravel() + self._ref_offset + self.leak_per_us * t_rel_us).astype(np.float32)
        self.initialized = True

    def restart(self) -> None:
        """Forget the pixel references and the sparse-scan queue: the next window re-initialises
        the sensor from the scene (like the first one). Thresholds, noise streams and the clock go on."""
        self.initialized = False
        self._key_k = None
        self._q_p = None
        if getattr(self, "_hot", None) is not None:
            self._is_hot[self._hot] = False
        self._hot = None
        self._prev_regions = []

    # ------------------------------------------------------------ readout
    def plan(self, a_rel: float, b_rel: float, regions: list | None = None, sky_key: tuple | None = None,
             full_scan: bool = False) -> np.ndarray | None:
        """The pixels whose slow ramp the next :meth:`readout` must scan (None = every pixel).

        Sparse slow scan: with ``sky_key = (k, K0, K1, T0_rel, T1_rel)`` (the sky's
        key frames around ``b``) the sky-only pixels are not scanned every window:
        at each new key interval every pixel's first threshold crossing of the
        key-frame ramp is predicted and queued; a window scans the queued pixels due
        by ``b``, the pixels of ``regions`` (boxes (u0, v0, u1, v1) where something
        other than the sky changes: UAV silhouettes, discs, occluders, this and the
        previous window) and every pixel already scanned in this key interval.
        ``full_scan=True`` scans every pixel (the reference the sparse scan equals).
        """
        new_key = sky_key is not None and sky_key[0] != getattr(self, "_key_k", None)
        n_pix = self.width * self.height
        if full_scan or sky_key is None or not self.initialized:
            if new_key:
                self._key_k = sky_key[0]
                self._q_p = None
            self._prev_regions = list(regions or [])
            return None
        cands = []
        if getattr(self, "_is_hot", None) is None:
            self._is_hot = np.zeros(n_pix, np.bool_)
            self._hot = None
        if new_key or getattr(self, "_q_p", None) is None:
            if getattr(self, "_q_p", None) is not None:
                cands.append(self._q_p[self._q_pos:])
            if self._hot is not None:
                self._is_hot[self._hot] = False
            self._hot = None
            self._boxes_added = set()
            k, K0, K1, T0k, T1k = sky_key
            tc = np.empty(K0.shape[0])
            _predict(K0, K1, float(T0k), float(T1k), self.l_ref, self.c_on, self.c_off, self.leak_per_us, tc)
            sel = np.flatnonzero(tc >= 0)
            order = np.argsort(tc[sel], kind="stable")
            self._q_p = sel[order].astype(np.int64)
            self._q_tc = tc[sel][order]
            self._q_pos = 0
            self._key_k = k
        margin = 2.0 * (b_rel - a_rel) + 1000.0
        j = int(np.searchsorted(self._q_tc, b_rel + margin, side="right"))
        if j > self._q_pos:
            cands.append(self._q_p[self._q_pos:j])
            self._q_pos = j
        boxes = list(regions or []) + list(getattr(self, "_prev_regions", []))
        self._prev_regions = list(regions or [])
        new_boxes = []
        for box in boxes:
            u0, v0, u1, v1 = box
            if u1 > u0 and v1 > v0 and box not in self._boxes_added:  # a box already added is all hot
                self._boxes_added.add(box)
                new_boxes.append(box)
        if cands or new_boxes:
            c = (cands[0] if len(cands) == 1 else np.concatenate(cands)).astype(np.int64, copy=False) if cands \
                else np.zeros(0, np.int64)
            bx = np.array(new_boxes, np.int64).reshape(-1, 4)
            out = np.empty(c.shape[0] + int(np.sum((bx[:, 2] - bx[:, 0]) * (bx[:, 3] - bx[:, 1]))), np.int64)
            n_new = _mark_hot(c, bx, self.width, self._is_hot, out)
            if n_new:  # keep one sorted array: memory-order scans are cache friendly
                new = np.sort(out[:n_new])
                self._hot = new if self._hot is None else _merge_sorted(self._hot, new)
        return self._hot if self._hot is not None else np.zeros(0, np.int64)

    def readout(self, t0_us: int, t1_us: int, S0: np.ndarray, S1: np.ndarray, a_rel: float, b_rel: float,
                ticks_rel: np.ndarray, prop: tuple | None = None, scan: np.ndarray | None = None) -> np.ndarray:
        """Events of the window [t0, t1).

        ``S0``/``S1``: flat float32 slow log intensity at ``a_rel``/``b_rel`` (only the
        entries of ``scan`` and of the override pixels are read).
        ``ticks_rel``: float64 tick times in (a, b] (last one == b).
        ``prop``: (idx, n_iv, iv_start, iv_t0, iv_t1, iv_level) of override pixels.
        ``scan``: pixels whose slow ramp is scanned (from :meth:`plan`; None = all).
        """
        self.window_index += 1
        wid = self.window_index
        n_ticks = ticks_rel.shape[0]
        if n_ticks == 0:
            return empty_events(0)
        refr = self.params.refractory_us
        n_ov = int(prop[0].shape[0]) if prop is not None else 0
        cap1 = n_ov * (n_ticks + 1) + 64 if n_ov else 0
        cap2 = (S0.shape[0] if scan is None else scan.shape[0]) * (n_ticks + 1) + 1024
        o_i, o_t, o_p = self._buffers(cap1 + cap2)
        n1 = 0
        if n_ov:
            idx, n_iv, iv_start, iv_t0, iv_t1, iv_lv = prop
            n1 = _scan_override(idx, n_iv, iv_start, iv_t0, iv_t1, iv_lv, S0, S1, a_rel, b_rel, ticks_rel,
                                self.l_ref, self.c_on, self.c_off, self.t_ready, refr,
                                self.stamp, wid, o_i[:cap1], o_t[:cap1], o_p[:cap1], self.leak_per_us,
                                *tick_table(ticks_rel, a_rel, b_rel))
        if scan is None:
            n2 = _scan_slow(S0, S1, a_rel, b_rel, ticks_rel, self.l_ref, self.c_on, self.c_off, self.t_ready,
                            refr, self.stamp, wid, o_i[n1:], o_t[n1:], o_p[n1:], cap2, self.leak_per_us)
        else:
            n2 = _scan_list(scan, S0, S1, a_rel, b_rel, ticks_rel, self.l_ref, self.c_on, self.c_off, self.t_ready,
                            refr, self.stamp, wid, o_i[n1:], o_t[n1:], o_p[n1:], cap2, self.leak_per_us)
        if n2 < 0:
            raise RuntimeError("slow scan overflow")  # pragma: no cover
        n_scene = n1 + n2
        ni, nt, npol = self._noise(b_rel - a_rel, n_ticks)
        n_all = n_scene + ni.shape[0]
        if n_all == 0:
            return empty_events(0)
        # at most one event per pixel per readout frame: first source wins (scene before noise);
        # order by (tick, row, col) like a row-scanning readout: one bit per (frame, pixel) and one summary
        # bit per non-zero bitmap word, so the cost is O(events + frames * W * H / 4096), no sort
        # (a smaller window's events are radix-sorted instead: same result, a smaller memory footprint)
        counts = np.zeros(n_ticks, np.int64)
        pb = max(1, (self.width * self.height - 1).bit_length())
        if n_all <= self.RADIX_MAX_EVENTS and (n_ticks << pb) < (1 << 60):
            if self._keys.shape[0] < n_all:
                self._keys = np.empty(max(n_all, 4096), np.int64)
                self._keys_tmp = np.empty(self._keys.shape[0], np.int64)
            m = _radix_unique(o_i, o_t, o_p, n_scene, ni, nt, npol, pb, n_ticks, self._keys, self._keys_tmp, counts)
            ev = np.empty(m, dtype=EVENT_DTYPE)
            _fill_from_keys(self._keys[:m], pb, self.width, ticks_rel, self.origin_us, ev["x"], ev["y"], ev["t"],
                            ev["p"])
        else:
            wpr = -(-(-(-(self.width * self.height) // 64)) // 64) * 64  # words per frame, a multiple of 64
            if self._occ.shape[0] < n_ticks * wpr:
                self._occ = np.zeros(n_ticks * wpr, np.uint64)
                self._polbm = np.zeros(n_ticks * wpr, np.uint64)
                self._summ = np.zeros(n_ticks * wpr // 64, np.uint64)
            m = _bitmap_insert(o_i, o_t, o_p, n_scene, ni, nt, npol, wpr, self._occ, self._polbm, self._summ, counts)
            ev = np.empty(m, dtype=EVENT_DTYPE)
            _bitmap_extract(self._occ, self._polbm, self._summ, wpr, n_ticks, self.width, ticks_rel, self.origin_us,
                            ev["x"], ev["y"], ev["t"], ev["p"])
        # bus-rate cap per readout frame
        cap_frame = self.params.bus_rate_mevps * 1e6 * self.params.readout_period_us * 1e-6
        if counts.max(initial=0) > cap_frame:
            keep = np.ones(m, bool)
            starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
            for k in np.flatnonzero(counts > cap_frame):
                c = int(counts[k])
                drop = self.rng.choice(c, size=c - int(cap_frame), replace=False)
                keep[starts[k] + drop] = False
            self.dropped += int((~keep).sum())
            ev = ev[keep]
        return ev

    def _buffers(self, n: int):
        """Reused (pixel, tick, polarity) output buffers of at least ``n`` entries (no page faults per window)."""
        if self._o_i.shape[0] < n:
            m = int(n * 1.25) + 1024
            self._o_i = np.empty(m, np.int64)
            self._o_t = np.empty(m, np.int32)
            self._o_p = np.empty(m, np.int8)
        return self._o_i, self._o_t, self._o_p

    def _noise(self, dt_us: float, n_ticks: int):
        p = self.params
        n_pix = self.width * self.height
        lam = p.shot_noise_hz * n_pix * dt_us * 1e-6
        k = int(self.rng.poisson(lam)) if lam > 0 else 0
        idx = self.rng.integers(0, n_pix, k)
        tick = self.rng.integers(0, n_ticks, k).astype(np.int32)
        pol = self.rng.integers(0, 2, k).astype(np.int8)
        if self.hot_idx.shape[0]:
            kh = self.rng.poisson(self.hot_rate_hz * dt_us * 1e-6)
            if kh.sum():
                hi = np.repeat(self.hot_idx, kh)
                idx = np.concatenate([idx, hi])
                tick = np.concatenate([tick, self.rng.integers(0, n_ticks, hi.shape[0]).astype(np.int32)])
                pol = np.concatenate([pol, np.repeat(self.hot_pol, kh)])
        return idx.astype(np.int64), tick, pol


# ---------------------------------------------------------------- kernels

@njit(cache=True)
def _first_tick_at_or_after(ticks, t):
    lo, hi = 0, ticks.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if ticks[mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return lo


def tick_table(ticks: np.ndarray, a: float, b: float) -> tuple[np.ndarray, int]:
    """Lookup table of :func:`_first_tick_at_or_after` over the integer microseconds of [a, b]:
    ``tab[ceil(t) - c0]`` is the first tick at or after ``t`` (exact for integer-valued ticks, which
    the readout clock gives; other ticks get an empty table and the binary search)."""
    if ticks.shape[0] == 0 or not (b - a < 1e6) or not _integral(ticks):
        return np.zeros(0, np.int64), 0
    c0 = int(math.floor(a))
    tab = np.empty(int(math.ceil(b)) + 2 - c0, np.int64)
    _fill_tick_table(ticks, c0, tab)
    return tab, c0


@njit(cache=True)
def _integral(x):
    for i in range(x.shape[0]):
        if x[i] != np.floor(x[i]):
            return False
    return True


@njit(cache=True)
def _fill_tick_table(ticks, c0, tab):
    """tab[i] = index of the first tick >= c0 + i (ticks sorted; np.searchsorted(ticks, c0 + i, "left"))."""
    k = 0
    nt = ticks.shape[0]
    for i in range(tab.shape[0]):
        c = np.float64(c0 + i)
        while k < nt and ticks[k] < c:
            k += 1
        tab[i] = k


@njit(cache=True)
def _ramp_crossing(s0, s1, a, b, lo, hi, lref, con, coff):
    """First t in [lo, hi] where the ramp S(t) crosses lref +- threshold; (t, pol) or (-1, 0)."""
    span = b - a
    v_lo = s0 + (s1 - s0) * (lo - a) / span
    if v_lo - lref >= con:
        return lo, 1
    if v_lo - lref <= -coff:
        return lo, 0
    v_hi = s0 + (s1 - s0) * (hi - a) / span
    if v_hi - lref >= con:
        return lo + (hi - lo) * (lref + con - v_lo) / (v_hi - v_lo), 1
    if v_hi - lref <= -coff:
        return lo + (hi - lo) * (lref - coff - v_lo) / (v_hi - v_lo), 0
    return -1.0, 0


@njit(cache=True, inline="always")
def _scan_ramp_pixel(p, S0, S1, a, b, ticks, lref, con, coff, t_ready, refr, o_i, o_t, o_p, n, cap, leak):
    lk = np.float64(leak[p])
    s0 = np.float64(S0[p]) + lk * a  # drift-compensated units
    s1 = np.float64(S1[p]) + lk * b
    lr = np.float64(lref[p])
    c_on = np.float64(con[p])
    c_off = np.float64(coff[p])
    mx = s0 if s0 > s1 else s1
    mn = s0 if s0 < s1 else s1
    if mx - lr < c_on and mn - lr > -c_off:
        return n
    nt = ticks.shape[0]
    dt = b - a
    cur = a
    tr = t_ready[p]
    while True:
        lo = cur if cur > tr else tr
        if lo >= b:
            break
        tc, pol = _ramp_crossing(s0, s1, a, b, lo, b, lr, c_on, c_off)
        if tc < 0:
            break
        k = _first_tick_at_or_after(ticks, tc)
        if k >= nt:
            break
        tt = ticks[k]
        if n >= cap:
            return -1
        o_i[n] = p
        o_t[n] = k
        o_p[n] = pol
        n += 1
        lr = s0 + (s1 - s0) * (tt - a) / dt
        tr = tt + refr
        cur = tt
        if tt >= b:
            break
    lref[p] = lr
    t_ready[p] = tr
    return n


@njit(cache=True, inline="always")
def _ramp_quiet(p, S0, S1, a, b, lref, con, coff, leak):
    """True when pixel p's ramp cannot reach a threshold in (a, b] (the test of :func:`_scan_ramp_pixel`).

    Done in the scan loops before the call: the whole per-pixel walk stays out of the hot loop,
    which is memory bound (about 4x faster on sparse scans)."""
    lk = np.float64(leak[p])
    s0 = np.float64(S0[p]) + lk * a
    s1 = np.float64(S1[p]) + lk * b
    lr = np.float64(lref[p])
    mx = s0 if s0 > s1 else s1
    mn = s0 if s0 < s1 else s1
    return mx - lr < np.float64(con[p]) and mn - lr > -np.float64(coff[p])


@njit(cache=True)
def _scan_slow(S0, S1, a, b, ticks, lref, con, coff, t_ready, refr, stamp, wid, o_i, o_t, o_p, cap, leak):
    n = 0
    for p in range(S0.shape[0]):
        if stamp[p] == wid:
            continue
        if _ramp_quiet(p, S0, S1, a, b, lref, con, coff, leak):
            continue
        n = _scan_ramp_pixel(p, S0, S1, a, b, ticks, lref, con, coff, t_ready, refr, o_i, o_t, o_p, n, cap, leak)
        if n < 0:
            return -1
    return n


@njit(cache=True)
def _scan_list(idx, S0, S1, a, b, ticks, lref, con, coff, t_ready, refr, stamp, wid, o_i, o_t, o_p, cap, leak):
    n = 0
    for q in range(idx.shape[0]):
        p = idx[q]
        if stamp[p] == wid:
            continue
        stamp[p] = wid
        if _ramp_quiet(p, S0, S1, a, b, lref, con, coff, leak):
            continue
        n = _scan_ramp_pixel(p, S0, S1, a, b, ticks, lref, con, coff, t_ready, refr, o_i, o_t, o_p, n, cap, leak)
        if n < 0:
            return -1
    return n


@njit(cache=True)
def _predict(K0, K1, T0, T1, lref, con, coff, leak, tc_out):
    """First crossing time of each pixel's key-frame ramp over [T0, T1] (-1 if none)."""
    for p in range(K0.shape[0]):
        lk = np.float64(leak[p])
        s0 = np.float64(K0[p]) + lk * T0
        s1 = np.float64(K1[p]) + lk * T1
        lr = np.float64(lref[p])
        c_on = np.float64(con[p])
        c_off = np.float64(coff[p])
        mx = s0 if s0 > s1 else s1
        mn = s0 if s0 < s1 else s1
        # clearly quiet (1e-9 log units from a threshold, far above the ramp's rounding): no crossing
        if mx - lr < c_on - 1e-9 and mn - lr > -c_off + 1e-9:
            tc_out[p] = -1.0
            continue
        t, _ = _ramp_crossing(s0, s1, T0, T1, T0, T1, lr, c_on, c_off)
        tc_out[p] = t


@njit(cache=True)
def _level_at(t, j0, j1, iv_t0, iv_t1, iv_lv, s0, s1, a, b, lk):
    for j in range(j0, j1):
        if iv_t0[j] <= t < iv_t1[j]:
            return iv_lv[j] + lk * t
    return s0 + (s1 - s0) * (t - a) / (b - a)


@njit(cache=True)
def _scan_override(idx, n_iv, iv_start, iv_t0, iv_t1, iv_lv, S0, S1, a, b, ticks, lref, con, coff, t_ready, refr,
                   stamp, wid, o_i, o_t, o_p, leak, tick_tab, tab_c0):
    n = 0
    nt = ticks.shape[0]
    n_tab = tick_tab.shape[0]
    cap = o_i.shape[0]
    for q in range(idx.shape[0]):
        p = idx[q]
        stamp[p] = wid
        lk = np.float64(leak[p])
        s0 = np.float64(S0[p]) + lk * a  # drift-compensated units (see the leak note)
        s1 = np.float64(S1[p]) + lk * b
        lr = np.float64(lref[p])
        tr = t_ready[p]
        c_on = np.float64(con[p])
        c_off = np.float64(coff[p])
        j0 = iv_start[q]
        j1 = j0 + n_iv[q]
        cur = a
        while n < cap:
            lo = cur if cur > tr else tr
            if lo >= b:
                break
            # walk pieces in time order from lo: ramp gaps and constant intervals
            tc = -1.0
            pol = 0
            t = lo
            j = j0
            while j < j1 and iv_t1[j] <= t:
                j += 1
            while t < b:
                if j < j1 and iv_t0[j] <= t:
                    lv = iv_lv[j] + lk * t
                    if lv - lr >= c_on:
                        tc = t
                        pol = 1
                        break
                    if lv - lr <= -c_off:
                        tc = t
                        pol = 0
                        break
                    t = iv_t1[j]
                    j += 1
                else:
                    e = iv_t0[j] if j < j1 else b
                    if e > b:
                        e = b
                    tcr, pr = _ramp_crossing(s0, s1, a, b, t, e, lr, c_on, c_off)
                    if tcr >= 0:
                        tc = tcr
                        pol = pr
                        break
                    t = e
            if tc < 0:
                break
            if n_tab:  # the first tick at or after tc (see tick_table)
                ci = math.ceil(tc) - tab_c0
                k = tick_tab[ci] if 0 <= ci < n_tab else (0 if ci < 0 else nt)
            else:
                k = _first_tick_at_or_after(ticks, tc)
            if k >= nt:
                break
            tt = ticks[k]
            o_i[n] = p
            o_t[n] = k
            o_p[n] = pol
            n += 1
            lr = _level_at(tt, j0, j1, iv_t0, iv_t1, iv_lv, s0, s1, a, b, lk)
            tr = tt + refr
            cur = tt
            if tt >= b:
                break
        lref[p] = lr
        t_ready[p] = tr
    return n


@njit(cache=True)
def _mark_hot(cand, boxes, width, is_hot, out):
    """Mark the candidate pixels and every pixel of ``boxes`` (k x (u0, v0, u1, v1)) hot; the pixels
    that were not hot yet go to ``out`` (each once); returns their count."""
    n = 0
    for i in range(cand.shape[0]):
        p = cand[i]
        if not is_hot[p]:
            is_hot[p] = True
            out[n] = p
            n += 1
    for b in range(boxes.shape[0]):
        for v in range(boxes[b, 1], boxes[b, 3]):
            for u in range(boxes[b, 0], boxes[b, 2]):
                p = v * width + u
                if not is_hot[p]:
                    is_hot[p] = True
                    out[n] = p
                    n += 1
    return n


@njit(cache=True)
def _merge_sorted(x, y):
    """Merge of two sorted int64 arrays."""
    out = np.empty(x.shape[0] + y.shape[0], np.int64)
    i = j = k = 0
    while i < x.shape[0] and j < y.shape[0]:
        if x[i] <= y[j]:
            out[k] = x[i]
            i += 1
        else:
            out[k] = y[j]
            j += 1
        k += 1
    while i < x.shape[0]:
        out[k] = x[i]
        i += 1
        k += 1
    while j < y.shape[0]:
        out[k] = y[j]
        j += 1
        k += 1
    return out


@njit(cache=True)
def fill_sky(idx, K0, K1, w, out):
    """out[p] = K0[p] + (K1[p] - K0[p]) * w for p in idx (lazy sky evaluation)."""
    for q in range(idx.shape[0]):
        p = idx[q]
        out[p] = K0[p] + (K1[p] - K0[p]) * w


@njit(cache=True)
def fill_prev(idx, valid, wid_prev, K0, K1, w, out):
    """For p in idx not computed in the previous window (valid[p] != wid_prev): out[p] = sky at w."""
    for q in range(idx.shape[0]):
        p = idx[q]
        if valid[p] != wid_prev:
            out[p] = K0[p] + (K1[p] - K0[p]) * w


@njit(cache=True)
def fill_window(idx, K0, K1, w, out, valid, wid, K0a, K1a, wa, out_a):
    """:func:`fill_sky` (``out`` at ``w``) and :func:`fill_prev` (``out_a`` at ``wa`` where ``valid`` is not
    ``wid - 1``) in one pass, then ``valid[idx] = wid``."""
    for q in range(idx.shape[0]):
        p = idx[q]
        out[p] = K0[p] + (K1[p] - K0[p]) * w
        if valid[p] != wid - 1:
            out_a[p] = K0a[p] + (K1a[p] - K0a[p]) * wa
        valid[p] = wid


_DEBRUIJN64 = np.uint64(0x03F79D71B4CB0A89)
_DEBRUIJN_IDX = np.zeros(64, np.int64)
for _i in range(64):
    _DEBRUIJN_IDX[int(((1 << _i) * 0x03F79D71B4CB0A89) % (1 << 64)) >> 58] = _i
del _i


@njit(cache=True)
def _bitmap_insert(s_pix, s_tick, s_pol, n_scene, z_pix, z_tick, z_pol, wpr, occ, polbm, summ, counts):
    """Set one bit per unique (tick, pixel) in ``occ`` (rows of ``wpr`` words per readout frame) and its
    polarity in ``polbm`` (``summ``: one bit per non-zero word); sources in priority order (the scene's ``n_scene`` entries, then the noise):
    the first event of a (tick, pixel) wins. Counts per tick into ``counts``; returns the number kept."""
    m = 0
    for src in range(2):
        n = n_scene if src == 0 else z_pix.shape[0]
        for i in range(n):
            if src == 0:
                p = s_pix[i]
                k = np.int64(s_tick[i])
                pol = s_pol[i]
            else:
                p = z_pix[i]
                k = np.int64(z_tick[i])
                pol = z_pol[i]
            w = k * wpr + (p >> 6)
            bit = np.uint64(1) << np.uint64(p & 63)
            if occ[w] & bit:
                continue
            if occ[w] == 0:
                summ[w >> 6] |= np.uint64(1) << np.uint64(w & 63)
            occ[w] |= bit
            if pol:
                polbm[w] |= bit
            counts[k] += 1
            m += 1
    return m


@njit(cache=True)
def _bitmap_extract(occ, polbm, summ, wpr, n_ticks, width, ticks_rel, origin_us, ex, ey, et, ep):
    """Events in (tick, pixel) order from the bitmaps of :func:`_bitmap_insert`, which are zeroed again."""
    i = 0
    for k in range(n_ticks):
        t = np.int64(ticks_rel[k]) + origin_us
        base = k * wpr
        y = 0
        row_end = width
        for sj in range(wpr // 64):
            sw = summ[base // 64 + sj]
            if sw == 0:
                continue
            summ[base // 64 + sj] = 0
            while sw != 0:
                slow = sw & (~sw + np.uint64(1))
                j = sj * 64 + _DEBRUIJN_IDX[(slow * _DEBRUIJN64) >> np.uint64(58)]
                sw ^= slow
                w = occ[base + j]
                pw = polbm[base + j]
                occ[base + j] = 0
                polbm[base + j] = 0
                while w != 0:
                    low = w & (~w + np.uint64(1))
                    p = j * 64 + _DEBRUIJN_IDX[(low * _DEBRUIJN64) >> np.uint64(58)]
                    while p >= row_end:
                        y += 1
                        row_end += width
                    ex[i] = p - (row_end - width)
                    ey[i] = y
                    et[i] = t
                    ep[i] = 1 if (pw & low) != 0 else 0
                    i += 1
                    w ^= low
    return i


@njit(cache=True)
def _radix_unique(s_pix, s_tick, s_pol, n_scene, z_pix, z_tick, z_pol, pb, n_ticks, keys, tmp, counts):
    """Same result as :func:`_bitmap_insert` + :func:`_bitmap_extract`, by sorting: ``keys[:m]`` =
    ``(((tick << pb) | pixel) << 1) | polarity`` sorted by (tick, pixel), the first source of equal
    (tick, pixel) kept (a stable LSD radix sort on bits 1.. keeps the sources' order). Returns m."""
    n = 0
    for i in range(n_scene):
        keys[n] = (((np.int64(s_tick[i]) << pb) | s_pix[i]) << 1) | np.int64(s_pol[i])
        n += 1
    for i in range(z_pix.shape[0]):
        keys[n] = (((np.int64(z_tick[i]) << pb) | z_pix[i]) << 1) | np.int64(z_pol[i])
        n += 1
    n_bits = pb + 1
    while (np.int64(1) << (n_bits - pb - 1)) < n_ticks:
        n_bits += 1
    n_pass = (n_bits - 1 + 11) // 12
    digit = (n_bits - 1 + n_pass - 1) // n_pass
    mask = (np.int64(1) << digit) - 1
    cnt = np.empty((np.int64(1) << digit) + 1, np.int64)
    src, dst = keys, tmp
    shift = 1
    for _ in range(n_pass):
        cnt[:] = 0
        for i in range(n):
            cnt[((src[i] >> shift) & mask) + 1] += 1
        for d in range(cnt.shape[0] - 1):
            cnt[d + 1] += cnt[d]
        for i in range(n):
            d = (src[i] >> shift) & mask
            dst[cnt[d]] = src[i]
            cnt[d] += 1
        src, dst = dst, src
        shift += digit
    m = 0
    last = np.int64(-1)
    for i in range(n):
        kk = src[i] >> 1
        if kk != last:
            keys[m] = src[i]
            counts[kk >> pb] += 1
            m += 1
            last = kk
    return m


@njit(cache=True)
def _fill_from_keys(keys, pb, width, ticks_rel, origin_us, ex, ey, et, ep):
    pmask = (np.int64(1) << pb) - 1
    for i in range(keys.shape[0]):
        k = keys[i]
        pt = k >> 1
        p = pt & pmask
        y = p // width
        ex[i] = p - y * width
        ey[i] = y
        et[i] = np.int64(ticks_rel[pt >> pb]) + origin_us
        ep[i] = k & 1
