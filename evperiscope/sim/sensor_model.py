"""A DVXplorer-like event sensor: per-pixel change detection read out at ~5 kHz.

The sensor is driven by the log intensity ``L(t)`` of each pixel inside one
readout interval ``(a, b]`` (``b`` = the last readout tick of the current
5 ms window, ``a`` = the last tick of the previous one). A pixel's signal is

* a slow *ramp* from ``S0`` (at ``a``) to ``S1`` (at ``b``): sky, clouds, sun,
  silhouettes of the UAV frame and occluders, which change little in 5 ms;
* optionally a list of *override intervals* ``[t_s, t_e)`` with a constant
  level: a propeller blade (or an LED on it) covering the pixel. Their times
  come in closed form from :mod:`evperiscope.sim.propellers`.

Pixel model (numba kernels in :mod:`~evperiscope.sim.sensor_kernels`):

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

from dataclasses import dataclass, replace

import numpy as np

from ..events import EVENT_DTYPE, empty_events
from .sensor_kernels import (_bitmap_extract, _bitmap_insert, _fill_from_keys, _mark_hot, _merge_sorted, _predict,
                             _radix_unique, _scan_list, _scan_override, _scan_slow, tick_table)


@dataclass(frozen=True)
class SensorParams:
    """Parameters of the event sensor; every default states its source.

    The simulated sensor's physics, not user configuration: not part of :class:`~evperiscope.config.Config`.
    """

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
