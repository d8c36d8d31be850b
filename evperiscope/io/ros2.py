"""ROS 2 bags: event sources (MCAP and sqlite ``.db3``), the other streams, and an MCAP writer.

Reading
-------
:class:`McapEventSource` and :class:`Db3EventSource` stream the events of one
topic in chunks of bounded size (one MCAP chunk / one sqlite row at a time,
never the whole bag). The event topic is found by message type:
``dv_ros2_msgs/msg/EventArray``, ``dvs_msgs/msg/EventArray``,
``prophesee_event_msgs/msg/EventArray`` (decoded in one compiled pass over the CDR
bytes, :mod:`evperiscope.io.cdr`) or ``event_camera_msgs/msg/EventPacket``
(payload decoded by :mod:`evperiscope.io.codecs`, event time = ``time_base``
+ decoded sensor time; an ``evt3`` stream with ``time_base == 0`` carries only
the camera clock, which is mapped onto the first packet's header stamp).

A bag directory (``metadata.yaml`` + storage files) opens too; its storage
files are read in order whatever ``storage_identifier`` says (the real
``test_events_2`` bag leaves it empty). A truncated MCAP yields the events
before the cut and warns (:class:`~evperiscope.errors.DataWarning`) with the
bytes lost; ``strict=True`` makes it an :class:`~evperiscope.errors.InputError`.

The low-rate streams (poses, odometry, images, camera info) are deserialised
with rosbags' typestore: :func:`read_poses`, :func:`read_odometry`,
:func:`iter_images`, :func:`read_camera_info`, :func:`list_topics`.

Writing
-------
:class:`McapWriter` writes a ROS 2 MCAP (``ros2msg`` schemas, CDR messages)
that rosbags' ``AnyReader`` and Rerun's MCAP importer open. EventArray
messages are encoded by numpy (byte-identical to rosbags' serializer); the
other messages by rosbags' serializer.
"""

from __future__ import annotations

import os
import struct
import time
import warnings
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import DataWarning, InputError
from ..events import EVENT_DTYPE, StreamStats, clip_to_sensor, concat, empty_events, reorder
from . import cdr
from ._stream import prefetch, reorder_flagged
from .base import EventSource, SourceInfo, TopicInfo
from .ros2_msgs import (EVENT_ARRAY_TYPES, EVENT_PACKET_TYPE, EVENT_TYPES, normalize_type, schema_text,
                        typestore)

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"

# ====================================================================== raw bag access


def _storage_files(path: Path) -> list[Path]:
    """The storage files of a bag file or bag directory, in order."""
    if not path.exists():
        raise InputError(f"no such file or directory: {path}")
    if not path.is_dir():
        return [path]
    files: list[Path] = []
    meta = path / "metadata.yaml"
    if meta.is_file():
        import yaml

        try:
            info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {}) or {}
        except yaml.YAMLError as exc:
            raise InputError(f"{meta}: not valid YAML ({str(exc).splitlines()[0]})") from None
        for rel in info.get("relative_file_paths", []) or []:
            f = path / rel
            if f.is_file():
                files.append(f)
    if not files:
        files = sorted(list(path.glob("*.mcap")) + list(path.glob("*.db3")))
    if not files:
        raise InputError(f"{path}: directory holds no .mcap or .db3 bag")
    return files


