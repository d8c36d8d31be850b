""":class:`RosbagEventSource`: the events of one topic of a ROS 1 bag.

Topic choice, ``--topic``, the reorder buffer and the warnings follow the ROS 2
reader (:mod:`evperiscope.io.ros2`).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from types import SimpleNamespace

import numpy as np

from ...errors import DataWarning, InputError
from .._stream import finish_stream, progress
from ..source import SourceInfo, TopicInfo
from ..ros2.bag import _topics_line
from ..ros2.decode import BagEventSource, clip_to_sensor_if, counts_and_range, estimate_events, event_topic_type
from ..ros2.messages import EVENT_PACKET_TYPE, EVENT_TYPES
from ..ros2.streams import _camera_from_msg
from .bag import _first_line, _truncation_message, _typestore, open_bag
from .framing import Ros1EventDecoder, check_definition, decode_event_array, parse_event_packet

CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
# framing of a message data record around its bytes: header length, op / conn / time fields, data length
_MSG_RECORD_BYTES = 4 + (4 + 4) + (4 + 5 + 4) + (4 + 5 + 8) + 4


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
