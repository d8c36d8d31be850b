"""Convert recordings between the formats we can write (a notebook calls this too).

``convert(in_path, out_path)`` streams the events of any readable recording
(MCAP, .db3, ROS 1 .bag, HDF5, AEDAT4, Prophesee RAW) into the format named by the output
extension: ``.mcap`` (``dv_ros2_msgs/msg/EventArray`` messages of
``packet_us``, plus the source's CameraInfo when it has one), ``.h5`` /
``.hdf5`` (the original tool's layout), ``.aedat4``, ``.raw`` (Prophesee
EVT 3.0). ``poses=TOPIC`` instead writes a TUM trajectory (``.txt`` / ``.tum``)
from a ``PoseStamped`` or ``Odometry`` topic of a bag.

Memory stays bounded by the reader's chunk size; a tqdm bar on stderr shows
progress when asked.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..events import rechunk_by_time
from ._stream import progress
from .base import open_source

EVENT_OUTPUTS = {".mcap": "mcap", ".h5": "hdf5", ".hdf5": "hdf5", ".aedat4": "aedat4", ".raw": "raw"}
POSE_OUTPUTS = {".txt", ".tum"}


def _writer(kind: str, out: Path, width: int, height: int):
    if kind == "hdf5":
        from .hdf5 import Hdf5Writer

        return Hdf5Writer(out, width, height)
    if kind == "aedat4":
        from .aedat4 import Aedat4Writer

        return Aedat4Writer(out, width, height)
    if kind == "raw":
        from .prophesee import RawWriter

        return RawWriter(out, width, height)
    raise AssertionError(kind)


def convert(in_path: str | Path, out_path: str | Path, topic: str | None = None, poses: str | None = None,
            strict: bool = False, progress_bar: bool = False, packet_us: int = 5000,
            event_topic: str = "/dvs/events", t_start_us: int | None = None, t_end_us: int | None = None) -> dict:
    """Convert ``in_path`` into ``out_path`` (format by extension); returns a summary dict."""
    in_path, out_path = Path(in_path), Path(out_path)
    ext = out_path.suffix.lower()
    if in_path.resolve() == out_path.resolve():
        raise InputError("input and output are the same file")
    if poses is not None:
        if ext not in POSE_OUTPUTS:
            raise InputError(f"--poses writes a TUM trajectory: give an output ending in .txt or .tum, not {ext or 'nothing'!r}")
        return convert_poses(in_path, out_path, poses)
    if ext in POSE_OUTPUTS:
        raise InputError("a .txt/.tum output is a TUM trajectory: name the pose topic with --poses TOPIC")
    if ext not in EVENT_OUTPUTS:
        raise InputError(f"unknown output format {ext or '(no extension)'!r}; "
                         f"use one of {', '.join(sorted(EVENT_OUTPUTS))} (or .tum with --poses)")
    kind = EVENT_OUTPUTS[ext]
    if not out_path.parent.is_dir():
        raise InputError(f"output folder does not exist: {out_path.parent}")
    created: list[bool] = []
    try:
        n, width, height, t_first, t_last = _convert_events(in_path, out_path, kind, topic, strict, progress_bar,
                                                            packet_us, event_topic, t_start_us, t_end_us, created)
    except BaseException:
        if created:
            out_path.unlink(missing_ok=True)  # no half-written output after an error
        raise
    return {"input": str(in_path), "output": str(out_path), "format": kind, "n_events": n,
            "width": width, "height": height, "t_start_us": t_first,
            "t_end_us": None if t_last is None else t_last + 1}


def _convert_events(in_path, out_path, kind, topic, strict, progress_bar, packet_us, event_topic,
                    t_start_us, t_end_us, created):
    n = 0
    width = height = None
    t_first = t_last = None
    with open_source(in_path, topic=topic, strict=strict) as src:
        width, height = src.width, src.height
        if not width or not height:
            raise InputError(f"{in_path}: sensor size unknown, cannot convert")
        if kind == "mcap":
            from .ros2 import McapWriter

            writer = McapWriter(out_path)
        else:
            writer = _writer(kind, out_path, width, height)
        created.append(True)
        cam = None
        try:
            cam = src.camera_info()
        except Exception:  # noqa: BLE001 - a calibration is optional for conversion
            cam = None
        with writer as w, progress(None, f"{in_path.name} -> {out_path.name}", unit="ev", enabled=progress_bar) as bar:
            for ch in src.chunks(t_start_us, t_end_us):
                if ch.shape[0] == 0:
                    continue
                if kind == "mcap":
                    if cam is not None and t_first is None:
                        w.write_camera_info(event_topic.rsplit("/", 1)[0] + "/camera_info", cam, int(ch["t"][0]))
                    for pkt in rechunk_by_time(ch, packet_us):
                        w.write_events(event_topic, pkt, width, height)
                else:
                    w.write(ch)
                n += ch.shape[0]
                t_first = int(ch["t"][0]) if t_first is None else t_first
                t_last = int(ch["t"][-1])
                bar.update(ch.shape[0])
    return n, width, height, t_first, t_last


def convert_poses(in_path: str | Path, out_path: str | Path, topic: str) -> dict:
    """Write the poses of a PoseStamped / Odometry topic as a TUM trajectory."""
    from .ros2 import read_poses
    from .tum import write_tum

    t_us, T = read_poses(in_path, topic)
    if len(t_us) == 0:
        raise InputError(f"{in_path}: topic {topic} holds no poses")
    write_tum(out_path, t_us, T, comment=f"poses of {topic} from {Path(in_path).name}")
    return {"input": str(in_path), "output": str(out_path), "format": "tum", "n_poses": int(len(t_us)),
            "topic": topic, "t_start_us": int(t_us[0]), "t_end_us": int(t_us[-1]) + 1}