def _kind(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "db3"
    raise InputError(f"{path}: not a ROS 2 bag (neither MCAP nor sqlite3 storage)")


_REC = struct.Struct("<BQ")  # record opcode, length
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05


def _chunk_messages(chunk, on_schema, on_channel, data=None) -> list[tuple[int, int, memoryview]]:
    """(channel id, log time ns, data) of the message records of an MCAP chunk, in order.

    Schema and channel records met inside the chunk go to the callbacks first
    (parsed by mcap). ``data`` are views into the decompressed chunk (pass
    ``data`` when it is already decompressed, :func:`_decompress`).
    """
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    if data is None:
        data = _decompress(chunk)
    mv = memoryview(data)
    out = []
    pos, size = 0, len(data)
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    while pos + 9 <= size:
        op, length = unpack_rec(data, pos)
        body = pos + 9
        pos = body + length
        if pos > size:
            raise ValueError("MCAP chunk record runs past the chunk")
        if op == _OP_MESSAGE:
            cid, _, log_time, _ = unpack_msg(data, body)
            out.append((cid, log_time, mv[body + 22:pos]))
        elif op == _OP_SCHEMA:
            on_schema(Schema.read(ReadDataStream(BytesIO(data[body:pos]))))
        elif op == _OP_CHANNEL:
            on_channel(Channel.read(ReadDataStream(BytesIO(data[body:pos]))))
    return out


def _ignore(_rec) -> None:
    pass


def _decompress(chunk) -> bytes:
    """The records of an MCAP chunk, decompressed (zstd and lz4 release the GIL)."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        from mcap.exceptions import UnsupportedCompressionError

        raise UnsupportedCompressionError(chunk.compression)
    return data


def _read_ahead(records, workers: int, depth: int = 4):
    """``(record, decompressed chunk or None)`` of an MCAP record stream, chunks decompressed ``depth``
    ahead by ``workers`` threads (in order; for intact files, where no record can fail half-way)."""
    from concurrent.futures import ThreadPoolExecutor

    from mcap.records import Chunk

    pending: deque = deque()
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="evperiscope-zstd") as pool:
        try:
            for rec in records:
                pending.append((rec, pool.submit(_decompress, rec) if isinstance(rec, Chunk) else None))
                if len(pending) > depth:
                    r, fut = pending.popleft()
                    yield r, None if fut is None else fut.result()
            while pending:
                r, fut = pending.popleft()
                yield r, None if fut is None else fut.result()
        finally:
            for _, fut in pending:
                if fut is not None:
                    fut.cancel()


class _LimitedReader:
    """A read-only view of a file up to ``end`` (the last complete record of a truncated MCAP)."""

    def __init__(self, fh, end: int) -> None:
        self._fh = fh
        self._end = end

    def read(self, n: int = -1) -> bytes:
        left = self._end - self._fh.tell()
        if left <= 0:
            return b""
        return self._fh.read(left if n is None or n < 0 else min(n, left))

    def tell(self) -> int:
        return self._fh.tell()

    def readable(self) -> bool:
        return True


class _McapFile:
    """Streaming access to one MCAP file (tolerates a truncated file)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.size = path.stat().st_size
        self.truncated: dict | None = None  # {"lost_bytes", "read_bytes", "messages"} once a cut was met
        self._topics: list[TopicInfo] | None = None
        self._summary = False  # not read yet
        self.valid_end = self._walk_records()

    def _walk_records(self) -> int:
        """Offset just past the last complete top-level record (the file size when intact).

        Walks the record framing (opcode u8, length u64) with seeks only, so a
        cut in the middle of a chunk loses that whole chunk and nothing is
        parsed from a partial record.
        """
        pos = len(MCAP_MAGIC)
        with open(self.path, "rb") as fh:
            if self.size >= 2 * len(MCAP_MAGIC) + 29:  # a footer record + closing magic end the file: intact
                fh.seek(self.size - 37)
                tail = fh.read(37)
                if tail[29:] == MCAP_MAGIC and tail[0] == 0x02 and struct.unpack_from("<Q", tail, 1)[0] == 20:
                    return self.size
            while True:
                fh.seek(pos)
                head = fh.read(9)
                if len(head) < 9:
                    return pos
                op, length = struct.unpack("<BQ", head)
                end = pos + 9 + length
                if end > self.size:
                    return pos
                if op == 0x02:  # Footer: the file is complete
                    return self.size
                pos = end

    def summary(self):
        """The file's MCAP summary (mcap ``Summary``: statistics, channels, chunk indexes), read once;
        None when the file is cut or was written without one."""
        if self._summary is False:
            self._summary = None
            if self.valid_end >= self.size:
                from mcap.reader import make_reader

                try:
                    with open(self.path, "rb") as fh:
                        self._summary = make_reader(fh).get_summary()
                except Exception:  # noqa: BLE001 - any failure means: no usable summary, scan instead
                    self._summary = None
        return self._summary

    def _summary_topics(self) -> list[TopicInfo] | None:
        summary = self.summary()
        if summary is None or summary.statistics is None or not summary.channels:
            return None
        counts = summary.statistics.channel_message_counts
        out = []
        for cid, ch in summary.channels.items():
            sc = summary.schemas.get(ch.schema_id)
            out.append(TopicInfo(ch.topic, normalize_type(sc.name) if sc else "", int(counts.get(cid, 0))))
        return out

    def topics(self) -> list[TopicInfo]:
        if self._topics is None:
            topics = self._summary_topics()
            if topics is None:  # no summary (truncated or written without one): scan the records
                for _ in self.messages(None, _scan=True):
                    pass
                topics = list(self._scan_channels.values())
            self._topics = topics
        return self._topics

    def messages(self, topics: set[str] | None, _scan: bool = False,
                 start_ns: int | None = None, workers: int = 1) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, log_time_ns, cdr bytes) in file order.

        ``start_ns``: skip messages logged before it, through the chunk index
        (intact files with a summary only; otherwise every message is read).
        ``workers`` > 1: chunks of an intact file are decompressed a few ahead by that many threads.
        """
        if start_ns is not None and not _scan and self.valid_end >= self.size:
            seeking = self._seek_messages(topics, start_ns)
            if seeking is not None:
                yield from seeking
                return
        from mcap.exceptions import McapError
        from mcap.records import Channel, Chunk, Message, Schema
        from mcap.stream_reader import StreamReader

        errors: tuple = (McapError, struct.error, ValueError, EOFError)
        try:
            import zstandard

            errors += (zstandard.ZstdError,)
        except ImportError:  # pragma: no cover
            pass
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        self._scan_channels: dict[str, TopicInfo] = {}
        n_msgs = 0

        def on_schema(rec) -> None:
            schemas[rec.id] = normalize_type(rec.name)

        def on_channel(rec) -> None:
            channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
            if rec.topic not in self._scan_channels:
                self._scan_channels[rec.topic] = TopicInfo(rec.topic, channels[rec.id][1], 0)

        with open(self.path, "rb") as raw:
            fh = raw if self.valid_end >= self.size else _LimitedReader(raw, self.valid_end)
            # mcap's stream reader walks the file (schemas, channels, chunks, a cut end); the
            # message records inside each chunk are split here with struct, ~20x faster than
            # mcap's per-field record parsing (which costs tens of microseconds per message)
            records = StreamReader(fh, skip_magic=False, emit_chunks=True).records
            if workers > 1 and self.valid_end >= self.size:
                records = _read_ahead(records, int(workers))
            else:
                records = ((r, None) for r in records)
            pos_ok = 0
            while True:
                try:
                    rec, unzipped = next(records)
                    inner = _chunk_messages(rec, on_schema, on_channel, unzipped) if isinstance(rec, Chunk) \
                        else None
                except StopIteration:
                    break
                except errors:
                    pos_ok = min(pos_ok, self.valid_end)
                    lost = self.size - pos_ok
                    avg = pos_ok / max(n_msgs, 1)
                    self.truncated = {"lost_bytes": int(lost), "read_bytes": int(pos_ok), "messages": n_msgs,
                                      "est_lost_messages": int(round(lost / avg)) if n_msgs else None}
                    return
                pos_ok = fh.tell()
                if inner is None:
                    if isinstance(rec, Message):
                        inner = [(rec.channel_id, rec.log_time, rec.data)]
                    elif isinstance(rec, Schema):
                        on_schema(rec)
                        continue
                    elif isinstance(rec, Channel):
                        on_channel(rec)
                        continue
                    else:
                        continue
                for channel_id, log_time, data in inner:
                    n_msgs += 1
                    ch = channels.get(channel_id)
                    if ch is None:
                        continue
                    if _scan:
                        self._scan_channels[ch[0]].count += 1
                    elif topics is None or ch[0] in topics:
                        yield ch[0], ch[1], log_time, data
        if self.valid_end < self.size and self.truncated is None:
            lost = self.size - self.valid_end
            avg = self.valid_end / max(n_msgs, 1)
            self.truncated = {"lost_bytes": int(lost), "read_bytes": int(self.valid_end), "messages": n_msgs,
                              "est_lost_messages": int(round(lost / avg)) if n_msgs else None}

    def event_samples(self, topic: str) -> dict | None:
        """The first and last chunk's messages of ``topic`` and its message count, from the summary.

        ``{"head": [cdr bytes...], "tail": [...], "n_messages": int}``: the messages of the topic in
        the chunk that starts first and in the chunk that ends last (by the chunk index's log
        times), each list in file order; two chunk reads, no scan. None without a usable summary
        (cut file, no statistics or chunk index).
        """
        from io import BytesIO

        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk

        summary = self.summary()
        if summary is None or summary.statistics is None or not summary.chunk_indexes:
            return None
        ids = {cid for cid, ch in summary.channels.items() if ch.topic == topic}
        if not ids:
            return {"head": [], "tail": [], "n_messages": 0}
        n_msgs = sum(int(summary.statistics.channel_message_counts.get(cid, 0)) for cid in ids)
        holding = [ci for ci in summary.chunk_indexes if ids & set(ci.message_index_offsets)]
        if not holding:
            return None if n_msgs else {"head": [], "tail": [], "n_messages": 0}
        first = min(holding, key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
        last = max(holding, key=lambda ci: (ci.message_end_time, ci.chunk_start_offset))

        share = [0, 0]  # bytes of the topic's messages, uncompressed bytes of the sampled chunks

        def read(ci) -> list[bytes]:
            with open(self.path, "rb") as fh:
                fh.seek(ci.chunk_start_offset)
                rec = fh.read(ci.chunk_length)
            op, length = _REC.unpack_from(rec, 0)
            if op != 0x06 or 9 + length > len(rec):
                raise ValueError("chunk index does not point at a chunk")
            chunk = Chunk.read(ReadDataStream(BytesIO(rec[9:9 + length])))
            out = [bytes(d) for cid, _, d in _chunk_messages(chunk, _ignore, _ignore) if cid in ids]
            share[0] += sum(len(d) for d in out)
            share[1] += ci.uncompressed_size
            return out

        head = read(first)
        tail = head if last is first else read(last)
        # the topic's bytes over the file: its share of the sampled chunks x every chunk holding it
        total = sum(ci.uncompressed_size for ci in holding) * share[0] / max(share[1], 1)
        return {"head": head, "tail": tail, "n_messages": n_msgs, "bytes_total": total}

    def _seek_messages(self, topics: set[str] | None, start_ns: int):
        from mcap.reader import make_reader

        fh = open(self.path, "rb")
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                fh.close()
                return None
        except Exception:  # noqa: BLE001 - no usable index: fall back to streaming
            fh.close()
            return None

        def gen():
            with fh:
                for schema, channel, msg in reader.iter_messages(topics=None if topics is None else list(topics),
                                                                 starting_at=int(start_ns), log_time_order=False):
                    yield channel.topic, normalize_type(schema.name) if schema else "", msg.log_time, msg.data
        return gen()


def rosbags_messages(reader, topics: set[str] | None, start_ns: int | None,
                     what: str) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, record time ns, serialized bytes) of a rosbags reader (ROS 2 sqlite or ROS 1),
    from ``start_ns``; an error of the reader on damaged data is one InputError naming ``what``."""
    conns = [c for c in reader.connections if topics is None or c.topic in topics]
    if not conns:
        return
    kw = {} if start_ns is None else {"start": max(0, int(start_ns))}
    it = reader.messages(connections=conns, **kw)
    n = 0
    while True:
        try:
            conn, t_ns, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - apsw / sqlite / decompressors raise many kinds on damaged data
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"{what} unreadable after {n} messages ({why})") from None
        n += 1
        yield conn.topic, normalize_type(conn.msgtype), int(t_ns), raw


