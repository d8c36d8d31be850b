"""Small valid recordings of every readable format, made by the project's own writers.

``make_samples(folder, formats)`` simulates a short hover (the ``hover-2m``
scenario, seed 0, ``SAMPLE_S`` seconds: a dv_ros2_msgs EventArray MCAP with
camera_info and poses, as the simulator records it) and writes the same
events as an evt3 EventPacket MCAP, a ROS 2 ``.db3``, a ROS 1 ``.bag``
(dvs_msgs/EventArray), HDF5, AEDAT4 and Prophesee RAW EVT 2.0 / 3.0 files.
The files are byte-identical from run to run, so a mutation seed names one
file.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

FORMATS = ("mcap-array", "mcap-packet", "db3", "ros1", "hdf5", "aedat4", "raw-evt2", "raw-evt3")
EXTENSIONS = {"mcap-array": ".mcap", "mcap-packet": ".mcap", "db3": ".db3", "ros1": ".bag", "hdf5": ".h5",
              "aedat4": ".aedat4", "raw-evt2": ".raw", "raw-evt3": ".raw"}
SAMPLE_S = 0.03  # simulated seconds: six 5 ms windows
PACKET_US = 1000  # event messages of about 1 ms, like the drivers
TOPIC = "/dvs/events"

# rpg_dvs_ros's ROS 1 definitions (dvs_msgs/msg/Event.msg, EventArray.msg)
_ROS1_EVENT_MSG = "uint16 x\nuint16 y\ntime ts\nbool polarity\n"
_ROS1_ARRAY_MSG = "Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n"


def _simulated(folder: Path) -> tuple[Path, np.ndarray, int, int]:
    from ..io.base import open_source
    from ..sim.simulator import Simulator

    path = folder / "mcap-array.mcap"
    Simulator.from_scenario("hover-2m", seed=0, duration_s=1.0).run_to_mcap(path, duration_s=SAMPLE_S,
                                                                            progress=False)
    for extra in folder.glob("mcap-array.gt.*"):
        extra.unlink()
    with open_source(path) as src:
        ev = np.concatenate(list(src.chunks()))
        return path, ev, int(src.width), int(src.height)


def _mcap_packet(path: Path, ev: np.ndarray, w: int, h: int) -> None:
    from ..events import rechunk_by_time
    from ..io import codecs
    from ..io.ros2 import McapWriter

    tb = int(ev["t"][0]) * 1000
    with McapWriter(path) as wr:
        for pkt in rechunk_by_time(ev, PACKET_US):
            wr.write_event_packet("/event_camera/events", codecs.encode("evt3", pkt, tb), w, h, "evt3",
                                  time_base_ns=tb, stamp_us=int(pkt["t"][0]))


def _db3(path: Path, ev: np.ndarray, w: int, h: int) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ..events import rechunk_by_time
    from ..io import cdr
    from ..io.ros2.messages import typestore

    bag = path.parent / (path.stem + "_bag")
    msgtype = "dv_ros2_msgs/msg/EventArray"
    with Writer(bag, version=8, storage_plugin=StoragePlugin.SQLITE3) as wr:
        conn = wr.add_connection(TOPIC, msgtype, typestore=typestore())
        for pkt in rechunk_by_time(ev, PACKET_US):
            t_ns = int(pkt["t"][0]) * 1000
            wr.write(conn, t_ns, cdr.encode_event_array(pkt, w, h, "dvs", stamp_ns=t_ns))
    shutil.move(str(next(bag.glob("*.db3"))), path)
    shutil.rmtree(bag)


def _ros1_array(pkt: np.ndarray, seq: int, w: int, h: int) -> bytes:
    from ..io.ros1 import EVENT1_DTYPE

    t0 = int(pkt["t"][0])
    rec = np.empty(pkt.shape[0], EVENT1_DTYPE)
    rec["x"], rec["y"], rec["p"] = pkt["x"], pkt["y"], pkt["p"]
    rec["sec"], rec["nsec"] = pkt["t"] // 1_000_000, (pkt["t"] % 1_000_000) * 1000
    head = np.array([seq, t0 // 1_000_000, (t0 % 1_000_000) * 1000, 3], "<u4").tobytes() + b"dvs"
    return head + np.array([h, w, pkt.shape[0]], "<u4").tobytes() + rec.tobytes()


def _ros1(path: Path, ev: np.ndarray, w: int, h: int) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from ..events import rechunk_by_time

    store = get_typestore(Stores.ROS1_NOETIC)
    types = get_types_from_msg(_ROS1_EVENT_MSG, "dvs_msgs/msg/Event")
    types.update(get_types_from_msg(_ROS1_ARRAY_MSG, "dvs_msgs/msg/EventArray"))
    store.register(types)
    wr = Writer(path)
    wr.chunk_threshold = 64 * 1024
    with wr:
        conn = wr.add_connection(TOPIC, "dvs_msgs/msg/EventArray", typestore=store)
        for k, pkt in enumerate(rechunk_by_time(ev, PACKET_US)):
            wr.write(conn, int(pkt["t"][-1]) * 1000, _ros1_array(pkt, k, w, h))


def _raw(path: Path, ev: np.ndarray, w: int, h: int, evt: str) -> None:
    from ..io.prophesee import write_raw

    rel = ev.copy()
    rel["t"] -= rel["t"][0]  # a camera's clock, like a real RAW file
    write_raw(path, rel, w, h, evt)


def _write(fmt: str, path: Path, ev: np.ndarray, w: int, h: int) -> None:
    if fmt == "mcap-packet":
        _mcap_packet(path, ev, w, h)
    elif fmt == "db3":
        _db3(path, ev, w, h)
    elif fmt == "ros1":
        _ros1(path, ev, w, h)
    elif fmt == "hdf5":
        from ..io.hdf5 import write_hdf5

        write_hdf5(path, ev, w, h)
    elif fmt == "aedat4":
        from ..io.aedat4 import write_aedat4

        write_aedat4(path, ev, w, h)
    elif fmt in ("raw-evt2", "raw-evt3"):
        _raw(path, ev, w, h, "2.0" if fmt == "raw-evt2" else "3.0")
    else:
        raise ValueError(f"unknown sample format {fmt!r}; known: {', '.join(FORMATS)}")


def make_samples(folder: str | Path, formats=FORMATS) -> dict[str, Path]:
    """Write one small valid recording per format of ``formats`` into ``folder``: ``{format: path}``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ValueError(f"unknown sample format {unknown[0]!r}; known: {', '.join(FORMATS)}")
    src, ev, w, h = _simulated(folder)
    out = {}
    for fmt in formats:
        path = folder / f"{fmt}{EXTENSIONS[fmt]}"
        if fmt != "mcap-array":
            _write(fmt, path, ev, w, h)
        out[fmt] = path
    if "mcap-array" not in formats:
        src.unlink()
    return out
