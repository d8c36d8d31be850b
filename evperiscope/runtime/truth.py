"""Ground truth beside a recording: the simulator's ``T_cam_body`` topic or its ``.gt.tum`` sidecar."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def truth_lookup(ground_truth, t_us: int, tol_us: int = 20_000):
    """Nearest ground-truth pose (4x4) to ``t_us`` within ``tol_us``, or None."""
    if ground_truth is None:
        return None
    ts, Ts = ground_truth
    if len(ts) == 0:
        return None
    j = int(np.searchsorted(ts, t_us))
    best = None
    for c in (j - 1, j):
        if 0 <= c < len(ts) and (best is None or abs(int(ts[c]) - t_us) < abs(int(ts[best]) - t_us)):
            best = c
    if best is None or abs(int(ts[best]) - t_us) > tol_us:
        return None
    return Ts[best]


GT_TOPIC = "/ground_truth/T_cam_body"


def gt_sidecar(path) -> Path:
    """``FILE.gt.tum`` beside ``FILE.mcap`` / ``FILE.db3`` / ``FILE.bag``: the simulator writes the same T_cam_body there."""
    path = Path(path)
    return path.with_name(path.stem + ".gt.tum")


def read_ground_truth(path, topic: str = GT_TOPIC):
    """(t_us, T) from a recording's ground-truth topic (ROS 2 or ROS 1 bag), or None when absent or unreadable.

    For the default topic a ``FILE.gt.tum`` sidecar is read instead when it exists (the simulator writes
    both, equal): reading the topic decompresses every chunk of the bag, the sidecar is a small text
    file, so a long simulated bag starts at once.
    """
    if topic == GT_TOPIC and gt_sidecar(path).is_file():
        from ..errors import EVPeriscopeError
        from ..io.tum import read_tum
        try:
            ts, Ts = read_tum(gt_sidecar(path))
        except (OSError, ValueError, EVPeriscopeError):  # a broken sidecar: the topic below
            ts = None
        if ts is not None and len(ts):
            return np.asarray(ts, dtype=np.int64), np.asarray(Ts, dtype=np.float64)
    try:
        from ..io import ros1, ros2  # io-ros
    except ImportError:
        return None
    reader = ros1 if ros1.is_ros1_bag(path) else ros2  # .bag (or its magic): ROS 1; else ROS 2
    try:
        ts, Ts = reader.read_poses(path, topic)
    except Exception:  # noqa: BLE001 - absent topic or another container: no ground truth
        return None
    if ts is None or len(ts) == 0:
        return None
    return np.asarray(ts, dtype=np.int64), np.asarray(Ts, dtype=np.float64)