class _Db3File:
    """Access to one ROS 2 sqlite3 storage file through rosbags."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.truncated = None
        from rosbags.rosbag2 import Reader

        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags/sqlite raise many kinds; all mean "unusable file"
            raise InputError(f"{path}: cannot open as a ROS 2 sqlite3 bag ({str(exc).splitlines()[0]})") from None

    def topics(self) -> list[TopicInfo]:
        return [TopicInfo(c.topic, normalize_type(c.msgtype), int(c.msgcount)) for c in self._reader.connections]

    def event_samples(self, topic: str, k: int = 20) -> dict | None:
        """The first and last ``k`` messages of ``topic`` (by timestamp) and its message count, through
        sqlite's timestamp index (two small queries, no scan); None when that is not possible
        (compressed messages, an unexpected schema)."""
        import sqlite3

        if getattr(self._reader, "compression_mode", "") not in ("", None, "none"):
            return None
        n_msgs = sum(int(c.msgcount) for c in self._reader.connections if c.topic == topic)
        try:
            con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
        except sqlite3.Error:
            return None
        try:
            row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
            if row is None:
                return {"head": [], "tail": [], "n_messages": 0}
            q = "SELECT data FROM messages WHERE topic_id = ? ORDER BY timestamp {0}, id {0} LIMIT ?"
            head = [bytes(r[0]) for r in con.execute(q.format("ASC"), (row[0], int(k)))]
            tail = [bytes(r[0]) for r in con.execute(q.format("DESC"), (row[0], int(k)))][::-1]
            # the topic's bytes: sqlite keeps each blob's length in its record header (no blob is read;
            # 1.5 ms for 517 messages), so the estimate can be per byte as for MCAP, not per message
            total = con.execute("SELECT SUM(LENGTH(data)) FROM messages WHERE topic_id = ?", (row[0],)).fetchone()[0]
        except sqlite3.Error:
            return None
        finally:
            con.close()
        return {"head": head, "tail": tail, "n_messages": n_msgs, "bytes_total": int(total or 0),
                "index": "sqlite blob lengths"}

    def messages(self, topics: set[str] | None, start_ns: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        yield from rosbags_messages(self._reader, topics, start_ns, f"{self.path.name}: sqlite3 bag")

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001
            pass


class Bag:
    """A ROS 2 bag: one file (.mcap / .db3) or a bag directory of storage files."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.files = []
        for f in _storage_files(self.path):
            self.files.append(_McapFile(f) if _kind(f) == "mcap" else _Db3File(f))

    @property
    def format(self) -> str:
        kinds = {"mcap" if isinstance(f, _McapFile) else "ros2-db3" for f in self.files}
        return "+".join(sorted(kinds))

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for f in self.files:
            for t in f.topics():
                if t.name in merged:
                    merged[t.name].count += t.count
                else:
                    merged[t.name] = TopicInfo(t.name, t.msgtype, t.count)
        return list(merged.values())

    def messages(self, topics: set[str] | None = None, start_ns: int | None = None,
                 workers: int = 1) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, log_time_ns, cdr bytes); ``start_ns`` skips messages logged before it;
        ``workers`` > 1 decompresses MCAP chunks ahead in that many threads."""
        for f in self.files:
            if isinstance(f, _McapFile):
                yield from f.messages(topics, start_ns=start_ns, workers=workers)
            else:
                yield from f.messages(topics, start_ns=start_ns)

    def event_samples(self, topic: str) -> dict | None:
        """``{"head", "tail", "n_messages"}`` of ``topic`` over the storage files (head from the first
        file holding the topic, tail from the last), without a scan; None when a file has no usable
        summary / index."""
        parts = []
        for f in self.files:
            part = f.event_samples(topic)
            if part is None:
                return None
            parts.append(part)
        held = [q for q in parts if q["head"] or q["tail"]]
        out = {"head": held[0]["head"] if held else [], "tail": held[-1]["tail"] if held else [],
               "n_messages": sum(q["n_messages"] for q in parts)}
        if all("bytes_total" in q for q in held):
            out["bytes_total"] = sum(q["bytes_total"] for q in held)
        return out

    def truncation(self) -> dict | None:
        """How much was lost if a storage file was cut (None when intact or not yet read)."""
        cuts = [f.truncated for f in self.files if f.truncated]
        if not cuts:
            return None
        return {"lost_bytes": sum(c["lost_bytes"] for c in cuts), "read_bytes": sum(c["read_bytes"] for c in cuts),
                "messages": sum(c["messages"] for c in cuts),
                "est_lost_messages": sum(c["est_lost_messages"] or 0 for c in cuts)}

    def truncation_message(self) -> str | None:
        cut = self.truncation()
        if cut is None:
            return None
        est = f" (about {cut['est_lost_messages']} messages)" if cut["est_lost_messages"] else ""
        return (f"{self.path.name}: truncated MCAP: {cut['lost_bytes']} of "
                f"{cut['lost_bytes'] + cut['read_bytes']} bytes unreadable{est}; "
                f"read {cut['messages']} messages before the cut")

    def close(self) -> None:
        for f in self.files:
            if isinstance(f, _Db3File):
                f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _file_identity(path: Path) -> tuple:
    st = path.stat()
    return str(path), st.st_size, st.st_mtime_ns


def list_topics(path: str | Path) -> list[TopicInfo]:
    """Topics of a bag with message type and message count."""
    with Bag(path) as bag:
        return bag.topics()


def _topics_line(topics: list[TopicInfo]) -> str:
    return ", ".join(f"{t.name} ({t.msgtype})" for t in topics) or "none"


# ====================================================================== event decoding


class _EventDecoder:
    """Turns the messages of one event topic into EVENT_DTYPE arrays (state across messages)."""

    def __init__(self, msgtype: str) -> None:
        self.msgtype = msgtype
        self.state = None
        self.encoding: str | None = None
        self.evt3_offset_us: int | None = None
        self.n_triggers = 0
        self.out_of_bounds = 0

    def sensor_size(self, data: bytes) -> tuple[int, int]:
        if self.msgtype in EVENT_ARRAY_TYPES:
            _, _, h, w, _, _ = cdr._event_array_layout(data)
            return int(w), int(h)
        pkt = cdr.parse_event_packet(data)
        return int(pkt.width), int(pkt.height)

    def decode(self, data: bytes) -> np.ndarray:
        if self.msgtype in EVENT_ARRAY_TYPES:
            return cdr.decode_event_array(data)[0]
        return self.decode_packet(cdr.parse_event_packet(data))

    def decode_packet(self, pkt: cdr.EventPacketMsg) -> np.ndarray:
        """The events of one parsed EventPacket (the ROS 1 reader parses its own framing, then calls this)."""
        from . import codecs

        if pkt.is_bigendian:
            raise InputError("big-endian EventPacket payloads are not supported")
        if self.encoding is None:
            self.encoding = pkt.encoding
        dec = codecs.get_decoder(pkt.encoding)
        ev, self.state = dec(pkt.events, pkt.width, pkt.height, self.state, pkt.time_base)
        self.n_triggers = self.state.n_triggers
        self.out_of_bounds = self.state.n_out_of_bounds
        if pkt.encoding == "evt3" and pkt.time_base == 0 and ev.shape[0]:
            # camera clock only: anchor it once on the first packet's header stamp
            if self.evt3_offset_us is None:
                self.evt3_offset_us = pkt.header.stamp_us - int(ev["t"][0])
            ev["t"] += self.evt3_offset_us
        return ev


class BagEventSource(EventSource):
    """What the ROS 2 and ROS 1 event readers share: the open bag handle (``self.bag``, opened on demand)
    and, from the event topic's first message, the sensor size and whether the bag can be seeked by its
    record times (:meth:`_first_message`)."""

    bag = None
    seek_margin_us = 0

    def close(self) -> None:
        if self.bag is not None:
            self.bag.close()
            self.bag = None

    def _require_open(self):
        if self.bag is None:
            self.open()
        return self.bag

    def _first_message(self, decoder, first_event_us) -> None:
        """``decoder.sensor_size`` of the first event message sets width / height; ``first_event_us(data)``
        (its first event time in us, or None) against the message's record time decides ``_seekable``:
        seek by record time only when the bag's record times follow its event times."""
        self._seekable = False
        first = self.bag.messages({self.topic})
        try:
            for _, _, rec_ns, data in first:
                w, h = decoder.sensor_size(data)
                self.width, self.height = w or None, h or None
                if self.msgtype in EVENT_ARRAY_TYPES:
                    t0 = first_event_us(data)
                    self._seekable = t0 is not None and abs(rec_ns // 1000 - t0) < self.seek_margin_us // 2
                break
        finally:
            first.close()

    def _decoded_batches(self, stop_after_us: int | None, dec, start_ns: int | None = None,
                         bar=None) -> Iterator[np.ndarray]:
        """Decoded, sensor-clipped events of the event topic in batches of about ``batch_events`` (record
        order), by ``dec.decode`` one message at a time; stops after a batch that starts at or after
        ``stop_after_us``. ``bar``: a progress bar updated with each message's events."""
        bag = self._require_open()
        cap = self.batch_events
        pending: list[np.ndarray] = []  # the codecs allocate their own arrays
        n_pending = 0
        oob_before = 0

        def flush() -> np.ndarray | None:
            nonlocal pending, n_pending
            batch, n = concat(pending), n_pending
            pending, n_pending = [], 0
            if n == 0:
                return None
            if self.width and self.height:
                batch = clip_to_sensor(batch, self.width, self.height, self.stats)
            return batch if batch.shape[0] else None

        for _, msgtype, _, data in bag.messages({self.topic}, start_ns=start_ns):
            if msgtype != self.msgtype:
                raise InputError(f"topic {self.topic} changes message type to {msgtype!r}")
            ev = dec.decode(data)
            self.stats.out_of_bounds += dec.out_of_bounds - oob_before
            oob_before = dec.out_of_bounds
            self.n_triggers = dec.n_triggers
            if bar is not None:
                bar.update(ev.shape[0])
            if ev.shape[0] == 0:
                continue
            pending.append(ev)
            n_pending += ev.shape[0]
            if n_pending >= cap:
                batch = flush()
                if batch is not None:
                    yield batch
                    if stop_after_us is not None and int(batch["t"].min()) >= stop_after_us:
                        return
        batch = flush()
        if batch is not None:
            yield batch


def clip_to_sensor_if(ev: np.ndarray, width: int | None, height: int | None) -> np.ndarray:
    """``ev`` clipped to a known sensor size (unchanged when the size is not known or ``ev`` is empty)."""
    return clip_to_sensor(ev, width, height) if width and height and ev.shape[0] else ev


def counts_and_range(event_arrays) -> tuple[list[int], int | None, int | None]:
    """``(events per array, earliest t, latest t)`` of sampled messages' decoded events (quick_info)."""
    counts, lo, hi = [], None, None
    for ev in event_arrays:
        counts.append(int(ev.shape[0]))
        if ev.shape[0]:
            a, b = int(ev["t"].min()), int(ev["t"].max())
            lo = a if lo is None else min(lo, a)
            hi = b if hi is None else max(hi, b)
    return counts, lo, hi


def _first_array_time_us(data) -> int | None:
    rng = cdr.event_array_times_range(data)
    return None if rng is None else rng[0]


class _Ros2EventSource(BagEventSource):
    """Shared implementation of the MCAP and .db3 event sources."""

    format = "ros2"

    def __init__(self, path, topic=None, strict=False, chunk_events=1_000_000, reorder_buffer_us=10_000,
                 batch_events: int | None = None, prefetch: bool = True) -> None:
        super().__init__(path, topic, strict, chunk_events, reorder_buffer_us)
        # EventArray topics of MCAP files are read and decoded in a background thread, a few batches ahead
        # (zstd and the compiled decoder release the GIL: reading overlaps with the consumer's work)
        self.prefetch = bool(prefetch)
        self._info_cache: tuple | None = None  # (file identity, SourceInfo) of the last info() scan
        self._quick_cache: tuple | None = None  # the same for quick_info()
        self._sample_encoding: str | None = None
        # decoded messages are gathered into batches of this many events before the reorder buffer
        # (disorder inside one batch is always repaired; across batches within reorder_buffer_us)
        self.batch_events = int(batch_events) if batch_events else max(1, min(200_000, self.chunk_events))
        # chunks(t_start_us) skips EventArray messages logged more than this before t_start_us
        # (only when the first message's log time is within half of it from its event times)
        self.seek_margin_us = 1_000_000
        self._seekable = False
        self.bag: Bag | None = None
        self.msgtype: str | None = None
        self.topics: list[TopicInfo] = []
        self.n_triggers = 0

    # ------------------------------------------------------------ open
    def open(self) -> None:
        self.bag = Bag(self.path)
        self.format = self.bag.format
        self.topics = self.bag.topics()
        if self.strict and self.bag.truncation():
            raise InputError(self.bag.truncation_message())
        if self.topic is not None:
            msgtype = event_topic_type(self.path.name, self.topics, self.topic)
        else:
            cands = [t for t in self.topics if t.msgtype in EVENT_TYPES]
            cut = self.bag.truncation()
            if not cands and cut and not self.topics:
                raise InputError(f"{self.path.name}: no readable MCAP record after the magic (cut or corrupt file)")
            if not cands and cut:
                raise InputError(f"{self.bag.truncation_message()}; no event topic before the cut")
            if not cands:
                raise InputError(f"{self.path.name}: no event topic (known types: {', '.join(EVENT_TYPES)}); "
                                 f"topics: {_topics_line(self.topics)}")
            if len(cands) > 1:
                raise InputError(f"{self.path.name}: several event topics, choose one with --topic: "
                                 f"{_topics_line(cands)}")
            self.topic = cands[0].name
            msgtype = cands[0].msgtype
        self.msgtype = msgtype
        self._first_message(_EventDecoder(msgtype), _first_array_time_us)

    # ------------------------------------------------------------ streaming
    def _array_batches(self, stop_after_us: int | None = None, start_ns: int | None = None,
                       workers: int = 1) -> Iterator[tuple[np.ndarray, bool, int]]:
        """EventArray topics: ``(events, sorted, n_outside)`` batches of about ``batch_events`` (file order).

        Each message is decoded and clipped to the sensor in one compiled pass
        straight into the batch (:func:`cdr.decode_event_array_clipped`);
        ``sorted`` says the batch's times never decrease (then the reorder
        buffer passes it on without copying), ``n_outside`` counts the events
        dropped outside the sensor. Every batch is a fresh array.
        """
        bag = self._require_open()
        cap = self.batch_events
        width, height = self.width, self.height
        decode = cdr.decode_event_array_clipped
        layout_of = cdr._event_array_layout
        buf = empty_events(cap)
        raw = buf.view(np.uint8)
        fill = oob = 0
        ordered = True
        first = last = 0
        for _, msgtype, _, data in bag.messages({self.topic}, start_ns=start_ns, workers=workers):
            if msgtype != self.msgtype:
                raise InputError(f"topic {self.topic} changes message type to {msgtype!r}")
            layout = layout_of(data)
            n = layout[4]
            if n == 0:
                continue
            if fill + n > buf.shape[0]:
                if fill or oob:
                    yield buf[:fill], ordered, oob
                    if fill and stop_after_us is not None and \
                            (first if ordered else int(buf["t"][:fill].min())) >= stop_after_us:
                        return
                buf = empty_events(max(cap, n))
                raw = buf.view(np.uint8)
                fill = oob = 0
                ordered = True
            w, o, srt, f, l_ = decode(data, layout, buf, fill, width, height, raw)
            oob += o
            if w:
                if fill == 0:
                    first = f
                elif f < last:
                    ordered = False
                ordered = ordered and srt
                last = l_
                fill += w
            if fill >= cap:
                yield buf[:fill], ordered, oob
                if stop_after_us is not None and (first if ordered else int(buf["t"][:fill].min())) >= stop_after_us:
                    return
                buf = empty_events(cap)
                raw = buf.view(np.uint8)
                fill = oob = 0
                ordered = True
        if fill or oob:
            yield buf[:fill], ordered, oob

    def _threaded(self) -> bool:
        return self.prefetch and all(isinstance(f, _McapFile) for f in self._require_open().files)

    def _counted(self, batches) -> Iterator[tuple[np.ndarray, bool]]:
        for batch, ordered, oob in batches:
            self.stats.out_of_bounds += oob
            if batch.shape[0]:
                yield batch, ordered

    def chunks(self, t_start_us: int | None = None, t_end_us: int | None = None) -> Iterator[np.ndarray]:
        """Time-sorted event chunks (at most ``chunk_events`` each) of ``[t_start_us, t_end_us)``."""
        self._require_open()
        self.stats = StreamStats()
        self.n_triggers = 0
        dec = _EventDecoder(self.msgtype)
        self.decoder = dec
        stop = None if t_end_us is None else int(t_end_us) + self.reorder_buffer_us
        start_ns = None
        if t_start_us is not None and self._seekable:
            start_ns = (int(t_start_us) - self.seek_margin_us) * 1000
        if self.msgtype in EVENT_ARRAY_TYPES:
            def make(stop=stop, start_ns=start_ns):
                return self._array_batches(stop, start_ns)
            batches = prefetch(make) if self._threaded() else make()
            ordered = reorder_flagged(self._counted(batches), self.reorder_buffer_us, self.stats)
        else:
            batches = self._decoded_batches(stop, dec, start_ns)
            ordered = reorder(batches, self.reorder_buffer_us, self.stats)
        try:
            yield from self._cut(ordered, t_start_us, t_end_us)
        finally:
            ordered.close()
            batches.close()  # stops the reader thread when the consumer stops early
        self._finish()

    def _cut(self, ordered, t_start_us: int | None, t_end_us: int | None) -> Iterator[np.ndarray]:
        out: list[np.ndarray] = []
        for c in ordered:
            if t_start_us is not None and c["t"][0] < t_start_us:
                c = c[np.searchsorted(c["t"], t_start_us, side="left"):]
            if t_end_us is not None and c.shape[0] and c["t"][-1] >= t_end_us:
                c = c[:np.searchsorted(c["t"], t_end_us, side="left")]
                if c.shape[0]:
                    out.append(c)
                break
            if c.shape[0] == 0:
                continue
            # the reorder buffer releases about one batch at a time: pass it on, split to chunk_events
            for k in range(0, c.shape[0], self.chunk_events):
                yield c[k:k + self.chunk_events]
        for c in out:
            for k in range(0, c.shape[0], self.chunk_events):
                yield c[k:k + self.chunk_events]

    def _finish(self) -> None:
        self.stats.warn(self.path.name)
        msg = self.bag.truncation_message() if self.bag is not None else None
        if msg:
            if self.strict:
                raise InputError(msg)
            warnings.warn(msg, DataWarning, stacklevel=3)

    # ------------------------------------------------------------ info
    def info(self, progress_bar: bool = False) -> SourceInfo:
        """Scan the event topic: counts (ON / OFF / triggers), time range, sensor size, topics."""
        from ._stream import progress

        bag = self._require_open()
        key = (tuple(_file_identity(f.path) for f in bag.files), self.topic, self.reorder_buffer_us,
               self.batch_events, self.width, self.height, self.strict)
        if self._info_cache is not None and self._info_cache[0] == key:
            return self._info_cache[1]  # the same files, unchanged since the last scan
        with warnings.catch_warnings(record=True) as caught, \
                progress(None, self.path.name, unit="ev", enabled=progress_bar) as bar:
            warnings.simplefilter("always", DataWarning)
            scan = self._scan_sorted(bar) if self.msgtype in EVENT_ARRAY_TYPES else None
            if scan is None:  # an EventPacket topic, or a stream out of time order: the reorder buffer decides
                n = n_on = 0
                t0 = t1 = None
                bar.reset()
                for c in self.chunks():
                    bar.update(c.shape[0])
                    n += c.shape[0]
                    n_on += int(np.count_nonzero(c["p"] > 0))
                    t0 = int(c["t"][0]) if t0 is None else t0
                    t1 = int(c["t"][-1])
            else:
                n, n_on, t0, t1 = scan
        dec = self.decoder
        bag = self.bag
        ev_topic = next(t for t in self.topics if t.name == self.topic)
        extra = {"message_types": {t.name: t.msgtype for t in self.topics},
                 "event_messages": ev_topic.count,
                 "out_of_bounds": self.stats.out_of_bounds, "reordered": self.stats.reordered,
                 "dropped_late": self.stats.dropped_late}
        cut = bag.truncation()
        if cut:
            extra["truncated"] = cut
        info = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                          t_start_us=t0, t_end_us=None if t1 is None else t1 + 1, n_events=n, n_on=n_on,
                          n_off=n - n_on, n_triggers=self.n_triggers, event_topic=self.topic,
                          encoding=dec.encoding if self.msgtype == EVENT_PACKET_TYPE else self.msgtype,
                          topics=[TopicInfo(t.name, t.msgtype, t.count) for t in self.topics], extra=extra,
                          warnings=[str(w.message) for w in caught if issubclass(w.category, DataWarning)])
        self._info_cache = (key, info)
        return info

    def quick_info(self) -> SourceInfo:
        """Sensor size, time range and topics from the bag's summary, without scanning the events.

        MCAP: the statistics (message counts per channel) and the chunk index (the first and the
        last chunk holding the event topic are read and their event messages decoded); ``.db3``:
        the message counts and the first / last event messages through sqlite's timestamp index.
        The time range is exact for a time-sorted stream (first / last event inside the sensor of
        those messages); ``n_events`` is an estimate (event messages x mean events per sampled
        message; ``exact`` False, ``n_on`` / ``n_off`` 0). An exact :meth:`info` already computed
        for these files is returned instead. Without a usable summary (a cut MCAP, compressed
        .db3 messages) this is :meth:`info`, the full scan, with its warnings.
        """
        bag = self._require_open()
        key = (tuple(_file_identity(f.path) for f in bag.files), self.topic, self.reorder_buffer_us,
               self.batch_events, self.width, self.height, self.strict)
        if self._info_cache is not None and self._info_cache[0] == key:
            return self._info_cache[1]
        if self._quick_cache is not None and self._quick_cache[0] == key:
            return self._quick_cache[1]
        try:
            sample = bag.event_samples(self.topic)
            rng = None if sample is None else self._sample_range(sample)
        except Exception:  # noqa: BLE001 - any sampling failure: the full scan decides (and reports real errors)
            rng = None
        if rng is None:  # no usable summary (cut or unindexed MCAP, ...): the full scan, with its warnings
            info = self.info()
            info.extra.setdefault("quick", {"n_events": "counted (no usable summary)",
                                            "time_range": "counted (no usable summary)"})
            return info
        t0, t1, n_est, how = rng
        ev_topic = next(t for t in self.topics if t.name == self.topic)
        extra = {"message_types": {t.name: t.msgtype for t in self.topics}, "event_messages": ev_topic.count,
                 "quick": how}
        info = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                          t_start_us=t0, t_end_us=None if t1 is None else t1 + 1, n_events=n_est,
                          event_topic=self.topic,
                          encoding=self._sample_encoding if self.msgtype == EVENT_PACKET_TYPE else self.msgtype,
                          topics=[TopicInfo(t.name, t.msgtype, t.count) for t in self.topics], extra=extra,
                          exact=False)
        self._quick_cache = (key, info)
        return info

    def _sample_range(self, sample: dict) -> tuple[int | None, int | None, int, dict] | None:
        """(first t, last t, estimated events, how) from the sampled head / tail messages; None when the
        samples hold no event inside the sensor (then only a scan can tell)."""
        n_msgs = int(sample["n_messages"])
        if n_msgs == 0:
            return None, None, 0, {"n_events": "no event message", "time_range": "none"}
        self._sample_encoding = None

        arrays = self.msgtype in EVENT_ARRAY_TYPES

        def decode(msgs: list[bytes], offset_us: int | None = None) -> tuple[list[int], int | None, int | None,
                                                                             int | None]:
            """(events per message, first t, last t, the EVT 3 clock offset used)"""
            dec = _EventDecoder(self.msgtype)  # in file order: stateful codecs see the packets in sequence
            dec.evt3_offset_us = offset_us  # an EVT 3 camera clock stays anchored on the first packet
            def events(data):
                if arrays:  # the reader's own compiled decode + clip (no extra kernel to load)
                    layout = cdr._event_array_layout(data)
                    ev = empty_events(layout[4])
                    return ev[:cdr.decode_event_array_clipped(data, layout, ev, 0, self.width, self.height)[0]]
                return clip_to_sensor_if(dec.decode(data), self.width, self.height)

            counts, lo, hi = counts_and_range(events(data) for data in msgs)
            self._sample_encoding = self._sample_encoding or dec.encoding
            return counts, lo, hi, dec.evt3_offset_us

        head_n, t0, _, offset_us = decode(sample["head"])
        tail_n, _, t1, _ = decode(sample["tail"], offset_us)
        end_how = "last event of the last event messages"
        if not arrays and sample["tail"]:
            # a packet codec's clock can carry state (EVT 3 time-high rollovers) that a decoder started
            # at the tail does not have: trust the tail decode only near the last packet's header stamp
            stamp = int(cdr.parse_event_packet(sample["tail"][-1]).header.stamp_us)
            if t1 is None or abs(t1 - stamp) > 1_000_000:
                t1, end_how = stamp, "header stamp of the last event packet"
        if t0 is None or t1 is None or t1 < t0:
            return None
        msgs = sample["head"] + (sample["tail"] if sample["tail"] is not sample["head"] else [])
        counted = head_n + (tail_n if sample["tail"] is not sample["head"] else [])
        n_est, est = estimate_events(counted, [len(d) for d in msgs], sample.get("bytes_total"), n_msgs,
                                     sample.get("index", "chunk index"))
        how = {"n_events": est,
               "time_range": f"first event of the first event messages (exact when time-sorted) .. {end_how}"}
        return t0, t1, n_est, how

    def _scan_sorted(self, bar) -> tuple[int, int, int | None, int | None] | None:
        """``(n, n_on, first t, last t)`` of an EventArray topic in one pass without the reorder buffer.

        Counts each message in one compiled pass over its bytes (nothing
        decoded into arrays; MCAP chunks decompressed ahead on every core:
        nothing else runs meanwhile). Exact when the stream is in time order
        (then the reorder buffer changes nothing); None as soon as a message
        is out of order (the caller scans through :meth:`chunks` instead).
        """
        bag = self._require_open()
        self.stats = StreamStats()
        self.n_triggers = 0
        self.decoder = _EventDecoder(self.msgtype)
        n = n_on = 0
        t0 = t1 = None
        workers = max(1, min(4, os.cpu_count() or 1)) if self.prefetch else 1
        scan, layout_of = cdr.event_array_scan, cdr._event_array_layout
        width, height = self.width, self.height
        msgs = bag.messages({self.topic}, workers=workers)
        pending = 0
        try:
            for _, msgtype, _, data in msgs:
                if msgtype != self.msgtype:
                    raise InputError(f"topic {self.topic} changes message type to {msgtype!r}")
                m, out, on, ordered, first, last = scan(data, layout_of(data), width, height)
                self.stats.out_of_bounds += out
                if m == 0:
                    continue
                if not ordered or (t1 is not None and first < t1):
                    return None
                n += m
                n_on += on
                t0 = first if t0 is None else t0
                t1 = last
                pending += m
                if pending >= 200_000:
                    bar.update(pending)
                    pending = 0
        finally:
            msgs.close()
        bar.update(pending)
        self._finish()
        return n, n_on, t0, t1

    def camera_info(self):
        """The bag's own event-camera calibration (``sensor_msgs/CameraInfo``), or None."""
        return read_camera_info(self.path)


