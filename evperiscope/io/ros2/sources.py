"""Event sources of ROS 2 bags: MCAP and sqlite ``.db3`` (a file or a bag directory)."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator

import numpy as np

from ...errors import DataWarning, InputError
from ...events import StreamStats, empty_events, reorder
from .. import cdr
from .._stream import cut_range, prefetch, reorder_flagged
from ..source import SourceInfo, TopicInfo
from .bag import Bag, _file_identity, _topics_line
from .decode import (BagEventSource, _EventDecoder, clip_to_sensor_if, counts_and_range, estimate_events,
                     event_topic_type)
from .mcap_file import _McapFile
from .messages import EVENT_ARRAY_TYPES, EVENT_PACKET_TYPE, EVENT_TYPES
from .streams import read_camera_info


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
            yield from cut_range(ordered, t_start_us, t_end_us, self.chunk_events)
        finally:
            ordered.close()
            batches.close()  # stops the reader thread when the consumer stops early
        self._finish()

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
        from .._stream import progress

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
