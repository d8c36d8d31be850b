"""Readers, writers and codecs of every recording format.

Import what you need from here; heavy dependencies (h5py, dv-processing,
mcap, rosbags) load lazily on first use of a name.

Readers (all :class:`~evperiscope.io.source.EventSource`): ``open_source(path)``
picks one by extension / magic bytes; ``McapEventSource``, ``Db3EventSource``
(ROS 2), ``RosbagEventSource`` (ROS 1), ``Hdf5EventSource``, ``Aedat4EventSource``, ``RawEventSource``.
Writers: ``McapWriter``, ``Hdf5Writer`` / ``write_hdf5``, ``Aedat4Writer`` /
``write_aedat4``, ``RawWriter`` / ``write_raw``, ``write_tum`` / ``read_tum``.
Conversion: ``convert(in_path, out_path, ...)``. Codecs: ``evperiscope.io.codecs``.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "EventSource": "source", "SourceInfo": "source", "TopicInfo": "source", "open_source": "base",
    "codecs": None,
    "Hdf5EventSource": "hdf5", "Hdf5Writer": "hdf5", "write_hdf5": "hdf5",
    "Aedat4EventSource": "aedat4", "Aedat4Writer": "aedat4", "write_aedat4": "aedat4",
    "RawEventSource": "prophesee", "write_raw": "prophesee", "RawWriter": "prophesee",
    "write_tum": "tum", "read_tum": "tum",
    "convert": "convert", "convert_poses": "convert",
    "RosbagEventSource": "ros1",
    "McapEventSource": "ros2", "Db3EventSource": "ros2", "McapWriter": "ros2", "read_poses": "ros2",
    "read_odometry": "ros2", "iter_images": "ros2", "read_camera_info": "ros2", "list_topics": "ros2",
    "iter_poses": "ros2",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    mod = _LAZY[name]
    if mod is None:
        return importlib.import_module(f"{__name__}.{name}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value