class McapEventSource(_Ros2EventSource):
    """Events of a ROS 2 MCAP bag (file or bag directory)."""

    format = "mcap"


class Db3EventSource(_Ros2EventSource):
    """Events of a ROS 2 sqlite3 (.db3) bag (file or bag directory)."""

    format = "ros2-db3"


# ====================================================================== other streams


def _deserialize(data: bytes, msgtype: str):
    try:
        return typestore().deserialize_cdr(bytes(data), msgtype)
    except KeyError:
        raise InputError(f"unknown message type {msgtype!r}") from None
    except Exception as exc:  # noqa: BLE001 - rosbags raises assorted errors on bad bytes
        raise InputError(f"cannot deserialise a {msgtype} message ({str(exc).splitlines()[0]})") from None


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def event_topic_type(name: str, topics: list[TopicInfo], topic: str) -> str:
    """The message type of the event topic a user asked for (``--topic``); one clear InputError when the
    file ``name`` has no such topic or it holds no event messages."""
    by_name = {t.name: t for t in topics}
    if topic not in by_name:
        raise InputError(f"{name}: no topic {topic!r}; available topics: {_topics_line(topics)}")
    msgtype = by_name[topic].msgtype
    if msgtype not in EVENT_TYPES:
        raise InputError(f"{name}: topic {topic} has message type {msgtype!r}, "
                         f"not an event message ({', '.join(EVENT_TYPES)})")
    return msgtype


