"""Live event sources: a DV network stream or a connected event camera.

Two :class:`~evperiscope.io.source.EventSource` subclasses make the pipeline
run on events as they happen:

* :class:`DvNetworkSource` (``dv://HOST:PORT`` or ``tcp://HOST:PORT``): a
  ``dv_processing.io.NetworkReader`` client of an AEDAT4 event stream served
  by ``dv_processing.io.NetworkWriter`` or by DV's "Network TCP server"
  output module. The sensor size comes from the stream's resolution.
* :class:`DvCameraSource` (``camera`` or ``camera:SERIAL``): an iniVation
  camera on USB through ``dv_processing.io.camera.open``.

A reader thread polls the dv-processing input (its ``getNextEventBatch`` does
not block) and appends each packet, converted to ``EVENT_DTYPE`` and with
out-of-sensor events dropped and counted, to a bounded queue. ``chunks()``
takes everything queued, repairs the order with
:func:`evperiscope.events.reorder` (bounded) and yields it.

A live pipeline must stay real time: when the consumer falls behind by more
than ``max_latency_ms`` of events (newest received timestamp minus the oldest
queued one), the oldest packets are dropped and counted (``stats``,
``info().extra``); the queue is also capped at ``max_queue_events``. Set
``max_latency_ms=None`` to keep every event (the queue cap still holds).

The stream ends cleanly on :meth:`close`, on Ctrl-C while ``chunks()`` waits
for events (the interrupt ends the stream instead of propagating, so a run
finishes and writes its outputs), at ``t_end_us``, or when the writer
disconnects / the camera goes away (a :class:`DataWarning` says so, as that
was not asked for; ``strict=True`` makes it an :class:`InputError`).
"""

from __future__ import annotations

import abc

import socket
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
from .source import EventSource, SourceInfo

DEFAULT_HOST = "127.0.0.1"
"""Host used when a ``dv://`` / ``tcp://`` address names only a port."""

_NET_SCHEMES = ("dv://", "tcp://")


def _dv():
    import dv_processing as dv

    return dv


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


# -- addresses ---------------------------------------------------------------------------------------------

def is_live_url(spec) -> bool:
    """True for ``dv://...``, ``tcp://...``, ``camera`` and ``camera:SERIAL`` (strings only)."""
    if not isinstance(spec, str):
        return False
    s = spec.strip()
    return s.lower().startswith(_NET_SCHEMES) or s == "camera" or s.startswith("camera:")


def parse_network_url(url: str) -> tuple[str, int]:
    """``dv://HOST:PORT`` / ``tcp://HOST:PORT`` -> (host, port); host defaults to 127.0.0.1.

    ``dv://7777`` and ``dv://:7777`` mean port 7777 on 127.0.0.1; IPv6 hosts go
    in brackets (``dv://[::1]:7777``).
    """
    s = url.strip()
    low = s.lower()
    scheme = next((p for p in _NET_SCHEMES if low.startswith(p)), None)
    if scheme is None:
        raise InputError(f"{url!r}: not a network stream address (expected dv://HOST:PORT or tcp://HOST:PORT)")
    rest = s[len(scheme):].rstrip("/")
    if rest.startswith("["):
        host, sep, port = rest[1:].partition("]")
        if not sep or (port and not port.startswith(":")):
            raise InputError(f"{url!r}: bad IPv6 address (expected {scheme}[ADDRESS]:PORT)")
        port = port[1:]
    elif rest.count(":") > 1:
        raise InputError(f"{url!r}: put an IPv6 host in brackets ({scheme}[ADDRESS]:PORT)")
    elif ":" in rest:
        host, _, port = rest.partition(":")
    elif rest.isdigit():
        host, port = "", rest
    else:
        host, port = rest, ""
    if not port:
        raise InputError(f"{url!r}: no port (expected {scheme}HOST:PORT, the port of the DV network server)")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"{url!r}: bad port {port!r} (expected a number in 1..65535)")
    return (host or DEFAULT_HOST), int(port)


def parse_camera_spec(spec: str) -> str | None:
    """``camera`` -> None (the first camera found), ``camera:SERIAL`` -> SERIAL."""
    s = spec.strip()
    if s == "camera":
        return None
    if not s.startswith("camera:"):
        raise InputError(f"{spec!r}: not a camera address (expected camera or camera:SERIAL)")
    serial = s[len("camera:"):].strip()
    return serial or None


