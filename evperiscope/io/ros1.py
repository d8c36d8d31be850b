"""ROS 1 bags (``.bag``, format 2.0): an event source.

:class:`RosbagEventSource` streams the events of one topic of type
``dvs_msgs/EventArray`` (rpg_dvs_ros), ``prophesee_event_msgs/EventArray`` or
``event_camera_msgs/EventPacket``, in time order and bounded memory (one bag
chunk and one batch of about ``batch_events`` events at a time). Topic
choice, ``--topic``, the reorder buffer and the warnings follow the ROS 2
reader (:mod:`evperiscope.io.ros2`).

Decoding
--------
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

Pose topics
-----------
:func:`iter_poses` / :func:`read_poses` / :func:`check_topic` read a pose topic (``geometry_msgs/PoseStamped``,
``nav_msgs/Odometry``, ``geometry_msgs/PoseWithCovarianceStamped``, ``geometry_msgs/TransformStamped``) for
``run --attitude-topic`` and the ground truth, like their :mod:`evperiscope.io.ros2` namesakes: one message
at a time, deserialised by rosbags with the definitions the bag stores for the topic.

Bag access
----------
An indexed bag is read through rosbags' ROS 1 reader (connections, chunk
infos and the per-connection index: message counts without a scan). A bag
rosbags cannot open (cut, so the index at its end is missing; or never
indexed, e.g. ``.bag.active`` of a recorder that died) is read by walking its
records from the start: the complete chunks before the cut give their
messages, and a :class:`~evperiscope.errors.DataWarning` says how many bytes
were unreadable (``strict=True``: an :class:`~evperiscope.errors.InputError`).
"""

from __future__ import annotations

import bz2
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..errors import DataWarning, InputError
from ..events import EVENT_DTYPE
from . import cdr
from ._stream import finish_stream, progress
from .source import SourceInfo, TopicInfo
from .ros2.bag import _topics_line, rosbags_messages
from .ros2.decode import (BagEventSource, _EventDecoder, clip_to_sensor_if, counts_and_range, estimate_events,
                          event_topic_type)
from .ros2.messages import EVENT_ARRAY_TYPES, EVENT_PACKET_TYPE, EVENT_TYPES, normalize_type
from .ros2.streams import _POSE_TYPES, _camera_from_msg, _checked_topic, _pose_of, _stamp_ns, _T_from_pose, collect_poses

BAG_MAGIC = b"#ROSBAG V2.0\n"
_OP_MSG, _OP_BAG_HEADER, _OP_CHUNK, _OP_CONNECTION = 0x02, 0x03, 0x05, 0x07
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
# framing of a message data record around its bytes: header length, op / conn / time fields, data length
_MSG_RECORD_BYTES = 4 + (4 + 4) + (4 + 5 + 4) + (4 + 5 + 8) + 4

# one ROS 1 Event: packed, little-endian (13 bytes)
EVENT1_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("p", "u1")])

# ====================================================================== ROS 1 framing of the event messages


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


# ====================================================================== bag access


def _record_header(buf) -> dict[str, bytes]:
    """The fields (``name=value``, each after a uint32 length) of a ROS 1 record header."""
    out: dict[str, bytes] = {}
    pos, size = 0, len(buf)
    while pos + 4 <= size:
        n = int.from_bytes(buf[pos:pos + 4], "little")
        field = bytes(buf[pos + 4:pos + 4 + n])
        pos += 4 + n
        name, sep, value = field.partition(b"=")
        if not sep:
            raise ValueError("record header field without '='")
        out[name.decode("ascii", "replace")] = value
    return out


def _records(buf, pos: int, end: int) -> Iterator[tuple[dict[str, bytes], int, int, int]]:
    """``(header fields, data start, data end, record end)`` of the complete records in ``buf[pos:end]``."""
    while pos + 4 <= end:
        hlen = int.from_bytes(buf[pos:pos + 4], "little")
        if pos + 8 + hlen > end:
            return
        fields = _record_header(buf[pos + 4:pos + 4 + hlen])
        dpos = pos + 4 + hlen
        dlen = int.from_bytes(buf[dpos:dpos + 4], "little")
        if dpos + 4 + dlen > end:
            return
        yield fields, dpos + 4, dpos + 4 + dlen, dpos + 4 + dlen
        pos = dpos + 4 + dlen


