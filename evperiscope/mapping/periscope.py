"""The periscope geometry: where the UAV (and its depth camera) is relative to the UGV.

Frames: ``T_world_ugv`` (UGV base), ``T_UGV_EVCAM`` (the upward event camera,
0.35 m above the base, axes aligned with the base: the rig of the contract),
``T_cam_body`` (the UAV body in the event-camera frame: what EVPeriscope
estimates), ``T_BODY_DEPTHCAM`` (the UAV's forward depth camera).

Relative-pose sources for registering the UAV's depth into the UGV's frame:

* ``fixed``: the tracking setpoint, UAV 1.5 m above the camera, level, yaw 0
  (what the paper did);
* ``estimated``: EVPeriscope's own estimate of ``T_cam_body`` updated online;
* ``truth``: the simulator's true relative pose (upper bound).

When the event pipeline is not run, :class:`EstimateNoise` stands in for the
estimate: truth plus temporally correlated errors sized from the paper's Table I
between 1 m and 2 m altitude. :class:`TrackingMotion` produces the UAV's true
motion about the setpoint in wind (tilted into the wind, position wander), and
:class:`VioDrift` the UAV's own VIO.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import invert_T, make_T, rot_from_euler_zyx, rot_from_rotvec, rot_z
from ..rig import T_BODY_DEPTHCAM, T_UGV_EVCAM

SETPOINT_ALT_M = 1.5
RELPOSE_SOURCES = ("fixed", "estimated", "truth")


def setpoint_T_cam_body(alt_m: float = SETPOINT_ALT_M) -> np.ndarray:
    return make_T(np.eye(3), (0.0, 0.0, alt_m))


def depthcam_in_world(T_world_ugv: np.ndarray, T_cam_body: np.ndarray) -> np.ndarray:
    """Pose of the UAV depth camera in the world, through the UGV and the relative pose."""
    return np.asarray(T_world_ugv) @ T_UGV_EVCAM @ np.asarray(T_cam_body) @ T_BODY_DEPTHCAM


def ugv_from_uav(T_world_uav: np.ndarray, T_cam_body: np.ndarray) -> np.ndarray:
    """UGV base pose from a UAV pose and the relative pose: T_world_ugv = T_world_uav inv(T_ugv_cam T_cam_body)."""
    return np.asarray(T_world_uav) @ invert_T(T_UGV_EVCAM @ np.asarray(T_cam_body))


class VioMapFrame:
    """The map frame of a closed loop: the UAV's VIO odom frame, anchored in the world at the first VIO pose.

    The first VIO sample is taken with the UAV at its known start pose (over the dock on the UGV), so
    ``T_world_odom = T_world_uav(start) inv(T_odom_body(start))``; afterwards ``T_map_uav = T_world_odom
    T_odom_body`` (the VIO's drift included). :meth:`update` takes a fly-loop frame's ``extra`` dict and returns
    the latest ``T_map_uav`` (None before the first VIO sample).
    """

    def __init__(self):
        self.T_world_odom: np.ndarray | None = None
        self.T_map_uav: np.ndarray | None = None

    def update(self, extra: dict) -> np.ndarray | None:
        vio = extra.get("vio")
        if vio is not None:
            T_ob = np.asarray(vio["T_odom_body"])
            if self.T_world_odom is None:
                self.T_world_odom = np.asarray(extra["T_world_uav"]) @ np.linalg.inv(T_ob)
            self.T_map_uav = self.T_world_odom @ T_ob
        return self.T_map_uav


class _OU:
    """Vector Ornstein-Uhlenbeck process with stationary std ``sigma`` and time constant ``tau_s``."""

    def __init__(self, sigma, tau_s: float, rng: np.random.Generator):
        self.sigma = np.asarray(sigma, dtype=float)
        self.tau = tau_s
        self.rng = rng
        self.x = self.sigma * rng.standard_normal(self.sigma.shape)

    def step(self, dt_s: float) -> np.ndarray:
        a = np.exp(-dt_s / self.tau)
        self.x = a * self.x + np.sqrt(1 - a * a) * self.sigma * self.rng.standard_normal(self.sigma.shape)
        return self.x


@dataclass(frozen=True)
class WindSpec:
    speed_mps: float = 5.6
    """12.5 mph, the middle of the paper's 10-15 mph."""
    direction_rad: float = 0.6
    """Direction the wind blows toward (ENU)."""
    tilt_deg_per_mps: float = 1.1
    """Steady tilt of the UAV into the wind per m/s of wind."""
    gust_frac: float = 0.3


class TrackingMotion:
    """True ``T_cam_body`` of a UAV tracking 1.5 m above the camera in wind.

    Position wanders about the setpoint (OU, ``pos_sigma_m``, about the paper's
    0.125 m closed-loop RMSE), yaw error ``yaw_sigma_deg``, and the body tilts
    into the wind by ``tilt_deg_per_mps`` x wind speed (with gusts).
    """

    def __init__(self, wind: WindSpec | None = None, pos_sigma_m=(0.08, 0.08, 0.04), pos_tau_s: float = 1.5,
                 yaw_sigma_deg: float = 0.9, seed: int = 0, alt_m: float = SETPOINT_ALT_M):
        self.wind = wind or WindSpec()
        self.alt_m = alt_m
        rng = np.random.default_rng(seed)
        self._pos = _OU(pos_sigma_m, pos_tau_s, rng)
        self._yaw = _OU([np.radians(yaw_sigma_deg)], 0.8, rng)
        self._gust = _OU([self.wind.gust_frac], 1.0, rng)
        self._tilt_noise = _OU(np.radians([1.0, 1.0]), 0.4, rng)

    def step(self, dt_s: float, T_world_ugv: np.ndarray) -> np.ndarray:
        """Advance and return the true ``T_cam_body``."""
        e = self._pos.step(dt_s)
        dyaw = float(self._yaw.step(dt_s)[0])
        g = float(self._gust.step(dt_s)[0])
        tn = self._tilt_noise.step(dt_s)
        w = self.wind
        tilt = np.radians(w.tilt_deg_per_mps * w.speed_mps * (1.0 + g))
        up_wind = -np.array([np.cos(w.direction_rad), np.sin(w.direction_rad), 0.0])
        axis = np.cross([0.0, 0.0, 1.0], up_wind)  # rotating +z toward the up-wind direction
        R_world_cam = np.asarray(T_world_ugv)[:3, :3] @ T_UGV_EVCAM[:3, :3]
        R_tilt_world = rot_from_rotvec(axis * tilt + np.array([tn[0], tn[1], 0.0]))
        R_world_body = R_tilt_world @ R_world_cam @ rot_z(dyaw)
        R_cam_body = R_world_cam.T @ R_world_body
        return make_T(R_cam_body, np.array([0.0, 0.0, self.alt_m]) + e)


class EstimateNoise:
    """Stand-in for EVPeriscope's estimate of ``T_cam_body``: truth plus correlated errors.

    Defaults are Table I of the paper interpolated at 1.5 m (position ~0.07-0.1 m,
    roll/pitch ~2.5 deg, yaw ~1.8 deg RMSE), with a 0.3 s correlation time (EKF smoothing).
    """

    def __init__(self, pos_sigma_m=(0.075, 0.105, 0.076), rp_sigma_deg=(2.5, 3.5), yaw_sigma_deg: float = 1.8,
                 tau_s: float = 0.3, seed: int = 1):
        rng = np.random.default_rng(seed)
        self._p = _OU(pos_sigma_m, tau_s, rng)
        self._a = _OU(np.radians([rp_sigma_deg[0], rp_sigma_deg[1], yaw_sigma_deg]), tau_s, rng)

    def step(self, dt_s: float, T_cam_body_true: np.ndarray) -> np.ndarray:
        dp = self._p.step(dt_s)
        da = self._a.step(dt_s)
        T = np.asarray(T_cam_body_true).copy()
        T[:3, :3] = T[:3, :3] @ rot_from_euler_zyx(da[0], da[1], da[2])
        T[:3, 3] = T[:3, 3] + dp
        return T


class VioDrift:
    """The UAV's own VIO (above the grass, it sees well): slow drift of position and yaw.

    Position drift grows as a random walk (``rw_m_per_sqrt_s``) plus ``scale_frac`` of the
    distance travelled; yaw drifts at ``yaw_rw_deg_per_sqrt_s``. Odom frame = world at start.
    """

    def __init__(self, rw_m_per_sqrt_s: float = 0.004, scale_frac: float = 0.005,
                 yaw_rw_deg_per_sqrt_s: float = 0.03, seed: int = 2):
        self.rng = np.random.default_rng(seed)
        self.rw = rw_m_per_sqrt_s
        self.scale = scale_frac
        self.yaw_rw = np.radians(yaw_rw_deg_per_sqrt_s)
        self._drift = np.zeros(3)
        self._yaw = 0.0
        self._prev = None

    def step(self, dt_s: float, T_world_uav: np.ndarray) -> np.ndarray:
        """Advance; return the VIO estimate ``T_odom_uav``."""
        T = np.asarray(T_world_uav)
        p = T[:3, 3]
        if self._prev is not None:
            step = p - self._prev
            self._drift += self.rw * np.sqrt(dt_s) * self.rng.standard_normal(3)
            self._drift += self.scale * step * self.rng.standard_normal()
            self._yaw += self.yaw_rw * np.sqrt(dt_s) * self.rng.standard_normal()
        self._prev = p.copy()
        Rd = rot_z(self._yaw)
        out = np.eye(4)
        out[:3, :3] = Rd @ T[:3, :3]
        out[:3, 3] = Rd @ p + self._drift
        return out


REGISTRATIONS = ("fused", "estimated", "estimated-6dof", "fixed", "truth")
"""How the UAV depth is placed in the UGV frame:

* ``estimated``: EVPeriscope's position and yaw, roll/pitch from the UAV's IMU attitude
  (gravity makes those two angles far better observed by the IMU than by the event camera);
* ``estimated-6dof``: all six from EVPeriscope's estimate;
* ``fused``: like ``estimated``, after :class:`RelPoseFuser` (the UAV's VIO motion
  between estimates, pulled toward each estimate with a 2 s time constant);
* ``fixed``: the tracking setpoint (1.5 m above the camera, yaw 0), roll/pitch from the IMU;
* ``truth``: the simulator's true relative pose.
"""


class ImuAttitude:
    """Roll and pitch (rad) of the UAV as its flight controller's attitude filter reports them."""

    def __init__(self, sigma_deg: float = 0.3, tau_s: float = 2.0, seed: int = 5):
        self._e = _OU(np.radians([sigma_deg, sigma_deg]), tau_s, np.random.default_rng(seed))

    def step(self, dt_s: float, T_cam_body_true: np.ndarray) -> np.ndarray:
        from ..geometry import euler_zyx_from_rot

        rpy = euler_zyx_from_rot(np.asarray(T_cam_body_true)[:3, :3])
        return rpy[:2] + self._e.step(dt_s)


def registration_pose(kind: str, T_cb_true: np.ndarray, T_cb_est: np.ndarray, imu_rp: np.ndarray,
                      alt_m: float = SETPOINT_ALT_M) -> np.ndarray:
    """``T_cam_body`` used to register the UAV's depth for a registration ``kind`` (see REGISTRATIONS)."""
    from ..geometry import T_from_pose, euler_zyx_from_rot

    if kind == "truth":
        return np.asarray(T_cb_true)
    if kind == "estimated-6dof":
        return np.asarray(T_cb_est)
    if kind in ("estimated", "fused"):
        yaw = euler_zyx_from_rot(np.asarray(T_cb_est)[:3, :3])[2]
        p = np.asarray(T_cb_est)[:3, 3]
        return T_from_pose(p[0], p[1], p[2], imu_rp[0], imu_rp[1], yaw)
    if kind == "fixed":
        return T_from_pose(0.0, 0.0, alt_m, imu_rp[0], imu_rp[1], 0.0)
    raise ValueError(f"unknown registration {kind!r}; choose from {', '.join(REGISTRATIONS)}")


class RelPoseFuser:
    """Complementary filter of the relative pose: VIO motion short-term, EVPeriscope's estimate long-term.

    Predict the UAV pose in the UGV's world with the UAV's VIO increment
    (accurate over seconds), then pull position and yaw toward the pose implied
    by the latest EVPeriscope estimate with gain dt / ``tau_s``; roll and pitch
    are the VIO's (gravity-aligned). Zero-mean
    estimate noise is averaged over ~``tau_s``; VIO drift is corrected at the
    same rate. Roll and pitch come from the IMU in the registration.
    """

    def __init__(self, tau_s: float = 2.0):
        self.tau_s = float(tau_s)
        self._T = None
        self._prev_vio = None

    def step(self, dt_s: float, T_world_ugv: np.ndarray, T_cb_est: np.ndarray, T_odom_uav: np.ndarray) -> np.ndarray:
        """Return the fused ``T_cam_body``."""
        from ..geometry import euler_zyx_from_rot

        T_w_cam = np.asarray(T_world_ugv) @ T_UGV_EVCAM
        meas = T_w_cam @ np.asarray(T_cb_est)
        if self._T is None:
            self._T = meas.copy()
        else:
            self._T = self._T @ invert_T(self._prev_vio) @ np.asarray(T_odom_uav)
            a = min(1.0, dt_s / self.tau_s)
            self._T[:3, 3] += a * (meas[:3, 3] - self._T[:3, 3])
            dyaw = euler_zyx_from_rot(meas[:3, :3] @ self._T[:3, :3].T)[2]
            self._T[:3, :3] = rot_z(a * dyaw) @ self._T[:3, :3]
        # roll and pitch from the gravity-aligned VIO attitude (the odom frame differs from the world only in yaw)
        rp = euler_zyx_from_rot(np.asarray(T_odom_uav)[:3, :3])
        yaw = euler_zyx_from_rot(self._T[:3, :3])[2]
        self._T[:3, :3] = rot_from_euler_zyx(rp[0], rp[1], yaw)
        self._prev_vio = np.asarray(T_odom_uav).copy()
        return invert_T(T_w_cam) @ self._T
