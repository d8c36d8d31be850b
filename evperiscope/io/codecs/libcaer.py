"""ros-event-camera's libcaer_cmp (16-bit words, numba), libcaer (8 bytes / event) and mono (u64 / event)."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...errors import InputError
from ...events import EVENT_DTYPE, empty_events
from .state import (_S_BASE, _S_COL, _S_HIGH, _S_LOW, _S_OOB, _S_POL, CodecState, _check_sorted, _clip,
                    _dims, _sensor_time, _state, _words)


# ====================================================================== libcaer_cmp
# 16-bit words, code in bits 12..15
_LC_TIME_HIGH, _LC_TIME_LOW, _LC_ADDR_X, _LC_ADDR_Y, _LC_VECT_BASE_Y, _LC_VECT_8 = 0, 1, 2, 3, 4, 5


# compiled per encoding like the EVT kernels (other word codes): a shared loop would branch per word
@njit(cache=True)
def _cmp_count(w):
    n = 0
    for i in range(w.shape[0]):
        c = w[i] >> 12
        if c == _LC_ADDR_Y:
            n += 1
        elif c == _LC_VECT_8:
            v = w[i] & 0xFF
            while v:
                v &= v - 1
                n += 1
    return n


@njit(cache=True)
def _cmp_kernel(w, width, height, tb_us, s, out):
    high = 0  # time bits reset at every packet (the time base moves instead)
    low = 0
    ex = s[_S_COL]
    base = s[_S_BASE]
    pol = s[_S_POL]
    oob = s[_S_OOB]
    k = 0
    for i in range(w.shape[0]):
        word = np.int64(w[i])
        c = word >> 12
        if c == _LC_ADDR_Y:
            y = word & 0x7FF
            if ex < width and y < height:
                out[k].x = ex
                out[k].y = y
                out[k].t = tb_us + (high | low)
                out[k].p = (word >> 11) & 1
                k += 1
            else:
                oob += 1
        elif c == _LC_ADDR_X:
            ex = word & 0x7FF
        elif c == _LC_TIME_LOW:
            low = word & 0xFFF
        elif c == _LC_TIME_HIGH:
            high = (word & 0xFFF) << 12
        elif c == _LC_VECT_BASE_Y:
            base = word & 0x7FF
            pol = (word >> 11) & 1
        elif c == _LC_VECT_8:
            v = word & 0xFF
            t = tb_us + (high | low)
            for b in range(8):
                if (v >> b) & 1:
                    y = base + b
                    if ex < width and y < height:
                        out[k].x = ex
                        out[k].y = y
                        out[k].t = t
                        out[k].p = pol
                        k += 1
                    else:
                        oob += 1
            base += 8
    s[_S_COL] = ex
    s[_S_BASE] = base
    s[_S_POL] = pol
    s[_S_OOB] = oob
    s[_S_HIGH] = high
    s[_S_LOW] = low
    return k


def decode_libcaer_cmp(buf, width, height, state: CodecState | None = None, time_base_ns: int | None = None):
    """Decode ros-event-camera's compressed libcaer encoding (16-bit words, times relative to time_base)."""
    state = _state(state, "libcaer_cmp", time_base_ns)
    w = _words(buf, "<u2")
    if w.shape[0] == 0:
        return empty_events(0), state
    out = np.empty(_cmp_count(w), dtype=EVENT_DTYPE)
    W, H = _dims(width, height)
    k = _cmp_kernel(w, W, H, state.time_base_ns // 1000, state._v, out)
    state.n_events += k
    return out[:k], state


@njit(cache=True)
def _cmp_encode_kernel(x, y, t, p, out):
    n = x.shape[0]
    k = 0
    last_high = 0
    last_low = 0
    last_x = -1
    i = 0
    while i < n:
        hi = (t[i] >> 12) & 0xFFF
        lo = t[i] & 0xFFF
        if hi != last_high:
            out[k] = (_LC_TIME_HIGH << 12) | hi
            k += 1
            last_high = hi
            out[k] = (_LC_TIME_LOW << 12) | lo
            k += 1
            last_low = lo
        elif lo != last_low:
            out[k] = (_LC_TIME_LOW << 12) | lo
            k += 1
            last_low = lo
        if x[i] != last_x:
            out[k] = (_LC_ADDR_X << 12) | x[i]
            k += 1
            last_x = x[i]
        j = i + 1
        while (j < n and t[j] == t[i] and x[j] == x[i] and p[j] == p[i] and y[j] > y[j - 1]
               and y[j] - y[i] < 8):
            j += 1
        if j - i >= 2:
            out[k] = (_LC_VECT_BASE_Y << 12) | (p[i] << 11) | y[i]
            k += 1
            v = 0
            for m in range(i, j):
                v |= 1 << (y[m] - y[i])
            out[k] = (_LC_VECT_8 << 12) | v
            k += 1
            i = j
        else:
            out[k] = (_LC_ADDR_Y << 12) | (p[i] << 11) | y[i]
            k += 1
            i += 1
    return k


def encode_libcaer_cmp(events: np.ndarray, time_base_ns: int) -> bytes:
    """libcaer_cmp payload of time-sorted events of one packet (t - time_base < 2^24 us)."""
    _check_sorted(events, "libcaer_cmp")
    if events.shape[0] == 0:
        return b""
    t = _sensor_time(events, time_base_ns)
    if t.max() >= (1 << 24):
        raise InputError("libcaer_cmp packets span at most 2^24 us (16.7 s) after their time base")
    if int(events["x"].max()) >= 2048 or int(events["y"].max()) >= 2048:
        raise InputError("libcaer_cmp addresses are 11 bits (x, y < 2048)")
    out = np.empty(events.shape[0] * 4 + 2, dtype="<u2")
    k = _cmp_encode_kernel(events["x"].astype(np.int64), events["y"].astype(np.int64), t,
                           (events["p"] > 0).astype(np.int64), out)
    return out[:k].tobytes()


# ====================================================================== libcaer (8 bytes / event)
_LIBCAER_DTYPE = np.dtype([("data", "<u4"), ("ts", "<i4")])


def decode_libcaer(buf, width, height, state: CodecState | None = None, time_base_ns: int | None = None):
    """Decode libcaer polarity events (uint32 data + int32 us timestamp relative to time_base)."""
    state = _state(state, "libcaer", time_base_ns)
    a = _words(buf, "<u8").view(_LIBCAER_DTYPE)
    n = a.shape[0]
    if n == 0:
        return empty_events(0), state
    d = a["data"]
    ts = a["ts"].astype(np.int64)
    if n > 1:  # a rollover of the 31-bit counter inside the packet
        roll = np.concatenate(([0], np.cumsum(ts[1:] < ts[:-1])))
        ts = ts + (roll.astype(np.int64) << 31)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"] = (d >> 17) & 0x7FFF
    ev["y"] = (d >> 2) & 0x7FFF
    ev["t"] = state.time_base_ns // 1000 + ts
    ev["p"] = (d >> 1) & 1
    ev = _clip(ev, width, height, state)
    state.n_events += ev.shape[0]
    return ev, state


def encode_libcaer(events: np.ndarray, time_base_ns: int) -> bytes:
    """libcaer payload (valid bit set) of events with 0 <= t - time_base < 2^31 us."""
    t = _sensor_time(events, time_base_ns)
    if t.shape[0] and t.max() >= (1 << 31):
        raise InputError("libcaer timestamps are 31-bit microseconds after the time base")
    a = np.empty(events.shape[0], dtype=_LIBCAER_DTYPE)
    a["data"] = (events["x"].astype(np.uint32) << 17) | (events["y"].astype(np.uint32) << 2) \
        | ((events["p"] > 0).astype(np.uint32) << 1) | np.uint32(1)
    a["ts"] = t.astype(np.int32)
    return a.tobytes()


# ====================================================================== mono (u64 / event)

def decode_mono(buf, width, height, state: CodecState | None = None, time_base_ns: int | None = None):
    """Decode 'mono' (u64 per event: ns offset | x << 32 | y << 48 | p << 63)."""
    state = _state(state, "mono", time_base_ns)
    w = _words(buf, "<u8")
    n = w.shape[0]
    if n == 0:
        return empty_events(0), state
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"] = (w >> np.uint64(32)) & np.uint64(0xFFFF)
    ev["y"] = (w >> np.uint64(48)) & np.uint64(0x7FFF)
    ev["t"] = (np.int64(state.time_base_ns) + (w & np.uint64(0xFFFFFFFF)).astype(np.int64)) // 1000
    ev["p"] = (w >> np.uint64(63)).astype(np.int8)
    ev = _clip(ev, width, height, state)
    state.n_events += ev.shape[0]
    return ev, state


def encode_mono(events: np.ndarray, time_base_ns: int) -> bytes:
    """'mono' payload; every event must lie within 2^32 ns (4.29 s) after the time base."""
    t_ns = _sensor_time(events, time_base_ns, step_ns=1)
    if t_ns.shape[0] and t_ns.max() >= (1 << 32):
        raise InputError("mono packets span at most 2^32 ns (4.29 s) after their time base")
    w = (t_ns.astype(np.uint64) | (events["x"].astype(np.uint64) << np.uint64(32))
         | (events["y"].astype(np.uint64) << np.uint64(48))
         | ((events["p"] > 0).astype(np.uint64) << np.uint64(63)))
    return w.astype("<u8").tobytes()
