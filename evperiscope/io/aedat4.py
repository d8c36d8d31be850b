"""AEDAT4 (iniVation's native format) through dv-processing.

:class:`Aedat4EventSource` streams the ``events`` stream batch by batch
(``MonoCameraRecording.getNextEventBatch().numpy()``) and reports the IMU
and trigger sample counts in ``info().extra``. :class:`Aedat4Writer` writes an
event-only AEDAT4 file (LZ4) with ``MonoCameraWriter``.

dv-processing offers no batch constructor of an ``EventStore`` from numpy,
so the writer fills stores with ``push_back`` per event (``evperiscope bench
io`` times it); reading is fully batched.
A truncated or corrupt AEDAT4 file is refused by dv-processing: that is one
clear :class:`~evperiscope.errors.InputError`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..events import EVENT_DTYPE, clip_to_sensor
from ._stream import finish_stream, scan_counts
from .source import EventSource, SourceInfo, TopicInfo


def _dv():
    import dv_processing as dv

    return dv


_MAGIC = b"#!AER-DAT4.0\r\n"


def _read_io_header(path: Path) -> tuple[int, int, int, bytes]:
    """(file size in bytes, compression code, dataTablePosition (byte offset, -1: none), IOHeader flatbuffer).

    Raises one clear InputError for a file that is not AEDAT4 or whose header is cut off / corrupt.
    """
    import struct

    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(18)
            if not head.startswith(_MAGIC):
                raise InputError(f"{path}: not an AEDAT4 file (no '#!AER-DAT4.0' version line)")
            if len(head) < 18:
                raise InputError(f"{path}: truncated AEDAT4 file (header cut off)")
            n = struct.unpack_from("<i", head, 14)[0]
            if n <= 0 or 18 + n > size:
                raise InputError(f"{path}: truncated or corrupt AEDAT4 file (header of {n} bytes, file of {size})")
            fb = fh.read(n)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    try:  # flatbuffer IOHeader: field 0 = compression (int32), field 1 = dataTablePosition (int64)
        root = struct.unpack_from("<I", fb, 0)[0]
        comp_at, pos_at = _fb_field(fb, root, 0), _fb_field(fb, root, 1)
        comp = struct.unpack_from("<i", fb, comp_at)[0] if comp_at else 0
        pos = struct.unpack_from("<q", fb, pos_at)[0] if pos_at else -1
    except struct.error:
        raise InputError(f"{path}: corrupt AEDAT4 header") from None
    return size, comp, pos, fb


def _fb_field(buf: bytes, table: int, index: int) -> int | None:
    """Absolute byte offset of field ``index`` of the flatbuffer table at ``table``; None when absent."""
    import struct

    vt = table - struct.unpack_from("<i", buf, table)[0]
    vsize = struct.unpack_from("<H", buf, vt)[0]
    if 4 + 2 * index + 2 > vsize:
        return None
    off = struct.unpack_from("<H", buf, vt + 4 + 2 * index)[0]
    return table + off if off else None


def _check_file(path: Path) -> None:
    """Cheap structural checks before dv-processing sees the file.

    dv-processing reports a damaged file with a multi-line C++ stack trace that
    takes seconds to build; we recognise the common cases first: not AEDAT4,
    a cut-off header, a data table (written at the end) past the end of file.
    """
    size, _, pos, _ = _read_io_header(path)
    if pos >= size:
        raise InputError(f"{path}: truncated AEDAT4 file ({size} bytes; its data table was written at byte {pos})")


# FileDataTable rows: stream id, packet byte offset and size, element count, first / last timestamp (us)
TABLE_DTYPE = np.dtype([("stream", "<i4"), ("offset", "<i8"), ("size", "<i4"), ("n", "<i8"),
                        ("t0", "<i8"), ("t1", "<i8")])


def _decompress(data: bytes, compression: int) -> bytes:
    """Undo the IOHeader's compression (0 none, 1/2 LZ4 frame, 3/4 Zstd); InputError when unknown."""
    if compression == 0:
        return data
    if compression in (1, 2):
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression in (3, 4):
        import zstandard

        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    raise InputError(f"unknown AEDAT4 compression code {compression}")


