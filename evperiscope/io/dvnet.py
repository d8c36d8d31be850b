"""The AEDAT4 network stream (DV "Network TCP server", dv-processing ``NetworkWriter``), read and checked by us.

A stream is the IOHeader, a size-prefixed flatbuffer (uint32 size, then the
buffer with file identifier ``IOHE``: compression, data table position and
the ``infoNode`` XML that declares the streams, their type identifiers and
the event resolution), followed by packets: an 8-byte header (int32 stream
id, int32 size) and ``size`` bytes, one size-prefixed flatbuffer (compressed
as the IOHeader says). An ``EventPacket`` (identifier ``EVTS``) holds a
vector of 16-byte structs: int64 timestamp (us), int16 x, int16 y, bool
polarity, 3 bytes padding.

Every size, offset and count is checked against what was read before
anything is allocated or handed to numpy, so a bad peer costs a
:class:`StreamFormatError` (one line), never the process: the header is
capped at :data:`MAX_HEADER_BYTES`, a packet at :data:`MAX_PACKET_BYTES`
(compressed and decompressed), the sensor at :data:`MAX_SENSOR_SIZE`.
:func:`encode_io_header` and :func:`encode_event_packet` write the same
format (loopback tests, ``bench soak``).
"""

from __future__ import annotations

import re
import socket
import struct
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

MAX_HEADER_BYTES = 1 << 20
"""Largest IOHeader accepted (its XML describes a few streams: a few kB)."""
MAX_PACKET_BYTES = 32 << 20
"""Largest packet accepted, compressed or not (2 M events at 16 bytes each)."""
MAX_SENSOR_SIZE = 8192
"""Largest sensor width / height a stream may declare."""

DV_EVENT = np.dtype([("timestamp", "<i8"), ("x", "<i2"), ("y", "<i2"), ("polarity", "i1")], align=True)
"""One element of an EventPacket's vector (16 bytes, the flatbuffer struct layout)."""

_COMPRESSION = {0: "NONE", 1: "LZ4", 2: "LZ4_HIGH", 3: "ZSTD", 4: "ZSTD_HIGH"}


class StreamFormatError(InputError):
    """The peer sent something that is not a well-formed AEDAT4 network stream."""


class StreamStalled(Exception):
    """No complete packet arrived within the stall timeout."""


class StreamClosed(Exception):
    """The peer closed the connection (``partial``: bytes of an unfinished packet that were lost)."""

    def __init__(self, partial: int = 0) -> None:
        super().__init__(partial)
        self.partial = partial


# -- flatbuffer reading, bounds-checked --------------------------------------------------------------------

def _u32(b, pos: int, what: str) -> int:
    if pos < 0 or pos + 4 > len(b):
        raise StreamFormatError(f"{what}: offset {pos} outside the {len(b)}-byte buffer")
    return int.from_bytes(b[pos:pos + 4], "little")


def _field(b, table: int, index: int, what: str) -> int | None:
    """Absolute position of field ``index`` of the table at ``table``, None when absent (its default)."""
    soff = _u32(b, table, what)
    soff = soff - (1 << 32) if soff >= 1 << 31 else soff
    vt = table - soff
    if vt < 0 or vt + 4 > len(b):
        raise StreamFormatError(f"{what}: vtable at {vt} outside the {len(b)}-byte buffer")
    vt_size = int.from_bytes(b[vt:vt + 2], "little")
    if vt_size < 4 or vt_size % 2 or vt + vt_size > len(b):
        raise StreamFormatError(f"{what}: bad vtable size {vt_size}")
    slot = 4 + 2 * index
    if slot + 2 > vt_size:
        return None
    off = int.from_bytes(b[vt + slot:vt + slot + 2], "little")
    return None if off == 0 else table + off


def _root(b, ident: bytes, what: str) -> int:
    """Check the size prefix and identifier of a size-prefixed flatbuffer; return its root table position."""
    if len(b) < 12:
        raise StreamFormatError(f"{what}: {len(b)} bytes, too short for a flatbuffer")
    size = _u32(b, 0, what)
    if size != len(b) - 4:
        raise StreamFormatError(f"{what}: size prefix {size} does not match its {len(b) - 4} bytes")
    if bytes(b[8:12]) != ident:
        raise StreamFormatError(f"{what}: identifier {bytes(b[8:12])!r}, expected {ident!r}")
    return 4 + _u32(b, 4, what)


