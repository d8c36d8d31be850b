"""The decay image with per-window cost independent of how many pixels are non-zero.

Same image, floor, statistics and threshold as :mod:`evperiscope.perception.decay`
(time-scaled float32 accumulator, exp lookup table, area-weighted undistortion),
but nothing walks the whole set of non-zero pixels per window:

* the sums of S and S^2 over the non-zero pixels are kept up to date as events
  arrive (adding ``w`` to a pixel holding ``a`` adds ``w`` and ``2aw + w^2``);
* each live pixel sits in a *death bucket*: the window where its value will
  have decayed to the floor if no event comes. Every window empties its own
  bucket: pixels still above the floor (they received events) move to their
  new bucket, the others leave the non-zero set and their sums are removed.
  A bucket is a list of fixed-size chunks (read in sequence, so the pixels'
  values are loaded independently, not along a linked list);
* the pixels above the threshold can only be the ones touched in this window
  or the ones above the threshold in the previous window, unless the threshold
  fell by more than one window's decay: then (rarely) the whole image is
  scanned.

Per pixel the hot path keeps 4 bytes, the float32 accumulator: a pixel is live
(S > floor) when its accumulator is non-zero, and during a window the sign bit
marks the pixels already touched in it (restored before the window returns); per
raw pixel one 8-byte record (rectified index, area weight) for the sparse scatter and
one 16-byte record (the same, then the window's float64 time-weight sum) for the
dense one. The image's state is mostly out of cache when a window starts, so the cost
is the cache lines touched; the scatters prefetch the window's events (non-temporal:
handed over by a reader, they are in main memory), the record and the accumulator of
events ahead, and the death buckets the accumulator of the pixels ahead. The arrays
sit in one 2 MB-aligned block (numpy's allocation is not advised for transparent huge pages, so on
machines with THP in ``madvise`` mode they sit on 4 kB pages).

The sums are recomputed exactly at every renormalization of the accumulator
(every ``RENORM_TAUS`` tau), which bounds float drift. Per window the cost is
O(events + pixels dying + pixels above the threshold).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

from ..events import EVENT_DTYPE
from .decay import RENORM_TAUS, DecaySnapshot
from .decay_scatter import _cycles, _prefetch, _scatter, _scatter_raw

RING = 1024
"""Death buckets (windows, a power of two); longer lifetimes are re-examined every RING windows."""
CHUNK = 64
"""Pixels per bucket chunk."""
RAW_SUM_EVENTS_PER_PIXEL = 1
"""Windows with at least this many events per live pixel take :func:`_scatter_raw` (time weights summed
per raw pixel first); sparser windows the direct :func:`_scatter`. Both give S to float rounding."""

SECTIONS = ("events pass", "births", "deaths", "threshold", "kernel")
"""What :attr:`FastDecay.section_cycles` holds per window (cycle counts of the last window): the scatter
over the events, the running sums and new live pixels, the death bucket and the window's bucket pushes
(births and survivors), the threshold / candidates / mask box, and the whole compiled kernel."""


PREFETCH_MAX_EVENTS_PER_PIXEL = 4
"""From this many events per live pixel on, the raw-pixel pre-sum prefetches nothing per event: its few
raw pixels stay in cache, and the prefetch's own work would be the larger cost."""
PREFETCH_BUCKET = 16
"""Pixels ahead in a death bucket whose accumulator is prefetched."""


@njit(cache=True, nogil=True)
def _death_window(a, t_ref, t1, k, w_us, tau_us, floor, ring):
    # S = a * exp(-(t - t_ref)/tau) <= floor  <=>  t >= t_ref + tau ln(a / floor)
    if a <= 0.0:
        return k
    t_die = t_ref + tau_us * math.log(a / floor)
    d = k + int(math.ceil((t_die - t1) / w_us))
    if d <= k:
        return k
    if d > k + ring - 1:
        d = k + ring - 1
    return d


