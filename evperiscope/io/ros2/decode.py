"""Event messages to EVENT_DTYPE arrays, and what the ROS 2 and ROS 1 event readers share."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from ...errors import InputError
from ...events import check_sensor_size, clip_to_sensor, concat
from .. import cdr
from ..source import EventSource, TopicInfo
from .bag import _topics_line
from .messages import EVENT_ARRAY_TYPES, EVENT_TYPES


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
        from .. import codecs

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
                check_sensor_size(w, h, f"{self.path}: topic {self.topic}: first event message")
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
