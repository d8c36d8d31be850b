"""Quadrotor geometry and SE(3) / rotation helpers.

Conventions (conventions.md): ``T_a_b`` maps frame-b coordinates into frame a;
Euler angles are ZYX (yaw, pitch, roll); quaternions are Hamilton, stored
``q_xyzw`` (scalar last) unless a name says ``wxyz``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError


MAX_ROTORS = 16
"""Most rotors a geometry may have (k of k-means)."""


@dataclass(frozen=True)
class QuadGeometry:
    """Propeller layout of an asymmetric quadrotor in its FLU body frame.

    Propeller centres: front-left (+a, +f, 0), front-right (+a, -f, 0),
    rear-right (-a, -r, 0), rear-left (-a, +r, 0). Defaults: the Kestrel
    (facts.md).
    """

    front_half_span_m: float = 0.13125
    """f: lateral distance of each front propeller from the centre line (m)."""
    rear_half_span_m: float = 0.11625
    """r: lateral distance of each rear propeller from the centre line (m)."""
    longitudinal_offset_m: float = 0.09625
    """a: forward distance of the front pair (and backward of the rear pair) (m)."""
    prop_radius_m: float = 0.0889
    """Propeller radius (m); 7-inch propellers."""
    n_rotors: int = 4
    """Number of rotors. 4 uses the asymmetric layout; other counts are a regular ring."""
    mass_kg: float = 1.2
    """Take-off mass (kg), used by the simulator."""

    def __post_init__(self) -> None:
        vals = (self.front_half_span_m, self.rear_half_span_m, self.longitudinal_offset_m, self.prop_radius_m)
        if not all(np.isfinite(v) and v >= 0 for v in vals) or self.prop_radius_m <= 0:
            raise ConfigError(f"quadrotor geometry must be finite and non-negative, got {vals}")
        if not 1 <= self.n_rotors <= MAX_ROTORS:
            raise ConfigError(f"n_rotors must be 1..{MAX_ROTORS}, got {self.n_rotors}")
        if self.n_rotors == 4 and (self.front_half_span_m <= 0 or self.rear_half_span_m <= 0
                                   or self.longitudinal_offset_m <= 0):
            raise ConfigError("a 4-rotor geometry needs positive front/rear half-spans and offset")

    @property
    def asymmetric(self) -> bool:
        """True when the front pair is measurably wider than the rear pair (yaw observable)."""
        return self.n_rotors == 4 and abs(self.front_half_span_m - self.rear_half_span_m) > 1e-3

    @property
    def rotor_positions_body(self) -> np.ndarray:
        """(n_rotors, 3) propeller centres in the body frame, in propeller order."""
        if self.n_rotors == 4:
            a, f, r = self.longitudinal_offset_m, self.front_half_span_m, self.rear_half_span_m
            return np.array([[a, f, 0.0], [a, -f, 0.0], [-a, -r, 0.0], [-a, r, 0.0]])
        radius = max(self.front_half_span_m, self.longitudinal_offset_m, 0.15)
        n = self.n_rotors
        if n == 1:
            return np.zeros((1, 3))
        ang = np.pi / n + 2 * np.pi * np.arange(n) / n  # counter-clockwise from front-left
        return np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], axis=1)

    @property
    def spin_directions(self) -> np.ndarray:
        """+1 counter-clockwise / -1 clockwise seen from above (PX4 quad-x: FR and RL CCW)."""
        if self.n_rotors == 4:
            return np.array([-1, 1, -1, 1])
        return np.where(np.arange(self.n_rotors) % 2 == 0, -1, 1)


# ---------------------------------------------------------------- rotations

def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rot_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_zyx_from_rot(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) of a rotation matrix, ZYX convention."""
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def quat_xyzw_from_rot(R: np.ndarray) -> np.ndarray:
    """Hamilton quaternion (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rot_from_quat_xyzw(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def skew(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def rot_from_rotvec(rv) -> np.ndarray:
    """Rodrigues: rotation matrix of a rotation vector (rad)."""
    rv = np.asarray(rv, dtype=float)
    th = np.linalg.norm(rv)
    if th < 1e-12:
        return np.eye(3) + skew(rv)
    k = skew(rv / th)
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


def wrap_angle(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- SE(3)

def make_T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply T (4x4) to (N, 3) points."""
    return np.asarray(pts) @ T[:3, :3].T + T[:3, 3]


def check_T(T) -> np.ndarray:
    """Validate a homogeneous transform; raise a ValueError naming what was wrong."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4x4 transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("transform has non-finite entries")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("transform rotation block is not a proper rotation")
    return T


def pose_from_T(T: np.ndarray) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw) of a transform."""
    return np.concatenate([T[:3, 3], euler_zyx_from_rot(T[:3, :3])])


def T_from_pose(x, y, z, roll, pitch, yaw) -> np.ndarray:
    return make_T(rot_from_euler_zyx(roll, pitch, yaw), (x, y, z))


# ---------------------------------------------------------------- trajectory alignment

def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991). src, dst: (N, d)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(src.shape[1])
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (a * a).sum(axis=1).mean()) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def ate_rmse(est_xyz: np.ndarray, ref_xyz: np.ndarray, align: bool = True) -> tuple[float, np.ndarray]:
    """Absolute trajectory error RMSE (m) of matched positions, and the aligned estimate."""
    est = np.asarray(est_xyz, dtype=np.float64)
    ref = np.asarray(ref_xyz, dtype=np.float64)
    if align:
        R, t, _ = umeyama(est, ref)
        est = est @ R.T + t
    return float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1)))), est