def _decompress(compression: bytes, data: bytes) -> bytes:
    kind = compression.decode("ascii", "replace")
    if kind == "none":
        return data
    if kind == "bz2":
        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {kind!r}")


class _Conn:
    """One connection of a bag: id, topic, message type (``pkg/msg/Type``) and stored definition."""

    def __init__(self, cid: int, topic: str, msgtype: str, msgdef: str) -> None:
        self.id, self.topic, self.msgtype, self.msgdef = cid, topic, normalize_type(msgtype), msgdef


class _ScannedBag:
    """A bag read by walking its records from the start (no usable index: cut or never indexed).

    Only complete top-level records are used: a chunk cut in the middle loses
    all its messages. ``truncated`` tells what was lost once a pass ended.
    """

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        self.size = path.stat().st_size
        self.conns: dict[int, _Conn] = {}
        self.counts: dict[int, int] = {}
        self.valid_end = len(BAG_MAGIC)
        self.n_messages = 0
        self.truncated: dict | None = None
        for _ in self.messages(None, _count=True):
            pass
        if not self.conns:
            raise InputError(f"{path.name}: cannot read as a ROS 1 bag ({reason}); no connection record "
                             f"in its {self.size} bytes")

    def _on_conn(self, buf, fields: dict[str, bytes], d0: int, d1: int) -> None:
        cid = int.from_bytes(fields["conn"], "little")
        if cid in self.conns:
            return
        inner = _record_header(buf[d0:d1])
        topic = fields.get("topic", inner.get("topic", b"")).decode("utf-8", "replace")
        self.conns[cid] = _Conn(cid, topic, inner.get("type", b"").decode("utf-8", "replace"),
                                inner.get("message_definition", b"").decode("utf-8", "replace"))

    def _chunk_records(self, buf, topics, start_ns, count):
        for fields, d0, d1, _ in _records(buf, 0, len(buf)):
            op = fields.get("op", b"\x00")[0]
            if op == _OP_CONNECTION:
                self._on_conn(buf, fields, d0, d1)
            elif op == _OP_MSG:
                cid = int.from_bytes(fields.get("conn", b"\xff\xff\xff\xff"), "little")
                conn = self.conns.get(cid)
                if conn is None:
                    continue
                if count:
                    self.counts[cid] = self.counts.get(cid, 0) + 1
                    continue
                if topics is not None and conn.topic not in topics:
                    continue
                t = fields.get("time", b"\x00" * 8)
                t_ns = int.from_bytes(t[:4], "little") * 1_000_000_000 + int.from_bytes(t[4:8], "little")
                if start_ns is not None and t_ns < start_ns:
                    continue
                yield conn.topic, conn.msgtype, t_ns, buf[d0:d1]

    def messages(self, topics: set[str] | None, start_ns: int | None = None,
                 _count: bool = False) -> Iterator[tuple[str, str, int, memoryview]]:
        """(topic, msgtype, record time ns, serialized bytes) in file order, up to the first incomplete record."""
        n_read = 0
        with open(self.path, "rb") as fh:
            fh.seek(len(BAG_MAGIC))
            pos = len(BAG_MAGIC)
            while True:
                head = fh.read(4)
                if len(head) < 4:
                    break
                hlen = int.from_bytes(head, "little")
                if pos + 8 + hlen > self.size:
                    break
                try:
                    fields = _record_header(fh.read(hlen))
                except ValueError:
                    break
                dlen = int.from_bytes(fh.read(4), "little")
                if pos + 8 + hlen + dlen > self.size:
                    break
                op = fields.get("op", b"\x00")[0]
                if op == _OP_CHUNK:
                    try:
                        buf = memoryview(_decompress(fields.get("compression", b"none"), fh.read(dlen)))
                    except (ValueError, OSError, EOFError, RuntimeError):
                        break  # a damaged chunk: treated as the cut
                    for item in self._chunk_records(buf, topics, start_ns, _count):
                        n_read += 1
                        yield item
                elif op == _OP_CONNECTION:
                    data = fh.read(dlen)
                    self._on_conn(memoryview(data), fields, 0, dlen)
                else:
                    fh.seek(dlen, 1)
                pos += 8 + hlen + dlen
        if _count:
            self.valid_end = pos
            self.n_messages = sum(self.counts.values())
        lost = self.size - self.valid_end
        self.truncated = {"lost_bytes": int(lost), "read_bytes": int(self.valid_end),
                          "messages": int(self.n_messages), "reason": self.reason}

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for cid, c in self.conns.items():
            if c.topic in merged:
                merged[c.topic].count += self.counts.get(cid, 0)
            else:
                merged[c.topic] = TopicInfo(c.topic, c.msgtype, self.counts.get(cid, 0))
        return list(merged.values())

    def samples(self, topic: str, k: int = 20) -> None:
        return None  # no index: only a scan can tell

    def close(self) -> None:
        pass


