"""Vectorized CDR (ROS 2 serialization) of event messages, over the raw bytes.

The event messages are too dense for generic per-field deserialisation
(several microseconds per event). Their layout is fixed, so strided numpy
views over the raw bytes encode them, and one compiled numba pass (or the same
numpy views) decodes them: no per-event Python either way.

CDR (little-endian, XCDR1 as ROS 2 uses) starts with a 4-byte encapsulation
header; alignment of every primitive is relative to the byte after it.
``EventArray`` (dv_ros2_msgs, dvs_msgs, prophesee_event_msgs)::

    Header: int32 sec, uint32 nanosec, string frame_id (uint32 length incl. NUL, bytes, NUL)
    uint32 height, uint32 width (aligned 4)
    uint32 n, then n Event {uint16 x, uint16 y, int32 sec, uint32 nanosec, bool polarity}

The sequence starts 4-aligned, so event 0 takes 13 bytes (+1 pad before the
next uint16); every later event starts 2 mod 4 and carries 2 pad bytes before
``sec``: a 16-byte stride, ``x, y, pad2, sec, nanosec, polarity, pad1``. The
last event has no trailing pad. Checked byte for byte against rosbags'
serializer (tests/test_io_ros2_cdr.py).

``EventPacket`` (event_camera_msgs)::

    Header, uint32 height, uint32 width, uint64 seq (aligned 8), uint64 time_base,
    string encoding, bool is_bigendian, uint8[] events
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..errors import InputError
from ..events import EVENT_DTYPE

CDR_LE = b"\x00\x01\x00\x00"
_U32 = np.dtype("<u4")

# field offsets inside an Event that starts 2 mod 4 (every event but the first)
_REST_FIELDS = (("x", "<u2", 0), ("y", "<u2", 2), ("sec", "<i4", 6), ("nsec", "<u4", 10), ("p", "u1", 14))
_FIRST_FIELDS = (("x", "<u2", 0), ("y", "<u2", 2), ("sec", "<i4", 4), ("nsec", "<u4", 8), ("p", "u1", 12))
_STRIDE = 16
_FIRST_SIZE = 14  # 13 bytes + 1 pad (when another event follows)


@dataclass
class Header:
    stamp_ns: int
    frame_id: str

    @property
    def stamp_us(self) -> int:
        return self.stamp_ns // 1000


@dataclass
class EventPacketMsg:
    header: Header
    height: int
    width: int
    seq: int
    time_base: int
    encoding: str
    is_bigendian: bool
    events: memoryview  # the encoded payload (a view, not a copy)


def _check_le(buf) -> None:
    if len(buf) < 4 or bytes(buf[:4]) != CDR_LE:
        head = bytes(buf[:4]).hex() if len(buf) >= 4 else "short"
        raise InputError(f"unsupported CDR encapsulation {head} (expected little-endian CDR 00010000)")


def _u32(buf, pos: int) -> int:
    if pos + 4 > len(buf):
        raise InputError("CDR message is truncated")
    return int.from_bytes(buf[pos:pos + 4], "little")


def _align(rel: int, n: int) -> int:
    return (rel + n - 1) // n * n


def _string(buf, rel: int) -> tuple[str, int]:
    """Read a CDR string at relative offset ``rel`` (aligned); returns (text, rel after)."""
    rel = _align(rel, 4)
    n = _u32(buf, 4 + rel)
    start = 4 + rel + 4
    if start + n > len(buf):
        raise InputError("CDR message is truncated (string)")
    raw = bytes(buf[start:start + max(n - 1, 0)])
    return raw.decode("utf-8", errors="replace"), rel + 4 + n


def parse_header(buf) -> tuple[Header, int]:
    """std_msgs/Header at the start of a message; returns (header, relative offset after it)."""
    _check_le(buf)
    if len(buf) < 16:
        raise InputError("CDR message is truncated (header)")
    sec = int.from_bytes(buf[4:8], "little", signed=True)
    nsec = int.from_bytes(buf[8:12], "little")
    frame_id, rel = _string(buf, 8)
    return Header(sec * 1_000_000_000 + nsec, frame_id), rel


_HDR = struct.Struct("<iII")  # stamp sec, stamp nanosec, frame_id length (after the encapsulation)
_SIZES = struct.Struct("<III")  # height, width, number of events
_EVENT = struct.Struct("<HHiIB")  # one event that starts 4-aligned (the first)
_EVENT_REST = struct.Struct("<HHxxiIB")  # one event that starts 2 mod 4 (every later one)
_REST_DTYPE = np.dtype({"names": [f[0] for f in _REST_FIELDS], "formats": [f[1] for f in _REST_FIELDS],
                        "offsets": [f[2] for f in _REST_FIELDS], "itemsize": _STRIDE})


def _event_array_layout(buf) -> tuple[int, int, int, int, int, int]:
    """(stamp_ns, frame_id length, height, width, n, absolute offset of the first event)."""
    size = len(buf)
    if size < 16 or buf[0:4] != CDR_LE:
        _check_le(buf)
        raise InputError("CDR message is truncated (header)")
    sec, nsec, slen = _HDR.unpack_from(buf, 4)
    rel = (12 + slen + 3) & ~3
    if 4 + rel + 12 > size:
        raise InputError("EventArray message is truncated")
    height, width, n = _SIZES.unpack_from(buf, 4 + rel)
    start = 4 + rel + 12
    need = start + (0 if n == 0 else 13 + (n - 1) * _STRIDE)
    if need > size:
        raise InputError(f"EventArray message is truncated ({size} bytes, {n} events need {need})")
    return sec * 1_000_000_000 + nsec, slen, height, width, n, start


def event_array_count(buf) -> int:
    """Number of events in a CDR ``EventArray`` (reads the header only)."""
    return _event_array_layout(buf)[4]


def decode_event_array(buf, out: np.ndarray | None = None, engine: str = "numba") -> tuple[np.ndarray, int, int, Header]:
    """Decode a CDR ``EventArray`` into ``(events EVENT_DTYPE, width, height, header)``.

    No per-event Python: ``engine="numba"`` (default) runs one compiled pass
    over the bytes; ``engine="numpy"`` uses one strided numpy view (same
    result, a few numpy calls per message, slower on small messages).
    Times are ``sec * 1e6 + nanosec // 1000`` microseconds. ``out`` (an
    EVENT_DTYPE array of at least :func:`event_array_count` events) is filled
    instead of a new array; the returned events are then a view of it.
    """
    return _decode_event_array(buf, _event_array_layout(buf), out, engine)


@njit(cache=True, nogil=True)
def _decode_kernel(raw, start, n, out):  # pragma: no cover - compiled
    for k in range(n):
        if k == 0:
            o = start
            so = o + 4
        else:
            o = start + _FIRST_SIZE + _STRIDE * (k - 1)
            so = o + 6
        sec = (np.int64(raw[so]) | (np.int64(raw[so + 1]) << 8) | (np.int64(raw[so + 2]) << 16)
               | (np.int64(raw[so + 3]) << 24))
        if sec >= 2147483648:
            sec -= 4294967296
        ns = (np.int64(raw[so + 4]) | (np.int64(raw[so + 5]) << 8) | (np.int64(raw[so + 6]) << 16)
              | (np.int64(raw[so + 7]) << 24))
        out[k]["x"] = raw[o] | (np.uint16(raw[o + 1]) << 8)
        out[k]["y"] = raw[o + 2] | (np.uint16(raw[o + 3]) << 8)
        out[k]["t"] = sec * 1000000 + ns // 1000
        out[k]["p"] = 1 if raw[so + 8] != 0 else 0


# EVENT_DTYPE is packed little-endian x u2 @0, y u2 @2, t i8 @4, p i1 @12: the clipping kernel writes its bytes
_PACKED = (EVENT_DTYPE.itemsize == 13 and np.little_endian
           and [EVENT_DTYPE.fields[k][1] for k in ("x", "y", "t", "p")] == [0, 2, 4, 12])
_NO_LIMIT = 1 << 16  # width / height that clip nothing (uint16 pixels)


@njit(cache=True, nogil=True)
def _decode_clip_kernel(raw, start, n, out, pos, width, height):  # pragma: no cover - compiled
    """Decode ``n`` events at ``raw[start:]`` into the packed EVENT_DTYPE bytes ``out`` from event ``pos`` on.

    Events outside ``width x height`` are skipped. Returns (written, outside, sorted, first t, last t) of
    the written events (sorted: their times never decrease).
    """
    w = 0
    oob = 0
    in_order = True
    first = np.int64(0)
    last = np.int64(0)
    for k in range(n):
        if k == 0:
            o = start
            so = o + 4
        else:
            o = start + _FIRST_SIZE + _STRIDE * (k - 1)
            so = o + 6
        x = np.uint32(raw[o]) | (np.uint32(raw[o + 1]) << 8)
        y = np.uint32(raw[o + 2]) | (np.uint32(raw[o + 3]) << 8)
        if x >= width or y >= height:
            oob += 1
            continue
        sec = np.int64(np.int32(np.uint32(raw[so]) | (np.uint32(raw[so + 1]) << 8) | (np.uint32(raw[so + 2]) << 16)
                                | (np.uint32(raw[so + 3]) << 24)))
        ns = np.int64(np.uint32(raw[so + 4]) | (np.uint32(raw[so + 5]) << 8) | (np.uint32(raw[so + 6]) << 16)
                      | (np.uint32(raw[so + 7]) << 24))
        t = sec * 1000000 + ns // 1000
        if w == 0:
            first = t
        elif t < last:
            in_order = False
        last = t
        d = (pos + w) * 13
        out[d] = raw[o]
        out[d + 1] = raw[o + 1]
        out[d + 2] = raw[o + 2]
        out[d + 3] = raw[o + 3]
        for b in range(8):
            out[d + 4 + b] = np.uint8((t >> (8 * b)) & 0xFF)
        out[d + 12] = 1 if raw[so + 8] != 0 else 0
        w += 1
    return w, oob, in_order, first, last


def decode_event_array_clipped(buf, layout, out: np.ndarray, pos: int, width: int | None, height: int | None,
                               out_bytes: np.ndarray | None = None) -> tuple[int, int, bool, int, int]:
    """Decode an EventArray (``layout`` from :func:`_event_array_layout`) into ``out[pos:]``, dropping
    events outside ``width x height`` (None: keep all) in the same compiled pass.

    Returns ``(written, outside, sorted, first_t, last_t)``: events written, events dropped, whether the
    written times never decrease, and the first / last written time (0 when none). ``out`` must hold
    ``pos + layout[4]`` events; ``out_bytes`` is ``out.view(np.uint8)`` (pass it to save the view).
    Same events as :func:`decode_event_array` followed by :func:`evperiscope.events.clip_to_sensor`.
    """
    n, start = layout[4], layout[5]
    if out.dtype != EVENT_DTYPE or out.shape[0] < pos + n:
        raise ValueError("out must be an EVENT_DTYPE array large enough for the message")
    if n == 0:
        return 0, 0, True, 0, 0
    w_lim = _NO_LIMIT if not width else int(width)
    h_lim = _NO_LIMIT if not height else int(height)
    if not _PACKED:  # pragma: no cover - an EVENT_DTYPE with another layout / a big-endian host
        ev = _decode_event_array(buf, layout, None)[0]
        keep = (ev["x"] < w_lim) & (ev["y"] < h_lim)
        ev = ev[keep]
        m = ev.shape[0]
        out[pos:pos + m] = ev
        t = ev["t"]
        return (m, n - m, bool(m < 2 or np.all(t[1:] >= t[:-1])), int(t[0]) if m else 0,
                int(t[-1]) if m else 0)
    if out_bytes is None:
        out_bytes = out.view(np.uint8)
    w, oob, ordered, first, last = _decode_clip_kernel(np.frombuffer(buf, dtype=np.uint8), start, n, out_bytes,
                                                       pos, w_lim, h_lim)
    return int(w), int(oob), bool(ordered), int(first), int(last)


@njit(cache=True, nogil=True)
def _scan_kernel(raw, start, n, width, height):  # pragma: no cover - compiled
    """(inside, ON inside, sorted, first t, last t) of the events inside ``width x height`` (nothing written)."""
    m = 0
    on = 0
    in_order = True
    first = np.int64(0)
    last = np.int64(0)
    for k in range(n):
        if k == 0:
            o = start
            so = o + 4
        else:
            o = start + _FIRST_SIZE + _STRIDE * (k - 1)
            so = o + 6
        x = np.uint32(raw[o]) | (np.uint32(raw[o + 1]) << 8)
        y = np.uint32(raw[o + 2]) | (np.uint32(raw[o + 3]) << 8)
        if x >= width or y >= height:
            continue
        sec = np.int64(np.int32(np.uint32(raw[so]) | (np.uint32(raw[so + 1]) << 8) | (np.uint32(raw[so + 2]) << 16)
                                | (np.uint32(raw[so + 3]) << 24)))
        ns = np.int64(np.uint32(raw[so + 4]) | (np.uint32(raw[so + 5]) << 8) | (np.uint32(raw[so + 6]) << 16)
                      | (np.uint32(raw[so + 7]) << 24))
        t = sec * 1000000 + ns // 1000
        if m == 0:
            first = t
        elif t < last:
            in_order = False
        last = t
        if raw[so + 8] != 0:
            on += 1
        m += 1
    return m, on, in_order, first, last


def event_array_scan(buf, layout, width: int | None, height: int | None) -> tuple[int, int, int, bool, int, int]:
    """Count an EventArray without decoding it: ``(inside, outside, ON inside, sorted, first_t, last_t)``.

    The same numbers as counting the output of :func:`decode_event_array_clipped` (one compiled pass
    over the bytes, nothing written); ``first_t`` / ``last_t`` are 0 when no event is inside.
    """
    n, start = layout[4], layout[5]
    if n == 0:
        return 0, 0, 0, True, 0, 0
    w_lim = _NO_LIMIT if not width else int(width)
    h_lim = _NO_LIMIT if not height else int(height)
    m, on, ordered, first, last = _scan_kernel(np.frombuffer(buf, dtype=np.uint8), start, n, w_lim, h_lim)
    return int(m), int(n - m), int(on), bool(ordered), int(first), int(last)


def _decode_event_array(buf, layout, out, engine: str = "numba"):
    stamp_ns, slen, height, width, n, start = layout
    header = Header(stamp_ns, bytes(buf[16:16 + max(slen - 1, 0)]).decode("utf-8", errors="replace"))
    if out is None:
        ev = np.empty(n, dtype=EVENT_DTYPE)
    else:
        if out.dtype != EVENT_DTYPE or out.shape[0] < n:
            raise ValueError("out must be an EVENT_DTYPE array large enough for the message")
        ev = out[:n]
    if n == 0:
        return ev, width, height, header
    if engine == "numba":
        _decode_kernel(np.frombuffer(buf, dtype=np.uint8), start, n, ev)
        return ev, width, height, header
    x, y, sec, nsec, p = _EVENT.unpack_from(buf, start)
    ev[0] = (x, y, sec * 1_000_000 + nsec // 1000, 1 if p else 0)
    if n == 1:
        return ev, width, height, header
    last = start + _FIRST_SIZE + (n - 2) * _STRIDE
    x, y, sec, nsec, p = _EVENT_REST.unpack_from(buf, last)
    ev[n - 1] = (x, y, sec * 1_000_000 + nsec // 1000, 1 if p else 0)
    m = n - 2  # full 16-byte records between the first and the last event
    if m:
        v = np.ndarray((m,), dtype=_REST_DTYPE, buffer=buf, offset=start + _FIRST_SIZE)
        records_to_events(v, ev[1:n - 1])
    return ev, width, height, header


def records_to_events(rec: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Fill ``out`` (EVENT_DTYPE) from event records with fields x, y, sec, nsec, p (ROS 2 CDR or ROS 1
    layouts): ``t = sec * 1e6 + nsec // 1000`` us, ``p`` = 1 where the polarity byte is non-zero."""
    out["x"] = rec["x"]
    out["y"] = rec["y"]
    t = out["t"]
    np.multiply(rec["sec"], 1_000_000, out=t, dtype=np.int64, casting="unsafe")
    t += rec["nsec"] // 1000
    np.not_equal(rec["p"], 0, out=out["p"], casting="unsafe")
    return out