def estimate_events(counted: list[int], sizes: list[int], bytes_total: int | None, n_msgs: int,
                    index: str) -> tuple[int, str]:
    """Events in a topic from a sample of its messages: ``(estimate, how it was made)``.

    ``counted`` / ``sizes``: events and bytes of each sampled message. With the topic's byte total
    (from the file's ``index``), events per sampled byte x those bytes; else the mean events per sampled
    message x ``n_msgs``.
    """
    if bytes_total:
        per_byte = sum(counted) / max(sum(sizes), 1)
        return int(round(per_byte * bytes_total)), (
            f"estimate: {bytes_total / 1e6:.1f} MB of event messages ({index}) x "
            f"{per_byte:.4f} events per byte ({len(counted)} sampled messages)")
    per_msg = sum(counted) / max(len(counted), 1)
    return int(round(per_msg * n_msgs)), (f"estimate: {n_msgs} event messages x {per_msg:.0f} events per message "
                                          f"(mean of {len(counted)} sampled messages)")


def _checked_topic(bag, path, topic: str, allowed: tuple[str, ...]) -> TopicInfo:
    """The bag's ``topic``; one clear InputError when it is missing or of another type than ``allowed``."""
    topics = {t.name: t for t in bag.topics()}
    if topic not in topics:
        raise InputError(f"{Path(path).name}: no topic {topic!r}; available topics: "
                         f"{_topics_line(list(topics.values()))}")
    mt = topics[topic].msgtype
    if mt not in allowed:
        raise InputError(f"{Path(path).name}: topic {topic} has type {mt!r}, expected one of {', '.join(allowed)}")
    return topics[topic]