# -- the IOHeader --------------------------------------------------------------------------------------------

@dataclass
class StreamHeader:
    """What an IOHeader declares: compression, the streams (id -> type identifier) and the event stream."""

    compression: str = "NONE"
    streams: dict[int, str] = field(default_factory=dict)
    event_stream: int | None = None
    width: int = 0
    height: int = 0
    camera: str = ""


def _attr(node, key: str) -> str | None:
    for a in node.iter("attr"):
        if a.get("key") == key:
            return (a.text or "").strip()
    return None


def parse_io_header(b: bytes) -> StreamHeader:
    """The IOHeader (size prefix included) -> :class:`StreamHeader`; StreamFormatError on anything off."""
    what = "stream header"
    table = _root(b, b"IOHE", what)
    out = StreamHeader()
    pos = _field(b, table, 0, what)
    code = 0 if pos is None else _u32(b, pos, what)
    if code not in _COMPRESSION:
        raise StreamFormatError(f"{what}: unknown compression {code}")
    out.compression = _COMPRESSION[code]
    pos = _field(b, table, 2, what)
    if pos is None:
        raise StreamFormatError(f"{what}: no stream description (infoNode)")
    s = pos + _u32(b, pos, what)
    n = _u32(b, s, what)
    if s + 4 + n > len(b):
        raise StreamFormatError(f"{what}: stream description of {n} bytes overruns the header")
    try:
        text = bytes(b[s + 4:s + 4 + n]).decode("utf-8")
    except UnicodeDecodeError:
        raise StreamFormatError(f"{what}: stream description is not UTF-8 text") from None
    if "<!" in text:
        raise StreamFormatError(f"{what}: stream description holds a DTD or entity declaration")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise StreamFormatError(f"{what}: stream description is not valid XML ({exc})") from None
    _read_streams(root, out, what)
    return out


def _read_streams(root, out: StreamHeader, what: str) -> None:
    info = next((nd for nd in root.iter("node") if nd.get("name") == "outInfo"), None)
    if info is None:
        raise StreamFormatError(f"{what}: no outInfo node in the stream description")
    for nd in info.findall("node"):
        name = nd.get("name", "")
        if not re.fullmatch(r"\d{1,9}", name):
            raise StreamFormatError(f"{what}: stream id {name!r} is not a number")
        sid = int(name)
        out.streams[sid] = _attr(nd, "typeIdentifier") or ""
        if out.streams[sid] == "EVTS" and out.event_stream is None:
            out.event_stream = sid
            sub = next((c for c in nd.findall("node") if c.get("name") == "info"), nd)
            out.width, out.height = (_int_attr(sub, k, what) for k in ("sizeX", "sizeY"))
            out.camera = _attr(sub, "source") or ""


def _int_attr(node, key: str, what: str) -> int:
    v = _attr(node, key)
    if v is None or not re.fullmatch(r"\d{1,5}", v) or not 0 < int(v) <= MAX_SENSOR_SIZE:
        raise StreamFormatError(f"{what}: event resolution {key} = {v!r} (expected 1..{MAX_SENSOR_SIZE})")
    return int(v)


# -- packets ---------------------------------------------------------------------------------------------------

def _decompress(b, compression: str) -> bytes:
    what = "packet"
    try:
        if compression.startswith("LZ4"):
            import lz4.frame

            d = lz4.frame.LZ4FrameDecompressor()
            out = d.decompress(bytes(b), max_length=MAX_PACKET_BYTES + 1)
        else:
            import zstandard

            with zstandard.ZstdDecompressor().stream_reader(bytes(b)) as r:
                out = r.read(MAX_PACKET_BYTES + 1)
    except Exception as exc:  # noqa: BLE001 - lz4 / zstd raise their own types on bad bytes
        raise StreamFormatError(f"{what}: cannot decompress ({compression}: {exc})") from None
    if len(out) > MAX_PACKET_BYTES:
        raise StreamFormatError(f"{what}: decompresses to more than {MAX_PACKET_BYTES} bytes")
    return out


