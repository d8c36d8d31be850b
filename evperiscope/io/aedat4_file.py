"""AEDAT4 file framing and packet decoding, every offset and size checked.

An AEDAT 4.0 file is the version line ``#!AER-DAT4.0\\r\\n``, an int32 size and that many bytes of
``IOHeader`` flatbuffer (compression, dataTablePosition, the infoNode XML naming each stream), then
packets, each an 8-byte header (int32 stream id, int32 size) and ``size`` bytes: one compressed,
size-prefixed flatbuffer (``EVTS`` events, ``IMUS`` IMU samples, ``TRIG`` triggers, ``FRME`` frames).
The ``FileDataTable`` (one row per packet) sits at dataTablePosition, compressed like the packets.

Everything here reads through bounds-checked helpers, so a damaged file costs a :class:`Corrupt`
(the caller stops there, keeping what it read before) or an :class:`~evperiscope.errors.InputError`
(nothing usable), never a hang, a crash or an allocation beyond the caps below.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

MAGIC = b"#!AER-DAT4.0\r\n"
MAX_HEADER_BYTES = 16 << 20  # IOHeader flatbuffer (infoNode XML included)
MAX_PACKET_BYTES = 64 << 20  # one packet as stored (compressed)
MAX_DECODED_BYTES = 64 << 20  # one packet, decompressed (4 Mi events)
MAX_TABLE_BYTES = 256 << 20  # the data table, as stored and decompressed
MAX_SENSOR = 8192  # largest sensor side accepted from the infoNode
MAX_GAP_US = 600_000_000  # longest time step between two events of a stream (a flipped high time byte)
COMPRESSIONS = {0: "none", 1: "LZ4", 2: "LZ4 high", 3: "Zstd", 4: "Zstd high"}

# one EventPacket element (flatbuffer struct Event: int64 timestamp, int16 x, int16 y, bool polarity, pad 3)
EVENT_STRUCT = np.dtype([("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "u1"), ("_pad", "V3")])
# FileDataTable rows: stream id, packet byte offset and size, element count, first / last timestamp (us)
TABLE_DTYPE = np.dtype([("stream", "<i4"), ("offset", "<i8"), ("size", "<i4"), ("n", "<i8"),
                        ("t0", "<i8"), ("t1", "<i8")])


class Corrupt(ValueError):
    """A packet, flatbuffer or table that does not hold together (the message says what and where)."""


@dataclass
class Stream:
    """One stream of the infoNode: id, name (originalOutputName), type identifier, sensor size, source."""

    id: int
    name: str
    type: str
    width: int | None = None
    height: int | None = None
    source: str = ""


@dataclass
class Header:
    """The checked IOHeader: file size, compression code, data table position (-1: none), streams."""

    size: int
    compression: int
    table_pos: int
    data_start: int  # first packet header
    data_end: int  # where packets stop: the data table when one starts there, else the end of file
    streams: dict[int, Stream] = field(default_factory=dict)
    fb: bytes = b""

    def by_name(self) -> dict[str, Stream]:
        return {s.name: s for s in self.streams.values()}


# ------------------------------------------------------------------ bounds-checked flatbuffer access

def _u(fmt: str, buf: bytes, at: int):
    if at < 0 or at + struct.calcsize(fmt) > len(buf):
        raise Corrupt(f"flatbuffer offset {at} outside its {len(buf)} bytes")
    return struct.unpack_from(fmt, buf, at)


def fb_field(buf: bytes, table: int, index: int) -> int | None:
    """Absolute byte offset of field ``index`` of the flatbuffer table at ``table``; None when absent."""
    vt = table - _u("<i", buf, table)[0]
    vsize = _u("<H", buf, vt)[0]
    if 4 + 2 * index + 2 > vsize:
        return None
    off = _u("<H", buf, vt + 4 + 2 * index)[0]
    return table + off if off else None


def fb_vector(buf: bytes, table: int, index: int, elem_size: int) -> tuple[int, int]:
    """(byte offset of the first element, element count) of vector field ``index``; (0, 0) when absent."""
    at = fb_field(buf, table, index)
    if at is None:
        return 0, 0
    at += _u("<I", buf, at)[0]
    n = _u("<I", buf, at)[0]
    if at + 4 + n * elem_size > len(buf):
        raise Corrupt(f"flatbuffer vector of {n} elements outside its {len(buf)} bytes")
    return at + 4, n


def _root(buf: bytes) -> int:
    return _u("<I", buf, 0)[0]


# ------------------------------------------------------------------ header

_LZ4_MAGIC = b"\x04\x22\x4d\x18"
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def _table_pos(fb: bytes) -> int:
    """The IOHeader's dataTablePosition (-1 when absent or unreadable)."""
    try:
        at = fb_field(fb, _root(fb), 1)
        return _u("<q", fb, at)[0] if at else -1
    except Corrupt:
        return -1