def _topic_messages(path, topic: str, allowed: tuple[str, ...]):
    """(msgtype, deserialised message) of one topic, checking its type."""
    with Bag(path) as bag:
        _checked_topic(bag, path, topic, allowed)
        for _, msgtype, _, data in bag.messages({topic}):
            yield msgtype, _deserialize(data, msgtype)
        msg = bag.truncation_message()
        if msg:
            warnings.warn(msg, DataWarning, stacklevel=3)


def _T_from_pose(pose) -> np.ndarray:
    from ..geometry import rot_from_quat_xyzw

    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = rot_from_quat_xyzw([q.x, q.y, q.z, q.w])
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


_POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry",
               "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/TransformStamped")


def _pose_of(msgtype: str, msg):
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return msg.pose
    if msgtype == "geometry_msgs/msg/TransformStamped":
        tr = msg.transform

        class _P:  # Transform -> Pose-like
            position = tr.translation
            orientation = tr.rotation
        return _P
    return msg.pose.pose  # Odometry, PoseWithCovarianceStamped


def iter_poses(path, topic: str) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_us, T (4, 4))`` of each message of a pose topic, in the bag's order, read as it goes.

    Accepts PoseStamped, Odometry (its pose), PoseWithCovarianceStamped and
    TransformStamped. ``t_us`` is the header stamp. The topic and its type are checked
    at the first ``next()`` (one clear InputError).
    """
    for msgtype, msg in _topic_messages(path, topic, _POSE_TYPES):
        yield _stamp_ns(msg.header) // 1000, _T_from_pose(_pose_of(msgtype, msg))


def check_topic(path, topic: str, allowed: tuple[str, ...] = _POSE_TYPES) -> int:
    """The number of messages of ``topic`` (from the bag's summary); one clear InputError when the topic
    is missing or of another type than ``allowed``."""
    with Bag(path) as bag:
        return int(_checked_topic(bag, path, topic, allowed).count)


def collect_poses(poses) -> tuple[np.ndarray, np.ndarray]:
    """``(t_us (N,) int64, T (N, 4, 4))`` of an iterator of ``(t_us, T)`` (a pose topic all at once)."""
    ts, Ts = [], []
    for t_us, T in poses:
        ts.append(t_us)
        Ts.append(T)
    return np.asarray(ts, dtype=np.int64), (np.asarray(Ts) if Ts else np.zeros((0, 4, 4)))


def read_poses(path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamped poses of a topic: ``(t_us (N,) int64, T (N, 4, 4))`` (:func:`iter_poses`, all at once)."""
    return collect_poses(iter_poses(path, topic))


def read_odometry(path, topic: str) -> dict:
    """``nav_msgs/Odometry``: dict(t_us, T, v_lin, v_ang, pose_cov, twist_cov, frame_id, child_frame_id).

    ``v_lin`` / ``v_ang`` are the twist as stored (ROS: in the child frame).
    """
    ts, Ts, vl, va, pc, tc = [], [], [], [], [], []
    frame = child = ""
    for _, msg in _topic_messages(path, topic, ("nav_msgs/msg/Odometry",)):
        ts.append(_stamp_ns(msg.header) // 1000)
        Ts.append(_T_from_pose(msg.pose.pose))
        tw = msg.twist.twist
        vl.append([tw.linear.x, tw.linear.y, tw.linear.z])
        va.append([tw.angular.x, tw.angular.y, tw.angular.z])
        pc.append(np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6))
        tc.append(np.asarray(msg.twist.covariance, dtype=float).reshape(6, 6))
        frame, child = msg.header.frame_id, msg.child_frame_id
    n = len(ts)
    return {"t_us": np.asarray(ts, dtype=np.int64), "T": np.asarray(Ts).reshape(n, 4, 4),
            "v_lin": np.asarray(vl, dtype=float).reshape(n, 3), "v_ang": np.asarray(va, dtype=float).reshape(n, 3),
            "pose_cov": np.asarray(pc).reshape(n, 6, 6), "twist_cov": np.asarray(tc).reshape(n, 6, 6),
            "frame_id": frame, "child_frame_id": child}


_IMAGE_ENCODINGS = {  # encoding -> (dtype, channels)
    "32FC1": ("f4", 1), "16UC1": ("u2", 1), "mono16": ("u2", 1), "mono8": ("u1", 1), "8UC1": ("u1", 1),
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "8UC3": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "32FC3": ("f4", 3), "64FC1": ("f8", 1),
}


def image_to_array(msg) -> np.ndarray:
    """``sensor_msgs/Image`` -> numpy array (H, W) or (H, W, C), honouring ``step`` and endianness."""
    enc = msg.encoding
    if enc not in _IMAGE_ENCODINGS:
        raise InputError(f"unsupported image encoding {enc!r} (supported: {', '.join(_IMAGE_ENCODINGS)})")
    dt, ch = _IMAGE_ENCODINGS[enc]
    dtype = np.dtype(("<" if not msg.is_bigendian else ">") + dt) if dt != "u1" else np.dtype("u1")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    row = w * ch * dtype.itemsize
    if step < row or raw.shape[0] < step * h:
        raise InputError(f"image data too short for {w}x{h} {enc} (step {step}, {raw.shape[0]} bytes)")
    img = raw[: step * h].reshape(h, step)[:, :row].copy().view(dtype)
    img = img.reshape(h, w, ch) if ch > 1 else img.reshape(h, w)
    return img.astype(dtype.newbyteorder("="), copy=False)


def iter_images(path, topic: str) -> Iterator[tuple[int, np.ndarray, str]]:
    """``(t_us, array, encoding)`` of an Image or CompressedImage topic.

    Image: the array in its own encoding (32FC1 float32 metres, 16UC1 uint16,
    rgb8 / bgr8 (H, W, 3), mono8 ...). CompressedImage: decoded with
    ``cv2.imdecode``; colour images come back as ``rgb8``, grey as ``mono8``
    (``mono16`` for 16-bit PNG).
    """
    for msgtype, msg in _topic_messages(path, topic, ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")):
        t_us = _stamp_ns(msg.header) // 1000
        if msgtype == "sensor_msgs/msg/Image":
            yield t_us, image_to_array(msg), msg.encoding
            continue
        import cv2

        img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{topic}: cannot decode a {msg.format!r} compressed image")
        if img.ndim == 3 and img.shape[2] == 3:
            yield t_us, cv2.cvtColor(img, cv2.COLOR_BGR2RGB), "rgb8"
        elif img.ndim == 3 and img.shape[2] == 4:
            yield t_us, cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA), "rgba8"
        else:
            yield t_us, img, ("mono16" if img.dtype == np.uint16 else "mono8")


def _camera_from_msg(msg):
    from ..camera import from_camera_info

    K = np.asarray(msg.k, dtype=float).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(K)):
        return None  # uncalibrated camera_info
    name = msg.header.frame_id or "camera"
    return from_camera_info(int(msg.width), int(msg.height), K, np.asarray(msg.d, dtype=float),
                            msg.distortion_model or "plumb_bob", name)