@njit(cache=True, nogil=True)
def _kernel(acc, chunks, cnext, bhead, btail, bfill, free, meta, pend, above, n_above_prev, cand, old, rrf, rri, rrw,
            rlist, sums, ev, evb, t0, t1, k, t_ref, lut, base, lki, lkw, use_tab, width, height, tau_us, floor, k_std, peak_frac,
            thr_prev, margin, ring, raw_sum, prefetch, cyc):
    """One window. ``sums`` = [n, S1, S2] over live pixels in accumulator units (updated in place);
    ``cyc`` gets the cycle counts of the window's sections (:data:`SECTIONS`). ``pend`` (n, 2) stages the
    window's bucket pushes (pixel, bucket), births then survivors of the death bucket, made in that order
    after the death bucket is emptied (each bucket gets its pixels in the same order as when pushed at
    once; one push loop inline, as a helper call per push with the seven bucket arrays as arguments
    costs far more than the push itself).

    Returns (n_live, mean, std, vmax, thr, n_above, x0, y0, roi, full_scan).
    """
    c_in = _cycles()
    w_us = float(t1 - t0)
    rmask = ring - 1  # ring is a power of two: d % ring = d & rmask (d > 0)
    inv_w = 1.0 / width
    n_live = int(sums[0])
    s1 = sums[1]
    s2 = sums[2]
    if raw_sum:
        nc = _scatter_raw(acc, cand, old, rrf, rri, rrw, rlist, ev, evb, t0, lut, base, width, height, prefetch)
    else:
        nc = _scatter(acc, cand, old, ev, evb, t0, lut, base, lki, lkw, use_tab, width, height)
    c_ev = _cycles()
    cyc[0] = c_ev - c_in
    # running sums and new live pixels, once per touched pixel (not per event); the touched pixels' peak
    amax = 0.0
    npend = 0
    for q in range(nc):
        j = cand[q]
        a = np.float64(old[q])
        an = -np.float64(acc[j])
        s1 += an - a
        s2 += an * an - a * a
        if an > amax:
            amax = an
        if a == 0.0:  # was not live
            n_live += 1
            d = _death_window(an, t_ref, t1, k, w_us, tau_us, floor, ring)
            if d <= k:
                d = k + 1
            pend[npend, 0] = j
            pend[npend, 1] = d & rmask
            npend += 1
    c_birth = _cycles()
    cyc[1] = c_birth - c_ev
    # empty this window's death bucket
    b = k % ring
    c = bhead[b]
    last = btail[b]
    fill_last = bfill[b]
    bhead[b] = -1
    btail[b] = -1
    bfill[b] = 0
    scale = math.exp(-(t1 - t_ref) / tau_us)
    while c >= 0:
        m = fill_last if c == last else chunks.shape[1]
        for q in range(min(PREFETCH_BUCKET, m)):
            _prefetch(acc, chunks[c, q])
        for q in range(m):
            if q + PREFETCH_BUCKET < m:  # the dying pixels were last touched windows ago: out of cache
                _prefetch(acc, chunks[c, q + PREFETCH_BUCKET])
            j = chunks[c, q]
            a = abs(np.float64(acc[j]))
            if a * scale <= floor:
                s1 -= a
                s2 -= a * a
                n_live -= 1
                acc[j] = 0.0
            else:
                d = _death_window(a, t_ref, t1, k, w_us, tau_us, floor, ring)
                if d <= k:
                    d = k + 1
                pend[npend, 0] = j
                pend[npend, 1] = d & rmask
                npend += 1
        nc_ = cnext[c]
        free[meta[0]] = c
        meta[0] += 1
        c = nc_
    # the staged pushes: append pixel j to bucket b (a bucket is a list of chunks; meta[0] = free chunks)
    nch = chunks.shape[1]
    for q in range(npend):
        j = pend[q, 0]
        b = pend[q, 1]
        t = btail[b]
        f = bfill[b]
        if t < 0 or f == nch:
            m = meta[0] - 1
            meta[0] = m
            cn = free[m]
            cnext[cn] = -1
            if t < 0:
                bhead[b] = cn
            else:
                cnext[t] = cn
            btail[b] = cn
            f = 0
            t = cn
        chunks[t, f] = j
        bfill[b] = f + 1
    sums[0] = n_live
    sums[1] = s1
    sums[2] = s2
    c_death = _cycles()
    cyc[2] = c_death - c_birth
    cyc[3] = 0
    if n_live <= 0:
        for q in range(nc):
            acc[cand[q]] = abs(acc[cand[q]])
        cyc[4] = _cycles() - c_in
        return 0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, np.zeros((0, 0), dtype=np.uint8), False
    mean = scale * s1 / n_live
    var = scale * scale * s2 / n_live - mean * mean
    std = math.sqrt(var) if var > 0 else 0.0
    # candidates: touched now, or above the threshold last window
    for q in range(n_above_prev):
        j = above[q]
        a = acc[j]
        if a > 0.0:  # live and not touched yet
            acc[j] = -a
            cand[nc] = j
            nc += 1
            if a > amax:
                amax = a
    vmax = amax * scale  # (a touched pixel that died in the bucket above holds at most the floor)
    thr = mean + k_std * std
    if vmax > 0 and thr > peak_frac * vmax:
        thr = peak_frac * vmax
    full = thr_prev <= 0.0 or thr < thr_prev * math.exp(-w_us / tau_us) * 0.999
    na = 0
    u0 = width
    v0 = height
    u1 = -1
    v1 = -1
    if full:
        for q in range(nc):
            acc[cand[q]] = abs(acc[cand[q]])
        npix = width * height
        vmax2 = 0.0
        for j in range(npix):
            if acc[j] != 0.0:
                v = np.float64(acc[j]) * scale
                if v > vmax2:
                    vmax2 = v
        vmax = vmax2
        thr = mean + k_std * std
        if vmax > 0 and thr > peak_frac * vmax:
            thr = peak_frac * vmax
        for j in range(npix):
            if acc[j] != 0.0 and np.float64(acc[j]) * scale > thr:
                above[na] = j
                na += 1
                v = np.int64((j + 0.5) * inv_w)  # = j // width (exact for j < 2^31), no idiv
                u = j - v * width
                u0 = min(u0, u)
                u1 = max(u1, u)
                v0 = min(v0, v)
                v1 = max(v1, v)
    else:
        # one pass: above the threshold, its bounding box, and the touched marks cleared
        for q in range(nc):
            j = cand[q]
            a = abs(acc[j])
            acc[j] = a
            if np.float64(a) * scale > thr:
                above[na] = j
                na += 1
                v = np.int64((j + 0.5) * inv_w)  # = j // width (exact for j < 2^31), no idiv
                u = j - v * width
                u0 = min(u0, u)
                u1 = max(u1, u)
                v0 = min(v0, v)
                v1 = max(v1, v)
    if na == 0:
        c_out = _cycles()
        cyc[3] = c_out - c_death
        cyc[4] = c_out - c_in
        return n_live, mean, std, vmax, thr, 0, 0, 0, np.zeros((0, 0), dtype=np.uint8), full
    x0 = max(0, u0 - margin)
    y0 = max(0, v0 - margin)
    x1 = min(width, u1 + margin + 1)
    y1 = min(height, v1 + margin + 1)
    roi = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    for q in range(na):
        j = above[q]
        v = np.int64((j + 0.5) * inv_w)  # = j // width (exact for j < 2^31), no idiv
        u = j - v * width
        roi[v - y0, u - x0] = 255
    c_out = _cycles()
    cyc[3] = c_out - c_death
    cyc[4] = c_out - c_in
    return n_live, mean, std, vmax, thr, na, x0, y0, roi, full