def event_array_times_range(buf) -> tuple[int, int] | None:
    """(first, last) event time in microseconds of an EventArray without decoding it (None if empty)."""
    _, _, _, _, n, start = _event_array_layout(buf)
    if n == 0:
        return None

    def t_at(off: int) -> int:
        sec = int.from_bytes(buf[off:off + 4], "little", signed=True)
        nsec = int.from_bytes(buf[off + 4:off + 8], "little")
        return sec * 1_000_000 + nsec // 1000

    last = start + 4 if n == 1 else start + _FIRST_SIZE + (n - 2) * _STRIDE + 6
    return t_at(start + 4), t_at(last)


def _header_bytes(stamp_ns: int, frame_id: str) -> bytes:
    fid = frame_id.encode("utf-8") + b"\x00"
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise InputError("header stamp does not fit a ROS 2 builtin_interfaces/Time (int32 seconds)")
    out = bytearray(CDR_LE)
    out += int(sec).to_bytes(4, "little", signed=True) + int(nsec).to_bytes(4, "little")
    out += len(fid).to_bytes(4, "little") + fid
    return bytes(out)


def _pad_to(out: bytearray, n: int) -> None:
    rel = len(out) - 4
    out += b"\x00" * (_align(rel, n) - rel)


def encode_event_array(events: np.ndarray, width: int, height: int, frame_id: str = "dvs",
                       stamp_ns: int | None = None) -> bytes:
    """CDR bytes of an ``EventArray``, byte-identical to rosbags' serializer.

    ``stamp_ns`` defaults to the first event's time (0 for an empty array).
    Event times are written as ``sec = t // 1e6``, ``nanosec = (t % 1e6) * 1000``.
    """
    n = int(events.shape[0])
    if stamp_ns is None:
        stamp_ns = int(events["t"][0]) * 1000 if n else 0
    head = bytearray(_header_bytes(stamp_ns, frame_id))
    _pad_to(head, 4)
    head += int(height).to_bytes(4, "little") + int(width).to_bytes(4, "little") + n.to_bytes(4, "little")
    start = len(head)
    size = start + (0 if n == 0 else 13 + (n - 1) * _STRIDE)
    buf = bytearray(size)
    buf[:start] = head
    if n == 0:
        return bytes(buf)
    raw = np.frombuffer(buf, dtype=np.uint8)
    t = np.asarray(events["t"], dtype=np.int64)
    sec, rem = np.divmod(t, 1_000_000)
    if sec.min() < -(2**31) or sec.max() >= 2**31:
        raise InputError("event time does not fit a ROS 2 builtin_interfaces/Time (int32 seconds)")
    nsec = rem * 1000
    cols = {"x": events["x"], "y": events["y"], "sec": sec, "nsec": nsec, "p": events["p"] > 0}
    for k, dt, off in _FIRST_FIELDS:
        raw[start + off:start + off + np.dtype(dt).itemsize] = np.asarray(cols[k][:1]).astype(dt).view(np.uint8)
    if n > 1:
        base = start + _FIRST_SIZE
        for k, dt, off in _REST_FIELDS:
            view = np.ndarray((n - 1,), dtype=dt, buffer=raw, offset=base + off, strides=(_STRIDE,))
            view[...] = cols[k][1:]
    return bytes(buf)