def read_camera_info(path, topic: str | None = None):
    """The first ``sensor_msgs/CameraInfo`` of ``topic`` (or of the event camera's topic) as a CameraModel.

    Without ``topic``: the CameraInfo topic sharing the event topic's namespace
    (e.g. ``/dvs/camera_info`` next to ``/dvs/events``), else one whose name
    mentions dvs / event, else the first. None when the bag has none (or it is
    uncalibrated).
    """
    ci = "sensor_msgs/msg/CameraInfo"
    if topic is None:
        topics = list_topics(path)
        infos = [t.name for t in topics if t.msgtype == ci]
        if not infos:
            return None
        ev_ns = [t.name.rsplit("/", 1)[0] for t in topics if t.msgtype in EVENT_TYPES]
        ranked = sorted(infos, key=lambda n: (n.rsplit("/", 1)[0] not in ev_ns,
                                              not any(k in n.lower() for k in ("dvs", "event")), n))
        topic = ranked[0]
    msgs = _topic_messages(path, topic, (ci,))
    try:
        for _, msg in msgs:
            return _camera_from_msg(msg)
    finally:
        msgs.close()
    return None


# ====================================================================== writer


def _time_fields(t_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return int(sec), int(nsec)


class McapWriter:
    """Write a ROS 2 MCAP bag (``ros2msg`` schemas, CDR). Use as a context manager.

    Message log times are the header stamps (``t_us``; for events
    ``stamp_us``, default the packet's first event time).
    """

    def __init__(self, path: str | Path, compression: str = "zstd", chunk_size: int = 1 << 20) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        if compression not in ("zstd", "lz4", "none"):
            raise InputError(f"MCAP compression must be zstd, lz4 or none, got {compression!r}")
        try:
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"cannot write {self.path}: {exc.strerror}") from None
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self._w.start(profile="ros2", library="evperiscope")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self._store = typestore()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._w.finish()
            self._fh.close()

    def _channel(self, topic: str, msgtype: str) -> int:
        msgtype = normalize_type(msgtype)
        if topic in self._channels:
            cid, mt = self._channels[topic]
            if mt != msgtype:
                raise InputError(f"topic {topic} already carries {mt}, cannot write {msgtype}")
            return cid
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._w.register_schema(name=msgtype, encoding="ros2msg",
                                                             data=schema_text(msgtype).encode())
        cid = self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype])
        self._channels[topic] = (cid, msgtype)
        return cid

    def write_raw(self, topic: str, msgtype: str, data: bytes, t_ns: int) -> None:
        """One already serialised CDR message."""
        cid = self._channel(topic, msgtype)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(channel_id=cid, log_time=int(t_ns), data=bytes(data), publish_time=int(t_ns),
                            sequence=seq)

    def _write_obj(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        self.write_raw(topic, msgtype, bytes(self._store.serialize_cdr(msg, msgtype)), t_ns)

    def _header(self, t_ns: int, frame_id: str):
        T = self._store.types
        sec, nsec = _time_fields(t_ns)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                       frame_id=str(frame_id))

    # ------------------------------------------------------------ events
    def write_events(self, topic: str, events: np.ndarray, width: int, height: int, frame_id: str = "dvs",
                     stamp_us: int | None = None, msgtype: str = "dv_ros2_msgs/msg/EventArray") -> None:
        """One EventArray message (``msgtype``: dv_ros2_msgs / dvs_msgs / prophesee_event_msgs)."""
        msgtype = normalize_type(msgtype)
        if msgtype not in EVENT_ARRAY_TYPES:
            raise InputError(f"write_events writes {', '.join(EVENT_ARRAY_TYPES)}, not {msgtype!r}")
        if events.dtype != EVENT_DTYPE:
            raise InputError("write_events expects an EVENT_DTYPE array")
        if stamp_us is None:
            stamp_us = int(events["t"][0]) if events.shape[0] else 0
        data = cdr.encode_event_array(events, width, height, frame_id, stamp_ns=int(stamp_us) * 1000)
        self.write_raw(topic, msgtype, data, int(stamp_us) * 1000)

    def write_event_packet(self, topic: str, payload, width: int, height: int, encoding: str,
                           time_base_ns: int, stamp_us: int, seq: int | None = None, frame_id: str = "dvs") -> None:
        """One ``event_camera_msgs/EventPacket`` with an already encoded payload."""
        if seq is None:
            seq = self._seq.get(topic, 0)
        data = cdr.encode_event_packet(payload, width, height, encoding, time_base=time_base_ns, seq=seq,
                                       stamp_ns=int(stamp_us) * 1000, frame_id=frame_id)
        self.write_raw(topic, EVENT_PACKET_TYPE, data, int(stamp_us) * 1000)

    # ------------------------------------------------------------ geometry
    def _pose(self, T_in):
        from ..geometry import quat_xyzw_from_rot

        T = np.asarray(T_in, dtype=float).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            raise InputError("pose contains NaN or infinite values")
        q = quat_xyzw_from_rot(T[:3, :3])
        Ty = self._store.types
        return Ty["geometry_msgs/msg/Pose"](
            position=Ty["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=Ty["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                           w=float(q[3])))

    def _twist(self, v_lin, v_ang):
        Ty = self._store.types
        vl = np.asarray(v_lin, dtype=float).reshape(3)
        va = np.asarray(v_ang, dtype=float).reshape(3)
        V = Ty["geometry_msgs/msg/Vector3"]
        return Ty["geometry_msgs/msg/Twist"](linear=V(x=float(vl[0]), y=float(vl[1]), z=float(vl[2])),
                                             angular=V(x=float(va[0]), y=float(va[1]), z=float(va[2])))

    def write_pose(self, topic: str, t_us: int, T, frame_id: str) -> None:
        """``geometry_msgs/PoseStamped`` of a 4x4 transform."""
        mt = "geometry_msgs/msg/PoseStamped"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), pose=self._pose(T))
        self._write_obj(topic, mt, msg, t_ns)

    def write_twist(self, topic: str, t_us: int, v_lin, v_ang, frame_id: str) -> None:
        """``geometry_msgs/TwistStamped``."""
        mt = "geometry_msgs/msg/TwistStamped"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), twist=self._twist(v_lin, v_ang))
        self._write_obj(topic, mt, msg, t_ns)

    def write_odometry(self, topic: str, t_us: int, T, v_lin, v_ang, frame_id: str, child_frame_id: str,
                       pose_cov=None, twist_cov=None) -> None:
        """``nav_msgs/Odometry`` (covariances 6x6, zeros by default)."""
        mt = "nav_msgs/msg/Odometry"
        Ty = self._store.types
        t_ns = int(t_us) * 1000
        pc = np.zeros(36) if pose_cov is None else np.asarray(pose_cov, dtype=np.float64).reshape(36)
        tc = np.zeros(36) if twist_cov is None else np.asarray(twist_cov, dtype=np.float64).reshape(36)
        msg = Ty[mt](header=self._header(t_ns, frame_id), child_frame_id=str(child_frame_id),
                     pose=Ty["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(T), covariance=pc),
                     twist=Ty["geometry_msgs/msg/TwistWithCovariance"](twist=self._twist(v_lin, v_ang),
                                                                       covariance=tc))
        self._write_obj(topic, mt, msg, t_ns)

    # ------------------------------------------------------------ images
    def write_image(self, topic: str, t_us: int, array: np.ndarray, encoding: str, frame_id: str) -> None:
        """``sensor_msgs/Image`` (32FC1, 16UC1, rgb8, mono8, ... little-endian)."""
        if encoding not in _IMAGE_ENCODINGS:
            raise InputError(f"unsupported image encoding {encoding!r} (supported: {', '.join(_IMAGE_ENCODINGS)})")
        dt, ch = _IMAGE_ENCODINGS[encoding]
        a = np.ascontiguousarray(np.asarray(array).astype("<" + dt if dt != "u1" else "u1", copy=False))
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != ch) or (a.ndim == 2 and ch != 1):
            raise InputError(f"image of shape {a.shape} does not match encoding {encoding}")
        h, w = a.shape[:2]
        mt = "sensor_msgs/msg/Image"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), height=h, width=w, encoding=encoding,
                                    is_bigendian=0, step=w * ch * a.dtype.itemsize,
                                    data=a.reshape(-1).view(np.uint8))
        self._write_obj(topic, mt, msg, t_ns)

    def write_compressed_image(self, topic: str, t_us: int, data: bytes, format: str, frame_id: str) -> None:
        """``sensor_msgs/CompressedImage`` (``format`` e.g. "jpeg" or "png")."""
        mt = "sensor_msgs/msg/CompressedImage"
        t_ns = int(t_us) * 1000
        msg = self._store.types[mt](header=self._header(t_ns, frame_id), format=str(format),
                                    data=np.frombuffer(bytes(data), dtype=np.uint8))
        self._write_obj(topic, mt, msg, t_ns)

    def write_camera_info(self, topic: str, cam, t_us: int, frame_id: str = "dvs") -> None:
        """``sensor_msgs/CameraInfo`` of a CameraModel (raw calibration; P = the rectified K_rect)."""
        mt = "sensor_msgs/msg/CameraInfo"
        Ty = self._store.types
        t_ns = int(t_us) * 1000
        if cam.model == "fisheye":
            dm = "equidistant"
        elif cam.D.size > 5:
            dm = "rational_polynomial"
        else:
            dm = "plumb_bob"
        P = np.zeros((3, 4))
        P[:, :3] = cam.K_rect
        roi = Ty["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = Ty[mt](header=self._header(t_ns, frame_id), height=int(cam.height), width=int(cam.width),
                     distortion_model=dm, d=np.asarray(cam.D, dtype=np.float64).copy(),
                     k=cam.K.reshape(9).astype(np.float64), r=np.eye(3).reshape(9), p=P.reshape(12),
                     binning_x=0, binning_y=0, roi=roi)
        self._write_obj(topic, mt, msg, t_ns)


