"""Prophesee EVT 3.0 (16-bit words) and EVT 2.0 (32-bit words): numba decoders and encoders."""

from __future__ import annotations

import numpy as np
from numba import njit

from ...errors import InputError
from ...events import EVENT_DTYPE, empty_events
from .state import (_S_BASE, _S_HIGH, _S_LOW, _S_OOB, _S_POL, _S_ROLL, _S_ROW, _S_SEEN_HIGH, _S_TRIG,
                    _S_TRIG_RISE, _S_VALID, TRIGGER_DTYPE, CodecState, _check_sorted, _dims, _sensor_time,
                    _state, _words)


# ====================================================================== EVT 3.0
# 16-bit words, code in bits 12..15
_E3_ADDR_Y, _E3_ADDR_X, _E3_VECT_BASE_X, _E3_VECT_12, _E3_VECT_8 = 0x0, 0x2, 0x3, 0x4, 0x5
_E3_TIME_LOW, _E3_CONTINUED_4, _E3_TIME_HIGH, _E3_EXT_TRIGGER = 0x6, 0x7, 0x8, 0xA
_E3_OTHERS, _E3_CONTINUED_12 = 0xE, 0xF


@njit(cache=True)
def _evt3_high(t, high):
    """New time-high slot (bits 12..23, rollovers above) given a TIME_HIGH payload."""
    last = (high >> 12) & 0xFFF
    if t < last and last - t > 10:  # a real rollover, not a small step back
        high += 1 << 24
    return (high & ~np.int64((1 << 24) - 1)) | (np.int64(t) << 12)


@njit(cache=True)
def _evt3_count(w):
    n = 0
    for i in range(w.shape[0]):
        c = w[i] >> 12
        if c == _E3_ADDR_X:
            n += 1
        elif c == _E3_VECT_12:
            v = w[i] & 0xFFF
            while v:
                v &= v - 1
                n += 1
        elif c == _E3_VECT_8:
            v = w[i] & 0xFF
            while v:
                v &= v - 1
                n += 1
    return n


@njit(cache=True)
def _evt3_kernel(w, width, height, tb_us, s, out, tout):
    high = s[_S_HIGH]
    low = s[_S_LOW]
    valid = s[_S_VALID]
    seen_high = s[_S_SEEN_HIGH]
    ey = s[_S_ROW]
    base = s[_S_BASE]
    pol = s[_S_POL]
    trig = s[_S_TRIG]
    oob = s[_S_OOB]
    k = 0
    nt = 0
    for i in range(w.shape[0]):
        word = np.int64(w[i])
        c = word >> 12
        if valid == 0:
            if c == _E3_TIME_HIGH:
                high = _evt3_high(word & 0xFFF, high)
                seen_high = 1
            elif c == _E3_TIME_LOW:
                low = word & 0xFFF
                if seen_high:
                    valid = 1
            continue
        if c == _E3_ADDR_X:
            x = word & 0x7FF
            if x < width and ey < height:
                out[k].x = x
                out[k].y = ey
                out[k].t = tb_us + (high | low)
                out[k].p = (word >> 11) & 1
                k += 1
            else:
                oob += 1
        elif c == _E3_ADDR_Y:
            ey = word & 0x7FF
        elif c == _E3_TIME_LOW:
            low = word & 0xFFF
        elif c == _E3_TIME_HIGH:
            high = _evt3_high(word & 0xFFF, high)
        elif c == _E3_VECT_BASE_X:
            base = word & 0x7FF
            pol = (word >> 11) & 1
        elif c == _E3_VECT_12 or c == _E3_VECT_8:
            nb = 12 if c == _E3_VECT_12 else 8
            v = word & ((1 << nb) - 1)
            t = tb_us + (high | low)
            for b in range(nb):
                if (v >> b) & 1:
                    x = base + b
                    if x < width and ey < height:
                        out[k].x = x
                        out[k].y = ey
                        out[k].t = t
                        out[k].p = pol
                        k += 1
                    else:
                        oob += 1
            base += nb
        elif c == _E3_EXT_TRIGGER:
            tout[nt].t = tb_us + (high | low)
            tout[nt].value = word & 1
            tout[nt].id = (word >> 8) & 0xF
            s[_S_TRIG_RISE] += word & 1
            nt += 1
            trig += 1
        # OTHERS, CONTINUED_4, CONTINUED_12, padding codes: ignored
    s[_S_HIGH] = high
    s[_S_LOW] = low
    s[_S_VALID] = valid
    s[_S_SEEN_HIGH] = seen_high
    s[_S_ROW] = ey
    s[_S_BASE] = base
    s[_S_POL] = pol
    s[_S_TRIG] = trig
    s[_S_OOB] = oob
    return k, nt


