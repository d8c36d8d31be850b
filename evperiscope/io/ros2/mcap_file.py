"""One MCAP file read as a stream of records, tolerating a truncated file.

mcap's stream reader walks the file (schemas, channels, chunks, a cut end);
the message records inside each chunk are split here with ``struct`` rather
than by mcap's per-field record parsing. Chunks can be decompressed a few
ahead in threads (zstd and lz4 release the GIL).
"""

from __future__ import annotations

import os
import struct
from collections import deque
from collections.abc import Iterator
from pathlib import Path

from ...errors import InputError
from ..source import TopicInfo
from .messages import normalize_type


MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 256 << 20
"""Largest uncompressed chunk accepted (bytes): a larger claimed size is damage, refused before allocating."""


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
    """The records of an MCAP chunk, decompressed (zstd and lz4 release the GIL).

    A claimed size over :data:`MAX_CHUNK_BYTES` (the chunk's or the zstd frame's) and a decoder's
    failure raise ValueError before anything that large is allocated.
    """
    size = int(chunk.uncompressed_size)
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"MCAP chunk claims {size} uncompressed bytes (cap {MAX_CHUNK_BYTES})")
    if chunk.compression == "zstd":
        import zstandard

        try:
            framed = zstandard.frame_content_size(chunk.data)
            if framed > MAX_CHUNK_BYTES:
                raise ValueError(f"zstd frame claims {framed} bytes (cap {MAX_CHUNK_BYTES})")
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise ValueError(f"damaged zstd chunk ({exc})") from None
    elif chunk.compression == "lz4":
        import lz4.frame

        try:
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size)
        except RuntimeError as exc:
            raise ValueError(f"damaged lz4 chunk ({exc})") from None
    elif chunk.compression == "":
        data = chunk.data
    else:
        from mcap.exceptions import UnsupportedCompressionError

        raise UnsupportedCompressionError(chunk.compression)
    return data


