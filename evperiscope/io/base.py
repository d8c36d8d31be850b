"""How a path becomes a source: :func:`open_source` picks the reader by extension or magic bytes.

The source interface (:class:`EventSource`, :class:`SourceInfo`,
:class:`TopicInfo`) is defined in :mod:`evperiscope.io.source` and
importable from here, its public place.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from ..errors import InputError
from .source import EventSource, SourceInfo, TopicInfo

__all__ = ["EventSource", "SourceInfo", "TopicInfo", "READERS", "open_source"]


# extension -> "module:Class"; magic sniffing refines in open_source
READERS: dict[str, str] = {
    ".mcap": "evperiscope.io.ros2:McapEventSource",
    ".db3": "evperiscope.io.ros2:Db3EventSource",
    ".h5": "evperiscope.io.hdf5:Hdf5EventSource",
    ".hdf5": "evperiscope.io.hdf5:Hdf5EventSource",
    ".aedat4": "evperiscope.io.aedat4:Aedat4EventSource",
    ".raw": "evperiscope.io.prophesee:RawEventSource",
    ".bag": "evperiscope.io.ros1:RosbagEventSource",
}


def _load(spec: str):
    mod, cls = spec.split(":")
    return getattr(importlib.import_module(mod), cls)


def open_source(path: str | Path, topic: str | None = None, strict: bool = False, **kw) -> EventSource:
    """The right reader for ``path`` (not yet opened: use it as a context manager).

    A directory holding a ROS 2 bag (``metadata.yaml`` + ``.db3`` / ``.mcap``)
    opens its storage file; a ROS 1 bag is a ``.bag`` file (or any file starting with ``#ROSBAG V``,
    e.g. a recorder's unindexed ``.bag.active``). Live sources (``evperiscope.io.live``): ``dv://HOST:PORT`` /
    ``tcp://HOST:PORT`` (a DV network stream) and ``camera`` / ``camera:SERIAL``.
    """
    if isinstance(path, str):
        from .live import is_live_url, open_live

        if is_live_url(path):
            return open_live(path, topic=topic, strict=strict, **kw)
    p = Path(path)
    if not p.exists():
        raise InputError(f"no such file: {p}")
    if p.is_dir():
        files = sorted(list(p.glob("*.mcap")) + list(p.glob("*.db3")))
        if not files:
            raise InputError(f"{p}: directory holds no .mcap or .db3 bag")
        p = files[0]
    ext = p.suffix.lower()
    if ext not in READERS:
        with open(p, "rb") as fh:
            head = fh.read(16)
        if head.startswith(b"\x89MCAP"):
            ext = ".mcap"
        elif head.startswith(b"SQLite format 3"):
            ext = ".db3"
        elif head.startswith(b"\x89HDF"):
            ext = ".h5"
        elif head.startswith(b"#!AER-DAT4"):
            ext = ".aedat4"
        elif head.startswith(b"%"):
            ext = ".raw"
        elif head.startswith(b"#ROSBAG V"):
            ext = ".bag"
        else:
            raise InputError(f"{p}: unknown recording format (expected .mcap, .db3, .bag, .h5, .aedat4 or .raw)")
    return _load(READERS[ext])(p, topic=topic, strict=strict, **kw)