def read_header(path: Path) -> Header:
    """The checked IOHeader of ``path``; one clear InputError for a file that is not AEDAT4 or whose
    header is cut off, corrupt, names an unknown compression or an impossible sensor size."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(18)
            if not head.startswith(MAGIC):
                raise InputError(f"{path}: not an AEDAT4 file (no '#!AER-DAT4.0' version line)")
            if len(head) < 18:
                raise InputError(f"{path}: truncated AEDAT4 file (header cut off)")
            n = struct.unpack_from("<i", head, 14)[0]
            if n <= 0 or n > MAX_HEADER_BYTES or 18 + n > size:
                raise InputError(f"{path}: truncated or corrupt AEDAT4 file (header of {n} bytes, file of {size})")
            fb = fh.read(n)
            table_head = b""
            if 18 + n <= _table_pos(fb) < size:
                fh.seek(_table_pos(fb))
                table_head = fh.read(12)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    try:  # IOHeader: field 0 compression (int32), 1 dataTablePosition (int64), 2 infoNode (string)
        root = _root(fb)
        comp_at, pos_at = fb_field(fb, root, 0), fb_field(fb, root, 1)
        comp = _u("<i", fb, comp_at)[0] if comp_at else 0
        pos = _u("<q", fb, pos_at)[0] if pos_at else -1
        at, n_text = fb_vector(fb, root, 2, 1)
        text = fb[at:at + n_text]
    except Corrupt as exc:
        raise InputError(f"{path}: corrupt AEDAT4 header ({exc})") from None
    if comp not in COMPRESSIONS:
        raise InputError(f"{path}: corrupt AEDAT4 header (unknown compression code {comp})")
    # packets end where a table starts (its compression's magic bytes, or the FTAB identifier): a
    # damaged dataTablePosition pointing anywhere else does not cut the packets short
    magic = {0: (8, b"FTAB"), 1: (0, _LZ4_MAGIC), 2: (0, _LZ4_MAGIC), 3: (0, _ZSTD_MAGIC), 4: (0, _ZSTD_MAGIC)}[comp]
    end = pos if table_head[magic[0]:magic[0] + 4] == magic[1] else size
    hdr = Header(size=size, compression=comp, table_pos=pos, data_start=18 + n, data_end=end, fb=fb)
    hdr.streams = _parse_streams(path, text)
    return hdr


def _parse_streams(path: Path, text: bytes) -> dict[int, Stream]:
    """Stream id -> :class:`Stream`, from the infoNode XML (``outInfo/<id>`` nodes)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text.decode("utf-8"))
    except (UnicodeError, ET.ParseError) as exc:
        raise InputError(f"{path}: corrupt AEDAT4 header (stream description: {exc})") from None
    streams: dict[int, Stream] = {}
    for node in root.iter("node"):
        name = node.find("attr[@key='originalOutputName']")
        nid = node.get("name", "")
        if name is None or not nid.isdigit() or len(nid) > 9:
            continue
        s = Stream(int(nid), name.text or "", (node.findtext("attr[@key='typeIdentifier']") or "").strip())
        info = node.find("node[@name='info']")
        if info is not None:
            s.source = (info.findtext("attr[@key='source']") or "").strip()
            sx, sy = info.findtext("attr[@key='sizeX']"), info.findtext("attr[@key='sizeY']")
            if sx is not None and sy is not None:
                s.width, s.height = _side(path, s.name, sx), _side(path, s.name, sy)
        streams[s.id] = s
    return streams


def _side(path: Path, stream: str, text: str) -> int:
    try:
        v = int(text.strip())
    except ValueError:
        raise InputError(f"{path}: corrupt AEDAT4 header (stream {stream!r}: sensor size {text.strip()!r})") from None
    if not 1 <= v <= MAX_SENSOR:
        raise InputError(f"{path}: stream {stream!r} has a sensor size of {v} px (accepted: 1..{MAX_SENSOR})")
    return v


# ------------------------------------------------------------------ packets