def decode_event_packet(b, compression: str = "NONE") -> np.ndarray:
    """An EventPacket's bytes -> its elements as a :data:`DV_EVENT` array (a view when aligned)."""
    if compression != "NONE":
        b = bytearray(_decompress(b, compression))
    what = "event packet"
    table = _root(b, b"EVTS", what)
    pos = _field(b, table, 0, what)
    if pos is None:
        return np.zeros(0, dtype=DV_EVENT)
    v = pos + _u32(b, pos, what)
    n = _u32(b, v, what)
    start = v + 4
    if n > (len(b) - start) // DV_EVENT.itemsize:
        raise StreamFormatError(f"{what}: {n} events overrun its {len(b)} bytes")
    a = np.frombuffer(b, dtype=DV_EVENT, count=n, offset=start)
    return a if a.flags.aligned and a.flags.writeable else a.copy()


# -- the connection ------------------------------------------------------------------------------------------

class DvConnection:
    """One TCP connection to a DV stream: the checked header, then :meth:`read_packet` one at a time.

    The socket polls every ``poll_s`` so a stop request is seen promptly; at
    most one packet (:data:`MAX_PACKET_BYTES`) is buffered.
    """

    def __init__(self, host: str, port: int, timeout_s: float, poll_s: float = 0.1) -> None:
        self.where = f"{host}:{port}"
        self.poll_s = float(poll_s)
        try:
            self.sock = socket.create_connection((host, port), timeout=timeout_s)
        except socket.gaierror:
            raise InputError(f"unknown host {host!r}") from None
        except ConnectionRefusedError:
            raise InputError(f"connection refused (is a DV network server / NetworkWriter running on "
                             f"{self.where}?)") from None
        except TimeoutError:
            raise InputError(f"no answer from {self.where} within {timeout_s:g} s") from None
        except OSError as exc:
            raise InputError(f"cannot connect to {self.where} ({exc.strerror or exc})") from None
        try:
            self.header = self._read_header(timeout_s)
        except BaseException:
            self.close()
            raise

    def _read_header(self, timeout_s: float) -> StreamHeader:
        deadline = time.monotonic() + timeout_s
        stop = lambda: time.monotonic() > deadline  # noqa: E731
        try:
            head = self._read_exact(4, stop)
            size = int.from_bytes(head, "little")
            if not 12 <= size <= MAX_HEADER_BYTES:
                raise StreamFormatError(f"not a DV event stream ({self.where} sent a header size of {size} "
                                        f"bytes; expected 12..{MAX_HEADER_BYTES})")
            body = self._read_exact(size, stop)
        except (StreamClosed, StreamStalled) as exc:
            got = "closed the connection" if isinstance(exc, StreamClosed) else "sent no complete header"
            raise StreamFormatError(f"not a DV event stream ({self.where} {got} within {timeout_s:g} s)") from None
        if body[4:8] != b"IOHE":
            raise StreamFormatError(f"not a DV event stream ({self.where} sent bytes that are not an AEDAT4 "
                                    f"stream header)")
        h = parse_io_header(head + body)
        if h.event_stream is None:
            kinds = ", ".join(sorted({k or "?" for k in h.streams.values()})) or "no streams"
            raise StreamFormatError(f"the DV stream carries {kinds} data, not events")
        return h

    def _read_exact(self, n: int, give_up: Callable[[], bool]) -> bytearray:
        """``n`` bytes; StreamClosed at EOF, StreamStalled once ``give_up()`` says so between polls."""
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        self.sock.settimeout(self.poll_s)
        while got < n:
            try:
                k = self.sock.recv_into(view[got:], n - got)
            except TimeoutError:
                if give_up():
                    raise StreamStalled() from None
                continue
            except (ConnectionResetError, BrokenPipeError):
                k = 0
            if k == 0:
                raise StreamClosed(got)
            got += k
        return buf

    def read_packet(self, give_up: Callable[[], bool]) -> tuple[int, bytearray]:
        """The next packet (stream id, bytes), its header checked; StreamClosed / StreamStalled / StreamFormatError."""
        head = self._read_exact(8, give_up)
        sid, size = struct.unpack("<ii", head)
        if sid not in self.header.streams:
            declared = ", ".join(map(str, sorted(self.header.streams)))
            raise StreamFormatError(f"packet of undeclared stream {sid} (the header declares {declared})")
        if not 12 <= size <= MAX_PACKET_BYTES:
            raise StreamFormatError(f"packet size {size} bytes (expected 12..{MAX_PACKET_BYTES})")
        try:
            return sid, self._read_exact(size, give_up)
        except StreamClosed as exc:
            raise StreamClosed(8 + exc.partial) from None

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


