"""The rig: where the cameras sit on the UGV and on the UAV (one place for the simulator and mapping).

Frames: the UGV base and the UAV body are FLU (x forward, y left, z up); cameras
are OpenCV (x right, y down, z optical axis), except the upward event camera,
whose axes are the UGV base's (the contract: cam X = UGV forward, Y = left, Z = up).
"""

from __future__ import annotations

import numpy as np

from .geometry import make_T, rot_y

CAM_HEIGHT_M = 0.35
"""Event camera height above the UGV base (contract)."""


def T_ugv_cam() -> np.ndarray:
    """Mounting of the event camera on the UGV (contract): identity rotation, 0.35 m up."""
    return make_T(np.eye(3), (0.0, 0.0, CAM_HEIGHT_M))


T_UGV_EVCAM = T_ugv_cam()
"""The upward event camera in the UGV base frame (the same as :func:`T_ugv_cam`, made once)."""

# OpenCV camera axes expressed in a FLU body: x_cam = -y_body, y_cam = -z_body, z_cam = +x_body
R_FLU_CV = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def forward_camera_pose(pitch_down_rad: float = 0.0, t_body=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``T_body_cam`` of a forward-looking OpenCV camera on a FLU body, pitched down by ``pitch_down_rad``."""
    return make_T(rot_y(pitch_down_rad) @ R_FLU_CV, t_body)


UAV_DEPTH_PITCH_DOWN_RAD = np.radians(10.0)
"""The UAV depth camera looks forward and 10 deg down (from 1.85 m it sees the ground from 2.3 m ahead)."""
T_BODY_DEPTHCAM = forward_camera_pose(UAV_DEPTH_PITCH_DOWN_RAD, (0.08, 0.0, -0.03))
"""Pose of the UAV depth camera (OpenCV) in the UAV body frame (FLU)."""

UGV_CAMERA_HEIGHT_M = 0.45
T_UGV_FWDCAM = forward_camera_pose(np.radians(5.0), (0.30, 0.0, UGV_CAMERA_HEIGHT_M))
"""Pose of the UGV's forward stereo camera in the UGV base frame (slightly pitched down)."""

UGV_LIDAR_HEIGHT_M = 0.70
T_UGV_LIDAR = make_T(np.eye(3), (0.0, 0.0, UGV_LIDAR_HEIGHT_M))
"""Pose of the UGV's spinning LiDAR in the UGV base frame."""
