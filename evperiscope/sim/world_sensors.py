"""Sensors that look at the simulated :class:`~evperiscope.sim.world.World`.

* :func:`uav_depth_camera` / :class:`DepthCamera`: the
  UAV's forward ZED-Mini-like depth camera (640 x 360, ~30 Hz, noise growing
  with the square of depth, like stereo).
* :class:`UgvCamera`: the UGV's forward stereo/depth camera near the ground
  (short range; tall grass blocks its view).
* :class:`UgvLidar`: a spinning LiDAR on the UGV (presets :data:`LIDAR_MODELS`: a VLP-16-like
  16-channel +-15 deg 100 m unit, and the paper's OS0-128-like 128-channel +-45 deg one).
* :class:`UgvVio`: forward-camera VIO of the UGV, degrading (drift and
  dropouts) when grass fills its view.
* :class:`LidarOdometry`: LiDAR odometry with per-scan noise (random walk).
* :class:`UgvGps`: GPS with the antenna below the grass (noisy, multipath bias).

All poses are ``T_world_x`` 4x4 in ENU; every noisy sensor takes a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import CameraModel
from ..geometry import make_T, rot_z
from ..rig import T_BODY_DEPTHCAM, T_UGV_FWDCAM, T_UGV_LIDAR, UGV_LIDAR_HEIGHT_M
from .world import HIT_GRASS, World, render_depth


def pinhole(width: int, height: int, hfov_deg: float, name: str) -> CameraModel:
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraModel(width, height, K, np.zeros(4), "pinhole", name)


def uav_depth_camera() -> CameraModel:
    """The UAV's forward depth camera: 640 x 360 pinhole, 90 deg horizontal field of view."""
    return pinhole(640, 360, 90.0, "uav_depth")


UAV_DEPTH_RATE_HZ = 30.0
UAV_DEPTH_MAX_RANGE_M = 12.0


def depth_noise_std(depth_m: np.ndarray, coeff_per_m: float = 0.0015, floor_m: float = 0.005) -> np.ndarray:
    """Stereo-like depth noise: sigma = floor + coeff * z^2."""
    return floor_m + coeff_per_m * np.square(depth_m)


@dataclass
class DepthCamera:
    """A depth camera rendering the world, with stereo-like noise."""

    cam: CameraModel
    T_mount_cam: np.ndarray
    """Pose of the camera in the frame it is mounted on (UAV body or UGV base)."""
    max_range_m: float = UAV_DEPTH_MAX_RANGE_M
    noise_coeff_per_m: float = 0.0015
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._frame = 0

    def render(self, world: World, T_world_mount: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth float32 HxW with NaN = no return, T_world_cam 4x4)."""
        T_world_cam = np.asarray(T_world_mount) @ self.T_mount_cam
        self._frame += 1
        d = render_depth(world, T_world_cam, self.cam, self.max_range_m, seed=self.seed * 100003 + self._frame)
        if self.noise_coeff_per_m > 0:
            ok = np.isfinite(d)
            d[ok] += (self._rng.standard_normal(int(ok.sum())) *
                      depth_noise_std(d[ok], self.noise_coeff_per_m)).astype(np.float32)
        return d, T_world_cam


def uav_depth_sensor(seed: int = 0) -> DepthCamera:
    """The UAV's depth camera mounted on the UAV body."""
    return DepthCamera(uav_depth_camera(), T_BODY_DEPTHCAM, UAV_DEPTH_MAX_RANGE_M, 0.0015, seed)


def ugv_camera_sensor(seed: int = 0, max_range_m: float = 8.0) -> DepthCamera:
    """The UGV's forward depth/stereo camera, 0.45 m above the ground, short range."""
    return DepthCamera(pinhole(640, 360, 90.0, "ugv_forward"), T_UGV_FWDCAM, max_range_m, 0.0025, seed)


# ---------------------------------------------------------------- UGV LiDAR

LIDAR_MODELS: dict[str, dict] = {
    "vlp16": {"n_beams": 16, "n_columns": 1800, "vfov_half_deg": 15.0, "max_range_m": 100.0, "rate_hz": 10.0,
              "range_noise_m": 0.03},
    "os0-128": {"n_beams": 128, "n_columns": 1024, "vfov_half_deg": 45.0, "max_range_m": 40.0, "rate_hz": 10.0,
                "range_noise_m": 0.015},
}
"""Spinning-LiDAR presets for :meth:`UgvLidar.model`.

* ``vlp16``: a typical ground-robot LiDAR (Velodyne VLP-16-like): 16 channels 2 deg apart over +-15 deg,
  0.2 deg azimuth steps (1800 per turn) at 10 Hz, 100 m range, 3 cm range noise.
* ``os0-128``: the paper's UGV LiDAR (Ouster OS0-128-like): 128 channels evenly over its 90 deg vertical field
  of view (+-45 deg), 1024 per turn at 10 Hz (of its 512/1024/2048 x 10/20 Hz modes), 40 m (its range on
  foliage), 1.5 cm. One return per beam (first blade/surface), as a LIO map keeps.
"""