@njit(cache=True, nogil=True)
def _renormalize(acc, factor, sums):
    """Multiply the live pixels by ``factor`` and recompute the sums exactly (dense, every few tau)."""
    n = 0
    s1 = 0.0
    s2 = 0.0
    for j in range(acc.shape[0]):
        if acc[j] != 0.0:
            a = np.float32(acc[j] * factor)
            acc[j] = a
            n += 1
            s1 += a
            s2 += np.float64(a) * a
    sums[0] = n
    sums[1] = s1
    sums[2] = s2


@njit(cache=True, nogil=True)
def _read_cycles():
    return _cycles()


def cycles_per_second(interval_s: float = 0.05) -> float:
    """The cycle counter's rate (Hz), measured against ``time.perf_counter`` over ``interval_s``."""
    import time

    _read_cycles()
    t0, c0 = time.perf_counter(), _read_cycles()
    while time.perf_counter() - t0 < interval_s:
        pass
    t1, c1 = time.perf_counter(), _read_cycles()
    return float(c1 - c0) / (t1 - t0)


_WARM = []


def _warm_up() -> None:
    """Compile (or load from numba's cache) the kernels a run reaches only later, once per process: the
    renormalization first runs after ``RENORM_TAUS`` tau, and loading it then would delay that window."""
    if not _WARM:
        _renormalize(np.zeros(1, dtype=np.float32), 1.0, np.zeros(3))
        _WARM.append(True)