def read_data_table(path: Path) -> np.ndarray | None:
    """The file's FileDataTable (one :data:`TABLE_DTYPE` row per packet), or None when it has none.

    AEDAT4 writes it at the end (``dataTablePosition`` of the IOHeader), compressed like the
    packets, as a size-prefixed flatbuffer ``FTAB``: a vector of FileDataDefinition tables
    (ByteOffset, PacketHeader {StreamID, Size}, NumElements, TimestampStart, TimestampEnd).
    None for ``dataTablePosition`` -1, a table past the end of the file or one that does not
    parse (a truncated or corrupt file: only a scan can tell).
    """
    import struct

    size, comp, pos, _ = _read_io_header(path)
    if pos < 0 or pos >= size:
        return None
    try:
        with open(path, "rb") as fh:
            fh.seek(pos)
            buf = _decompress(fh.read(size - pos), comp)
        n = struct.unpack_from("<I", buf, 0)[0]
        if n + 4 > len(buf) or buf[8:12] != b"FTAB":
            return None
        buf = buf[4:4 + n]
        root = struct.unpack_from("<I", buf, 0)[0]
        vec = _fb_field(buf, root, 0)
        if vec is None:
            return np.zeros(0, dtype=TABLE_DTYPE)
        vec += struct.unpack_from("<I", buf, vec)[0]
        count = struct.unpack_from("<I", buf, vec)[0]
        rows = np.zeros(count, dtype=TABLE_DTYPE)
        for i in range(count):
            at = vec + 4 + 4 * i
            tab = at + struct.unpack_from("<I", buf, at)[0]
            vals = []
            for field_i, fmt in ((0, "<q"), (1, "<ii"), (2, "<q"), (3, "<q"), (4, "<q")):
                f = _fb_field(buf, tab, field_i)
                vals.append(struct.unpack_from(fmt, buf, f) if f is not None else (0,) * len(fmt[1:]))
            rows[i] = (vals[1][0], vals[0][0], vals[1][1], vals[2][0], vals[3][0], vals[4][0])
    except (OSError, RuntimeError, ValueError, struct.error):  # lz4 / zstd raise RuntimeError / ZstdError
        return None
    return rows


def _stream_ids(fb: bytes) -> dict[str, int]:
    """Stream name (``originalOutputName``) -> stream id, from the IOHeader's infoNode XML."""
    import struct
    import xml.etree.ElementTree as ET

    root = struct.unpack_from("<I", fb, 0)[0]
    at = _fb_field(fb, root, 2)
    if at is None:
        return {}
    at += struct.unpack_from("<I", fb, at)[0]
    text = fb[at + 4: at + 4 + struct.unpack_from("<I", fb, at)[0]].decode("utf-8", "replace")
    ids = {}
    for node in ET.fromstring(text).iter("node"):
        name = node.find("attr[@key='originalOutputName']")
        if name is not None and node.get("name", "").isdigit():
            ids[name.text or ""] = int(node.get("name"))
    return ids


