"""The low-rate streams of a ROS 2 bag (poses, odometry, images, camera info), through rosbags' typestore."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ...errors import DataWarning, InputError
from ..source import TopicInfo
from .bag import Bag, list_topics, _topics_line
from .messages import EVENT_TYPES, typestore


def _deserialize(data: bytes, msgtype: str):
    try:
        return typestore().deserialize_cdr(bytes(data), msgtype)
    except KeyError:
        raise InputError(f"unknown message type {msgtype!r}") from None
    except Exception as exc:  # noqa: BLE001 - rosbags raises assorted errors on bad bytes
        raise InputError(f"cannot deserialise a {msgtype} message ({str(exc).splitlines()[0]})") from None


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _checked_topic(bag, path, topic: str, allowed: tuple[str, ...]) -> TopicInfo:
    """The bag's ``topic``; one clear InputError when it is missing or of another type than ``allowed``."""
    topics = {t.name: t for t in bag.topics()}
    if topic not in topics:
        raise InputError(f"{Path(path).name}: no topic {topic!r}; available topics: "
                         f"{_topics_line(list(topics.values()))}")
    mt = topics[topic].msgtype
    if mt not in allowed:
        raise InputError(f"{Path(path).name}: topic {topic} has type {mt!r}, expected one of {', '.join(allowed)}")
    return topics[topic]


def _topic_messages(path, topic: str, allowed: tuple[str, ...]):
    """(msgtype, deserialised message) of one topic, checking its type."""
    with Bag(path) as bag:
        _checked_topic(bag, path, topic, allowed)
        for _, msgtype, _, data in bag.messages({topic}):
            yield msgtype, _deserialize(data, msgtype)
        msg = bag.truncation_message()
        if msg:
            warnings.warn(msg, DataWarning, stacklevel=3)


def _T_from_pose(pose) -> np.ndarray:
    from ...geometry import rot_from_quat_xyzw

    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = rot_from_quat_xyzw([q.x, q.y, q.z, q.w])
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


_POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry",
               "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/TransformStamped")


def _pose_of(msgtype: str, msg):
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return msg.pose
    if msgtype == "geometry_msgs/msg/TransformStamped":
        tr = msg.transform

        class _P:  # Transform -> Pose-like
            position = tr.translation
            orientation = tr.rotation
        return _P
    return msg.pose.pose  # Odometry, PoseWithCovarianceStamped


def iter_poses(path, topic: str) -> Iterator[tuple[int, np.ndarray]]:
    """``(t_us, T (4, 4))`` of each message of a pose topic, in the bag's order, read as it goes.

    Accepts PoseStamped, Odometry (its pose), PoseWithCovarianceStamped and
    TransformStamped. ``t_us`` is the header stamp. The topic and its type are checked
    at the first ``next()`` (one clear InputError).
    """
    for msgtype, msg in _topic_messages(path, topic, _POSE_TYPES):
        yield _stamp_ns(msg.header) // 1000, _T_from_pose(_pose_of(msgtype, msg))


def check_topic(path, topic: str, allowed: tuple[str, ...] = _POSE_TYPES) -> int:
    """The number of messages of ``topic`` (from the bag's summary); one clear InputError when the topic
    is missing or of another type than ``allowed``."""
    with Bag(path) as bag:
        return int(_checked_topic(bag, path, topic, allowed).count)


def collect_poses(poses) -> tuple[np.ndarray, np.ndarray]:
    """``(t_us (N,) int64, T (N, 4, 4))`` of an iterator of ``(t_us, T)`` (a pose topic all at once)."""
    ts, Ts = [], []
    for t_us, T in poses:
        ts.append(t_us)
        Ts.append(T)
    return np.asarray(ts, dtype=np.int64), (np.asarray(Ts) if Ts else np.zeros((0, 4, 4)))