def parse_event_packet(buf) -> EventPacketMsg:
    """Parse an ``event_camera_msgs/EventPacket``; ``events`` is a view of the payload."""
    header, rel = parse_header(buf)
    rel = _align(rel, 4)
    height = _u32(buf, 4 + rel)
    width = _u32(buf, 4 + rel + 4)
    rel = _align(rel + 8, 8)
    if 4 + rel + 16 > len(buf):
        raise InputError("EventPacket message is truncated")
    seq = int.from_bytes(buf[4 + rel:4 + rel + 8], "little")
    time_base = int.from_bytes(buf[4 + rel + 8:4 + rel + 16], "little")
    encoding, rel = _string(buf, rel + 16)
    if 4 + rel >= len(buf):
        raise InputError("EventPacket message is truncated")
    is_be = bool(buf[4 + rel])
    rel = _align(rel + 1, 4)
    n = _u32(buf, 4 + rel)
    start = 4 + rel + 4
    if start + n > len(buf):
        raise InputError(f"EventPacket payload is truncated ({len(buf) - start} of {n} bytes)")
    return EventPacketMsg(header, height, width, seq, time_base, encoding, is_be,
                          memoryview(buf)[start:start + n])


def encode_event_packet(payload, width: int, height: int, encoding: str, time_base: int = 0, seq: int = 0,
                        stamp_ns: int = 0, frame_id: str = "dvs", is_bigendian: bool = False) -> bytes:
    """CDR bytes of an ``EventPacket`` (same bytes as rosbags' serializer)."""
    out = bytearray(_header_bytes(stamp_ns, frame_id))
    _pad_to(out, 4)
    out += int(height).to_bytes(4, "little") + int(width).to_bytes(4, "little")
    _pad_to(out, 8)
    out += int(seq).to_bytes(8, "little") + int(time_base).to_bytes(8, "little")
    enc = encoding.encode() + b"\x00"
    out += len(enc).to_bytes(4, "little") + enc
    out += b"\x01" if is_bigendian else b"\x00"
    _pad_to(out, 4)
    data = bytes(payload) if not isinstance(payload, np.ndarray) else payload.astype(np.uint8, copy=False).tobytes()
    out += len(data).to_bytes(4, "little") + data
    return bytes(out)


__all__ = ["Header", "EventPacketMsg", "parse_header", "decode_event_array", "decode_event_array_clipped",
           "event_array_scan", "event_array_count", "encode_event_array",
           "event_array_times_range", "parse_event_packet", "encode_event_packet", "EVENT_DTYPE"]