def _dv_message(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    for ln in lines:
        if "Error info:" in ln:
            return ln.split("Error info:", 1)[1].strip().rstrip(".")
    return (lines[0] if lines else exc.__class__.__name__).rstrip(".")


def _to_events(a: np.ndarray) -> np.ndarray:
    ev = np.empty(a.shape[0], dtype=EVENT_DTYPE)
    ev["x"] = a["x"]
    ev["y"] = a["y"]
    ev["t"] = a["timestamp"]
    ev["p"] = a["polarity"] > 0
    return ev


class Aedat4EventSource(EventSource):
    """AEDAT4 reader (events stream ``topic`` or ``events``)."""

    format = "aedat4"

    def __init__(self, path, topic=None, strict=False, **kw) -> None:
        super().__init__(path, topic=topic, strict=strict, **kw)
        self._rec = None
        self.stream = topic or "events"
        self.camera_name = ""

    def _open_recording(self):
        _check_file(self.path)
        dv = _dv()
        try:
            return dv.io.MonoCameraRecording(str(self.path))
        except RuntimeError as exc:
            raise InputError(f"{self.path}: not a readable AEDAT4 file ({_dv_message(exc)})") from None

    def open(self) -> None:
        rec = self._open_recording()
        names = list(rec.getStreamNames())
        if self.topic is None:
            evs = [n for n in names if rec.isStreamOfEventType(n)]
            if not evs:
                raise InputError(f"{self.path}: AEDAT4 file has no event stream (streams: {', '.join(names) or 'none'})")
            self.stream = "events" if "events" in evs else evs[0]
        elif self.topic not in names or not rec.isStreamOfEventType(self.topic):
            raise InputError(f"{self.path}: no event stream {self.topic!r} (streams: {', '.join(names)})")
        res = rec.getEventResolution(self.stream)
        if res is None:
            raise InputError(f"{self.path}: event stream {self.stream!r} has no resolution")
        self.width, self.height = int(res[0]), int(res[1])
        self.camera_name = rec.getCameraName()
        self._rec = rec
        self._names = names

    def close(self) -> None:
        self._rec = None

    def _raw_chunks(self, t_start_us=None, bar=None) -> Iterator[np.ndarray]:
        rec = self._open_recording()  # a fresh handle: sequential reads start at the beginning
        while True:
            try:
                b = rec.getNextEventBatch(self.stream)
            except RuntimeError as exc:
                raise InputError(f"{self.path}: corrupt AEDAT4 data ({_dv_message(exc)})") from None
            if b is None:
                break
            if b.size() == 0:
                continue
            if t_start_us is not None and b.getHighestTime() < t_start_us - self.reorder_buffer_us:
                continue
            ev = _to_events(b.numpy())
            if bar is not None:
                bar.update(ev.shape[0])
            ev = clip_to_sensor(ev, self.width, self.height, self.stats)
            if ev.shape[0]:
                yield ev

    def chunks(self, t_start_us=None, t_end_us=None) -> Iterator[np.ndarray]:
        if self._rec is None:
            self.open()
        yield from finish_stream(self._raw_chunks(t_start_us), self, t_start_us, t_end_us)

    def _count(self, getter) -> int:
        rec = self._open_recording()
        n = 0
        while True:
            b = getter(rec)
            if b is None:
                return n
            n += len(b)

    def info(self, progress_bar: bool = False) -> SourceInfo:
        if self._rec is None:
            self.open()
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         event_topic=self.stream)
        scan_counts(inf, self, lambda bar: self._raw_chunks(None, bar), None, enabled=progress_bar)
        rec = self._rec
        for name in self._names:
            if rec.isStreamOfEventType(name):
                kind, n = "events", (inf.n_events if name == self.stream else -1)
            elif rec.isStreamOfImuType(name):
                kind, n = "imu", self._count(lambda r, s=name: r.getNextImuBatch(s))
                inf.extra["n_imu"] = inf.extra.get("n_imu", 0) + n
            elif rec.isStreamOfTriggerType(name):
                kind, n = "triggers", self._count(lambda r, s=name: r.getNextTriggerBatch(s))
                inf.n_triggers += n
            elif rec.isStreamOfFrameType(name):
                kind, n = "frames", -1
            else:
                kind, n = "other", -1
            inf.topics.append(TopicInfo(name, kind, n))
        inf.extra.setdefault("n_imu", 0)
        inf.extra["camera"] = self.camera_name
        inf.extra["out_of_bounds"] = self.stats.out_of_bounds
        return inf

    def quick_info(self) -> SourceInfo:
        """Sensor size, time range and counts from the file's FileDataTable, without reading a packet.

        The table (at ``dataTablePosition``, see :func:`read_data_table`) lists every packet with
        its stream, element count and first / last timestamp (us): the event stream's time range
        is its first packet's TimestampStart .. its last packet's TimestampEnd + 1 (exact, as
        written by the recorder), ``n_events`` the sum of its packets' NumElements (exact unless
        events lie outside the sensor; ``n_on`` / ``n_off`` 0, ``exact`` False). IMU and trigger
        counts come from the same table. Without a usable table (none written, cut or corrupt)
        this is :meth:`info`, the full scan.
        """
        if self._rec is None:
            self.open()
        rows, ids = self._table_rows()
        ev = None if rows is None else rows[rows["stream"] == ids.get(self.stream, -1)]
        if ev is None or ev.shape[0] == 0 or np.any(ev["n"] <= 0):
            info = self.info()
            info.extra.setdefault("quick", {"n_events": "counted (no usable FileDataTable)",
                                            "time_range": "counted (no usable FileDataTable)"})
            return info
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         event_topic=self.stream, t_start_us=int(ev["t0"].min()), t_end_us=int(ev["t1"].max()) + 1,
                         n_events=int(ev["n"].sum()), exact=False)
        rec = self._rec
        n_imu = 0
        for name in self._names:
            n = int(rows["n"][rows["stream"] == ids[name]].sum()) if name in ids else -1
            if rec.isStreamOfEventType(name):
                kind = "events"
            elif rec.isStreamOfImuType(name):
                kind, n_imu = "imu", n_imu + max(n, 0)
            elif rec.isStreamOfTriggerType(name):
                kind = "triggers"
                inf.n_triggers += max(n, 0)
            else:
                kind = "frames" if rec.isStreamOfFrameType(name) else "other"
            inf.topics.append(TopicInfo(name, kind, n))
        inf.extra.update(n_imu=n_imu, camera=self.camera_name, event_packets=int(ev.shape[0]), quick={
            "n_events": f"sum of NumElements of the {ev.shape[0]} event packets (FileDataTable; "
                        "exact unless events lie outside the sensor)",
            "time_range": "first packet's TimestampStart .. last packet's TimestampEnd + 1 (FileDataTable)"})
        return inf

    def _table_rows(self) -> tuple[np.ndarray | None, dict[str, int]]:
        """(the FileDataTable rows or None, stream name -> id); (None, {}) when either does not parse."""
        try:
            rows = read_data_table(self.path)
            ids = _stream_ids(_read_io_header(self.path)[3]) if rows is not None else {}
        except (InputError, ValueError, SyntaxError, UnicodeError):  # ET.ParseError is a SyntaxError
            return None, {}
        return rows, ids