@dataclass
class UgvLidar:
    """A spinning LiDAR: ``n_beams`` evenly spread over +-``vfov_half_deg``, ``n_columns`` per turn.

    The defaults are the OS0-128-like preset; :meth:`model` builds a named preset (:data:`LIDAR_MODELS`).
    A sweep is cast at one instant (at 10 Hz and < 1 m/s the robot moves < 0.1 m, one voxel, per turn).
    """

    n_beams: int = 128
    n_columns: int = 1024
    vfov_half_deg: float = 45.0
    max_range_m: float = 40.0
    range_noise_m: float = 0.015
    T_ugv_lidar: np.ndarray = None  # type: ignore[assignment]
    seed: int = 0
    rate_hz: float = 10.0
    name: str = "os0-128"

    @classmethod
    def model(cls, name: str, seed: int = 0, height_m: float = UGV_LIDAR_HEIGHT_M) -> "UgvLidar":
        """A preset of :data:`LIDAR_MODELS`, mounted level ``height_m`` above the UGV base."""
        from ..errors import InputError

        if name not in LIDAR_MODELS:
            raise InputError(f"unknown LiDAR model {name!r}; choose from: {', '.join(LIDAR_MODELS)}")
        return cls(**LIDAR_MODELS[name], T_ugv_lidar=make_T(np.eye(3), (0.0, 0.0, float(height_m))), seed=seed,
                   name=name)

    @property
    def elevations_deg(self) -> np.ndarray:
        return np.linspace(-self.vfov_half_deg, self.vfov_half_deg, self.n_beams)

    def __post_init__(self) -> None:
        if self.T_ugv_lidar is None:
            self.T_ugv_lidar = T_UGV_LIDAR.copy()
        el = np.radians(self.elevations_deg)
        az = np.linspace(-np.pi, np.pi, self.n_columns, endpoint=False)
        E, A = np.meshgrid(el, az, indexing="ij")
        self.dirs_lidar = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
        self._rng = np.random.default_rng(self.seed)
        self._scan = 0

    def scan(self, world: World, T_world_ugv: np.ndarray):
        """One sweep: (origin_world (3,), endpoints_world (N,3), hit (N,) bool, hit class (N,) int8).

        Endpoints of rays without a return are placed at ``max_range_m`` with ``hit`` False.
        """
        T = np.asarray(T_world_ugv) @ self.T_ugv_lidar
        d = self.dirs_lidar @ T[:3, :3].T
        self._scan += 1
        rng_m, cls = world.cast(T[:3, 3], d, self.max_range_m, seed=self.seed * 7919 + self._scan + 10**6)
        hit = np.isfinite(rng_m)
        r = np.where(hit, rng_m + self._rng.standard_normal(rng_m.shape) * self.range_noise_m, self.max_range_m)
        return T[:3, 3].copy(), T[:3, 3] + d * r[:, None], hit, cls


# ---------------------------------------------------------------- UGV odometry sensors

def _yaw_of(T) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def _planar_T(x, y, yaw, z=0.0) -> np.ndarray:
    return make_T(rot_z(yaw), (x, y, z))


def forward_view_blockage(world: World, T_world_ugv: np.ndarray, near_m: float = 1.5) -> float:
    """Fraction of a coarse forward-camera view (64 x 36) blocked by grass closer than ``near_m``."""
    cam = _coarse_cam()
    d, cls = render_depth(world, np.asarray(T_world_ugv) @ T_UGV_FWDCAM, cam, 20.0, seed=17, return_class=True)
    blocked = (cls == HIT_GRASS) & (d < near_m)
    return float(blocked.mean())


_COARSE = []


def _coarse_cam() -> CameraModel:
    if not _COARSE:
        _COARSE.append(pinhole(64, 36, 90.0, "coarse"))
    return _COARSE[0]


