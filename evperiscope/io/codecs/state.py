"""The decoder state carried from one buffer to the next, and the helpers every codec shares."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...errors import InputError

TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("value", "i1"), ("id", "i1")])
"""External trigger edges: t (us, same clock as the events), value (1 rising, 0 falling), channel id."""

# state vector slots shared by the numba kernels
_S_HIGH, _S_LOW, _S_VALID, _S_ROW, _S_BASE, _S_POL, _S_TRIG, _S_OOB, _S_SEEN_HIGH, _S_COL, _S_TRIG_RISE, _S_ROLL = range(12)
_S_LEN = 12


@dataclass
class CodecState:
    """Decoder state carried from one buffer to the next.

    ``time_base_ns``: the current packet's time base (ns), added to every
    decoded sensor time. ``n_trigger_edges``: external trigger words seen
    (``n_trigger_rising`` + ``n_trigger_falling``); ``n_triggers``: completed
    trigger pulses (= falling edges). ``triggers``: the trigger edges of the
    last call (:data:`TRIGGER_DTYPE`). ``n_out_of_bounds``: events dropped
    because they fell outside the sensor. ``n_events``: events yielded so far.
    The raw slots (time high bits with rollovers, current row / column, vector
    base, polarity) live in ``_v``.
    """

    encoding: str = ""
    time_base_ns: int = 0
    n_events: int = 0
    triggers: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=TRIGGER_DTYPE), repr=False)
    _v: np.ndarray = field(default_factory=lambda: np.zeros(_S_LEN, dtype=np.int64), repr=False)

    @property
    def n_trigger_edges(self) -> int:
        return int(self._v[_S_TRIG])

    @property
    def n_trigger_rising(self) -> int:
        return int(self._v[_S_TRIG_RISE])

    @property
    def n_trigger_falling(self) -> int:
        return int(self._v[_S_TRIG] - self._v[_S_TRIG_RISE])

    @property
    def n_triggers(self) -> int:
        """Completed trigger pulses (falling edges)."""
        return self.n_trigger_falling

    @property
    def n_out_of_bounds(self) -> int:
        return int(self._v[_S_OOB])

    @property
    def has_valid_time(self) -> bool:
        """EVT 2/3: a TIME_HIGH (and for EVT 3 a TIME_LOW) has been seen."""
        return bool(self._v[_S_VALID])


def _state(state: CodecState | None, encoding: str, time_base_ns: int | None) -> CodecState:
    if state is None:
        state = CodecState(encoding=encoding)
    elif state.encoding and state.encoding != encoding:
        raise InputError(f"decoder state belongs to {state.encoding!r}, not {encoding!r}")
    state.encoding = encoding
    if time_base_ns is not None:
        state.time_base_ns = int(time_base_ns)
    return state


def _words(buf, dtype: str) -> np.ndarray:
    """A little-endian word view of ``buf`` (a trailing partial word is ignored)."""
    if isinstance(buf, np.ndarray):
        if buf.dtype == np.dtype(dtype):
            return buf.ravel()
        a = np.ascontiguousarray(buf).view(np.uint8).ravel()
    else:
        a = np.frombuffer(buf, dtype=np.uint8)
    size = np.dtype(dtype).itemsize
    n = a.shape[0] // size
    return a[: n * size].view(dtype)


def _dims(width, height) -> tuple[int, int]:
    w = int(width) if width else 0
    h = int(height) if height else 0
    return (w if w > 0 else 1 << 16), (h if h > 0 else 1 << 16)


_MAX_NS_US = (2**63 - 1) // 1000  # event times (us) whose nanoseconds fit int64


def _sensor_time(ev: np.ndarray, time_base_ns: int, step_ns: int = 1000) -> np.ndarray:
    """Event times minus the time base, in units of ``step_ns``; InputError when not representable."""
    t = ev["t"].astype(np.int64)
    if t.shape[0] == 0:
        return t
    tb = int(time_base_ns)
    if step_ns == 1000 and tb % 1000 == 0:
        t = t - tb // 1000  # whole microseconds: no nanosecond overflow
    else:
        if max(abs(int(t.min())), abs(int(t.max()))) > _MAX_NS_US:
            raise InputError(f"event times beyond +-{_MAX_NS_US} us cannot be encoded in nanoseconds")
        t = (t * 1000 - tb) // step_ns
    if t.min() < 0:
        raise InputError("events before the packet's time base cannot be encoded")
    return t


def _check_sorted(ev: np.ndarray, what: str) -> None:
    t = ev["t"]
    if t.shape[0] > 1 and np.any(t[1:] < t[:-1]):
        raise InputError(f"{what} encoder needs time-sorted events")


def _clip(ev: np.ndarray, width, height, state: CodecState) -> np.ndarray:
    W, H = _dims(width, height)
    bad = (ev["x"] >= W) | (ev["y"] >= H)
    nb = int(np.count_nonzero(bad))
    if nb:
        state._v[_S_OOB] += nb
        ev = ev[~bad]
    return ev