class _IndexedBag:
    """An intact, indexed bag through rosbags' ROS 1 reader."""

    truncated = None

    def __init__(self, reader) -> None:
        self._reader = reader
        self.conns = {c.id: _Conn(c.id, c.topic, c.msgtype, c.msgdef.data) for c in reader.connections}

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for c in self._reader.connections:
            n = len(self._reader.indexes.get(c.id, ()))
            if c.topic in merged:
                merged[c.topic].count += n
            else:
                merged[c.topic] = TopicInfo(c.topic, normalize_type(c.msgtype), n)
        return list(merged.values())

    def _connections(self, topics: set[str] | None) -> list:
        return [c for c in self._reader.connections if topics is None or c.topic in topics]

    def messages(self, topics: set[str] | None, start_ns: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, record time ns, serialized bytes) in record-time order (rosbags' index)."""
        yield from rosbags_messages(self._reader, topics, start_ns, f"{self._reader.path.name}: ROS 1 bag")

    def samples(self, topic: str, k: int = 20) -> dict | None:
        """The first and last ``k`` messages of ``topic`` (by record time) and its message count, through
        the index (at most two chunk reads)."""
        conns = self._connections({topic})
        times = sorted(e.time for c in conns for e in self._reader.indexes.get(c.id, ()))
        if not times:
            return {"head": [], "tail": [], "n_messages": 0}
        head = []
        for _, _, _, raw in self.messages({topic}):
            head.append(raw)
            if len(head) >= k:
                break
        tail = [raw for _, _, _, raw in self.messages({topic}, start_ns=times[max(0, len(times) - k)])]
        return {"head": head, "tail": tail[-k:], "n_messages": len(times),
                "bytes_total": self._topic_bytes({c.id for c in conns})}

    def _topic_bytes(self, ids: set[int]) -> float:
        """Serialized bytes of the messages of connections ``ids`` (record framing included), from the
        index alone: a message record spans from its offset in the (uncompressed) chunk to the next
        record's; the last record of a chunk counts as the chunk's mean record."""
        offs, chunk, mine = [], [], []
        for cid, entries in self._reader.indexes.items():
            offs.append(np.fromiter((e.offset for e in entries), np.int64, len(entries)))
            chunk.append(np.fromiter((e.chunk_pos for e in entries), np.int64, len(entries)))
            mine.append(np.full(len(entries), cid in ids))
        offs, chunk, mine = np.concatenate(offs), np.concatenate(chunk), np.concatenate(mine)
        order = np.lexsort((offs, chunk))
        offs, chunk, mine = offs[order], chunk[order], mine[order]
        size = np.diff(offs, append=0).astype(float)
        last = np.append(chunk[1:] != chunk[:-1], True)  # the last record of each chunk
        inner = ~last
        size[last] = size[inner].mean() if inner.any() else 0.0
        return float(size[mine].sum())

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001
            pass


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def open_bag(path: Path):
    """An indexed bag through rosbags, else (bad index, cut file) the record walk; InputError when neither works."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(len(BAG_MAGIC))
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if not magic.startswith(b"#ROSBAG V"):
        raise InputError(f"{path.name}: not a ROS 1 bag (no '#ROSBAG V2.0' magic)")
    if magic != BAG_MAGIC:
        raise InputError(f"{path.name}: ROS 1 bag version {magic[9:].decode('ascii', 'replace').strip()!r} "
                         "is not supported (only 2.0)")
    from rosbags.rosbag1 import Reader

    reader = Reader(path)
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001 - a cut or unindexed bag: walk its records instead
        return _ScannedBag(path, f"rosbags: {_first_line(exc)}")
    return _IndexedBag(reader)


def _truncation_message(path: Path, cut: dict | None) -> str | None:
    if not cut:
        return None
    lost = (f"{cut['lost_bytes']} of {cut['lost_bytes'] + cut['read_bytes']} bytes unreadable"
            if cut["lost_bytes"] else "no bytes lost")
    return (f"{path.name}: truncated or unindexed ROS 1 bag (no usable index): {lost}; "
            f"read {cut['messages']} messages from its complete chunks")


def _typestore(conns):
    """A rosbags typestore holding the types the bag's connections define (like AnyReader's)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types: dict = {}
    for c in conns:
        if c.msgdef.strip():
            types.update(get_types_from_msg(c.msgdef, c.msgtype))
    store.register(types)
    return store