@dataclass
class UgvVio:
    """Forward-camera VIO of the UGV: small drift when it sees the scene, failure when grass fills its view.

    While the coarse forward view is more than ``fail_blockage`` blocked by grass
    within 1.5 m, visual tracking is lost: the filter dead-reckons on a biased
    IMU, so the estimate drifts with a random velocity bias (``lost_bias_mps``)
    and yaw rate bias (``lost_yaw_bias_dps``) until it sees texture again.
    """

    rate_hz: float = 15.0
    drift_frac: float = 0.01
    fail_blockage: float = 0.5
    lost_bias_mps: float = 0.4
    lost_yaw_bias_dps: float = 8.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._prev = None
        self._est = None
        self._bias = None
        self.lost = False

    def update(self, world: World, T_world_ugv: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance by one sample; returns the estimate ``T_odom_ugv`` (planar, odom = start pose)."""
        T = np.asarray(T_world_ugv)
        x, y, yaw = T[0, 3], T[1, 3], _yaw_of(T)
        if self._prev is None:
            self._prev = (x, y, yaw)
            self._est = np.array([x, y, yaw])
            return _planar_T(*self._est)
        px, py, pyaw = self._prev
        # true increment in the previous body frame
        c, s = np.cos(pyaw), np.sin(pyaw)
        dxb = c * (x - px) + s * (y - py)
        dyb = -s * (x - px) + c * (y - py)
        dyaw = float(np.angle(np.exp(1j * (yaw - pyaw))))
        self.lost = forward_view_blockage(world, T) > self.fail_blockage
        if self.lost:
            if self._bias is None:
                b = self._rng.standard_normal(3)
                self._bias = np.array([b[0] * self.lost_bias_mps, b[1] * self.lost_bias_mps,
                                       np.radians(self.lost_yaw_bias_dps) * b[2]])
            dxb_e = self._bias[0] * dt_s + 0.5 * dxb
            dyb_e = self._bias[1] * dt_s
            dyaw_e = self._bias[2] * dt_s + dyaw
        else:
            self._bias = None
            step = np.hypot(dxb, dyb)
            n = self._rng.standard_normal(3)
            dxb_e = dxb * (1 + self.drift_frac * n[0])
            dyb_e = dyb + self.drift_frac * step * n[1]
            dyaw_e = dyaw + 0.002 * step * n[2]
        e = self._est
        ce, se = np.cos(e[2]), np.sin(e[2])
        self._est = np.array([e[0] + ce * dxb_e - se * dyb_e, e[1] + se * dxb_e + ce * dyb_e, e[2] + dyaw_e])
        self._prev = (x, y, yaw)
        return _planar_T(*self._est)


@dataclass
class LidarOdometry:
    """Scan-to-scan LiDAR odometry: per-scan increment noise that grows when few returns hit structure.

    ``structure_frac`` (the share of returns on trees/ground beyond the grass) scales the
    per-scan noise from ``sigma_t_m`` (open field) up to ``sigma_t_m / max(structure_frac, 0.05)``
    capped at 4x. The output also carries scan-matching jitter (``jitter_m``).
    """

    rate_hz: float = 10.0
    sigma_t_m: float = 0.02
    sigma_yaw_deg: float = 0.25
    jitter_m: float = 0.08
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._prev = None
        self._est = None

    def update(self, T_world_ugv: np.ndarray, structure_frac: float = 1.0) -> np.ndarray:
        T = np.asarray(T_world_ugv)
        x, y, yaw = T[0, 3], T[1, 3], _yaw_of(T)
        if self._prev is None:
            self._prev = (x, y, yaw)
            self._est = np.array([x, y, yaw])
            return _planar_T(*self._est)
        px, py, pyaw = self._prev
        c, s = np.cos(pyaw), np.sin(pyaw)
        dxb = c * (x - px) + s * (y - py)
        dyb = -s * (x - px) + c * (y - py)
        dyaw = float(np.angle(np.exp(1j * (yaw - pyaw))))
        k = min(4.0, 1.0 / max(structure_frac, 0.05) ** 0.5)
        n = self._rng.standard_normal(3)
        dxb += n[0] * self.sigma_t_m * k
        dyb += n[1] * self.sigma_t_m * k
        dyaw += np.radians(self.sigma_yaw_deg) * k * n[2]
        e = self._est
        ce, se = np.cos(e[2]), np.sin(e[2])
        self._est = np.array([e[0] + ce * dxb - se * dyb, e[1] + se * dxb + ce * dyb, e[2] + dyaw])
        self._prev = (x, y, yaw)
        j = self._rng.standard_normal(2) * self.jitter_m * k
        return _planar_T(self._est[0] + j[0], self._est[1] + j[1], self._est[2])


@dataclass
class UgvGps:
    """GPS with the antenna below the grass: white noise plus slowly wandering multipath bias (metres)."""

    rate_hz: float = 5.0
    white_m: float = 0.8
    bias_m: float = 1.2
    bias_tau_s: float = 8.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._bias = self._rng.standard_normal(2) * self.bias_m

    def sample(self, T_world_ugv: np.ndarray, dt_s: float) -> np.ndarray:
        """A position fix (x, y) in the world frame."""
        a = np.exp(-dt_s / self.bias_tau_s)
        self._bias = a * self._bias + np.sqrt(1 - a * a) * self.bias_m * self._rng.standard_normal(2)
        return np.asarray(T_world_ugv)[:2, 3] + self._bias + self.white_m * self._rng.standard_normal(2)
