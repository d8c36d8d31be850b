"""Small helpers shared by several test files (imported as ``from _util import ...``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from evperiscope.events import EVENT_DTYPE

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def real_path(rel: str) -> Path:
    """A file of the real recordings folder (../shared/data/real); skips the test when it is absent."""
    p = REAL / rel
    if not p.exists():
        pytest.skip(f"real recording not found: {p} (they live outside the project)")
    return p


# the event messages as the drivers ship them (relative Event[] inside the package): the tests' own
# definitions, independent of evperiscope.io.ros2.messages
ROS2_EVENT_PKGS = ("dv_ros2_msgs", "dvs_msgs", "prophesee_event_msgs")
ROS2_EVENT_MSG = "uint16 x\nuint16 y\nbuiltin_interfaces/Time ts\nbool polarity\n"
ROS2_ARRAY_MSG = "std_msgs/Header header\nuint32 height\nuint32 width\nEvent[] events\n"
PACKET_MSG = ("std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
              "string encoding\nbool is_bigendian\nuint8[] events\n")
# rpg_dvs_ros's definitions (dvs_msgs/msg/Event.msg, EventArray.msg); prophesee_event_msgs has the same fields
ROS1_EVENT_MSG = "# A DVS event\nuint16 x\nuint16 y\ntime ts\nbool polarity\n"
ROS1_ARRAY_MSG = ("# This message contains an array of events\n# (0, 0) is at top-left corner of image\n#\n\n"
                  "Header header\n\nuint32 height         # image height, that is, number of rows\n"
                  "uint32 width          # image width, that is, number of columns\n\n# an array of events\n"
                  "Event[] events\n")


def ros2_typestore():
    """rosbags' ROS 2 Humble typestore with the three EventArray packages and EventPacket registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for pkg in ROS2_EVENT_PKGS:
        types.update(get_types_from_msg(ROS2_EVENT_MSG, f"{pkg}/msg/Event"))
        types.update(get_types_from_msg(ROS2_ARRAY_MSG, f"{pkg}/msg/EventArray"))
    types.update(get_types_from_msg(PACKET_MSG, "event_camera_msgs/msg/EventPacket"))
    store.register(types)
    return store


def ros1_typestore(pkg: str = "dvs_msgs", event_msg: str = ROS1_EVENT_MSG):
    """rosbags' ROS 1 Noetic typestore with ``pkg``'s Event (of definition ``event_msg``) and EventArray."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = get_types_from_msg(event_msg, f"{pkg}/msg/Event")
    types.update(get_types_from_msg(ROS1_ARRAY_MSG.replace("Event[]", f"{pkg}/Event[]"), f"{pkg}/msg/EventArray"))
    store.register(types)
    return store


def random_events(n: int, seed: int, width: int = 640, height: int = 480,
                  t0: int = 1_700_000_000_000_000, span_us: int = 500_000) -> np.ndarray:
    """``n`` seeded uniform events in EVENT_DTYPE, time-sorted over ``[t0, t0 + span_us)``."""
    rng = np.random.default_rng(seed)
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["t"] = t0 + np.sort(rng.integers(0, span_us, n))
    ev["p"] = rng.integers(0, 2, n)
    return ev


@dataclass
class MissionResult:
    """Just the WindowResult fields the controller and the mission read."""

    t1_us: int
    pose_valid: bool = True
    stable: bool = True
    state: np.ndarray | None = None
    track_state: str = "tracking"
    T_cam_body: np.ndarray | None = None


def mission_result(t_us, p=(0.0, 0.0, 1.5), yaw=0.0, valid=True, stable=True, track="tracking") -> MissionResult:
    """A window result at camera-frame position ``p`` (m) and yaw (rad); no state when not ``valid``."""
    s = np.zeros(12)
    s[:3] = p
    s[5] = yaw
    return MissionResult(t_us, valid, stable, s if valid else None, track)