class Aedat4Writer:
    """Write events into an event-only AEDAT4 file (context manager; ``.write(events)`` per chunk)."""

    def __init__(self, path: str | Path, width: int, height: int, camera_name: str = "EVPeriscope") -> None:
        self.path = Path(path)
        self.width = int(width)
        self.height = int(height)
        self.camera_name = camera_name
        self.n = 0
        self._w = None
        self._last_t = None

    def __enter__(self):
        dv = _dv()
        cfg = dv.io.MonoCameraWriter.EventOnlyConfig(self.camera_name, (self.width, self.height))
        try:
            self._w = dv.io.MonoCameraWriter(str(self.path), cfg)
        except RuntimeError as exc:
            raise InputError(f"{self.path}: cannot create AEDAT4 file ({exc})") from None
        return self

    def write(self, events: np.ndarray) -> None:
        n = int(events.shape[0])
        if n == 0:
            return
        t = events["t"]
        if (n > 1 and np.any(t[1:] < t[:-1])) or (self._last_t is not None and t[0] < self._last_t):
            raise InputError("AEDAT4 needs time-sorted events")
        if int(t[0]) < 0:
            raise InputError(f"AEDAT4 cannot hold negative times (an event at t = {int(t[0])} us)")
        from collections import deque

        dv = _dv()
        store = dv.EventStore()
        # one C++ call per event is unavoidable (no batch constructor); map() keeps the Python loop in C
        deque(map(store.push_back, t.tolist(), events["x"].tolist(), events["y"].tolist(),
                  (events["p"] > 0).tolist()), maxlen=0)
        self._w.writeEvents(store)
        self._last_t = int(t[-1])
        self.n += n

    def __exit__(self, *exc) -> None:
        self._w = None  # the writer flushes and closes when released


def write_aedat4(path: str | Path, events: np.ndarray, width: int, height: int) -> None:
    with Aedat4Writer(path, width, height) as w:
        w.write(events)