def _chunk_overruns(raw, pos: int, chunk) -> bool:
    """True when the chunk record at ``pos`` holds more or less than its record length says (a damaged
    data length made mcap read past the record, so the records after it cannot be trusted)."""
    head = os.pread(raw.fileno(), 9, pos)
    return len(head) < 9 or 40 + len(chunk.compression.encode()) + len(chunk.data) != _REC.unpack(head)[1]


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
    """A read-only view of a file up to ``end`` (the file size, or the last complete record of a
    truncated MCAP): a length field that claims more than is left reads only what is left."""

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

    def seek(self, off: int, whence: int = 0) -> int:
        return self._fh.seek(off, whence)

    def seekable(self) -> bool:
        return self._fh.seekable()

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
                        self._summary = make_reader(_LimitedReader(fh, self.size)).get_summary()
                except Exception:  # noqa: BLE001 - any failure means: no usable summary, scan instead
                    self._summary = None
                if self._summary is not None and not self._sane_index(self._summary):
                    self._summary = None
        return self._summary

    def _sane_index(self, summary) -> bool:
        """True when every chunk index points inside the file at a chunk of a bounded size."""
        for ci in summary.chunk_indexes:
            if (ci.chunk_start_offset < len(MCAP_MAGIC) or ci.chunk_length < 9
                    or ci.chunk_start_offset + ci.chunk_length > self.size
                    or ci.uncompressed_size > MAX_CHUNK_BYTES):
                return False
        return True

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
        from mcap.records import Channel, Message, Schema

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

        damaged: list[int] = []  # the offset where the intact part ends, once a damaged record was met
        records = self._records(workers, on_schema, on_channel, damaged)
        try:
            for rec, inner in records:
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
        finally:
            records.close()
        if damaged:
            self.truncated = self._truncation(damaged[0], n_msgs)
        elif self.valid_end < self.size and self.truncated is None:
            self.truncated = self._truncation(self.valid_end, n_msgs)

    def _truncation(self, read_bytes: int, n_msgs: int) -> dict:
        """What a cut after ``read_bytes`` (``n_msgs`` messages read before it) loses."""
        lost = self.size - read_bytes
        avg = read_bytes / max(n_msgs, 1)
        return {"lost_bytes": int(lost), "read_bytes": int(read_bytes), "messages": n_msgs,
                "est_lost_messages": int(round(lost / avg)) if n_msgs and avg >= 31 else None}  # 31: smallest record

    def _records(self, workers: int, on_schema, on_channel, damaged: list[int]):
        """``(record, its chunk's message records or None)`` of the file, in order; stops at the first
        damaged record, appending the offset where the intact part ends to ``damaged``."""
        from mcap.exceptions import McapError
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader

        errors: tuple = (McapError, struct.error, ValueError, EOFError)
        try:
            import zstandard

            errors += (zstandard.ZstdError,)
        except ImportError:  # pragma: no cover
            pass
        with open(self.path, "rb") as raw:
            fh = _LimitedReader(raw, self.valid_end)
            records = StreamReader(fh, skip_magic=False, emit_chunks=True).records
            ahead = workers > 1 and self.valid_end >= self.size
            records = _read_ahead(records, int(workers)) if ahead else ((r, None) for r in records)
            pos_ok = len(MCAP_MAGIC)
            while True:
                try:
                    rec, unzipped = next(records)
                    overrun = isinstance(rec, Chunk) and not ahead and _chunk_overruns(raw, pos_ok, rec)
                    inner = _chunk_messages(rec, on_schema, on_channel, unzipped) if isinstance(rec, Chunk) \
                        else None
                except StopIteration:
                    return
                except errors:
                    damaged.append(min(pos_ok, self.valid_end))
                    return
                if overrun:  # what decoded of it is kept; the file is unreadable from its start on
                    yield rec, inner
                    damaged.append(min(pos_ok, self.valid_end))
                    return
                pos_ok = fh.tell()
                yield rec, inner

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

    def _read_chunk(self, ci) -> list[tuple[int, int, memoryview]]:
        """The message records of the chunk a (sane) chunk index points at; ValueError when damaged."""
        from io import BytesIO

        from mcap.data_stream import ReadDataStream
        from mcap.exceptions import McapError
        from mcap.records import Chunk

        with open(self.path, "rb") as fh:
            fh.seek(ci.chunk_start_offset)
            rec = fh.read(ci.chunk_length)
        op, length = _REC.unpack_from(rec, 0)
        if op != 0x06 or 9 + length > len(rec):
            raise ValueError("chunk index does not point at a chunk")
        try:
            chunk = Chunk.read(ReadDataStream(_LimitedReader(BytesIO(rec[9:9 + length]), length)))
        except (McapError, struct.error, EOFError, UnicodeDecodeError) as exc:
            raise ValueError(f"damaged MCAP chunk at byte {ci.chunk_start_offset} ({exc})") from None
        return _chunk_messages(chunk, _ignore, _ignore)

    def _seek_messages(self, topics: set[str] | None, start_ns: int):
        """Messages logged at or after ``start_ns`` through the chunk index, one chunk in memory at a
        time (the chunks in index order, each chunk's messages in file order); None without an index."""
        summary = self.summary()
        if summary is None or not summary.chunk_indexes:
            return None
        ids = None if topics is None else {cid for cid, ch in summary.channels.items() if ch.topic in topics}
        names = {cid: (ch.topic, normalize_type(summary.schemas[ch.schema_id].name)
                       if ch.schema_id in summary.schemas else "") for cid, ch in summary.channels.items()}

        def gen():
            for ci in summary.chunk_indexes:
                if ci.message_end_time < start_ns:
                    continue
                if ids is not None and ci.message_index_offsets and not ids & set(ci.message_index_offsets):
                    continue
                try:
                    inner = self._read_chunk(ci)
                except (ValueError, struct.error) as exc:
                    raise InputError(f"{self.path}: {exc}") from None
                for cid, log_time, data in inner:
                    if log_time < start_ns or cid not in names or (ids is not None and cid not in ids):
                        continue
                    yield names[cid][0], names[cid][1], log_time, data
        return gen()