def decode_evt3(buf, width, height, state: CodecState | None = None, time_base_ns: int | None = None):
    """Decode Prophesee EVT 3.0 (16-bit little-endian words); see the module doc for units."""
    state = _state(state, "evt3", time_base_ns)
    w = _words(buf, "<u2")
    if w.shape[0] == 0:
        return empty_events(0), state
    out = np.empty(_evt3_count(w), dtype=EVENT_DTYPE)
    tout = np.empty(int(np.count_nonzero((w >> 12) == _E3_EXT_TRIGGER)), dtype=TRIGGER_DTYPE)
    W, H = _dims(width, height)
    k, nt = _evt3_kernel(w, W, H, state.time_base_ns // 1000, state._v, out, tout)
    state.n_events += k
    state.triggers = tout[:nt]
    return out[:k], state


_E3_SLOTS = 1 << 12  # time-high slots per period of the 24-bit clock (4096 us each)
_E3_LOOP_DROP = _E3_SLOTS - 11  # Metavision counts a rollover when TIME_HIGH drops by this many slots or more
MAX_EVT3_ROLLOVERS = 1 << 20  # rollovers one payload may cross (about 203 days): 2 words each


@njit(cache=True)
def _evt3_time_high(last_high, hi, out, k):
    """Emit the TIME_HIGH words that take a decoder from absolute slot ``last_high`` to ``hi``.

    Slots are ``t_us >> 12`` without wrapping. Each rollover of the 24-bit clock is written as
    TIME_HIGH 0xFFF then 0x000 (a drop every decoder counts as one rollover), unless a single
    rollover already drops by ``_E3_LOOP_DROP`` slots. ``last_high`` < 0: a fresh stream."""
    target = hi & 0xFFF
    if last_high >= 0:
        loops = (hi >> 12) - (last_high >> 12)
        if loops > 0 and not (loops == 1 and (last_high & 0xFFF) - target >= _E3_LOOP_DROP):
            slot = last_high & 0xFFF
            for _ in range(loops):
                if slot != 0xFFF:
                    out[k] = (_E3_TIME_HIGH << 12) | 0xFFF
                    k += 1
                out[k] = _E3_TIME_HIGH << 12
                k += 1
                slot = 0
            if target == 0:
                return k
    out[k] = (_E3_TIME_HIGH << 12) | target
    return k + 1


@njit(cache=True)
def _evt3_encode_kernel(x, y, t, p, prev_high, out):
    """EVT 3 words for time-sorted events (t = sensor us >= 0, not wrapped). Returns the word count.

    Emits TIME_HIGH + TIME_LOW first, then TIME_HIGH (with the rollover words of
    :func:`_evt3_time_high`) / TIME_LOW / ADDR_Y when they change, and groups runs of
    same (t, y, p) within 12 columns into VECT_BASE_X + VECT_12 words (single events
    use ADDR_X). ``prev_high``: the decoder's slot before this payload, or -1."""
    n = x.shape[0]
    k = 0
    last_high = prev_high
    last_low = -1
    last_y = -1
    i = 0
    while i < n:
        ti = t[i]
        hi = ti >> 12
        lo = ti & 0xFFF
        if hi != last_high or last_low == -1:
            k = _evt3_time_high(last_high, hi, out, k)
            last_high = hi
            last_low = -1
        if lo != last_low:
            out[k] = (_E3_TIME_LOW << 12) | lo
            k += 1
            last_low = lo
        if y[i] != last_y:
            out[k] = (_E3_ADDR_Y << 12) | y[i]
            k += 1
            last_y = y[i]
        # how many following events share t, y, p and fit in x[i] .. x[i]+11 (increasing x)
        j = i + 1
        while (j < n and t[j] == ti and y[j] == y[i] and p[j] == p[i] and x[j] > x[j - 1]
               and x[j] - x[i] < 12):
            j += 1
        if j - i >= 2:
            out[k] = (_E3_VECT_BASE_X << 12) | (p[i] << 11) | x[i]
            k += 1
            v = 0
            for m in range(i, j):
                v |= 1 << (x[m] - x[i])
            out[k] = (_E3_VECT_12 << 12) | v
            k += 1
            i = j
        else:
            out[k] = (_E3_ADDR_X << 12) | (p[i] << 11) | x[i]
            k += 1
            i += 1
    return k


def encode_evt3(events: np.ndarray, time_base_ns: int = 0, prev_sensor_us: int | None = None) -> bytes:
    """EVT 3.0 payload of time-sorted events (sensor time = t - time_base, in us).

    A fresh stream (``prev_sensor_us`` None) starts at the first event's time modulo
    the 2^24 us period of the counter; every rollover after it is written out (two
    TIME_HIGH words each), so any gap between events decodes exactly. To continue a
    stream in a new payload, pass the sensor time of the previous payload's last
    event as ``prev_sensor_us``: a decoder carrying its state then crosses the gap
    exactly too. Use one constant ``time_base_ns`` for the whole stream (drivers
    send 0; a multiple of 2^24 us restores epoch times exactly).
    """
    _check_sorted(events, "evt3")
    if events.shape[0] == 0:
        return b""
    t = _sensor_time(events, time_base_ns)
    if int(events["x"].max()) >= 2048 or int(events["y"].max()) >= 2048:
        raise InputError("evt3 addresses are 11 bits (x, y < 2048)")
    start = int(t[0]) if prev_sensor_us is None else int(prev_sensor_us)
    if start > int(t[0]):
        raise InputError(f"evt3 encoder needs time-sorted events: the payload starts at sensor time {int(t[0])} us, "
                         f"before the previous payload's last event ({start} us)")
    period0 = start >> 24
    rollovers = (int(t[-1]) >> 24) - period0
    if rollovers > MAX_EVT3_ROLLOVERS:
        raise InputError(f"evt3: a time span of {(int(t[-1]) - start) / 3.6e9:.0f} h cannot be written "
                         f"(over {MAX_EVT3_ROLLOVERS} rollovers of the 24-bit microsecond clock)")
    t = t - (period0 << 24)
    prev_high = -1 if prev_sensor_us is None else (start - (period0 << 24)) >> 12
    out = np.empty(events.shape[0] * 4 + 2 * rollovers + 2, dtype="<u2")
    k = _evt3_encode_kernel(events["x"].astype(np.int64), events["y"].astype(np.int64), t,
                            (events["p"] > 0).astype(np.int64), np.int64(prev_high), out)
    return out[:k].tobytes()


# ====================================================================== EVT 2.0
# 32-bit words, type in bits 28..31
_E2_CD_OFF, _E2_CD_ON, _E2_TIME_HIGH, _E2_EXT_TRIGGER = 0x0, 0x1, 0x8, 0xA


# EVT 2 has its own compiled loop beside EVT 3's: another word layout, no vector words
@njit(cache=True)
def _evt2_kernel(w, width, height, tb_us, s, out, tout):
    high = s[_S_HIGH]
    valid = s[_S_VALID]
    trig = s[_S_TRIG]
    oob = s[_S_OOB]
    low = s[_S_LOW]
    k = 0
    nt = 0
    for i in range(w.shape[0]):
        word = np.int64(w[i])
        c = word >> 28
        if c == _E2_TIME_HIGH:
            nh = (word & 0xFFFFFFF) << 6
            if valid and nh < high and high - nh > (np.int64(1) << 33):
                s[_S_ROLL] += 1  # 34-bit rollover
            high = nh
            valid = 1
        elif c == _E2_CD_OFF or c == _E2_CD_ON:
            if valid == 0:
                continue
            x = (word >> 11) & 0x7FF
            y = word & 0x7FF
            low = (word >> 22) & 0x3F
            if x < width and y < height:
                out[k].x = x
                out[k].y = y
                out[k].t = tb_us + (s[_S_ROLL] << 34) + (high | low)
                out[k].p = c
                k += 1
            else:
                oob += 1
        elif c == _E2_EXT_TRIGGER:
            if valid:
                tout[nt].t = tb_us + (s[_S_ROLL] << 34) + (high | ((word >> 22) & 0x3F))
                tout[nt].value = word & 1
                tout[nt].id = (word >> 8) & 0x1F
                s[_S_TRIG_RISE] += word & 1
                nt += 1
                trig += 1
    s[_S_HIGH] = high
    s[_S_LOW] = low
    s[_S_VALID] = valid
    s[_S_TRIG] = trig
    s[_S_OOB] = oob
    return k, nt


def decode_evt2(buf, width, height, state: CodecState | None = None, time_base_ns: int | None = None):
    """Decode Prophesee EVT 2.0 (32-bit little-endian words).

    CD words before the first TIME_HIGH of the stream carry no usable time and
    are skipped (as Metavision does).
    """
    state = _state(state, "evt2", time_base_ns)
    w = _words(buf, "<u4")
    if w.shape[0] == 0:
        return empty_events(0), state
    types = w >> 28
    out = np.empty(int(np.count_nonzero(types <= 1)), dtype=EVENT_DTYPE)
    tout = np.empty(int(np.count_nonzero(types == _E2_EXT_TRIGGER)), dtype=TRIGGER_DTYPE)
    W, H = _dims(width, height)
    k, nt = _evt2_kernel(w, W, H, state.time_base_ns // 1000, state._v, out, tout)
    state.n_events += k
    state.triggers = tout[:nt]
    return out[:k], state


def encode_evt2(events: np.ndarray, time_base_ns: int = 0) -> bytes:
    """EVT 2.0 payload of time-sorted events (a TIME_HIGH word whenever t >> 6 changes)."""
    _check_sorted(events, "evt2")
    n = events.shape[0]
    if n == 0:
        return b""
    t = _sensor_time(events, time_base_ns)
    if t.max() >= (1 << 34):
        raise InputError(f"evt2 sensor times are 34-bit microseconds (under {1 << 34} us, 4.8 h), "
                         f"got {int(t.max())} us")
    if int(events["x"].max()) >= 2048 or int(events["y"].max()) >= 2048:
        raise InputError("evt2 addresses are 11 bits (x, y < 2048)")
    high = t >> 6
    new_high = np.ones(n, dtype=bool)
    new_high[1:] = high[1:] != high[:-1]
    n_high = int(np.count_nonzero(new_high))
    # position of each event word: its index + number of TIME_HIGH words up to and including it
    pos = np.arange(n) + np.cumsum(new_high)
    out = np.empty(n + n_high, dtype="<u4")
    out[pos[new_high] - 1] = (np.uint32(_E2_TIME_HIGH) << 28) | high[new_high].astype(np.uint32)
    cd = ((events["p"] > 0).astype(np.uint32) << 28) | ((t & 0x3F).astype(np.uint32) << 22) \
        | (events["x"].astype(np.uint32) << 11) | events["y"].astype(np.uint32)
    out[pos] = cd
    return out.tobytes()