# ====================================================================== event source


class RosbagEventSource(BagEventSource):
    """Events of a ROS 1 bag (``.bag``): EventArray (dvs_msgs, prophesee_event_msgs) or EventPacket."""

    format = "rosbag1"

    def __init__(self, path, topic=None, strict=False, chunk_events=1_000_000, reorder_buffer_us=10_000,
                 batch_events: int | None = None) -> None:
        super().__init__(path, topic, strict, chunk_events, reorder_buffer_us)
        # decoded messages are gathered into batches of this many events before the reorder buffer
        self.batch_events = int(batch_events) if batch_events else max(1, min(200_000, self.chunk_events))
        # chunks(t_start_us) skips messages recorded more than this before t_start_us (EventArray, and
        # only when the first message's record time is within half of it from its event times)
        self.seek_margin_us = 1_000_000
        self._seekable = False
        self.bag = None
        self.msgtype: str | None = None
        self.topics: list[TopicInfo] = []
        self.n_triggers = 0
        self.decoder: Ros1EventDecoder | None = None
        self._info_cache: SourceInfo | None = None

    # ------------------------------------------------------------ open
    def open(self) -> None:
        """Open the bag, choose the event topic, read the sensor size from its first message."""
        if not self.path.is_file():
            raise InputError(f"no such file: {self.path}")
        self.bag = open_bag(self.path)
        self.topics = self.bag.topics()
        msg = self.truncation_message()
        if self.strict and msg:
            raise InputError(msg)
        self.topic, self.msgtype = self._choose_topic()
        for c in self.bag.conns.values():
            if c.topic == self.topic:
                why = check_definition(c.msgtype, c.msgdef)
                if why:
                    raise InputError(f"{self.path.name}: topic {self.topic} ({c.msgtype}): {why}")
        self._first_message(Ros1EventDecoder(self.msgtype), self._first_array_time_us)

    def _choose_topic(self) -> tuple[str, str]:
        """(topic, msgtype) of the event topic: ``self.topic`` checked, else the only event topic."""
        if self.topic is not None:
            return self.topic, event_topic_type(self.path.name, self.topics, self.topic)
        cands = [t for t in self.topics if t.msgtype in EVENT_TYPES]
        if not cands:
            cut = self.truncation_message()
            if cut:
                raise InputError(f"{cut}; no event topic before the cut")
            raise InputError(f"{self.path.name}: no event topic (known types: {', '.join(EVENT_TYPES)}); "
                             f"topics: {_topics_line(self.topics)}")
        if len(cands) > 1:
            raise InputError(f"{self.path.name}: several event topics, choose one with --topic: "
                             f"{_topics_line(cands)}")
        return cands[0].name, cands[0].msgtype

    @staticmethod
    def _first_array_time_us(data) -> int | None:
        ev = decode_event_array(data)
        return int(ev["t"][0]) if ev.shape[0] else None

    def truncation_message(self) -> str | None:
        """What a cut / unindexed bag lost (None when it was read through its index); rosbags' own
        complaint about the index is in ``info().extra["truncated"]["reason"]``."""
        return None if self.bag is None else _truncation_message(self.path, self.bag.truncated)

    # ------------------------------------------------------------ streaming
    def chunks(self, t_start_us: int | None = None, t_end_us: int | None = None, _bar=None) -> Iterator[np.ndarray]:
        """Time-sorted event chunks (at most ``chunk_events`` each) of ``[t_start_us, t_end_us)``."""
        self._require_open()
        self.n_triggers = 0
        self.decoder = Ros1EventDecoder(self.msgtype)
        stop = None if t_end_us is None else int(t_end_us) + self.reorder_buffer_us
        start_ns = None
        if t_start_us is not None and self._seekable:
            start_ns = max(0, (int(t_start_us) - self.seek_margin_us) * 1000)
        batches = self._decoded_batches(stop, self.decoder, start_ns, _bar)
        yield from finish_stream(batches, self, t_start_us, t_end_us)
        msg = self.truncation_message()
        if msg:
            if self.strict:
                raise InputError(msg)
            warnings.warn(msg, DataWarning, stacklevel=2)

    # ------------------------------------------------------------ info
    def _extra(self) -> dict:
        ev_topic = next(t for t in self.topics if t.name == self.topic)
        return {"message_types": {t.name: t.msgtype for t in self.topics}, "event_messages": ev_topic.count}

    def info(self, progress_bar: bool = False) -> SourceInfo:
        """Scan the event topic: counts (ON / OFF / triggers), time range, sensor size, topics."""
        self._require_open()
        if self._info_cache is not None:
            return self._info_cache
        n = n_on = 0
        t0 = t1 = None
        with warnings.catch_warnings(record=True) as caught, \
                progress(None, self.path.name, unit="ev", enabled=progress_bar) as bar:
            warnings.simplefilter("always", DataWarning)
            for c in self.chunks(_bar=bar):
                n += c.shape[0]
                n_on += int(np.count_nonzero(c["p"] > 0))
                t0 = int(c["t"][0]) if t0 is None else t0
                t1 = int(c["t"][-1])
        extra = self._extra()
        extra.update(out_of_bounds=self.stats.out_of_bounds, reordered=self.stats.reordered,
                     dropped_late=self.stats.dropped_late)
        if self.bag.truncated:
            extra["truncated"] = dict(self.bag.truncated)
        info = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                          t_start_us=t0, t_end_us=None if t1 is None else t1 + 1, n_events=n, n_on=n_on,
                          n_off=n - n_on, n_triggers=self.n_triggers, event_topic=self.topic,
                          encoding=self.decoder.encoding if self.msgtype == EVENT_PACKET_TYPE else self.msgtype,
                          topics=[TopicInfo(t.name, t.msgtype, t.count) for t in self.topics], extra=extra,
                          warnings=[str(w.message) for w in caught if issubclass(w.category, DataWarning)])
        self._info_cache = info
        return info

    def quick_info(self) -> SourceInfo:
        """Sensor size, time range and topics from the bag's index, without decoding every event.

        Message counts per topic come from the index rosbags reads on open; the first and last 20
        event messages (by record time, at most two chunk reads) are decoded: the time range is
        their first / last event inside the sensor (exact for a time-sorted stream; for a packet
        codec whose clock needs the whole stream, the last packet's header stamp when the tail's
        decode strays more than 1 s from it), ``n_events`` = event messages x mean events per
        sampled message (``exact`` False, ``n_on`` / ``n_off`` 0). A cut or unindexed bag, or
        samples without an event, give :meth:`info` (the full scan, with its warnings).
        """
        bag = self._require_open()
        if self._info_cache is not None:
            return self._info_cache
        try:
            sample = bag.samples(self.topic)
            rng = None if sample is None else self._sample_range(sample)
        except InputError:
            rng = None
        if rng is None:
            info = self.info()
            info.extra.setdefault("quick", {"n_events": "counted (no usable index)",
                                            "time_range": "counted (no usable index)"})
            return info
        t0, t1, n_est, encoding, how = rng
        extra = self._extra()
        extra["quick"] = how
        return SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                          t_start_us=t0, t_end_us=None if t1 is None else t1 + 1, n_events=n_est,
                          event_topic=self.topic,
                          encoding=encoding if self.msgtype == EVENT_PACKET_TYPE else self.msgtype,
                          topics=[TopicInfo(t.name, t.msgtype, t.count) for t in self.topics], extra=extra,
                          exact=False)

    def _decode_samples(self, msgs: list, offset_us: int | None = None) -> tuple[list[int], int | None,
                                                                                 int | None, Ros1EventDecoder]:
        """(events inside the sensor per message, first t, last t, the decoder) of consecutive messages."""
        dec = Ros1EventDecoder(self.msgtype)
        dec.evt3_offset_us = offset_us  # an evt3 camera clock stays anchored on the first packet
        counts, lo, hi = counts_and_range(clip_to_sensor_if(dec.decode(data), self.width, self.height)
                                          for data in msgs)
        return counts, lo, hi, dec

    def _sample_range(self, sample: dict):
        """(first t, last t, estimated events, encoding, how) from the head / tail messages, or None."""
        n_msgs = int(sample["n_messages"])
        if n_msgs == 0:
            return None, None, 0, None, {"n_events": "no event message", "time_range": "none"}
        head_n, t0, _, dec = self._decode_samples(sample["head"])
        tail_n, _, t1, _ = self._decode_samples(sample["tail"], dec.evt3_offset_us)
        end_how = "last event of the last event messages"
        if self.msgtype == EVENT_PACKET_TYPE and sample["tail"]:
            stamp = int(parse_event_packet(sample["tail"][-1]).header.stamp_us)
            if t1 is None or abs(t1 - stamp) > 1_000_000:
                t1, end_how = stamp, "header stamp of the last event packet"
        if t0 is None or t1 is None or t1 < t0:
            return None
        counted = head_n + tail_n
        msgs = sample["head"] + sample["tail"]
        # the index's byte offsets count whole message records: the sampled sizes include their headers
        n_est, est = estimate_events(counted, [len(d) + _MSG_RECORD_BYTES for d in msgs], sample.get("bytes_total"),
                                     n_msgs, "bag index offsets")
        how = {"n_events": est,
               "time_range": f"first event of the first event messages (exact when time-sorted) .. {end_how}"}
        return t0, t1, n_est, dec.encoding, how

    # ------------------------------------------------------------ calibration
    def camera_info(self):
        """The bag's own calibration (the first ``sensor_msgs/CameraInfo`` message) as a CameraModel, or None.

        The CameraInfo topic sharing the event topic's namespace is preferred (``/dvs/camera_info``
        next to ``/dvs/events``), then one whose name mentions dvs / event, then the first.
        """
        bag = self._require_open()
        infos = sorted({c.topic for c in bag.conns.values() if c.msgtype == CAMERA_INFO_TYPE})
        if not infos:
            return None
        ns = (self.topic or "").rsplit("/", 1)[0]
        topic = sorted(infos, key=lambda n: (n.rsplit("/", 1)[0] != ns,
                                             not any(k in n.lower() for k in ("dvs", "event")), n))[0]
        conns = [c for c in bag.conns.values() if c.topic == topic]
        try:
            store = _typestore(bag.conns.values())
        except Exception as exc:  # noqa: BLE001 - rosbags' msg parser raises its own errors
            raise InputError(f"{self.path.name}: cannot parse the CameraInfo definition ({_first_line(exc)})") from None
        msgs = bag.messages({topic})
        try:
            for _, _, _, data in msgs:
                try:
                    msg = store.deserialize_ros1(bytes(data), conns[0].msgtype)
                except Exception as exc:  # noqa: BLE001 - assorted errors on bad bytes
                    raise InputError(f"{self.path.name}: cannot deserialise a CameraInfo message on {topic} "
                                     f"({_first_line(exc)})") from None
                return _camera_from_msg(_camera_info_fields(msg))
        finally:
            msgs.close()
        return None