def pack_lookup(lookup) -> np.ndarray:
    """One 8-byte record per raw pixel: (rectified index as int32, area weight as float32), shape (N, 2) int32.

    ``lookup`` is :func:`evperiscope.perception.decay.fused_lookup`'s ``(ridx, weight)``; read the weight
    column through ``.view(np.float32)``.
    """
    ridx, wt = lookup
    rec = np.empty((ridx.shape[0], 2), dtype=np.int32)
    rec[:, 0] = ridx
    rec[:, 1] = np.ascontiguousarray(wt, dtype=np.float32).view(np.int32)
    return rec


_EMPTY = np.zeros(0, dtype=EVENT_DTYPE)
_NO_BYTES = np.zeros(0, dtype=np.uint8)
HUGE_PAGE = 1 << 21


def _bytes_of(ev: np.ndarray) -> np.ndarray:
    """The events' bytes, for the scatters' prefetch (empty, so no prefetch, if they are not contiguous)."""
    return ev.view(np.uint8) if ev.flags.c_contiguous and ev.shape[0] else _NO_BYTES


PAGE = 4096


def _aligned_arrays(specs):
    """Zeroed arrays ``[(shape, dtype), ...]`` carved from one 2 MB-aligned block (see the module
    docstring on huge pages). Returns ``(block, arrays)``.

    Every page of the block is written once here: ``np.zeros`` maps a large block lazily, so otherwise
    each page faults on its first write in some later window (the candidate lists and death-bucket
    chunks reach new pages for hundreds of windows): the faults happen at construction instead of in
    whichever window first reaches a page.
    """
    sizes = [(int(np.prod(shape)) * np.dtype(dt).itemsize + 63) // 64 * 64 for shape, dt in specs]
    block = np.zeros(sum(sizes) + HUGE_PAGE, dtype=np.uint8)
    block[::PAGE] = 0  # fault every page in now
    off = (-block.ctypes.data) % HUGE_PAGE
    out = []
    for (shape, dt), nb in zip(specs, sizes):
        n = int(np.prod(shape)) * np.dtype(dt).itemsize
        out.append(block[off:off + n].view(dt).reshape(shape))
        off += nb
    return block, out
_NO_LKI = np.zeros((1, 2), dtype=np.int32)
_NO_LKW = np.ones((1, 2), dtype=np.float32)


class FastDecay:
    """Cross-window state of the incremental decay image (see the module docstring)."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)
        n = self.width * self.height
        self.acc = np.zeros(n, dtype=np.float32)
        n_chunks = n // CHUNK + RING + 2
        self.chunks = np.zeros((n_chunks, CHUNK), dtype=np.int32)
        self.cnext = np.full(n_chunks, -1, dtype=np.int32)
        self.free = np.zeros(n_chunks, dtype=np.int32)
        self.bhead = np.full(RING, -1, dtype=np.int32)
        self.btail = np.full(RING, -1, dtype=np.int32)
        self.bfill = np.zeros(RING, dtype=np.int32)
        self.meta = np.zeros(1, dtype=np.int64)
        # the per-pixel arrays in one 2 MB-aligned block (see the module docstring on huge pages)
        self._block, arrs = _aligned_arrays([
            ((n,), np.float32), ((n_chunks, CHUNK), np.int32), ((n,), np.int32),
            ((n + 1,), np.int32), ((n + 1,), np.float32),  # cand / old: one spare slot (see _scatter)
            ((n + 1,), np.int32), ((n, 2), np.float64), ((n, 2), np.int32), ((n, 2), np.int32)])
        self.acc, self.chunks, self.above, self.cand, self.old, self.rlist, self.rrf, self._rec, self.pend = arrs
        # one 16-byte record per raw pixel for the dense scatter: (rectified index int32, weight float32)
        # then the window's time-weight sum (float64, zero between windows)
        self.rri = self.rrf.view(np.int32)
        self.rrw = self.rrf.view(np.float32)
        self.sums = np.zeros(3, dtype=np.float64)
        _warm_up()
        self.section_cycles = np.zeros(len(SECTIONS), dtype=np.int64)
        """Cycle counts of the last window's sections (:data:`SECTIONS`; :func:`cycles_per_second`)."""
        self._lk_src = None
        self._lki = self._lkw = None
        self.reset()

    def reset(self) -> None:
        self.acc[:] = 0.0
        self.bhead[:] = -1
        self.btail[:] = -1
        self.bfill[:] = 0
        self.free[:] = np.arange(self.free.shape[0], dtype=np.int32)
        self.meta[0] = self.free.shape[0]
        self.sums[:] = 0.0
        self.n_above = 0
        self.thr_prev = 0.0
        self.k = 0
        self.t_ref_us: int | None = None
        self.t_end_us: int | None = None
        self.tau_us: float | None = None
        self._lut_key = None
        self._lut = np.ones(1)
        self.full_scans = 0
        self.n_live = 0

    def _lut_for(self, w_us: int, tau_us: float) -> np.ndarray:
        key = (w_us, tau_us)
        if key != self._lut_key:
            self._lut = np.exp(np.arange(w_us + 1, dtype=np.float64) / tau_us)
            self._lut_key = key
        return self._lut

    def _packed(self, lookup):
        if lookup is None:
            if self._lk_src != "identity":
                self.rri[:, 0] = np.arange(self.width * self.height, dtype=np.int32)
                self.rrw[:, 1] = 1.0
                self._lk_src = "identity"
            return _NO_LKI, _NO_LKW, False
        if not isinstance(self._lk_src, tuple) or self._lk_src[0] is not lookup[0] or self._lk_src[1] is not lookup[1]:
            rec = pack_lookup(lookup)
            self._rec[:] = rec
            self._lki, self._lkw = self._rec, self._rec.view(np.float32)
            self.rri[:, :2] = rec
            self._lk_src = (lookup[0], lookup[1])
        return self._lki, self._lkw, True

    def window(self, events: np.ndarray, t0_us: int, t1_us: int, tau_ms: float, lookup, floor: float,
               threshold_k: float, peak_fraction: float, margin_px: int):
        """Add one window; returns ``(mean, std, vmax, thr, n_above, x0, y0, roi)`` of S after it.

        ``lookup`` is :func:`evperiscope.perception.decay.fused_lookup` of the camera, or None.
        """
        tau_us = float(tau_ms) * 1000.0
        if (self.t_end_us is not None and t0_us < self.t_end_us) or (self.tau_us is not None
                                                                     and tau_us != self.tau_us):
            # a seek, or a new tau (death buckets depend on it): start a fresh image
            self.reset()
        self.tau_us = tau_us
        if self.t_ref_us is None:
            self.t_ref_us = int(t0_us)
        elif (t1_us - self.t_ref_us) > RENORM_TAUS * tau_us:
            f = math.exp(-(t0_us - self.t_ref_us) / tau_us)
            _renormalize(self.acc, f, self.sums)
            self.t_ref_us = int(t0_us)
        w = max(1, int(t1_us - t0_us))
        lut = self._lut_for(w, tau_us)
        base = math.exp((t0_us - self.t_ref_us) / tau_us)
        lki, lkw, use = self._packed(lookup)
        self.k += 1
        ev = events if events.shape[0] else _EMPTY
        raw = ev.shape[0] >= RAW_SUM_EVENTS_PER_PIXEL * max(self.n_live, 1000)
        pf = ev.shape[0] < PREFETCH_MAX_EVENTS_PER_PIXEL * max(self.n_live, 1000)
        out = _kernel(self.acc, self.chunks, self.cnext, self.bhead, self.btail, self.bfill, self.free,
                      self.meta, self.pend, self.above, self.n_above, self.cand, self.old, self.rrf, self.rri, self.rrw,
                      self.rlist, self.sums, ev, _bytes_of(ev),
                      np.int64(t0_us), np.int64(t1_us), np.int64(self.k), float(self.t_ref_us), lut, base, lki, lkw,
                      use, self.width, self.height, tau_us, float(floor), float(threshold_k), float(peak_fraction),
                      float(self.thr_prev), int(margin_px), RING, raw, pf, self.section_cycles)
        n_live, mean, std, vmax, thr, n_above, x0, y0, roi, full = out
        self.n_above = int(n_above)
        self.thr_prev = float(thr) if n_live else 0.0
        self.full_scans += int(full)
        self.t_end_us = int(t1_us)
        self.n_live = int(n_live)
        return mean, std, vmax, thr, n_above, x0, y0, roi

    def _scale(self) -> float:
        return math.exp(-(self.t_end_us - self.t_ref_us) / self.tau_us) if self.t_end_us is not None else 1.0

    def snapshot(self) -> DecaySnapshot:
        """The non-zero pixels of S now (a dense scan: for viewers, not for the hot path)."""
        return _snapshot_of(self.width, self.height, self.acc, self._scale())

    def capture(self, scaled: bool = False) -> "CapturedDecay":
        """S now, as a copy of the accumulator (one memcpy): the pixel scan of :meth:`snapshot` is done
        later, when ``idx`` / ``val`` are first read (a viewer's worker thread, off the run loop).

        ``scaled=True``: only what a viewer draws, the uint8 image of :meth:`CapturedDecay.u8`, made now
        (a max and a scaling pass over the state, writing a quarter of what a copy would: the copy of
        the cold state is the run loop's largest logging cost); ``idx`` / ``val`` / ``image()`` are not
        available then."""
        if scaled:
            acc = self.acc.reshape(self.height, self.width)
            m = float(acc.max()) if acc.size else 0.0
            u8 = np.empty((self.height, self.width), np.uint8)
            if m > 0 and np.isfinite(m):
                cv2.convertScaleAbs(acc, dst=u8, alpha=255.0 / m)
            else:
                u8.fill(0)
            cap = CapturedDecay(self.width, self.height, None, self._scale())
            cap._u8img = u8
            return cap
        return CapturedDecay(self.width, self.height, self.acc.copy(), self._scale())


def _snapshot_of(width: int, height: int, acc: np.ndarray, scale: float) -> DecaySnapshot:
    idx = np.flatnonzero(acc).astype(np.int32)
    val = (acc[idx].astype(np.float64) * scale).astype(np.float32)
    return DecaySnapshot(width, height, idx, val)


class CapturedDecay:
    """A copied decay state whose non-zero pixels (``idx``, ``val``, as :class:`DecaySnapshot`) are
    found on first use; ``image()`` gives the dense (H, W) float32 image."""

    def __init__(self, width: int, height: int, acc: np.ndarray | None, scale: float) -> None:
        self.width, self.height = int(width), int(height)
        self._acc, self._scale = acc, float(scale)
        self._snap: DecaySnapshot | None = None
        self._u8img: np.ndarray | None = None  # a scaled capture (FastDecay.capture(scaled=True))

    def _resolve(self) -> DecaySnapshot:
        if self._snap is None:
            if self._u8img is not None:
                raise RuntimeError("a scaled capture holds the uint8 image only (capture(scaled=True))")
            self._snap = _snapshot_of(self.width, self.height, self._acc, self._scale)
            self._acc = None  # the copy is no longer needed
        return self._snap

    @property
    def idx(self) -> np.ndarray:
        return self._resolve().idx

    @property
    def val(self) -> np.ndarray:
        return self._resolve().val

    def image(self) -> np.ndarray:
        return self._resolve().image()

    def u8(self, out: np.ndarray | None = None) -> np.ndarray:
        """The (H, W) uint8 image scaled to 0 .. its maximum, straight from the copied accumulator (the
        global time scale cancels in that normalisation, so no pixel scan): what a viewer draws.

        A scaled capture returns its own image (made at capture; ``out`` is not used)."""
        if self._u8img is not None:
            return self._u8img
        if self._acc is None:  # already scanned: from the sparse pixels
            snap = self._snap
            u8 = np.zeros(self.width * self.height, np.uint8) if out is None else out.reshape(-1)
            u8.fill(0)
            m = float(snap.val.max()) if snap.val.size else 0.0
            if m > 0 and np.isfinite(m):
                u8[snap.idx] = cv2.convertScaleAbs(snap.val, alpha=255.0 / m).ravel()
            return u8.reshape(self.height, self.width)
        acc = self._acc.reshape(self.height, self.width)
        m = float(acc.max()) if acc.size else 0.0
        if out is None:
            out = np.empty((self.height, self.width), np.uint8)
        if not (m > 0 and np.isfinite(m)):
            out.fill(0)
            return out
        return cv2.convertScaleAbs(acc, dst=out, alpha=255.0 / m)


__all__ = ["CapturedDecay", "FastDecay", "RING", "SECTIONS", "cycles_per_second", "pack_lookup"]