def iter_packets(path: Path, hdr: Header, wanted: set[int], problems: list[str]) -> Iterator[tuple[int, int, bytes]]:
    """(stream id, byte offset, payload) of every packet of a stream in ``wanted``, in file order.

    Every packet header is checked: a stream id the infoNode names, a size in 1..MAX_PACKET_BYTES that
    stays before the data table (or the end of file). At the first bad one the walk stops and the reason
    is appended to ``problems``; so is a data table position past the end of file (a cut-off recording).
    """
    end = hdr.data_end
    at = hdr.data_start
    with open(path, "rb") as fh:
        fh.seek(at)
        while at < end:
            if end - at < 8:
                problems.append(f"a packet header cut off at byte {at}")
                return
            sid, n = struct.unpack("<ii", fh.read(8))
            if sid not in hdr.streams:
                problems.append(f"unknown stream id {sid} at byte {at}")
                return
            if n <= 0 or n > MAX_PACKET_BYTES:
                problems.append(f"a packet size of {n} bytes at byte {at}")
                return
            if at + 8 + n > end:
                problems.append(f"a packet cut off at byte {at}" if end == hdr.size
                                else f"a packet at byte {at} running into the data table")
                return
            if sid in wanted:
                data = fh.read(n)
                if len(data) < n:
                    problems.append(f"a packet cut off at byte {at}")
                    return
                yield sid, at, data
            else:
                fh.seek(n, 1)
            at += 8 + n
    if hdr.table_pos >= hdr.size:
        problems.append(f"the data table (at byte {hdr.table_pos}) is missing: the file ends at byte {hdr.size}")


def decompress(data: bytes, compression: int, limit: int = MAX_DECODED_BYTES) -> bytes:
    """Undo the IOHeader's compression, refusing more than ``limit`` bytes of output (Corrupt)."""
    if compression == 0:
        return data
    if compression in (1, 2):
        import lz4.frame

        # output in pieces growing geometrically from a few times the input: no buffer of ``limit``
        # bytes for a small packet, few calls for a large one
        d = lz4.frame.LZ4FrameDecompressor()
        pieces, total, step, feed = [], 0, min(limit, 4 * len(data) + (64 << 10)), data
        try:
            while True:
                pieces.append(d.decompress(feed, max_length=step))
                feed, total = b"", total + len(pieces[-1])
                if d.eof or d.needs_input or total >= limit:
                    break
                step = min(limit - total, total)
        except RuntimeError as exc:
            raise Corrupt(f"LZ4 data does not decompress ({str(exc).rsplit(': ', 1)[-1]})") from None
        if not d.eof:
            raise Corrupt(f"LZ4 data cut off or over {limit >> 20} MiB decoded")
        return pieces[0] if len(pieces) == 1 else b"".join(pieces)
    import io

    import zstandard

    try:
        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=False) as r:
            out = r.read(limit + 1)
    except zstandard.ZstdError as exc:
        raise Corrupt(f"Zstd data does not decompress ({str(exc).rsplit(': ', 1)[-1]})") from None
    if len(out) > limit:
        raise Corrupt(f"Zstd data over {limit >> 20} MiB decoded")
    return out


def _packet_root(buf: bytes, ident: bytes) -> tuple[bytes, int]:
    """The flatbuffer inside a size-prefixed packet payload and its root table offset."""
    n = _u("<I", buf, 0)[0]
    if n + 4 > len(buf) or n < 8:
        raise Corrupt(f"size prefix of {n} bytes in a payload of {len(buf)}")
    fb = memoryview(buf)[4:4 + n]
    if fb[4:8] != ident:
        raise Corrupt(f"payload identifier {bytes(fb[4:8])!r}, expected {ident!r}")
    return fb, _root(fb)


def decode_events(payload: bytes, compression: int) -> np.ndarray:
    """The elements of one EventPacket as an :data:`EVENT_STRUCT` array (a view of the decoded bytes)."""
    fb, root = _packet_root(decompress(payload, compression), b"EVTS")
    at, n = fb_vector(fb, root, 0, EVENT_STRUCT.itemsize)
    return np.frombuffer(fb, dtype=EVENT_STRUCT, count=n, offset=at) if n else np.zeros(0, EVENT_STRUCT)


class TimeStep(Corrupt):
    """A packet whose first event does not follow the previous packet's last one: either is damaged."""


