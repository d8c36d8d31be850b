"""The poses of an attitude topic in a ROS bag (``run --attitude-topic``), for the EKF's attitude input.

:func:`attitude_poses` reads the whole topic; :func:`attitude_pose_stream` checks the topic now (from
the bag's summary / index) and returns an iterator factory that reads its messages later, e.g. in the
background thread of :class:`~evperiscope.estimation.attitude.AttitudeLoader`. ROS 2 (.mcap, .db3, a
bag folder) and ROS 1 bags (.bag); nav_msgs/Odometry, PoseStamped, PoseWithCovarianceStamped. One clear
:class:`~evperiscope.errors.InputError` when the source is not a ROS bag, the topic is missing or of
another type, or it holds no message.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def _pose_reader(p: Path, topic: str):
    """The module reading pose topics of ``p``: :mod:`evperiscope.io.ros1` for a ROS 1 bag (``.bag`` or the
    ``#ROSBAG V`` magic), :mod:`evperiscope.io.ros2` for a ROS 2 bag (.mcap, .db3, a bag folder)."""
    try:
        from . import ros1, ros2
    except ImportError as e:  # pragma: no cover - rosbags is a declared dependency
        raise InputError(f"reading the attitude topic needs the ROS bag readers: {e}") from None
    if ros1.is_ros1_bag(p):
        return ros1
    if p.is_dir() or p.suffix.lower() in (".mcap", ".db3"):
        return ros2
    raise InputError(f"--attitude-topic {topic} needs a ROS bag (.mcap, .db3, a bag folder or .bag); "
                     f"{p.name} is not one")


def attitude_poses(path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """``(t_us (N,), T_world_body (N, 4, 4))`` of the bag topic, in the bag's order."""
    p = Path(path)
    ts, T = _pose_reader(p, topic).read_poses(p, topic)
    if len(ts) == 0:
        raise InputError(f"{p.name}: attitude topic {topic} holds no message")
    return ts, T


def attitude_pose_stream(path, topic: str):
    """``(make_iter, n_messages)``: the topic and its type checked now; ``make_iter()`` yields
    ``(t_us, T_world_body (4, 4))`` in the bag's order."""
    p = Path(path)
    reader = _pose_reader(p, topic)
    n = reader.check_topic(p, topic)
    if n == 0:
        raise InputError(f"{p.name}: attitude topic {topic} holds no message")
    return (lambda: reader.iter_poses(p, topic)), n