# ====================================================================== benchmark


def bench_decode(n_events: int = 1_000_000, repeats: int = 3, seed: int = 0) -> list[tuple[str, float]]:
    """Measured EventArray CDR decode (and encode) throughput, events/s.

    Returns ``[(format, events_per_s), ...]``: the compiled CDR decoder on
    one message of ``n_events`` (best of ``repeats``), alone and with the
    sensor clip in the same pass (what the reader runs), on 1000-event
    messages, the encoder, and whole MCAP files read by
    :class:`McapEventSource` (1 ms packets, zstd, reorder buffer; with and
    without the background thread) and its ``info()`` scan.
    """
    import tempfile

    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, n_events * 2, n_events)).astype(np.int64) + 1_700_000_000_000_000
    ev = empty_events(n_events)
    ev["x"] = rng.integers(0, 640, n_events)
    ev["y"] = rng.integers(0, 480, n_events)
    ev["t"] = t
    ev["p"] = rng.integers(0, 2, n_events)

    def best(fn) -> float:
        dt = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            dt.append(time.perf_counter() - t0)
        return min(dt)

    data = cdr.encode_event_array(ev, 640, 480)
    out = [("EventArray CDR decode, one message (numba pass over the bytes)", n_events / best(lambda: cdr.decode_event_array(data)))]
    layout = cdr._event_array_layout(data)
    dst = empty_events(n_events)
    dst_u8 = dst.view(np.uint8)
    out.append(("EventArray CDR decode + sensor clip, one pass (the reader's kernel)",
                n_events / best(lambda: cdr.decode_event_array_clipped(data, layout, dst, 0, 640, 480, dst_u8))))
    small = [cdr.encode_event_array(ev[k:k + 1000], 640, 480) for k in range(0, n_events, 1000)]

    def decode_small():
        for m in small:
            cdr.decode_event_array(m)
    out.append(("EventArray CDR decode, 1000-event messages", n_events / best(decode_small)))
    out.append(("EventArray CDR encode, one message", n_events / best(lambda: cdr.encode_event_array(ev, 640, 480))))
    with tempfile.TemporaryDirectory() as d:
        for rate_mev in (1, 10):
            p = Path(d) / f"bench{rate_mev}.mcap"
            ev["t"] = t[0] + np.arange(n_events, dtype=np.int64) // rate_mev  # rate_mev events per us
            with McapWriter(p) as w:
                for k in range(0, n_events, 1000 * rate_mev):  # 1 ms packets
                    w.write_events("/dvs/events", ev[k:k + 1000 * rate_mev], 640, 480)

            def read_all(p=p, thread=True):
                with McapEventSource(p, prefetch=thread) as src:
                    for _ in src.chunks():
                        pass

            def info(p=p):
                with McapEventSource(p) as src:
                    src.info()
            out.append((f"McapEventSource EventArray, {rate_mev} Mev/s in 1 ms packets (zstd, reorder)",
                        n_events / best(read_all)))
            out.append((f"McapEventSource EventArray, {rate_mev} Mev/s, no reader thread",
                        n_events / best(lambda: read_all(thread=False))))
            out.append((f"McapEventSource.info() scan, {rate_mev} Mev/s", n_events / best(info)))
    return out


__all__ = ["Bag", "McapEventSource", "Db3EventSource", "McapWriter", "read_poses", "read_odometry",
           "iter_images", "image_to_array", "read_camera_info", "list_topics", "bench_decode"]