def _camera_info_fields(msg):
    """A ROS 1 CameraInfo (fields ``D``, ``K``) with the ROS 2 field names ``_camera_from_msg`` reads."""
    get = lambda *names: next((getattr(msg, n) for n in names if hasattr(msg, n)), None)  # noqa: E731
    return SimpleNamespace(k=get("k", "K"), d=get("d", "D"), width=msg.width, height=msg.height,
                           distortion_model=msg.distortion_model, header=msg.header)


# ====================================================================== pose topics


def is_ros1_bag(path) -> bool:
    """Whether ``path`` names a ROS 1 bag: a ``.bag`` name (existing or not: opening it says what is
    wrong), or a file starting with the ``#ROSBAG V`` magic (e.g. a recorder's ``.bag.active``)."""
    p = Path(path)
    if p.suffix.lower() == ".bag":
        return True
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            return fh.read(9) == BAG_MAGIC[:9]
    except OSError:
        return False


def _topic_typestore(path: Path, conns: list[_Conn]):
    """A rosbags typestore for one topic's connections: the bag's own definitions (rosbags' Noetic types
    when the bag stores none)."""
    from rosbags.typesys import Stores, get_typestore

    if not any(c.msgdef.strip() for c in conns):
        return get_typestore(Stores.ROS1_NOETIC)
    try:
        return _typestore(conns)
    except Exception as exc:  # noqa: BLE001 - rosbags' msg parser raises its own errors
        raise InputError(f"{path.name}: cannot parse the message definition of topic {conns[0].topic} "
                         f"({_first_line(exc)})") from None


