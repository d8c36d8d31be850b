"""Row buffers sent with ``rr.send_columns``, and the time of a window's ``rr.log`` calls.

Every ``rr.log`` call is expensive in Python, so what is logged per window is buffered as rows per
entity and sent as one batch of columns.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr

from .shapes import covariance_ellipsoids


def time_index(t_us: np.ndarray, as_timestamp: bool) -> rr.TimeColumn:
    """The ``t`` timeline of a batch: epoch-like clocks as timestamps, small ones as durations."""
    if as_timestamp:
        return rr.TimeColumn("t", timestamp=np.asarray(t_us, dtype="datetime64[us]"))
    return rr.TimeColumn("t", duration=np.asarray(t_us, dtype="timedelta64[us]"))


class TimedLog:
    """``rec.log`` for one window: the recording's time for this thread is set on the first call only
    (setting both timelines is costly in the SDK, and most windows log nothing with ``rr.log``)."""

    __slots__ = ("obs", "t_us", "window", "done")

    def __init__(self, obs: Any, t_us: int, window: int) -> None:
        self.obs, self.t_us, self.window, self.done = obs, t_us, window, False

    def touch(self) -> None:
        if not self.done:
            self.obs._set_time(self.t_us, self.window)
            self.done = True

    def log(self, *args, **kwargs) -> None:
        if not self.done:
            self.touch()
        self.obs.rec.log(*args, **kwargs)


class Columns:
    """Per-entity buffers of rows, sent with ``send_columns`` in one batch."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.w: list[int] = []
        self.rows: dict[str, list] = {}

    def add(self, t_us: int, window: int, **fields) -> None:
        self.t.append(int(t_us))
        self.w.append(int(window))
        for k, v in fields.items():
            self.rows.setdefault(k, []).append(v)

    def __len__(self) -> int:
        return len(self.t)

    def clear(self) -> None:
        self.t.clear()
        self.w.clear()
        self.rows.clear()

    def indexes(self, as_timestamp: bool) -> list[rr.TimeColumn]:
        """The ``t`` and ``window`` timelines of the buffered rows."""
        return [time_index(np.asarray(self.t, dtype=np.int64), as_timestamp),
                rr.TimeColumn("window", sequence=np.asarray(self.w, dtype=np.int64))]


def series_columns(rows: dict[str, list]):
    """The component columns of buffered 3D / series rows: scalars ``s``, line strips ``strip``,
    covariance ellipsoids ``c`` + ``cov``, else transforms ``tr`` + ``q``."""
    if "s" in rows:
        return rr.Scalars.columns(scalars=np.asarray(rows["s"], dtype=np.float64))
    if "strip" in rows:
        return rr.LineStrips3D.columns(strips=rows["strip"]).partition([1] * len(rows["strip"]))
    if "cov" in rows:
        half, q = covariance_ellipsoids(np.asarray(rows["cov"]))
        return rr.Ellipsoids3D.columns(centers=np.asarray(rows["c"]), half_sizes=half, quaternions=q)
    return rr.Transform3D.columns(translation=np.asarray(rows["tr"]), quaternion=np.asarray(rows["q"]))
