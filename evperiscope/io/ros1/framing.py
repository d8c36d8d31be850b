"""ROS 1 serialization of the event messages.

ROS 1 serialization is little-endian without alignment padding. EventArray::

    Header: uint32 seq, time stamp (uint32 secs, uint32 nsecs), string frame_id (uint32 length, bytes)
    uint32 height, uint32 width
    uint32 n, then n Event {uint16 x, uint16 y, time ts (uint32 secs, uint32 nsecs), bool polarity}

so the events are a packed 13-byte record array, read by one numpy view per
message (no per-event Python; the layout is checked against the definition
the bag stores for the connection). EventPacket has the same fields as in
ROS 2 (``seq``, ``time_base``, ``encoding``, ``is_bigendian``, ``uint8[]
events``) without CDR's padding or string terminators; its payload is decoded
by the ROS 2 reader's decoder (:mod:`evperiscope.io.codecs`: evt3,
libcaer_cmp, ...), event time = ``time_base`` + sensor time (an evt3 camera
clock with ``time_base == 0`` anchored on the first packet's header stamp).
"""

from __future__ import annotations

import numpy as np

from ...errors import InputError
from ...events import EVENT_DTYPE
from .. import cdr
from ..ros2.decode import _EventDecoder
from ..ros2.messages import EVENT_ARRAY_TYPES, EVENT_PACKET_TYPE

# one ROS 1 Event: packed, little-endian (13 bytes)
EVENT1_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("p", "u1")])


def _u32(buf, pos: int) -> int:
    if pos + 4 > len(buf):
        raise InputError("ROS 1 message is truncated")
    return int.from_bytes(buf[pos:pos + 4], "little")


