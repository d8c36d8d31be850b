"""The shared part of the live sources: a reader thread, a bounded dropping queue, ``chunks()`` as events arrive.

:class:`LiveEventSource` is the base of the sources in :mod:`.live` (a DV
network stream, a camera). Each packet is converted to ``EVENT_DTYPE`` by a
compiled kernel that drops and counts events outside the sensor and
timestamps far from their packet's median, then queued; when the consumer
falls more than ``max_latency_ms`` of event time behind (or the queue holds
``max_queue_events``), the oldest packets are dropped and counted.
"""

from __future__ import annotations

import abc
import threading
import time
import warnings
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..errors import DataWarning, InputError
from ..events import EVENT_DTYPE, StreamStats, concat, reorder
from ._stream import cut_chunk
from .dvnet import DV_EVENT
from .source import EventSource, SourceInfo

PACKET_SPAN_US = 1_000_000
"""Events more than this far from their packet's median timestamp are corrupt (dropped and counted)."""
SPIKE_US = 10_000
"""An event later than both neighbours by more than this (a packet is time-sorted) is corrupt too."""


def _dv_message(exc: Exception) -> str:
    """The first meaningful line of a dv-processing (C++/boost) error."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    for ln in lines:
        if "Error info:" in ln:
            return ln.split("Error info:", 1)[1].strip().rstrip(".")
    for ln in lines:  # "RuntimeError: Could not find device ..." after a source-location line
        if ln.startswith("RuntimeError:"):
            return ln.split(":", 1)[1].strip().rstrip(".")
    msg = lines[0] if lines else exc.__class__.__name__
    return msg.split(" [", 1)[0].rstrip(".")  # boost: "connect: Connection refused [system:111 at ...]"


# -- the kernel ---------------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _convert(ts, xs, ys, ps, width, height, t_lo, t_hi, spike, out_t, out_x, out_y, out_p):  # pragma: no cover
    """dv packet columns -> EVENT_DTYPE columns in one pass, dropping events outside the sensor.

    Events with a timestamp outside ``[t_lo, t_hi]`` or later than both
    neighbours by more than ``spike`` are dropped too (one corrupt timestamp
    would otherwise push the stream's clock ahead). Returns
    (kept, n_on, t_min, t_max, n_bad_time). Compiled and nogil, so the reader
    thread does not stall the consumer.
    """
    k = 0
    n_on = 0
    n_time = 0
    t_min = np.iinfo(np.int64).max
    t_max = np.iinfo(np.int64).min
    n = ts.shape[0]
    for i in range(n):
        x = xs[i]
        y = ys[i]
        if x < 0 or y < 0 or x >= width or y >= height:
            continue
        t = ts[i]
        if t < t_lo or t > t_hi or (i + 1 < n and t - spike > ts[i + 1] and (i == 0 or t - spike > ts[i - 1])):
            n_time += 1
            continue
        out_t[k] = t
        out_x[k] = x
        out_y[k] = y
        on = 1 if ps[i] > 0 else 0
        out_p[k] = on
        n_on += on
        if t < t_min:
            t_min = t
        if t > t_max:
            t_max = t
        k += 1
    return k, n_on, t_min, t_max, n_time


def _warm_up() -> None:
    """Run the kernel on dv's packet layout before the reader starts (loads the cache, or compiles once).

    Two lengths: numba types the strided columns of a one-event packet as
    contiguous, a second specialization that must not compile mid-stream.
    """
    for n in (2, 1):
        a = np.zeros(n, dtype=DV_EVENT)
        ev = np.empty(n, dtype=EVENT_DTYPE)
        _convert(a["timestamp"], a["x"], a["y"], a["polarity"], 1, 1, 0, 0, SPIKE_US,
                 ev["t"], ev["x"], ev["y"], ev["p"])


class _Url(str):
    """The address of a live source where file readers keep a Path (``str()`` and ``.name`` give it back)."""

    @property
    def name(self) -> str:
        return str(self)


# -- the queue and the stream ------------------------------------------------------------------------------

@dataclass
class LiveStats(StreamStats):
    """:class:`StreamStats` plus what a live stream received and dropped to stay real time."""

    packets_received: int = 0
    events_received: int = 0  # inside the sensor (out-of-sensor ones are in out_of_bounds)
    packets_dropped: int = 0
    events_dropped: int = 0  # dropped by the latency policy / queue cap
    max_backlog_ms: float = 0.0  # largest event-time span waiting in the queue
    max_latency_ms: float | None = None
    events_bad_time: int = 0  # corrupt timestamps: far from their packet's median or ahead of both neighbours
    packets_corrupt: int = 0  # well-framed packets whose contents could not be decoded (skipped)
    corrupt_reason: str = ""  # why the first of them could not

    def warn(self, source: str = "stream") -> None:
        super().warn(source)
        if self.events_bad_time:
            warnings.warn(f"{source}: dropped {self.events_bad_time} events with a corrupt timestamp (more than "
                          f"{PACKET_SPAN_US / 1e6:g} s from their packet's median, or ahead of both "
                          f"neighbours)", DataWarning, stacklevel=3)
        if self.packets_corrupt:
            warnings.warn(f"{source}: skipped {self.packets_corrupt} corrupt packets (first: {self.corrupt_reason})",
                          DataWarning, stacklevel=3)
        if self.events_dropped:
            why = (f"the consumer fell more than {self.max_latency_ms:g} ms behind"
                   if self.max_latency_ms is not None else "the queue was full")
            warnings.warn(f"{source}: dropped {self.events_dropped} events in {self.packets_dropped} packets "
                          f"to stay real time ({why})", DataWarning, stacklevel=3)


class LiveEventSource(EventSource):
    """Base of the live sources: a reader thread, a bounded dropping queue, ``chunks()`` as events arrive.

    Subclasses implement :meth:`_connect` returning an input, the sensor size
    and a name; the default reader thread polls a dv-processing input
    (``getNextEventBatch()`` / ``isRunning()``), a subclass may read its own.
    """

    format = "live"
    peer_gone = "the stream stopped"
    """How a stream that ended by itself is described in its warning."""

    def __init__(self, url: str, topic: str | None = None, strict: bool = False,
                 max_latency_ms: float | None = 100.0, max_queue_events: int = 5_000_000,
                 poll_interval_s: float = 0.001, reorder_buffer_us: int = 2_000,
                 chunk_events: int = 1_000_000, **kw) -> None:
        super().__init__(str(url), topic=topic, strict=strict, chunk_events=chunk_events,
                         reorder_buffer_us=reorder_buffer_us, **kw)
        self.url = str(url).strip()
        self.path = _Url(self.url)  # not a file: keep the address readable (Path would fold "//")
        if max_latency_ms is not None and not max_latency_ms > 0:
            raise InputError(f"max_latency_ms must be positive or None, got {max_latency_ms}")
        self.max_latency_ms = None if max_latency_ms is None else float(max_latency_ms)
        self.max_queue_events = max(1, int(max_queue_events))
        self.poll_interval_s = float(poll_interval_s)
        self.camera_name = ""
        self.stats = LiveStats(max_latency_ms=self.max_latency_ms)
        self.stop_reason: str | None = None  # closed, disconnected, interrupted, t_end, stalled: ..., error: ...
        self._handle = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._queue: deque[np.ndarray] = deque()
        self._queued_events = 0
        self._ended = False  # the reader thread has finished (no more packets will come)
        self._newest_t: int | None = None
        self._first_t: int | None = None
        self._n_on = 0
        self._n_delivered = 0
        self._warned = False
        self._notices: list[str] = []
        self._opened_wall: float | None = None

    def _reset_session(self) -> None:
        """Fresh queue, counters and stop reason for a new connection (a re-open after close())."""
        self.stats = LiveStats(max_latency_ms=self.max_latency_ms)
        self.stop_reason = None
        self._stop = threading.Event()
        self._queue.clear()
        self._queued_events = 0
        self._ended = False
        self._newest_t = self._first_t = None
        self._n_on = self._n_delivered = 0
        self._warned = False
        self._notices = []

    # -- subclass hook
    @abc.abstractmethod
    def _connect(self):
        """Return (input, width, height, camera name); raise InputError with one clear line."""

    # -- lifecycle
    def open(self) -> None:
        """Connect and start the reader thread (no-op while connected; after :meth:`close` it reconnects)."""
        if self._handle is not None:
            return
        handle, w, h, name = self._connect()
        self._reset_session()
        self._handle = handle
        self.width, self.height = int(w), int(h)
        self.camera_name = name or ""
        self._opened_wall = time.monotonic()
        _warm_up()  # compile / load the kernel now: a stalled reader thread loses a disconnecting writer's tail
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader_loop, args=(handle, self._stop),
                                        name=f"evperiscope-live {self.url}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._cond:
            if self.stop_reason is None:
                self.stop_reason = "closed"
        self._stop.set()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout=2.0)
        with self._cond:
            self._ended = True
            self._cond.notify_all()
        self._handle = None  # releasing the dv input closes the socket / the device (a stuck thread keeps its own)
        self._thread = None
        self._emit_warnings()

    # -- the reader thread
    def _reader_loop(self, handle, stop: threading.Event) -> None:
        reason = None
        try:
            while not stop.is_set():
                try:
                    batch = handle.getNextEventBatch()
                except RuntimeError as exc:  # dv-processing reports a broken stream this way
                    reason = f"error: {_dv_message(exc)}"
                    break
                if batch is None:
                    if not handle.isRunning():
                        batch = handle.getNextEventBatch()  # drain what arrived with the disconnect
                        if batch is None:
                            reason = "disconnected"
                            break
                    else:
                        stop.wait(self.poll_interval_s)
                        continue
                if batch.size():
                    self._push(batch.numpy(), stop)
        except Exception as exc:  # noqa: BLE001 - never die silently: the consumer is told why
            reason = f"error: {exc.__class__.__name__}: {exc}"
        finally:
            self._reader_done(stop, reason)

    def _reader_done(self, stop: threading.Event, reason: str | None) -> None:
        with self._cond:
            if self._stop is stop:  # not a stale thread of an earlier, closed session
                if self.stop_reason is None and reason is not None:
                    self.stop_reason = reason
                self._ended = True
                self._cond.notify_all()

    def _notice(self, msg: str, stop: threading.Event | None = None) -> None:
        """A warning from the reader thread, emitted by the consumer (so it reaches the consumer's filters)."""
        with self._cond:
            if stop is None or stop is self._stop:
                self._notices.append(msg)
                self._cond.notify_all()

    def _emit_notices(self) -> None:
        with self._cond:
            msgs, self._notices = self._notices, []
        for m in msgs:
            warnings.warn(m, DataWarning, stacklevel=4)

    def _push(self, a: np.ndarray, stop: threading.Event | None = None) -> None:
        """Queue one dv packet (structured timestamp/x/y/polarity), applying the sensor clip and drop policy."""
        ev = np.empty(a.shape[0], dtype=EVENT_DTYPE)
        mid = int(np.median(a["timestamp"])) if a.shape[0] > 2 else int(a["timestamp"][0]) if a.shape[0] else 0
        n, n_on, t_min, t_max, n_time = _convert(a["timestamp"], a["x"], a["y"], a["polarity"], self.width,
                                                 self.height, mid - PACKET_SPAN_US, mid + PACKET_SPAN_US, SPIKE_US,
                                                 ev["t"], ev["x"], ev["y"], ev["p"])
        n_bad = int(a.shape[0]) - int(n) - int(n_time)
        if n < a.shape[0]:
            ev = ev[:n]
        with self._cond:
            if stop is not None and stop is not self._stop:
                return  # a stale reader of a closed session
            st = self.stats
            st.out_of_bounds += n_bad
            st.events_bad_time += int(n_time)
            st.packets_received += 1
            if n == 0:
                return
            st.events_received += n
            self._n_on += int(n_on)
            t_max, t_min = int(t_max), int(t_min)
            self._first_t = t_min if self._first_t is None else min(self._first_t, t_min)
            self._newest_t = t_max if self._newest_t is None else max(self._newest_t, t_max)
            self._queue.append(ev)
            self._queued_events += n
            limit_us = None if self.max_latency_ms is None else self.max_latency_ms * 1000.0
            while len(self._queue) > 1:
                head = self._queue[0]
                backlog_us = self._newest_t - int(head["t"][0])
                if self._queued_events <= self.max_queue_events and (limit_us is None or backlog_us <= limit_us):
                    break
                self._queue.popleft()
                self._queued_events -= head.shape[0]
                st.packets_dropped += 1
                st.events_dropped += int(head.shape[0])
            backlog_ms = (self._newest_t - int(self._queue[0]["t"][0])) / 1000.0
            st.max_backlog_ms = max(st.max_backlog_ms, backlog_ms)
            self._cond.notify_all()

    # -- the consumer side
    def _packets(self) -> Iterator[np.ndarray]:
        """Everything queued, as one array per wake-up, until the stream ends; Ctrl-C ends it too."""
        while True:
            try:
                with self._cond:
                    while not self._queue and not self._ended and not self._notices:
                        self._cond.wait(0.1)
                if self._notices:
                    self._emit_notices()
                with self._cond:
                    if not self._queue:
                        if self._ended:
                            return
                        continue  # woken by a notice only
                    batch = list(self._queue)
                    self._queue.clear()
                    self._queued_events = 0
            except KeyboardInterrupt:
                with self._cond:
                    if self.stop_reason is None:
                        self.stop_reason = "interrupted"
                self._stop.set()
                return
            yield concat(batch)

    def chunks(self, t_start_us: int | None = None, t_end_us: int | None = None) -> Iterator[np.ndarray]:
        """Event chunks as they arrive (time-sorted, in the sensor), until the stream ends.

        May be called again (e.g. after a seek): it continues with the events
        received since; events before ``t_start_us`` are skipped. After
        :meth:`close` it reconnects (a new live session).
        """
        if self._handle is None:
            self.open()
        limit = max(1, int(self.chunk_events))
        for ch in reorder(self._packets(), max(0, int(self.reorder_buffer_us)), self.stats):
            ch, stop = cut_chunk(ch, t_start_us, t_end_us)
            for i in range(0, ch.shape[0], limit):
                part = ch[i:i + limit]
                self._n_delivered += int(part.shape[0])
                yield part
            if stop:
                with self._cond:
                    if self.stop_reason is None:
                        self.stop_reason = "t_end"
                return
        self._finish()

    def _finish(self) -> None:
        """The stream has ended by itself: say why if that was not asked for."""
        self._emit_notices()
        reason = self.stop_reason
        if reason is not None and (reason == "disconnected" or reason.startswith(("error", "stalled"))):
            what = self.peer_gone
            if reason.startswith(("error", "stalled")):
                what = reason.split(": ", 1)[1]
            msg = (f"{self.url}: live stream ended ({what}) after {self.stats.events_received} events "
                   f"in {self.stats.packets_received} packets")
            if self.strict:
                raise InputError(msg)
            warnings.warn(msg, DataWarning, stacklevel=3)
        self._emit_warnings()

    def _emit_warnings(self) -> None:
        if not self._warned:
            self._warned = True
            self.stats.warn(self.url)

    # -- reporting
    @property
    def connected(self) -> bool:
        return self._handle is not None and not self._ended

    def info(self, progress_bar: bool = False) -> SourceInfo:
        """Sensor size and what has been received so far (does not wait for events)."""
        if self._handle is None and self._opened_wall is None:
            self.open()
        st = self.stats
        with self._cond:
            n = st.events_received
            inf = SourceInfo(path=self.url, format=self.format, width=self.width, height=self.height,
                             t_start_us=self._first_t,
                             t_end_us=None if self._newest_t is None else self._newest_t + 1,
                             n_events=n, n_on=self._n_on, n_off=n - self._n_on, event_topic=self.topic)
            inf.extra.update({
                "live": True,
                "camera": self.camera_name,
                "connected": self.connected,
                "stop_reason": self.stop_reason,
                "packets_received": st.packets_received,
                "events_delivered": self._n_delivered,
                "events_queued": self._queued_events,
                "packets_dropped": st.packets_dropped,
                "events_dropped": st.events_dropped,
                "max_latency_ms": self.max_latency_ms,
                "max_backlog_ms": st.max_backlog_ms,
                "out_of_bounds": st.out_of_bounds,
                "seconds_connected": (time.monotonic() - self._opened_wall) if self._opened_wall else 0.0,
            })
        if st.events_dropped:
            inf.warnings.append(f"dropped {st.events_dropped} events in {st.packets_dropped} packets to stay "
                                f"real time")
        return inf



__all__ = ["PACKET_SPAN_US", "LiveStats", "LiveEventSource"]
