"""Live event sources: a DV network stream or a connected event camera.

Two :class:`~evperiscope.io.source.EventSource` subclasses make the pipeline
run on events as they happen:

* :class:`DvNetworkSource` (``dv://HOST:PORT`` or ``tcp://HOST:PORT``): a
  client of an AEDAT4 event stream served by ``dv_processing.io.NetworkWriter``
  or by DV's "Network TCP server" output module, read and checked by
  :mod:`.dvnet` (a malformed stream costs one clear line, never the process).
  The sensor size comes from the stream's resolution.
* :class:`DvCameraSource` (``camera`` or ``camera:SERIAL``): an iniVation
  camera on USB through ``dv_processing.io.camera.open``.

A reader thread reads the socket (or polls the camera's dv-processing input)
and appends each packet, converted to ``EVENT_DTYPE`` and with out-of-sensor
events and timestamps far from their packet's median dropped and counted, to a
bounded queue. ``chunks()``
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
disconnects, stalls (no complete packet for ``stall_timeout_s``) or breaks the
stream format / the camera goes away (a :class:`DataWarning` says so, as that
was not asked for; ``strict=True`` makes it an :class:`InputError`). Every
packet that arrived complete before the end is delivered. A network source
with ``reconnect=True`` connects again instead of ending (after a warning).
"""

from __future__ import annotations

import threading
import time

from ..errors import InputError
from .dvnet import DvConnection, StreamClosed, StreamFormatError, StreamStalled, decode_event_packet
from .live_base import LiveEventSource, _dv_message

DEFAULT_HOST = "127.0.0.1"
"""Host used when a ``dv://`` / ``tcp://`` address names only a port."""

_NET_SCHEMES = ("dv://", "tcp://")


def _dv():
    import dv_processing as dv

    return dv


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

class DvNetworkSource(LiveEventSource):
    """Events from a dv-processing ``NetworkWriter`` / DV "Network TCP server" (``dv://HOST:PORT``).

    ``stall_timeout_s``: no complete packet for this long ends the stream (a
    warning says so); ``reconnect=True``: a stall, a disconnect or a broken
    stream format connects again (retrying every second) instead of ending.
    """

    format = "dv-network"
    peer_gone = "the writer disconnected"

    def __init__(self, url: str, topic: str | None = None, strict: bool = False,
                 connect_timeout_s: float = 3.0, stall_timeout_s: float = 10.0, reconnect: bool = False,
                 **kw) -> None:
        super().__init__(url, topic=topic, strict=strict, **kw)
        self.host, self.port = parse_network_url(self.url)
        self.connect_timeout_s = float(connect_timeout_s)
        if not 0 < float(stall_timeout_s) < float("inf"):
            raise InputError(f"stall timeout must be a positive number of seconds, got {stall_timeout_s}")
        self.stall_timeout_s = float(stall_timeout_s)
        self.reconnect = bool(reconnect)

    def _dial(self) -> DvConnection:
        try:
            return DvConnection(self.host, self.port, self.connect_timeout_s)
        except InputError as exc:
            raise InputError(f"{self.url}: {exc}") from None

    def _connect(self):
        conn = self._dial()
        h = conn.header
        return conn, h.width, h.height, h.camera

    def _reader_loop(self, conn: DvConnection, stop: threading.Event) -> None:
        reason = None
        try:
            while True:
                try:
                    reason = self._read_connection(conn, stop)
                finally:
                    conn.close()
                if stop.is_set() or not self.reconnect or reason is None:
                    break
                why = "the writer disconnected" if reason == "disconnected" else reason.split(": ", 1)[1]
                self._notice(f"{self.url}: {why}; reconnecting", stop)
                conn, reason = self._redial(stop)
                if conn is None:
                    break
        except Exception as exc:  # noqa: BLE001 - never die silently: the consumer is told why
            reason = f"error: {exc.__class__.__name__}: {exc}"
        finally:
            self._reader_done(stop, reason)

    def _redial(self, stop: threading.Event):
        """A new connection to the same stream (None and a reason when it changed or on stop)."""
        while not stop.wait(1.0):
            try:
                conn = self._dial()
            except InputError:
                continue
            h = conn.header
            if (h.width, h.height) != (self.width, self.height):
                conn.close()
                return None, f"error: the stream came back as {h.width}x{h.height}, not {self.width}x{self.height}"
            self._notice(f"{self.url}: reconnected", stop)
            return conn, None
        return None, None

    def _read_connection(self, conn: DvConnection, stop: threading.Event) -> str | None:
        """Read packets until the connection ends; the reason (None: stopped on request)."""
        last = time.monotonic()

        def give_up() -> bool:
            return stop.is_set() or time.monotonic() - last > self.stall_timeout_s

        h = conn.header
        while True:
            try:
                sid, buf = conn.read_packet(give_up)
            except StreamStalled:
                return None if stop.is_set() else f"stalled: no complete packet for {self.stall_timeout_s:g} s"
            except StreamClosed as exc:
                if exc.partial:
                    self._notice(f"{self.url}: the writer disconnected in the middle of a packet ({exc.partial} "
                                 f"bytes of it lost)", stop)
                return "disconnected"
            except StreamFormatError as exc:
                return f"error: {exc}"
            except OSError as exc:
                return f"error: {exc.strerror or exc}"
            last = time.monotonic()
            if sid != h.event_stream:
                continue
            try:
                a = decode_event_packet(buf, h.compression)
            except StreamFormatError as exc:
                with self._cond:
                    self.stats.packets_corrupt += 1
                    self.stats.corrupt_reason = self.stats.corrupt_reason or str(exc)
                continue
            self._push(a, stop)


def _describe(dev) -> str:
    model = str(getattr(dev, "cameraModel", "") or "").strip()
    serial = str(getattr(dev, "serialNumber", "") or "").strip()
    return f"{model} {serial}".strip() or "unnamed device"


class DvCameraSource(LiveEventSource):
    """Events from an iniVation camera on USB (``camera`` = the first found, ``camera:SERIAL``)."""

    format = "dv-camera"
    peer_gone = "the camera stopped"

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


__all__ = ["DEFAULT_HOST", "DvNetworkSource", "DvCameraSource",
           "is_live_url", "parse_network_url", "parse_camera_spec", "open_live"]
