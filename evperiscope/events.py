"""The one event model and exact, packet-independent time windows.

``EVENT_DTYPE`` is the single structured dtype every reader yields and every
stage consumes: ``x``, ``y`` (uint16 pixel column / row), ``t`` (int64
microseconds on the recording's own clock), ``p`` (int8 polarity, 1 = ON,
0 = OFF). Little-endian, packed, defined here only.

:func:`iter_windows` slices any stream of event chunks into non-overlapping
windows with exact half-open bounds ``[t0 + k*w, t0 + (k+1)*w)``: the result
does not depend on how the source packetized the events, and empty windows are
still yielded so that time moves on for the decay image.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .errors import DataWarning, InputError

EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("t", "<i8"), ("p", "i1")])
"""x, y uint16; t int64 microseconds; p int8 (1 ON, 0 OFF)."""


MAX_SENSOR_PX = 8192
"""Largest sensor width or height accepted from a file, a message or a calibration (pixels)."""


def check_sensor_size(width, height, where: str) -> None:
    """Raise InputError naming ``where`` unless ``width`` x ``height`` is within :data:`MAX_SENSOR_PX`.

    A size read from a header is checked before anything is allocated from it; 0 (unknown) passes.
    """
    for name, v in (("width", width), ("height", height)):
        if v is None:
            continue
        if v < 0 or v > MAX_SENSOR_PX:
            raise InputError(f"{where}: sensor {name} {v} is outside 0..{MAX_SENSOR_PX} pixels "
                             f"(sensor {width}x{height})")


def empty_events(n: int = 0) -> np.ndarray:
    """An uninitialised event array of length ``n``."""
    return np.empty(n, dtype=EVENT_DTYPE)


def make_events(x, y, t_us, p=None) -> np.ndarray:
    """Build an event array from column arrays (p defaults to 1)."""
    x = np.asarray(x)
    ev = np.empty(x.shape[0], dtype=EVENT_DTYPE)
    ev["x"] = x
    ev["y"] = y
    ev["t"] = t_us
    ev["p"] = 1 if p is None else p
    return ev


def concat(chunks: list[np.ndarray]) -> np.ndarray:
    """Concatenate event chunks (an empty list gives an empty array)."""
    if not chunks:
        return empty_events(0)
    if len(chunks) == 1:
        return chunks[0]
    return np.concatenate(chunks)


@dataclass(frozen=True)
class Window:
    """One time window: events with ``t0_us <= t < t1_us``."""

    index: int
    t0_us: int
    t1_us: int
    events: np.ndarray = field(repr=False)

    @property
    def duration_us(self) -> int:
        return self.t1_us - self.t0_us

    def __len__(self) -> int:
        return int(self.events.shape[0])


@dataclass
class StreamStats:
    """Counters a stream keeps about the input it had to repair."""

    out_of_bounds: int = 0
    reordered: int = 0
    dropped_late: int = 0

    def warn(self, source: str = "stream") -> None:
        if self.out_of_bounds:
            warnings.warn(
                f"{source}: dropped {self.out_of_bounds} events outside the sensor size",
                DataWarning, stacklevel=3)
        if self.reordered:
            warnings.warn(
                f"{source}: {self.reordered} events arrived out of time order and were re-sorted",
                DataWarning, stacklevel=3)
        if self.dropped_late:
            warnings.warn(
                f"{source}: dropped {self.dropped_late} events older than the reorder buffer",
                DataWarning, stacklevel=3)


def clip_to_sensor(ev: np.ndarray, width: int, height: int, stats: StreamStats | None = None) -> np.ndarray:
    """Drop events outside ``[0, width) x [0, height)``, counting them in ``stats``."""
    bad = (ev["x"] >= width) | (ev["y"] >= height)
    n_bad = int(np.count_nonzero(bad))
    if n_bad == 0:
        return ev
    if stats is not None:
        stats.out_of_bounds += n_bad
    return ev[~bad]


def reorder(chunks: Iterable[np.ndarray], buffer_us: int = 10_000,
            stats: StreamStats | None = None) -> Iterator[np.ndarray]:
    """Make a stream time-sorted using a bounded reorder buffer.

    Events up to ``buffer_us`` older than the newest seen so far are sorted
    into place (counted as ``reordered``); older ones are dropped (counted as
    ``dropped_late``). Memory is bounded by the events inside the buffer.
    """
    stats = stats if stats is not None else StreamStats()
    held = empty_events(0)
    newest = np.iinfo(np.int64).min
    released_up_to = np.iinfo(np.int64).min  # everything < this has been yielded
    held_sorted = True  # fast path: in-order input is never re-sorted
    for chunk in chunks:
        if chunk.shape[0] == 0:
            continue
        t = chunk["t"]
        in_order = not (t.shape[0] > 1 and np.any(t[1:] < t[:-1]))
        if not in_order:
            # count inversions against the running maximum
            run_max = np.maximum.accumulate(np.concatenate(([newest], t)))[:-1]
            stats.reordered += int(np.count_nonzero(t < run_max))
        elif t[0] < newest:
            stats.reordered += int(np.count_nonzero(t < newest))
            in_order = False
        if not in_order:
            late = t < released_up_to
            if late.any():
                stats.dropped_late += int(np.count_nonzero(late))
                stats.reordered -= min(stats.reordered, int(np.count_nonzero(late)))
                chunk = chunk[~late]
                if chunk.shape[0] == 0:
                    continue
            held_sorted = False
        newest = max(newest, int(chunk["t"][-1] if in_order else chunk["t"].max()))
        held = np.concatenate((held, chunk)) if held.shape[0] else chunk
        cut = newest - buffer_us
        if held.shape[0] and (held["t"][0] if held_sorted else held["t"].min()) < cut:
            if not held_sorted:
                held = held[np.argsort(held["t"], kind="stable")]
                held_sorted = True
            k = int(np.searchsorted(held["t"], cut, side="left"))
            if k:
                yield held[:k]
                released_up_to = cut
                held = held[k:]
    if held.shape[0]:
        yield held if held_sorted else held[np.argsort(held["t"], kind="stable")]


MAX_EVENT_T_US = 1 << 62
"""Events with ``|t|`` beyond this (about 146,000 years) are dropped by :func:`iter_windows` with a
warning: only a corrupt timestamp gets there, and window ends past it would overflow int64."""

MAX_GAP_US = 2_000_000
"""The longest run of empty windows :func:`iter_windows` yields before it skips to the next event: past
that the track is long lost, and a corrupt timestamp could otherwise stretch a recording into billions of
empty windows."""


def iter_windows(chunks: Iterable[np.ndarray], window_us: int = 5000, t0_us: int | None = None,
                 t_end_us: int | None = None) -> Iterator[Window]:
    """Slice a time-sorted stream of event chunks into exact windows.

    Window ``k`` holds the events with ``t0 + k*w <= t < t0 + (k+1)*w``.
    ``t0_us`` defaults to the first event's timestamp. Windows with no events
    are yielded too, for at most :data:`MAX_GAP_US` in a row: a longer gap
    is skipped with a :class:`DataWarning` (the window indices keep counting
    time). If ``t_end_us`` is given, windows are yielded up to (and including)
    the one containing ``t_end_us - 1`` even when events end earlier, within
    the same bound. The last partial window is yielded as a full-length window.

    Raises :class:`InputError` on an unsorted chunk (use :func:`reorder`).
    """
    if window_us <= 0:
        raise InputError(f"window length must be positive, got {window_us} us")
    w = int(window_us)
    pending: list[np.ndarray] = []  # events of the current window, in order
    k = 0
    t0 = t0_us
    last_t = np.iinfo(np.int64).min
    for chunk in chunks:
        n = chunk.shape[0]
        if n == 0:
            continue
        t = chunk["t"]
        if t[0] < last_t or (n > 1 and np.any(t[1:] < t[:-1])):
            raise InputError("events are not sorted by time; pass the stream through events.reorder()")
        last_t = int(t[-1])
        if t[0] < -MAX_EVENT_T_US or last_t > MAX_EVENT_T_US:
            chunk, t = _plausible(chunk, t)
            if chunk.shape[0] == 0:
                continue
        if t0 is None:
            t0 = int(t[0])
        if t[0] < t0:
            keep = int(np.searchsorted(t, t0, side="left"))
            chunk, t = chunk[keep:], t[keep:]
            if chunk.shape[0] == 0:
                continue
        for kk, part in _window_parts(chunk, t, t0, w, k):
            if kk != k:
                yield Window(k, t0 + k * w, t0 + (k + 1) * w, concat([p for p in pending if p.shape[0]]))
                pending = []
                yield from _empty_windows(k + 1, kk, t0, w)
                k = kk
            pending.append(part)
    if t0 is None:
        if t0_us is None or t_end_us is None:
            return
        t0 = t0_us
    yield Window(k, t0 + k * w, t0 + (k + 1) * w, concat([p for p in pending if p.shape[0]]))
    if t_end_us is not None:
        last_window = (int(t_end_us) - 1 - t0) // w
        yield from _empty_windows(k + 1, min(last_window + 1, k + 1 + max(MAX_GAP_US // w, 1)), t0, w)


def _plausible(chunk: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The part of a sorted chunk within ``[-MAX_EVENT_T_US, MAX_EVENT_T_US]``, with a warning."""
    a = int(np.searchsorted(t, -MAX_EVENT_T_US, side="left"))
    b = int(np.searchsorted(t, MAX_EVENT_T_US, side="right"))
    warnings.warn(f"{a + t.shape[0] - b} events with impossible timestamps (|t| > 2^62 us) dropped",
                  DataWarning, stacklevel=3)
    return chunk[a:b], t[a:b]


