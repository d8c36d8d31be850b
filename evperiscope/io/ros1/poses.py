"""Pose topics of a ROS 1 bag.

:func:`iter_poses` / :func:`read_poses` / :func:`check_topic` read a pose topic (``geometry_msgs/PoseStamped``,
``nav_msgs/Odometry``, ``geometry_msgs/PoseWithCovarianceStamped``, ``geometry_msgs/TransformStamped``) for
``run --attitude-topic`` and the ground truth, like their :mod:`evperiscope.io.ros2` namesakes: one message
at a time, deserialised by rosbags with the definitions the bag stores for the topic.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ...errors import DataWarning, InputError
from ..ros2.streams import _POSE_TYPES, _T_from_pose, _checked_topic, _pose_of, _stamp_ns, collect_poses
from .bag import BAG_MAGIC, _Conn, _first_line, _truncation_message, _typestore, open_bag


def is_ros1_bag(path) -> bool:
    """Whether ``path`` names a ROS 1 bag: a ``.bag`` name (existing or not: opening it says what is
    wrong), or a file starting with the ``#ROSBAG V`` magic (e.g. a recorder's ``.bag.active``)."""
    p = Path(path)
    if p.suffix.lower() == ".bag":
        return True
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            return fh.read(9) == BAG_MAGIC[:9]
    except OSError:
        return False


def _topic_typestore(path: Path, conns: list[_Conn]):
    """A rosbags typestore for one topic's connections: the bag's own definitions (rosbags' Noetic types
    when the bag stores none)."""
    from rosbags.typesys import Stores, get_typestore

    if not any(c.msgdef.strip() for c in conns):
        return get_typestore(Stores.ROS1_NOETIC)
    try:
        return _typestore(conns)
    except Exception as exc:  # noqa: BLE001 - rosbags' msg parser raises its own errors
        raise InputError(f"{path.name}: cannot parse the message definition of topic {conns[0].topic} "
                         f"({_first_line(exc)})") from None


def _topic_messages(path, topic: str, allowed: tuple[str, ...]) -> Iterator[tuple[str, object]]:
    """(msgtype, deserialised message) of one topic of a ROS 1 bag, one message at a time, in the bag's
    order; the topic and its type are checked at the first ``next()`` (one clear InputError)."""
    p = Path(path)
    bag = open_bag(p)
    try:
        _checked_topic(bag, p, topic, allowed)
        store = _topic_typestore(p, [c for c in bag.conns.values() if c.topic == topic])
        for _, msgtype, _, data in bag.messages({topic}):
            if msgtype not in allowed:
                raise InputError(f"{p.name}: topic {topic} changes message type to {msgtype!r}")
            try:
                msg = store.deserialize_ros1(bytes(data), msgtype)
            except Exception as exc:  # noqa: BLE001 - assorted errors on bad bytes
                raise InputError(f"{p.name}: cannot deserialise a {msgtype} message on {topic} "
                                 f"({_first_line(exc)})") from None
            yield msgtype, msg
        cut = _truncation_message(p, bag.truncated)
        if cut:
            warnings.warn(cut, DataWarning, stacklevel=3)
    finally:
        bag.close()


def iter_poses(path, topic: str) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_us, T (4, 4))`` of each message of a pose topic of a ROS 1 bag, in the bag's order, read as it goes.

    Accepts PoseStamped, Odometry (its pose), PoseWithCovarianceStamped and TransformStamped. ``t_us`` is
    the header stamp (secs * 1e6 + nsecs // 1000), ``T`` the pose (metres). The topic and its type are
    checked at the first ``next()`` (one clear InputError, worded as :func:`evperiscope.io.ros2.iter_poses`').
    """
    for msgtype, msg in _topic_messages(path, topic, _POSE_TYPES):
        yield _stamp_ns(msg.header) // 1000, _T_from_pose(_pose_of(msgtype, msg))


def check_topic(path, topic: str, allowed: tuple[str, ...] = _POSE_TYPES) -> int:
    """The number of messages of ``topic`` (from the bag's index; a cut bag: its complete chunks); one
    clear InputError when the topic is missing or of another type than ``allowed``."""
    p = Path(path)
    bag = open_bag(p)
    try:
        return int(_checked_topic(bag, p, topic, allowed).count)
    finally:
        bag.close()


def read_poses(path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamped poses of a ROS 1 topic: ``(t_us (N,) int64, T (N, 4, 4))`` (:func:`iter_poses`, all at once)."""
    return collect_poses(iter_poses(path, topic))
