"""Geometry for the viewer: the quadrotor model, covariance ellipsoids, the yaw arrow in pixels (no rerun here)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ...geometry import QuadGeometry, quat_xyzw_from_rot


def quad_model_strips(geometry: QuadGeometry, n_seg: int = 24) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(arms, propeller discs) of a quadrotor as 3D line strips in its body frame."""
    rotors = geometry.rotor_positions_body
    arms = [np.array([[0.0, 0.0, 0.0], p]) for p in rotors]
    ang = np.linspace(0, 2 * np.pi, n_seg + 1)
    circle = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1) * geometry.prop_radius_m
    discs = [circle + p for p in rotors]
    return arms, discs


def covariance_ellipsoid(cov3: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """(half_sizes (3,), quaternion xyzw (4,)) of the n-sigma ellipsoid of a 3x3 covariance."""
    c = 0.5 * (np.asarray(cov3, dtype=float) + np.asarray(cov3, dtype=float).T)
    w, V = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return n_sigma * np.sqrt(w), quat_xyzw_from_rot(V)


def covariance_ellipsoids(cov3: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`covariance_ellipsoid` of a stack of 3x3 covariances (N, 3, 3): half sizes (N, 3), quaternions (N, 4)."""
    from scipy.spatial.transform import Rotation

    c = np.asarray(cov3, dtype=float).reshape(-1, 3, 3)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    w, V = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    flip = np.linalg.det(V) < 0
    V[flip, :, 0] = -V[flip, :, 0]
    if not len(c):
        return np.zeros((0, 3)), np.zeros((0, 4))
    q = Rotation.from_matrix(V).as_quat()  # x y z w
    q[q[:, 3] < 0] *= -1.0
    return n_sigma * np.sqrt(w), q


def _project_rectified2(camera, pts: np.ndarray) -> np.ndarray:
    """``camera.project_rectified`` of points in front of the camera (z > 0), the same arithmetic in
    Python floats (cheaper than the array path for the yaw arrow's two points)."""
    K = getattr(camera, "K_rect", None)
    if K is None:
        return camera.project_rectified(pts)
    fx, cx, fy, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    return np.array([[fx * x / z + cx, fy * y / z + cy] for x, y, z in pts.tolist()])


def yaw_arrow(result: Any, camera, geometry: QuadGeometry, length_m: float | None = None):
    """(origin (2,), vector (2,)) in rectified pixels, or None.

    From the pose when there is one (body origin -> body +X), else from the
    ordered centroids (rotor centroid -> front-pair midpoint).
    """
    T = getattr(result, "T_cam_body", None)
    L = length_m or 2.0 * max(geometry.longitudinal_offset_m, geometry.prop_radius_m, 0.05)
    if T is not None:
        T = np.asarray(T, dtype=float)
        pts = (T[:3, :3] @ np.array([[0.0, 0, 0], [L, 0, 0]]).T).T + T[:3, 3]
        if np.all(pts[:, 2] > 1e-3):
            uv = _project_rectified2(camera, pts)
            if np.all(np.isfinite(uv)):
                oc = getattr(result, "ordered_centroids", None)
                origin = uv[0]
                if oc is not None and np.all(np.isfinite(oc)) and len(oc):
                    origin = np.asarray(oc, float).mean(axis=0)
                return origin, uv[1] - uv[0]
    oc = getattr(result, "ordered_centroids", None)
    if oc is None or geometry.n_rotors != 4:
        return None
    oc = np.asarray(oc, dtype=float)
    if oc.shape != (4, 2) or not np.all(np.isfinite(oc)):
        return None
    c = oc.mean(axis=0)
    front = 0.5 * (oc[0] + oc[1])
    return c, 2.0 * (front - c)