def check_times(t: np.ndarray, prev_us: int | None, back_us: int) -> None:
    """Corrupt unless the timestamps ``t`` of one event packet are sorted (dv's event stores always
    are) without a step over :data:`MAX_GAP_US` (a damaged time field, not a pause of the camera);
    :class:`TimeStep` unless its first event lies within ``back_us`` before .. MAX_GAP_US after
    ``prev_us``, the last event of the packet before (a flipped time field in either packet)."""
    if t.shape[0] > 1:
        d = np.diff(t)
        if int(d.min()) < 0:
            raise Corrupt("events out of time order inside the packet")
        if int(t[-1]) - int(t[0]) > MAX_GAP_US and int(d.max()) > MAX_GAP_US:
            raise Corrupt(f"a time jump of {int(d.max()) / 1e6:.0f} s inside the packet")
    if prev_us is not None and not -back_us <= int(t[0]) - prev_us <= MAX_GAP_US:
        raise TimeStep(f"its first event {(int(t[0]) - prev_us) / 1e6:+.3f} s from the last one before it")


_IDENT = {"IMUS": b"IMUS", "TRIG": b"TRIG", "EVTS": b"EVTS"}


def count_elements(payload: bytes, compression: int, kind: str) -> int:
    """Element count of one packet of type ``kind`` (``EVTS``, ``IMUS``, ``TRIG``)."""
    fb, root = _packet_root(decompress(payload, compression), _IDENT[kind])
    return fb_vector(fb, root, 0, 16 if kind == "EVTS" else 4)[1]


# ------------------------------------------------------------------ data table

def read_data_table(path: Path, hdr: Header) -> np.ndarray | None:
    """The file's FileDataTable (one :data:`TABLE_DTYPE` row per packet), or None when it has none.

    A size-prefixed flatbuffer ``FTAB``: a vector of FileDataDefinition tables (ByteOffset,
    PacketHeader {StreamID, Size}, NumElements, TimestampStart, TimestampEnd). None for
    ``dataTablePosition`` -1, a table outside the file, one that does not parse or whose rows do not
    describe packets of this file (unknown streams, offsets out of order or outside the packet area).
    """
    pos = hdr.table_pos
    if pos < hdr.data_start or pos >= hdr.size or hdr.size - pos > MAX_TABLE_BYTES:
        return None
    try:
        with open(path, "rb") as fh:
            fh.seek(pos)
            buf = decompress(fh.read(hdr.size - pos), hdr.compression, MAX_TABLE_BYTES)
        fb, root = _packet_root(buf, b"FTAB")
        vec, count = fb_vector(fb, root, 0, 4)
        rows = np.zeros(count, dtype=TABLE_DTYPE)
        for i in range(count):
            at = vec + 4 * i
            tab = at + _u("<I", fb, at)[0]
            vals = []
            for field_i, fmt in ((0, "<q"), (1, "<ii"), (2, "<q"), (3, "<q"), (4, "<q")):
                f = fb_field(fb, tab, field_i)
                vals.append(_u(fmt, fb, f) if f is not None else (0,) * len(fmt[1:]))
            rows[i] = (vals[1][0], vals[0][0], vals[1][1], vals[2][0], vals[3][0], vals[4][0])
    except (OSError, Corrupt):
        return None
    return rows if _table_ok(rows, hdr) else None


def _table_ok(rows: np.ndarray, hdr: Header) -> bool:
    """Rows that can describe this file's packets: known streams, sizes within the packet cap,
    offsets increasing and inside the packet area, no overlap, counts >= 0, TimestampStart <= End,
    and event packets whose times follow the rule of :func:`check_times`."""
    if rows.shape[0] == 0:
        return True
    off, size = rows["offset"], rows["size"].astype(np.int64)
    if not (np.isin(rows["stream"], np.fromiter(hdr.streams, dtype=np.int64)).all()
            and (size > 0).all() and (size <= MAX_PACKET_BYTES).all()
            and off[0] >= hdr.data_start + 8 and off[-1] + size[-1] <= hdr.table_pos
            and (off[1:] >= off[:-1] + size[:-1] + 8).all()
            and (rows["n"] >= 0).all() and (rows["t0"] <= rows["t1"]).all()):
        return False
    for sid, s in hdr.streams.items():
        ev = rows[rows["stream"] == sid]
        if s.type == "EVTS" and ev.shape[0] and not (
                (ev["t1"] - ev["t0"] <= np.maximum(ev["n"] - 1, 0) * MAX_GAP_US).all()
                and (np.abs(ev["t0"][1:] - ev["t1"][:-1]) <= MAX_GAP_US).all()):
            return False
    return True