def _string(buf, pos: int) -> tuple[str, int]:
    """A ROS 1 string (uint32 length, bytes, no terminator) at ``pos``: (text, position after it)."""
    n = _u32(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise InputError("ROS 1 message is truncated (string runs past the end)")
    return bytes(buf[pos + 4:end]).decode("utf-8", "replace"), end


def parse_header(buf) -> tuple[cdr.Header, int]:
    """``std_msgs/Header`` (uint32 seq, uint32 secs, uint32 nsecs, string frame_id): (header, end)."""
    if len(buf) < 16:
        raise InputError("ROS 1 message is truncated (header)")
    secs, nsecs = _u32(buf, 4), _u32(buf, 8)
    frame_id, pos = _string(buf, 12)
    return cdr.Header(secs * 1_000_000_000 + nsecs, frame_id), pos


def event_array_layout(buf) -> tuple[int, int, int, int]:
    """``(width, height, n_events, offset of event 0)`` of a ROS 1 EventArray; checks the length."""
    _, pos = parse_header(buf)
    height, width, n = _u32(buf, pos), _u32(buf, pos + 4), _u32(buf, pos + 8)
    start = pos + 12
    if start + n * EVENT1_DTYPE.itemsize > len(buf):
        raise InputError(f"ROS 1 EventArray is truncated ({len(buf) - start} bytes for {n} events)")
    return width, height, n, start


def decode_event_array(buf, layout: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The events of a ROS 1 EventArray as EVENT_DTYPE (t in us = secs * 1e6 + nsecs // 1000).

    One strided numpy view over the packed 13-byte records; no per-event Python.
    """
    _, _, n, start = event_array_layout(buf) if layout is None else layout
    rec = np.frombuffer(buf, dtype=EVENT1_DTYPE, count=n, offset=start)
    return cdr.records_to_events(rec, np.empty(n, dtype=EVENT_DTYPE))


def parse_event_packet(buf) -> cdr.EventPacketMsg:
    """A ROS 1 ``event_camera_msgs/EventPacket``; ``events`` is a view of the encoded payload."""
    header, pos = parse_header(buf)
    height, width = _u32(buf, pos), _u32(buf, pos + 4)
    pos += 8
    if pos + 16 > len(buf):
        raise InputError("ROS 1 EventPacket is truncated")
    seq = int.from_bytes(buf[pos:pos + 8], "little")
    time_base = int.from_bytes(buf[pos + 8:pos + 16], "little")
    encoding, pos = _string(buf, pos + 16)
    if pos >= len(buf):
        raise InputError("ROS 1 EventPacket is truncated")
    is_be = bool(buf[pos])
    n = _u32(buf, pos + 1)
    start = pos + 5
    if start + n > len(buf):
        raise InputError(f"ROS 1 EventPacket payload is truncated ({len(buf) - start} of {n} bytes)")
    return cdr.EventPacketMsg(header, height, width, seq, time_base, encoding, is_be,
                              memoryview(buf)[start:start + n])


# the fields (type, name) each definition must have for the decoders above; "*" matches any package
_LAYOUTS = {
    "EventArray": [("Header", "header"), ("uint32", "height"), ("uint32", "width"), ("*/Event[]", "events")],
    "Event": [("uint16", "x"), ("uint16", "y"), ("time", "ts"), ("bool", "polarity")],
    "EventPacket": [("Header", "header"), ("uint32", "height"), ("uint32", "width"), ("uint64", "seq"),
                    ("uint64", "time_base"), ("string", "encoding"), ("bool", "is_bigendian"),
                    ("uint8[]", "events")],
    "Header": [("uint32", "seq"), ("time", "stamp"), ("string", "frame_id")],
}


def _msgdef_fields(text: str) -> dict[str, list[tuple[str, str]]]:
    """Short type name -> [(type, name)] of every section of a ROS 1 ``message_definition`` (constants
    and comments left out; the first section is the main type, under the key ``""``)."""
    out: dict[str, list[tuple[str, str]]] = {}
    key = ""
    for line in text.splitlines():
        if line.startswith("=" * 10):
            continue
        if line.startswith("MSG: "):
            key = line[5:].strip().rsplit("/", 1)[-1]
            continue
        line = line.split("#", 1)[0].strip()
        parts = line.split()
        if len(parts) < 2 or "=" in line:
            continue
        out.setdefault(key, []).append((parts[0], parts[1]))
    return out


def _type_matches(got: str, want: str) -> bool:
    if want.startswith("*/"):
        return got == want[2:] or got.endswith("/" + want[2:])
    if want == "Header":
        return got in ("Header", "std_msgs/Header")
    if want == "bool":
        return got in ("bool", "uint8")
    return got == want


def check_definition(msgtype: str, msgdef: str) -> str | None:
    """Why the decoders above do not fit the bag's definition of ``msgtype`` (None: they fit;
    also when the bag stores no definition)."""
    if not msgdef.strip():
        return None
    secs = _msgdef_fields(msgdef)
    main = "EventPacket" if msgtype == EVENT_PACKET_TYPE else "EventArray"
    wanted = [("", main), ("Header", "Header")] + ([("Event", "Event")] if main == "EventArray" else [])
    for key, layout in wanted:
        got = secs.get(key, [])
        want = _LAYOUTS[layout]
        if len(got) != len(want) or not all(_type_matches(g[0], w[0]) and g[1] == w[1] for g, w in zip(got, want)):
            shown = ", ".join(f"{t} {n}" for t, n in got) or "nothing"
            return f"its {layout} definition in the bag ({shown}) differs from the known layout"
    return None


class Ros1EventDecoder(_EventDecoder):
    """:class:`~evperiscope.io.ros2._EventDecoder` over ROS 1 serialized messages (same codec state)."""

    def sensor_size(self, data) -> tuple[int, int]:
        """(width, height) in pixels from one message."""
        if self.msgtype in EVENT_ARRAY_TYPES:
            w, h, _, _ = event_array_layout(data)
            return int(w), int(h)
        pkt = parse_event_packet(data)
        return int(pkt.width), int(pkt.height)

    def decode(self, data) -> np.ndarray:
        """The events of one message (EVENT_DTYPE, not yet clipped to the sensor)."""
        if self.msgtype in EVENT_ARRAY_TYPES:
            return decode_event_array(data)
        return self.decode_packet(parse_event_packet(data))