@njit(cache=True, nogil=True)
def _convert(ts, xs, ys, ps, width, height, out_t, out_x, out_y, out_p):  # pragma: no cover - compiled
    """dv packet columns -> EVENT_DTYPE columns in one pass, dropping events outside the sensor.

    Returns (kept, n_on, t_min, t_max). About 15-20 ns per event, against about
    130 for the numpy expression (strided structured-array columns); nogil, so
    the reader thread does not stall the consumer.
    """
    k = 0
    n_on = 0
    t_min = np.iinfo(np.int64).max
    t_max = np.iinfo(np.int64).min
    for i in range(ts.shape[0]):
        x = xs[i]
        y = ys[i]
        if x < 0 or y < 0 or x >= width or y >= height:
            continue
        t = ts[i]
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
    return k, n_on, t_min, t_max


_DV_PACKET = np.dtype([("timestamp", "<i8"), ("x", "<i2"), ("y", "<i2"), ("polarity", "i1")], align=True)


def _warm_up() -> None:
    """Run the kernel on dv's packet layout before the reader starts (loads the cache, or compiles once).

    Two lengths: numba types the strided columns of a one-event packet as
    contiguous, a second specialization that must not compile mid-stream.
    """
    for n in (2, 1):
        a = np.zeros(n, dtype=_DV_PACKET)
        ev = np.empty(n, dtype=EVENT_DTYPE)
        _convert(a["timestamp"], a["x"], a["y"], a["polarity"], 1, 1, ev["t"], ev["x"], ev["y"], ev["p"])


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

    def warn(self, source: str = "stream") -> None:
        super().warn(source)
        if self.events_dropped:
            why = (f"the consumer fell more than {self.max_latency_ms:g} ms behind"
                   if self.max_latency_ms is not None else "the queue was full")
            warnings.warn(f"{source}: dropped {self.events_dropped} events in {self.packets_dropped} packets "
                          f"to stay real time ({why})", DataWarning, stacklevel=3)


class LiveEventSource(EventSource):
    """Base of the live sources: a reader thread, a bounded dropping queue, ``chunks()`` as events arrive.

    Subclasses implement :meth:`_connect` returning a dv-processing input
    (``getNextEventBatch()`` / ``isRunning()``), the sensor size and a name.
    """

    format = "live"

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
        self.stop_reason: str | None = None  # closed, disconnected, interrupted, t_end, error: ...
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

    # -- subclass hook
    @abc.abstractmethod
    def _connect(self):
        """Return (dv input, width, height, camera name); raise InputError with one clear line."""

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
            with self._cond:
                if self._stop is stop:  # not a stale thread of an earlier, closed session
                    if self.stop_reason is None and reason is not None:
                        self.stop_reason = reason
                    self._ended = True
                    self._cond.notify_all()

    def _push(self, a: np.ndarray, stop: threading.Event | None = None) -> None:
        """Queue one dv packet (structured timestamp/x/y/polarity), applying the sensor clip and drop policy."""
        ev = np.empty(a.shape[0], dtype=EVENT_DTYPE)
        n, n_on, t_min, t_max = _convert(a["timestamp"], a["x"], a["y"], a["polarity"], self.width, self.height,
                                         ev["t"], ev["x"], ev["y"], ev["p"])
        n_bad = int(a.shape[0]) - int(n)
        if n_bad:
            ev = ev[:n]
        with self._cond:
            if stop is not None and stop is not self._stop:
                return  # a stale reader of a closed session
            st = self.stats
            st.out_of_bounds += n_bad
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
                    while not self._queue and not self._ended:
                        self._cond.wait(0.1)
                    if self._queue:
                        batch = list(self._queue)
                        self._queue.clear()
                        self._queued_events = 0
                    else:
                        return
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
        reason = self.stop_reason
        if reason is not None and (reason == "disconnected" or reason.startswith("error")):
            what = "the writer disconnected" if isinstance(self, DvNetworkSource) else "the camera stopped"
            if reason.startswith("error"):
                what = reason[len("error: "):]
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


