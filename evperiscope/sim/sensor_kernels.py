"""The event sensor's compiled kernels (numba): pixel scans over a readout interval and event packing.

Used by :class:`~evperiscope.sim.sensor_model.EventSensor` (the pixel model is described there):
threshold crossings of slow ramps and of propeller override intervals, the hot-pixel mask, and the
per-window merge of scene and noise events into time-sorted arrays (:func:`fill_window`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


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
    which is memory bound."""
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


# the sparse twin of _scan_slow, kept apart so the dense scan has no index indirection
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
