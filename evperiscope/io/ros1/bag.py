"""A ROS 1 bag's records: connections, chunks and messages.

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
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..source import TopicInfo
from ..ros2.bag import rosbags_messages
from ..ros2.messages import normalize_type

BAG_MAGIC = b"#ROSBAG V2.0\n"
_OP_MSG, _OP_BAG_HEADER, _OP_CHUNK, _OP_CONNECTION = 0x02, 0x03, 0x05, 0x07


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
        conn = fields.get("conn")
        if conn is None or len(conn) != 4:  # a damaged connection record: its messages go unread
            return
        cid = int.from_bytes(conn, "little")
        if cid in self.conns:
            return
        inner = _record_header(buf[d0:d1])
        topic = fields.get("topic", inner.get("topic", b"")).decode("utf-8", "replace")
        self.conns[cid] = _Conn(cid, topic, inner.get("type", b"").decode("utf-8", "replace"),
                                inner.get("message_definition", b"").decode("utf-8", "replace"))

    def _chunk_records(self, buf, topics, start_ns, count):
        for fields, d0, d1, _ in _records(buf, 0, len(buf)):
            op = (fields.get("op") or b"\x00")[0]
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
                op = (fields.get("op") or b"\x00")[0]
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