class DvNetworkSource(LiveEventSource):
    """Events from a dv-processing ``NetworkWriter`` / DV "Network TCP server" (``dv://HOST:PORT``)."""

    format = "dv-network"

    def __init__(self, url: str, topic: str | None = None, strict: bool = False,
                 connect_timeout_s: float = 3.0, **kw) -> None:
        super().__init__(url, topic=topic, strict=strict, **kw)
        self.host, self.port = parse_network_url(self.url)
        self.connect_timeout_s = float(connect_timeout_s)

    def _probe(self) -> None:
        """Check that a DV stream answers before dv-processing connects.

        ``NetworkReader`` blocks (holding the GIL) until it has read a stream
        header, so a wrong port (a web server, say) would hang forever; a
        plain socket with a timeout checks for the AEDAT4 IOHeader (identifier "IOHE") first.
        """
        where = f"{self.host}:{self.port}"
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except socket.gaierror:
            raise InputError(f"{self.url}: unknown host {self.host!r}") from None
        except ConnectionRefusedError:
            raise InputError(f"{self.url}: connection refused (is a DV network server / NetworkWriter "
                             f"running on {where}?)") from None
        except TimeoutError:
            raise InputError(f"{self.url}: no answer from {where} within {self.connect_timeout_s:g} s") from None
        except OSError as exc:
            raise InputError(f"{self.url}: cannot connect to {where} ({exc.strerror or exc})") from None
        try:
            head = b""
            deadline = time.monotonic() + self.connect_timeout_s
            while len(head) < 12:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                sock.settimeout(left)
                try:
                    part = sock.recv(12 - len(head))
                except TimeoutError:
                    break
                except OSError:
                    part = b""
                if not part:
                    break
                head += part
        finally:
            sock.close()
        if head[8:12] != b"IOHE":  # uint32 size prefix, flatbuffer root offset, file identifier
            got = "nothing" if not head else f"{len(head)} bytes that are not an AEDAT4 stream header"
            raise InputError(f"{self.url}: not a DV event stream ({where} sent {got} within "
                             f"{self.connect_timeout_s:g} s)")

    def _connect(self):
        self._probe()
        dv = _dv()
        try:
            reader = dv.io.NetworkReader(self.host, self.port)
        except RuntimeError as exc:
            raise InputError(f"{self.url}: cannot read the DV stream ({_dv_message(exc)})") from None
        if not reader.isEventStreamAvailable():
            sd = reader.getStreamDefinition()
            raise InputError(f"{self.url}: the DV stream carries {sd.mTypeIdentifier!r} data, not events")
        res = reader.getEventResolution()
        if res is None:
            raise InputError(f"{self.url}: the DV event stream declares no resolution")
        return reader, int(res[0]), int(res[1]), reader.getCameraName()


def _describe(dev) -> str:
    model = str(getattr(dev, "cameraModel", "") or "").strip()
    serial = str(getattr(dev, "serialNumber", "") or "").strip()
    return f"{model} {serial}".strip() or "unnamed device"


class DvCameraSource(LiveEventSource):
    """Events from an iniVation camera on USB (``camera`` = the first found, ``camera:SERIAL``)."""

    format = "dv-camera"

    def __init__(self, url: str = "camera", topic: str | None = None, strict: bool = False, **kw) -> None:
        super().__init__(url, topic=topic, strict=strict, **kw)
        self.serial = parse_camera_spec(self.url)

    def _connect(self):
        dv = _dv()
        try:
            devices = list(dv.io.camera.discover())
        except RuntimeError as exc:
            raise InputError(f"{self.url}: cannot list cameras ({_dv_message(exc)})") from None
        names = [_describe(d) for d in devices]
        listed = ", ".join(names) if names else "none"
        if not devices:
            raise InputError("no event camera found (dv.io.camera.discover() lists none); connected cameras: "
                             "none (plugged in, with iniVation's udev rules? or stream it with dv://HOST:PORT)")
        if self.serial is not None:
            match = [d for d in devices if str(getattr(d, "serialNumber", "")) == self.serial]
            if not match:
                raise InputError(f"no event camera with serial {self.serial!r}; connected cameras: {listed}")
            target = match[0]
        else:
            target = devices[0]
        try:
            cam = dv.io.camera.open(target)
        except (RuntimeError, IndexError) as exc:  # unplugged between discover() and open(), busy, no access
            raise InputError(f"cannot open event camera {_describe(target)} ({_dv_message(exc)}); "
                             f"connected cameras: {listed}") from None
        if not cam.isEventStreamAvailable():
            raise InputError(f"event camera {_describe(target)} has no event stream")
        res = cam.getEventResolution()
        if res is None:
            raise InputError(f"event camera {_describe(target)} reports no event resolution")
        return cam, int(res[0]), int(res[1]), cam.getCameraName()


def open_live(spec: str, topic: str | None = None, strict: bool = False, **kw) -> LiveEventSource:
    """The live source for ``dv://``/``tcp://`` addresses and ``camera``/``camera:SERIAL`` (not yet opened)."""
    s = spec.strip()
    if s.lower().startswith(_NET_SCHEMES):
        return DvNetworkSource(s, topic=topic, strict=strict, **kw)
    if s == "camera" or s.startswith("camera:"):
        return DvCameraSource(s, topic=topic, strict=strict, **kw)
    raise InputError(f"{spec!r}: not a live source (expected dv://HOST:PORT, tcp://HOST:PORT, camera or camera:SERIAL)")


__all__ = ["DEFAULT_HOST", "LiveStats", "LiveEventSource", "DvNetworkSource", "DvCameraSource",
           "is_live_url", "parse_network_url", "parse_camera_spec", "open_live"]