# -- writing (loopback tests, bench soak) ----------------------------------------------------------------------

def _info_xml(width: int, height: int, camera: str, stream_id: int = 0) -> bytes:
    attr = '<attr key="{}" type="{}">{}</attr>'.format
    return ('<dv version="2.0"><node name="outInfo" path="/outInfo/">'
            f'<node name="{stream_id}" path="/outInfo/{stream_id}/">'
            + attr("compression", "string", "NONE") + attr("originalModuleName", "string", "evperiscope")
            + attr("originalOutputName", "string", "events") + attr("typeIdentifier", "string", "EVTS")
            + f'<node name="info" path="/outInfo/{stream_id}/info/">'
            + attr("sizeX", "int", int(width)) + attr("sizeY", "int", int(height)) + attr("source", "string", camera)
            + '</node></node></node></dv>\n').encode()


def encode_io_header(width: int, height: int, camera: str = "", stream_id: int = 0,
                     compression: str = "NONE") -> bytes:
    """An IOHeader declaring one event stream (size prefix included)."""
    code = {v: k for k, v in _COMPRESSION.items()}[compression]
    xml = _info_xml(width, height, camera, stream_id)
    # from byte 4: root offset (table at 24), "IOHE", vtable (12..22) + 2 pad, table (24..48): soffset,
    # compression, infoNode offset, 4 pad, int64 data table position; then the string (length, text, NUL)
    body = struct.pack("<I", 20) + b"IOHE" + struct.pack("<HHHHH", 10, 24, 4, 16, 8) + b"\0\0"
    body += struct.pack("<iII", 12, code, 48 - 32) + b"\0" * 4 + struct.pack("<q", -1)
    body += struct.pack("<I", len(xml)) + xml + b"\0"
    body += b"\0" * (-(len(body) + 4) % 8)
    return struct.pack("<I", len(body)) + body


def encode_event_packet(ev: np.ndarray, stream_id: int = 0, compression: str = "NONE") -> bytes:
    """An EventPacket of ``ev`` (EVENT_DTYPE or DV_EVENT fields) with its 8-byte packet header."""
    n = ev.shape[0]
    a = np.zeros(n, dtype=DV_EVENT)
    a["timestamp"] = ev["t"] if "t" in ev.dtype.names else ev["timestamp"]
    a["x"], a["y"] = ev["x"], ev["y"]
    a["polarity"] = (ev["p"] if "p" in ev.dtype.names else ev["polarity"]) > 0
    # [size][root=16]["EVTS"][pad 2][vtable 6,8,4][table: soffset=6, elements off=4][len][structs]
    head = struct.pack("<I", 16) + b"EVTS" + b"\0\0" + struct.pack("<HHH", 6, 8, 4)
    head += struct.pack("<iII", 6, 4, n)
    body = head + a.tobytes()
    pkt = struct.pack("<I", len(body)) + body
    if compression.startswith("LZ4"):
        import lz4.frame

        pkt = lz4.frame.compress(pkt)
    elif compression.startswith("ZSTD"):
        import zstandard

        pkt = zstandard.ZstdCompressor().compress(pkt)
    return struct.pack("<ii", stream_id, len(pkt)) + pkt


__all__ = ["MAX_HEADER_BYTES", "MAX_PACKET_BYTES", "MAX_SENSOR_SIZE", "DV_EVENT", "StreamFormatError",
           "StreamStalled", "StreamClosed", "StreamHeader", "parse_io_header", "decode_event_packet",
           "DvConnection", "encode_io_header", "encode_event_packet"]
