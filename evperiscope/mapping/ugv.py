"""Unicycle model of the ground robot and its velocity command."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import make_T, rot_z


@dataclass(frozen=True)
class UgvCommand:
    """Forward speed (m/s) and yaw rate (rad/s, counter-clockwise) for the UGV base."""

    t_us: int = 0
    v_mps: float = 0.0
    omega_radps: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.v_mps) and math.isfinite(self.omega_radps)):
            raise ValueError("UgvCommand must be finite")


@dataclass(frozen=True)
class UgvParams:
    """The UGV's footprint and motion limits: a vehicle model, not user configuration (not in
    :class:`~evperiscope.config.Config`)."""

    radius_m: float = 0.35
    """Footprint radius (a Go2-W is about 0.7 m long)."""
    max_speed_mps: float = 1.0
    max_yaw_rate_radps: float = 1.5
    max_accel_mps2: float = 1.5
    tau_v_s: float = 0.15
    """First-order lag of the speed response."""
    tau_omega_s: float = 0.10


@dataclass
class Unicycle:
    """x, y, yaw in the world (ENU), speed v and yaw rate omega with first-order response and limits."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    params: UgvParams = field(default_factory=UgvParams)
    v: float = 0.0
    omega: float = 0.0

    def step(self, dt_s: float, cmd: UgvCommand | None) -> None:
        p = self.params
        v_c = 0.0 if cmd is None else float(np.clip(cmd.v_mps, -p.max_speed_mps, p.max_speed_mps))
        w_c = 0.0 if cmd is None else float(np.clip(cmd.omega_radps, -p.max_yaw_rate_radps, p.max_yaw_rate_radps))
        dv = (v_c - self.v) * min(1.0, dt_s / p.tau_v_s)
        dv = float(np.clip(dv, -p.max_accel_mps2 * dt_s, p.max_accel_mps2 * dt_s))
        self.v += dv
        self.omega += (w_c - self.omega) * min(1.0, dt_s / p.tau_omega_s)
        # exact arc integration
        if abs(self.omega) > 1e-9:
            r = self.v / self.omega
            y1 = self.yaw + self.omega * dt_s
            self.x += r * (math.sin(y1) - math.sin(self.yaw))
            self.y += -r * (math.cos(y1) - math.cos(self.yaw))
            self.yaw = y1
        else:
            self.x += self.v * math.cos(self.yaw) * dt_s
            self.y += self.v * math.sin(self.yaw) * dt_s
        self.yaw = (self.yaw + math.pi) % (2 * math.pi) - math.pi

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])

    @property
    def T_world_ugv(self) -> np.ndarray:
        return make_T(rot_z(self.yaw), (self.x, self.y, 0.0))


class WheelOdometry:
    """The UGV's own dead reckoning: wheel (or leg) odometry for the distance, a MEMS gyro for the heading.

    A sensor model: fed the true base pose at its rate (:meth:`update`), it returns the measured planar
    increment ``(dx_body_m, dy_body_m, dyaw_rad)`` since the previous call, in the previous body frame, with

    * a per-run scale error of the distance (``scale_sigma``: effective wheel radius / slip in the grass),
    * slip noise growing with the distance (``slip_m_per_sqrt_m`` along, ``skid_m_per_sqrt_m`` across),
    * gyro yaw: a per-run residual bias (``gyro_bias_dps``, after the usual standstill bias calibration)
      plus angle random walk (``gyro_arw_deg_per_sqrt_s``).

    Defaults are those of a wheeled ground robot in tall grass (a few % of the distance, well below the
    UGV camera VIO's failures and the LiDAR odometry's random walk under grass).
    """

    def __init__(self, scale_sigma: float = 0.02, slip_m_per_sqrt_m: float = 0.01, skid_m_per_sqrt_m: float = 0.01,
                 gyro_bias_dps: float = 0.005, gyro_arw_deg_per_sqrt_s: float = 0.01, seed: int = 0):
        self._rng = np.random.default_rng(seed)
        self.scale = 1.0 + scale_sigma * float(self._rng.standard_normal())
        self.gyro_bias_radps = math.radians(gyro_bias_dps) * float(self._rng.standard_normal())
        self.slip = float(slip_m_per_sqrt_m)
        self.skid = float(skid_m_per_sqrt_m)
        self.arw = math.radians(gyro_arw_deg_per_sqrt_s)
        self._prev = None

    def update(self, pose_true, dt_s: float) -> tuple[float, float, float]:
        """True (x, y, yaw) now and the time since the previous call; returns the measured increment."""
        x, y, yaw = (float(v) for v in pose_true)
        if self._prev is None:
            self._prev = (x, y, yaw)
            return 0.0, 0.0, 0.0
        px, py, pyaw = self._prev
        self._prev = (x, y, yaw)
        c, s = math.cos(pyaw), math.sin(pyaw)
        dxb = c * (x - px) + s * (y - py)
        dyb = -s * (x - px) + c * (y - py)
        dyaw = math.remainder(yaw - pyaw, 2 * math.pi)
        ds = math.hypot(dxb, dyb)
        n = self._rng.standard_normal(3)
        dt = max(float(dt_s), 0.0)
        return (dxb * self.scale + self.slip * math.sqrt(ds) * float(n[0]),
                dyb + self.skid * math.sqrt(ds) * float(n[1]),
                dyaw + self.gyro_bias_radps * dt + self.arw * math.sqrt(dt) * float(n[2]))