def _topic_messages(path, topic: str, allowed: tuple[str, ...]) -> Iterator[tuple[str, object]]:
    """(msgtype, deserialised message) of one topic of a ROS 1 bag, one message at a time, in the bag's
    order; the topic and its type are checked at the first ``next()`` (one clear InputError)."""
    p = Path(path)
    bag = open_bag(p)
    try:
        _checked_topic(bag, p, topic, allowed)
        store = _topic_typestore(p, [c for c in bag.conns.values() if c.topic == topic])
        for _, msgtype, _, data in bag.messages({topic}):
            if msgtype not in allowed:
                raise InputError(f"{p.name}: topic {topic} changes message type to {msgtype!r}")
            try:
                msg = store.deserialize_ros1(bytes(data), msgtype)
            except Exception as exc:  # noqa: BLE001 - assorted errors on bad bytes
                raise InputError(f"{p.name}: cannot deserialise a {msgtype} message on {topic} "
                                 f"({_first_line(exc)})") from None
            yield msgtype, msg
        cut = _truncation_message(p, bag.truncated)
        if cut:
            warnings.warn(cut, DataWarning, stacklevel=3)
    finally:
        bag.close()


def iter_poses(path, topic: str) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_us, T (4, 4))`` of each message of a pose topic of a ROS 1 bag, in the bag's order, read as it goes.

    Accepts PoseStamped, Odometry (its pose), PoseWithCovarianceStamped and TransformStamped. ``t_us`` is
    the header stamp (secs * 1e6 + nsecs // 1000), ``T`` the pose (metres). The topic and its type are
    checked at the first ``next()`` (one clear InputError, worded as :func:`evperiscope.io.ros2.iter_poses`').
    """
    for msgtype, msg in _topic_messages(path, topic, _POSE_TYPES):
        yield _stamp_ns(msg.header) // 1000, _T_from_pose(_pose_of(msgtype, msg))


def check_topic(path, topic: str, allowed: tuple[str, ...] = _POSE_TYPES) -> int:
    """The number of messages of ``topic`` (from the bag's index; a cut bag: its complete chunks); one
    clear InputError when the topic is missing or of another type than ``allowed``."""
    p = Path(path)
    bag = open_bag(p)
    try:
        return int(_checked_topic(bag, p, topic, allowed).count)
    finally:
        bag.close()


def read_poses(path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamped poses of a ROS 1 topic: ``(t_us (N,) int64, T (N, 4, 4))`` (:func:`iter_poses`, all at once)."""
    return collect_poses(iter_poses(path, topic))


__all__ = ["RosbagEventSource", "Ros1EventDecoder", "decode_event_array", "event_array_layout",
           "parse_event_packet", "parse_header", "check_definition", "open_bag", "EVENT1_DTYPE", "BAG_MAGIC",
           "is_ros1_bag", "iter_poses", "check_topic", "read_poses"]
