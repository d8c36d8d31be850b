"""What every event source provides: the :class:`EventSource` interface and its :class:`SourceInfo`.

A source is a context manager over one recording. ``chunks(t_start_us,
t_end_us)`` streams time-sorted event arrays (``EVENT_DTYPE``) of the
half-open range, in bounded memory, events outside the sensor dropped and
counted, out-of-order timestamps repaired by a bounded reorder buffer.
``info()`` reports sensor size, time range, topics and counts (it may scan
every event). ``quick_info()`` reports what a run needs before its first
window (sensor size, time range, topics) from the file's own summary when it
has one, without scanning the events: its ``exact`` is False when the counts
are estimates (see :class:`SourceInfo`); readers without a cheap summary fall
back to ``info()``.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..events import StreamStats


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int


@dataclass
class SourceInfo:
    """What ``evperiscope info`` prints about a recording."""

    path: str
    format: str
    width: int | None = None
    height: int | None = None
    t_start_us: int | None = None
    t_end_us: int | None = None  # last event timestamp + 1 (half-open)
    n_events: int = 0
    n_on: int = 0
    n_off: int = 0
    n_triggers: int = 0
    event_topic: str | None = None
    encoding: str | None = None
    topics: list[TopicInfo] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    # True: every event was counted (``info()``). False (``quick_info()`` from a summary): ``n_events`` is an
    # estimate, ``n_on`` / ``n_off`` are 0 (unknown), the time range comes from the first and last event
    # messages (exact for a time-sorted stream); ``extra["quick"]`` says how each figure was obtained
    exact: bool = True

    @property
    def duration_s(self) -> float:
        if self.t_start_us is None or self.t_end_us is None:
            return 0.0
        return (self.t_end_us - self.t_start_us) / 1e6

    @property
    def event_rate_hz(self) -> float:
        d = self.duration_s
        return self.n_events / d if d > 0 else 0.0


class EventSource(abc.ABC):
    """Base class of every reader. Subclasses fill ``width``/``height`` on open."""

    format: str = "?"

    def __init__(self, path: str | Path, topic: str | None = None, strict: bool = False,
                 chunk_events: int = 1_000_000, reorder_buffer_us: int = 10_000) -> None:
        self.path = Path(path)
        self.topic = topic
        self.strict = strict
        self.chunk_events = int(chunk_events)
        self.reorder_buffer_us = int(reorder_buffer_us)
        self.width: int | None = None
        self.height: int | None = None
        self.stats = StreamStats()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:  # noqa: B027 - optional hook
        """Open the file and read its header (sensor size, topics)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release file handles."""

    @abc.abstractmethod
    def chunks(self, t_start_us: int | None = None, t_end_us: int | None = None) -> Iterator[np.ndarray]:
        """Time-sorted event chunks with ``t_start_us <= t < t_end_us``."""

    @abc.abstractmethod
    def info(self) -> SourceInfo:
        """Sensor size, time range, topics and counts (may scan the file)."""

    def quick_info(self) -> SourceInfo:
        """Sensor size, time range and topics without scanning the events when the file has a summary.

        What a run needs before its first window (the time range for ``--start``/``--end``,
        seeking and progress). The default is :meth:`info` (exact); readers with a cheap
        summary (MCAP statistics and chunk index, ROS 2 sqlite bags, HDF5 dataset lengths, AEDAT4's
        file data table, a RAW file's first block and tail) override it and return
        ``exact=False`` with an estimated ``n_events``. Falls back to :meth:`info` (with its
        warnings) when there is no usable summary, e.g. a truncated MCAP.
        """
        return self.info()

    def camera_info(self):
        """The recording's own calibration (a CameraModel), or None."""
        return None