def _window_parts(chunk: np.ndarray, t: np.ndarray, t0: int, w: int, k: int):
    """``(window index, events)`` of a sorted chunk's runs, in order; the first may continue window ``k``."""
    last_k = (int(t[-1]) - t0) // w
    if last_k == k:
        yield k, chunk
        return
    if last_k - k <= 4096:  # the usual case: few windows, one search over their bounds
        bounds = t0 + w * np.arange(k + 1, last_k + 1, dtype=np.int64)
        cuts = np.searchsorted(t, bounds, side="left")
        start = 0
        for j, c in enumerate(cuts):
            c = int(c)
            yield k + j, chunk[start:c]
            start = c
        yield last_k, chunk[start:]
        return
    ki = (t - t0) // w  # a long gap inside the chunk: only the windows that hold events
    starts = np.concatenate(([0], np.flatnonzero(ki[1:] != ki[:-1]) + 1, [t.shape[0]]))
    for a, b in zip(starts[:-1], starts[1:]):
        yield int(ki[a]), chunk[a:b]


def _empty_windows(k_from: int, k_to: int, t0: int, w: int) -> Iterator[Window]:
    """Empty windows ``k_from .. k_to - 1``, for at most :data:`MAX_GAP_US` (then a warning)."""
    n = k_to - k_from
    cap = max(MAX_GAP_US // w, 1)
    for kk in range(k_from, k_from + min(n, cap)):
        yield Window(kk, t0 + kk * w, t0 + (kk + 1) * w, empty_events(0))
    if n > cap:
        warnings.warn(f"no event for {n * w * 1e-6:.3f} s from t = {(t0 + k_from * w) * 1e-6:.6f} s: "
                      f"{n - cap} empty windows skipped", DataWarning, stacklevel=3)


def rechunk_by_time(ev: np.ndarray, packet_us: int) -> Iterator[np.ndarray]:
    """Split a sorted event array into packets of ``packet_us`` (for tests and writers)."""
    if ev.shape[0] == 0:
        return
    t = ev["t"]
    edges = np.arange(int(t[0]) + packet_us, int(t[-1]) + packet_us + 1, packet_us, dtype=np.int64)
    cuts = np.searchsorted(t, edges, side="left")
    start = 0
    for c in cuts:
        c = int(c)
        if c > start:
            yield ev[start:c]
        start = c
    if start < ev.shape[0]:
        yield ev[start:]


def merge_sorted(streams: list[np.ndarray]) -> np.ndarray:
    """Merge several time-sorted event arrays into one (stable by stream order)."""
    streams = [s for s in streams if s.shape[0]]
    if not streams:
        return empty_events(0)
    ev = np.concatenate(streams)
    return ev[np.argsort(ev["t"], kind="stable")]


__all__ = [
    "EVENT_DTYPE", "Window", "StreamStats", "empty_events", "make_events", "concat",
    "clip_to_sensor", "reorder", "iter_windows", "rechunk_by_time", "merge_sorted",
]