def read_poses(path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamped poses of a topic: ``(t_us (N,) int64, T (N, 4, 4))`` (:func:`iter_poses`, all at once)."""
    return collect_poses(iter_poses(path, topic))


def read_odometry(path, topic: str) -> dict:
    """``nav_msgs/Odometry``: dict(t_us, T, v_lin, v_ang, pose_cov, twist_cov, frame_id, child_frame_id).

    ``v_lin`` / ``v_ang`` are the twist as stored (ROS: in the child frame).
    """
    ts, Ts, vl, va, pc, tc = [], [], [], [], [], []
    frame = child = ""
    for _, msg in _topic_messages(path, topic, ("nav_msgs/msg/Odometry",)):
        ts.append(_stamp_ns(msg.header) // 1000)
        Ts.append(_T_from_pose(msg.pose.pose))
        tw = msg.twist.twist
        vl.append([tw.linear.x, tw.linear.y, tw.linear.z])
        va.append([tw.angular.x, tw.angular.y, tw.angular.z])
        pc.append(np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6))
        tc.append(np.asarray(msg.twist.covariance, dtype=float).reshape(6, 6))
        frame, child = msg.header.frame_id, msg.child_frame_id
    n = len(ts)
    return {"t_us": np.asarray(ts, dtype=np.int64), "T": np.asarray(Ts).reshape(n, 4, 4),
            "v_lin": np.asarray(vl, dtype=float).reshape(n, 3), "v_ang": np.asarray(va, dtype=float).reshape(n, 3),
            "pose_cov": np.asarray(pc).reshape(n, 6, 6), "twist_cov": np.asarray(tc).reshape(n, 6, 6),
            "frame_id": frame, "child_frame_id": child}


_IMAGE_ENCODINGS = {  # encoding -> (dtype, channels)
    "32FC1": ("f4", 1), "16UC1": ("u2", 1), "mono16": ("u2", 1), "mono8": ("u1", 1), "8UC1": ("u1", 1),
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "8UC3": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "32FC3": ("f4", 3), "64FC1": ("f8", 1),
}


def image_to_array(msg) -> np.ndarray:
    """``sensor_msgs/Image`` -> numpy array (H, W) or (H, W, C), honouring ``step`` and endianness."""
    enc = msg.encoding
    if enc not in _IMAGE_ENCODINGS:
        raise InputError(f"unsupported image encoding {enc!r} (supported: {', '.join(_IMAGE_ENCODINGS)})")
    dt, ch = _IMAGE_ENCODINGS[enc]
    dtype = np.dtype(("<" if not msg.is_bigendian else ">") + dt) if dt != "u1" else np.dtype("u1")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    row = w * ch * dtype.itemsize
    if step < row or raw.shape[0] < step * h:
        raise InputError(f"image data too short for {w}x{h} {enc} (step {step}, {raw.shape[0]} bytes)")
    img = raw[: step * h].reshape(h, step)[:, :row].copy().view(dtype)
    img = img.reshape(h, w, ch) if ch > 1 else img.reshape(h, w)
    return img.astype(dtype.newbyteorder("="), copy=False)


def iter_images(path, topic: str) -> Iterator[tuple[int, np.ndarray, str]]:
    """``(t_us, array, encoding)`` of an Image or CompressedImage topic.

    Image: the array in its own encoding (32FC1 float32 metres, 16UC1 uint16,
    rgb8 / bgr8 (H, W, 3), mono8 ...). CompressedImage: decoded with
    ``cv2.imdecode``; colour images come back as ``rgb8``, grey as ``mono8``
    (``mono16`` for 16-bit PNG).
    """
    for msgtype, msg in _topic_messages(path, topic, ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")):
        t_us = _stamp_ns(msg.header) // 1000
        if msgtype == "sensor_msgs/msg/Image":
            yield t_us, image_to_array(msg), msg.encoding
            continue
        import cv2

        img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{topic}: cannot decode a {msg.format!r} compressed image")
        if img.ndim == 3 and img.shape[2] == 3:
            yield t_us, cv2.cvtColor(img, cv2.COLOR_BGR2RGB), "rgb8"
        elif img.ndim == 3 and img.shape[2] == 4:
            yield t_us, cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA), "rgba8"
        else:
            yield t_us, img, ("mono16" if img.dtype == np.uint16 else "mono8")


def _camera_from_msg(msg):
    from ...camera import from_camera_info

    K = np.asarray(msg.k, dtype=float).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(K)):
        return None  # uncalibrated camera_info
    name = msg.header.frame_id or "camera"
    return from_camera_info(int(msg.width), int(msg.height), K, np.asarray(msg.d, dtype=float),
                            msg.distortion_model or "plumb_bob", name)


def read_camera_info(path, topic: str | None = None):
    """The first ``sensor_msgs/CameraInfo`` of ``topic`` (or of the event camera's topic) as a CameraModel.

    Without ``topic``: the CameraInfo topic sharing the event topic's namespace
    (e.g. ``/dvs/camera_info`` next to ``/dvs/events``), else one whose name
    mentions dvs / event, else the first. None when the bag has none (or it is
    uncalibrated).
    """
    ci = "sensor_msgs/msg/CameraInfo"
    if topic is None:
        topics = list_topics(path)
        infos = [t.name for t in topics if t.msgtype == ci]
        if not infos:
            return None
        ev_ns = [t.name.rsplit("/", 1)[0] for t in topics if t.msgtype in EVENT_TYPES]
        ranked = sorted(infos, key=lambda n: (n.rsplit("/", 1)[0] not in ev_ns,
                                              not any(k in n.lower() for k in ("dvs", "event")), n))
        topic = ranked[0]
    msgs = _topic_messages(path, topic, (ci,))
    try:
        for _, msg in msgs:
            return _camera_from_msg(msg)
    finally:
        msgs.close()
    return None
