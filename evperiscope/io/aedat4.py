"""AEDAT4 (iniVation's native format): a checked reader and a dv-processing writer.

:class:`Aedat4EventSource` walks the file's packets itself (:mod:`evperiscope.io.aedat4_file` checks
the header, every packet header and every flatbuffer before numpy views the events), streams the
``events`` stream packet by packet and reports the IMU and trigger sample counts in ``info().extra``.
A damaged packet ends the stream there: what came before it is delivered with one
:class:`~evperiscope.errors.DataWarning`, or one :class:`~evperiscope.errors.InputError` when nothing
usable came before it. :class:`Aedat4Writer` writes an event-only AEDAT4 file (LZ4) with
dv-processing's ``MonoCameraWriter``; dv-processing offers no batch constructor of an ``EventStore``
from numpy, so it fills stores with ``push_back`` per event (``evperiscope bench io`` times it).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import DataWarning, InputError
from ..events import EVENT_DTYPE, clip_to_sensor
from ._stream import finish_stream, scan_counts
from .aedat4_file import (Corrupt, Header, TimeStep, check_times, count_elements, decode_events, iter_packets,
                          read_data_table, read_header)
from .source import EventSource, SourceInfo, TopicInfo


def _dv():
    import dv_processing as dv

    return dv


_KINDS = {"EVTS": "events", "IMUS": "imu", "TRIG": "triggers", "FRME": "frames"}


def _to_events(a: np.ndarray) -> np.ndarray:
    ev = np.empty(a.shape[0], dtype=EVENT_DTYPE)
    ev["x"] = a["x"]
    ev["y"] = a["y"]
    ev["t"] = a["t"]
    ev["p"] = a["p"] > 0
    return ev


class Aedat4EventSource(EventSource):
    """AEDAT4 reader (events stream ``topic`` or ``events``)."""

    format = "aedat4"

    def __init__(self, path, topic=None, strict=False, **kw) -> None:
        super().__init__(path, topic=topic, strict=strict, **kw)
        self._hdr: Header | None = None
        self.stream = topic or "events"
        self.camera_name = ""

    def open(self) -> None:
        hdr = read_header(self.path)
        names = hdr.by_name()
        evs = [n for n, s in names.items() if s.type == "EVTS"]
        if self.topic is None:
            if not evs:
                raise InputError(f"{self.path}: AEDAT4 file has no event stream (streams: {', '.join(names) or 'none'})")
            self.stream = "events" if "events" in evs else evs[0]
        elif self.topic not in evs:
            raise InputError(f"{self.path}: no event stream {self.topic!r} (streams: {', '.join(names)})")
        s = names[self.stream]
        if s.width is None:
            raise InputError(f"{self.path}: event stream {self.stream!r} has no resolution")
        self.width, self.height = s.width, s.height
        self.camera_name = s.source
        self._hdr = hdr

    def close(self) -> None:
        self._hdr = None

    def _checked_packets(self, counts: dict[int, int] | None, problems: list[str]) -> Iterator[np.ndarray]:
        """The event stream's decoded packets (:data:`~evperiscope.io.aedat4_file.EVENT_STRUCT`), each
        held back until the next one shows that time runs on between them; with ``counts``, also the
        element count of every IMU and trigger packet by stream id. Stops at the first damaged packet,
        its reason in ``problems``."""
        hdr = self._hdr
        sid = hdr.by_name()[self.stream].id
        others = {i for i, s in hdr.streams.items() if s.type in ("IMUS", "TRIG")} if counts is not None else set()
        held = None
        for i, at, payload in iter_packets(self.path, hdr, {sid} | others, problems):
            try:
                if i != sid:
                    counts[i] = counts.get(i, 0) + count_elements(payload, hdr.compression, hdr.streams[i].type)
                    continue
                a = decode_events(payload, hdr.compression)
                if a.shape[0] == 0:
                    continue
                check_times(a["t"], None if held is None else int(held["t"][-1]), self.reorder_buffer_us)
            except Corrupt as exc:
                problems.append(f"the packet at byte {at}" + (" or the one before" if isinstance(exc, TimeStep)
                                                               else "") + f": {exc}")
                if isinstance(exc, TimeStep):
                    held = None
                break
            if held is not None:
                yield held
            held = a
        if held is not None:
            yield held

    def _raw_chunks(self, t_start_us=None, bar=None, counts: dict[int, int] | None = None) -> Iterator[np.ndarray]:
        """The event stream's packets as event arrays (see :meth:`_checked_packets`); a damaged packet
        ends them with a warning, or an InputError when no event came before it."""
        problems: list[str] = []
        n_read = 0
        for a in self._checked_packets(counts, problems):
            n_read += a.shape[0]
            if t_start_us is not None and int(a["t"][-1]) < t_start_us - self.reorder_buffer_us:
                continue
            ev = _to_events(a)
            if bar is not None:
                bar.update(ev.shape[0])
            ev = clip_to_sensor(ev, self.width, self.height, self.stats)
            if ev.shape[0]:
                yield ev
        if problems:
            self._damaged(problems[0], n_read)

    def _damaged(self, why: str, n_read: int) -> None:
        if n_read == 0:
            raise InputError(f"{self.path}: corrupt AEDAT4 file: {why} (no event before it)")
        warnings.warn(f"{self.path.name}: truncated or corrupt AEDAT4 file: {why}; "
                      f"read the {n_read:,} events before it", DataWarning, stacklevel=2)

    def chunks(self, t_start_us=None, t_end_us=None) -> Iterator[np.ndarray]:
        if self._hdr is None:
            self.open()
        yield from finish_stream(self._raw_chunks(t_start_us), self, t_start_us, t_end_us)

    def info(self, progress_bar: bool = False) -> SourceInfo:
        if self._hdr is None:
            self.open()
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         event_topic=self.stream)
        counts: dict[int, int] = {}
        scan_counts(inf, self, lambda bar: self._raw_chunks(None, bar, counts), None, enabled=progress_bar)
        self._fill_topics(inf, lambda s: inf.n_events if s.name == self.stream
                          else counts.get(s.id, 0) if s.type in ("IMUS", "TRIG") else -1)
        inf.extra["camera"] = self.camera_name
        inf.extra["out_of_bounds"] = self.stats.out_of_bounds
        return inf

    def _fill_topics(self, inf: SourceInfo, count) -> None:
        """One topic per stream (in the infoNode's order) with ``count(stream)`` samples (-1: not
        counted); the IMU and trigger totals into ``inf``."""
        n_imu = 0
        for s in self._hdr.streams.values():
            kind = _KINDS.get(s.type, "other")
            n = count(s)
            if kind == "imu":
                n_imu += max(n, 0)
            elif kind == "triggers":
                inf.n_triggers += max(n, 0)
            inf.topics.append(TopicInfo(s.name, kind, n))
        inf.extra["n_imu"] = n_imu

    def quick_info(self) -> SourceInfo:
        """Sensor size, time range and counts from the file's FileDataTable, without reading a packet.

        The table (at ``dataTablePosition``, see :func:`~evperiscope.io.aedat4_file.read_data_table`)
        lists every packet with its stream, element count and first / last timestamp (us): the event
        stream's time range is its first packet's TimestampStart .. its last packet's TimestampEnd + 1
        (exact, as written by the recorder), ``n_events`` the sum of its packets' NumElements (exact
        unless events lie outside the sensor; ``n_on`` / ``n_off`` 0, ``exact`` False). IMU and trigger
        counts come from the same table. Without a usable table (none written, cut or corrupt) this is
        :meth:`info`, the full scan.
        """
        if self._hdr is None:
            self.open()
        rows = read_data_table(self.path, self._hdr)
        sid = self._hdr.by_name()[self.stream].id
        ev = None if rows is None else rows[rows["stream"] == sid]
        if ev is None or ev.shape[0] == 0 or np.any(ev["n"] <= 0):
            info = self.info()
            info.extra.setdefault("quick", {"n_events": "counted (no usable FileDataTable)",
                                            "time_range": "counted (no usable FileDataTable)"})
            return info
        inf = SourceInfo(path=str(self.path), format=self.format, width=self.width, height=self.height,
                         event_topic=self.stream, t_start_us=int(ev["t0"].min()), t_end_us=int(ev["t1"].max()) + 1,
                         n_events=int(ev["n"].sum()), exact=False)
        self._fill_topics(inf, lambda s: int(rows["n"][rows["stream"] == s.id].sum()))
        inf.extra.update(camera=self.camera_name, event_packets=int(ev.shape[0]), quick={
            "n_events": f"sum of NumElements of the {ev.shape[0]} event packets (FileDataTable; "
                        "exact unless events lie outside the sensor)",
            "time_range": "first packet's TimestampStart .. last packet's TimestampEnd + 1 (FileDataTable)"})
        return inf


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
