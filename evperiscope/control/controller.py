"""Camera-frame position error -> body-frame velocity command (PID per axis).

Frames (conventions.md): the pose estimate is ``T_cam_body``; the camera looks
up (+Z sky), so the UAV's position in the camera frame ``p_cam`` is its offset
from the camera axis (X, Y) and its height above the camera (Z). The target is
a point in the camera frame (``ControlConfig.target_x_m`` ... default 1.5 m
straight above the camera) and a yaw of ``T_cam_body``.

1. error ``e_cam = target - p_cam`` (yaw error wrapped to (-pi, pi]);
2. one PID per axis turns it into a camera-frame velocity ``v_cam`` (three gain
   sets: planar X/Y, vertical Z, yaw), derivative on the measurement (its
   difference, low-pass filtered with ``D_FILTER_S``; the EKF's own velocity
   can be used instead with ``use_rates=True``, but it lags the truth by about
   0.2 s in closed loop, which costs phase margin);
3. the velocity is rotated into the UAV body frame with the EKF's yaw:
   ``v_body = R_body_cam v_cam`` with ``R_cam_body = Rz(yaw)`` for a level UAV,
   so ``v_body = Rz(-yaw) v_cam``. Only the yaw is used (not roll/pitch) because
   PX4 interprets a body-frame velocity setpoint in the yaw-rotated, level frame
   (``MAV_FRAME_BODY_NED``); both Z axes point up, so ``vz`` passes unchanged;
4. limits: the planar command is limited **as a vector norm**
   ``|(vx, vy)| <= max_vel_xy_mps`` (direction preserved; the norm is invariant
   under the yaw rotation, so each body axis also stays within the limit);
   ``|vz| <= max_vel_z_mps``; ``|yaw_rate| <= max_yaw_rate_radps``.

Feed-forward of the ground robot's own motion (optional ``feedforward_cam``):
``(v_cam_mps (3,), yaw_rate_radps)`` = the camera frame's velocity over the
ground, expressed in the camera frame, and its yaw rate (for the UGV rig,
``v_cam = (v, 0, 0)`` and ``yaw_rate = omega`` of the UGV's unicycle command,
cam X = UGV forward: :func:`feedforward_from_ugv`). To hold a fixed point of
the moving camera frame the UAV must move with it: its velocity over the
ground, in camera axes, is ``v_cam + omega z x p_cam``, and its yaw rate is
``omega``; that is added to the PID output (camera axes) before the rotation
into the body frame and before the limits (so the sum is limited, never the
parts). Without it the PIDs only react to the error the robot's motion
creates, i.e. they lag a moving robot.

Disturbance observer (``ControlConfig.dob_gain > 0``, the ``gust`` preset):
the PX4 velocity loop answers a velocity set point like a first-order lag
(``vel_loop_tau_s``) and a gust as an unknown acceleration ``b``. A small
Kalman filter per planar axis (:class:`DisturbanceObserver`, camera axes,
state ``[p, v, b]``, model ``p' = v - f``, ``v' = (u - v) / tau + b`` with the
command ``u`` actually sent and the feed-forward ``f``) estimates both from the
measured positions. Its velocity (which knows the commands, so it lags far
less than a differentiated or constant-velocity estimate) feeds the planar
PIDs' derivative, and ``- dob_gain * tau * b`` is added to the command before
the limits: in the first-order loop that cancels the gust's acceleration
instead of waiting for the position error it causes. The same filter over the
yaw (``dob_yaw_gain``, ``yaw_loop_tau_s``; angles wrapped) cancels part of the
yaw torque disturbances of gusty flight (rotor torque imbalance).

A non-finite or missing pose gives a hover (all zeros, ``hover=True``) and
leaves the PID state untouched. The output is never NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import ControlConfig
from ..messages import VehicleAction, VelocityCommand
from .pid import PID, PIDGains, wrap_pi


GAIN_PRESETS: dict[str, dict[str, float]] = {
    "field": {},
    "wind": {"kp_xy": 4.0, "ki_xy": 2.0, "kd_xy": 1.0, "kp_z": 3.0, "ki_z": 1.0, "kd_z": 1.0},
    "gust": {"kp_xy": 4.0, "ki_xy": 2.0, "kd_xy": 1.0, "kp_z": 3.0, "ki_z": 1.0, "kd_z": 1.0,
             "kp_yaw": 3.0, "ki_yaw": 0.5, "kd_yaw": 0.0, "dob_gain": 0.4, "dob_yaw_gain": 0.5,
             "max_vel_xy_mps": 0.8},
}
"""Named gain sets. ``field`` = the original system's gains (the ControlConfig defaults, facts.md).
``wind`` = stiffer planar / vertical gains tuned for 10-15 mph gusts (kd damps the motion measured by the
filtered derivative of the position, on top of PX4's own velocity loop); limits unchanged.
``gust`` = the ``wind`` planar gains with the disturbance observers on (module docstring: 0.4 of the estimated
planar and 0.5 of the yaw disturbance cancelled), yaw kp 3 / ki 0.5 without D, and a 0.8 m/s planar limit: in
15 mph gusts the 0.5 m/s field limit is what bounds the error (the compensation alone needs more); stiffer planar
gains or a fuller compensation shake the yaw (rotor torque imbalance of the harder manoeuvres, and the yaw
estimate's errors during them), yaw kp 8 goes unstable in simulation."""


def with_gains(cfg: ControlConfig, preset: str) -> ControlConfig:
    """``cfg`` with a named gain preset applied (see :data:`GAIN_PRESETS`)."""
    import dataclasses

    from ..errors import ConfigError

    if preset not in GAIN_PRESETS:
        raise ConfigError(f"unknown gain preset {preset!r}; choose one of: {', '.join(GAIN_PRESETS)}")
    return dataclasses.replace(cfg, **GAIN_PRESETS[preset])


MAX_RANGE_M = 1000.0
"""A pose farther than this from the camera is not a pose (treated as invalid)."""


@dataclass(frozen=True)
class Target:
    """A set point in the camera frame: position (m) and yaw of T_cam_body (rad)."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float

    @staticmethod
    def from_config(cfg: ControlConfig) -> "Target":
        return Target(cfg.target_x_m, cfg.target_y_m, cfg.target_z_m, cfg.target_yaw_rad)


def pose_from_result(result) -> tuple[np.ndarray, float] | None:
    """(p_cam (3,), yaw) of a WindowResult's estimate, or None when there is none / it is not finite."""
    if result is None or not getattr(result, "pose_valid", False):
        return None
    state = getattr(result, "state", None)
    if state is not None:
        s = np.asarray(state, dtype=float)
        if s.shape[0] >= 6 and np.all(np.isfinite(s[:6])) and np.all(np.abs(s[:3]) < MAX_RANGE_M):
            return s[:3].copy(), float(s[5])
        return None
    T = getattr(result, "T_cam_body", None)
    if T is None:
        return None
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.all(np.abs(T[:3, 3]) < MAX_RANGE_M):
        return None
    return T[:3, 3].copy(), float(math.atan2(T[1, 0], T[0, 0]))


def rates_from_result(result) -> tuple[np.ndarray, float] | None:
    """(camera-frame velocity (3,), yaw rate) from the EKF state, or None when absent / not finite.

    The EKF's constant-velocity state is ``[p, roll, pitch, yaw, d p/dt, d(roll, pitch, yaw)/dt]``
    of ``T_cam_body``; a position-only estimate has zero angular rates.
    """
    state = getattr(result, "state", None)
    if state is None:
        return None
    s = np.asarray(state, dtype=float)
    if s.shape[0] < 12 or not np.all(np.isfinite(s[6:12])) or not np.all(np.abs(s[6:9]) < MAX_RANGE_M):
        return None
    return s[6:9].copy(), float(s[11])


FeedForward = tuple  # (v_cam_mps (3,), yaw_rate_radps)
MAX_FF_MPS = 100.0
"""A feed-forward speed (m/s) or yaw rate (rad/s) beyond this is not a measurement: ignored."""


def feedforward_from_ugv(v_mps: float, omega_radps: float) -> tuple[np.ndarray, float]:
    """``feedforward_cam`` of a ground robot driving a unicycle ``(v forward, omega yaw rate)``.

    The rig (contracts): ``T_ugv_cam`` has an identity rotation and sits on the UGV's vertical axis,
    so the camera moves with ``(v, 0, 0)`` in its own frame (cam X = UGV forward) and yaws at omega.
    """
    return np.array([float(v_mps), 0.0, 0.0]), float(omega_radps)


def _feedforward_terms(ff, p_cam: np.ndarray) -> tuple[float, float, float, float] | None:
    """(vx, vy, vz, yaw rate) in camera axes that keep ``p_cam`` fixed in the moving camera frame."""
    if ff is None:
        return None
    try:
        v, w = ff
        v = np.asarray(v, dtype=float).reshape(-1)
        w = float(w)
    except (TypeError, ValueError):
        from ..errors import InputError

        raise InputError("feedforward_cam must be (v_cam_mps (3,), yaw_rate_radps)") from None
    if v.shape[0] != 3:
        from ..errors import InputError

        raise InputError(f"feedforward_cam velocity must have 3 components, got {v.shape[0]}")
    if not (np.all(np.isfinite(v)) and math.isfinite(w)) or np.any(np.abs(v) > MAX_FF_MPS) or abs(w) > MAX_FF_MPS:
        return None  # a broken odometry value never reaches the command: no feed-forward this window
    # omega z x p = (-w p_y, w p_x, 0)
    return float(v[0] - w * p_cam[1]), float(v[1] + w * p_cam[0]), float(v[2]), w


def cam_to_body(v_cam: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotate a camera-frame velocity into the (level) UAV body frame: ``Rz(-yaw) @ v_cam``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    vx, vy, vz = float(v_cam[0]), float(v_cam[1]), float(v_cam[2])
    return np.array([c * vx + s * vy, -s * vx + c * vy, vz])


def limit_command(vx: float, vy: float, vz: float, wz: float, cfg: ControlConfig) -> tuple[float, float, float, float]:
    """Apply the limits (planar norm, vertical, yaw rate); non-finite values become 0."""
    vals = [v if math.isfinite(v) else 0.0 for v in (vx, vy, vz, wz)]
    vx, vy, vz, wz = vals
    n = math.hypot(vx, vy)
    lim = cfg.max_vel_xy_mps
    if n > lim:
        k = lim / n if n > 0 else 0.0
        vx, vy = vx * k, vy * k
        # rounding: make sure the result is within the limit
        while math.hypot(vx, vy) > lim:
            vx, vy = math.nextafter(vx, 0.0), math.nextafter(vy, 0.0)
    vz = min(max(vz, -cfg.max_vel_z_mps), cfg.max_vel_z_mps)
    wz = min(max(wz, -cfg.max_yaw_rate_radps), cfg.max_yaw_rate_radps)
    return vx, vy, vz, wz


def within_limits(cmd: VelocityCommand, cfg: ControlConfig, eps: float = 1e-9) -> bool:
    """True when a command is finite and inside the configured limits."""
    vals = (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps)
    if not all(math.isfinite(v) for v in vals):
        return False
    return (math.hypot(cmd.vx_mps, cmd.vy_mps) <= cfg.max_vel_xy_mps + eps
            and abs(cmd.vz_mps) <= cfg.max_vel_z_mps + eps
            and abs(cmd.yaw_rate_radps) <= cfg.max_yaw_rate_radps + eps)


class DisturbanceObserver:
    """Per-axis Kalman filter of ``[p, v, b]`` over a first-order vehicle loop (planar X, Y; or yaw).

    ``p_{k+1} = p + (v - f) dt``, ``v_{k+1} = v + ((u - v) / tau + b) dt``, ``b`` a random walk; ``u`` =
    the command sent after the previous update (camera axes, feed-forward included), ``f`` = the
    feed-forward (the camera frame's own motion); measurement = the estimated position (or yaw, with
    ``angular=True``: innovations wrapped to (-pi, pi]).
    """

    SIGMA_M = 0.004
    """Position measurement noise (m), the pipeline at 1-2 m."""
    Q_V = 0.05
    """Velocity process noise density (m^2/s^3): unmodelled inner-loop behaviour."""
    Q_B = 2.0
    """Disturbance random-walk density (m^2/s^5): how fast a gust's acceleration may change."""
    JUMP_M = 0.5
    """A measurement this far from the prediction restarts the filter at it."""
    MAX_V_MPS, MAX_B_MPS2 = 20.0, 20.0
    """Bounds of the velocity and disturbance states (a quadrotor does not exceed them)."""

    def __init__(self, tau_s: float, n_axes: int = 2, sigma: float | None = None, q_v: float | None = None,
                 q_b: float | None = None, jump: float | None = None, angular: bool = False) -> None:
        self.tau_s = float(tau_s)
        self.n = int(n_axes)
        self.sigma = self.SIGMA_M if sigma is None else float(sigma)
        self.q_v = self.Q_V if q_v is None else float(q_v)
        self.q_b = self.Q_B if q_b is None else float(q_b)
        self.jump = self.JUMP_M if jump is None else float(jump)
        self.angular = angular
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None  # (n axes, 3 states)
        self.P: np.ndarray | None = None  # (n, 3, 3)
        self._t_s: float | None = None

    def update(self, p, t_s: float, u, f=None) -> np.ndarray:
        """New measurement (n,) at ``t_s`` -> state (n, 3) ``[p, v, b]`` per axis."""
        z = np.asarray(p, dtype=float).reshape(self.n)
        if self.x is None or self._t_s is None:
            self.x = np.zeros((self.n, 3))
            self.x[:, 0] = z
            self.P = np.tile(np.diag([self.sigma ** 2, 0.1, 1.0]), (self.n, 1, 1))
            self._t_s = t_s
            return self.x.copy()
        dt = min(max(t_s - self._t_s, 0.0), 0.1)
        self._t_s = t_s
        if dt > 0:
            tau = self.tau_s
            F = np.array([[1.0, dt, 0.0], [0.0, 1.0 - dt / tau, dt], [0.0, 0.0, 1.0]])
            Q = np.diag([1e-8, self.q_v * dt, self.q_b * dt])
            self.x = self.x @ F.T
            if f is not None:
                self.x[:, 0] -= np.asarray(f, dtype=float).reshape(self.n) * dt
            self.x[:, 1] += np.asarray(u, dtype=float).reshape(self.n) * dt / tau
            self.P = F @ self.P @ F.T + Q
        innov = z - self.x[:, 0]
        if self.angular:
            innov = np.remainder(innov + math.pi, 2.0 * math.pi) - math.pi
        if not np.all(np.abs(innov) < self.jump):
            self.reset()  # the estimate jumped (a new track, a re-ordering): start again from it
            return self.update(p, t_s, u, f)
        S = self.P[:, 0, 0] + self.sigma ** 2
        K = self.P[:, :, 0] / S[:, None]  # (n, 3)
        self.x = self.x + K * innov[:, None]
        if self.angular:
            self.x[:, 0] = np.remainder(self.x[:, 0] + math.pi, 2.0 * math.pi) - math.pi
        self.P = self.P - K[:, :, None] * self.P[:, 0, :][:, None, :]
        self.x[:, 1] = np.clip(self.x[:, 1], -self.MAX_V_MPS, self.MAX_V_MPS)
        self.x[:, 2] = np.clip(self.x[:, 2], -self.MAX_B_MPS2, self.MAX_B_MPS2)
        if not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.P))):
            self.reset()
            return self.update(p, t_s, u, f)
        return self.x.copy()


YAW_OBSERVER = {"sigma": 0.012, "q_v": 0.5, "q_b": 20.0, "jump": 0.5}
"""Yaw observer noise: yaw estimate ~0.7 deg, faster yaw-rate disturbances than planar ones (rad units)."""


D_FILTER_S = 0.05
"""Low-pass time constant of the derivative of the measurement (s)."""


def _gains(cfg: ControlConfig) -> tuple[PIDGains, PIDGains, PIDGains]:
    xy = PIDGains(cfg.kp_xy, cfg.ki_xy, cfg.kd_xy, limit=cfg.max_vel_xy_mps, d_filter_s=D_FILTER_S)
    z = PIDGains(cfg.kp_z, cfg.ki_z, cfg.kd_z, limit=cfg.max_vel_z_mps, d_filter_s=D_FILTER_S)
    yaw = PIDGains(cfg.kp_yaw, cfg.ki_yaw, cfg.kd_yaw, limit=cfg.max_yaw_rate_radps, d_filter_s=D_FILTER_S)
    return xy, z, yaw


class VelocityController:
    """PID velocity controller: ``update(result, t_us) -> VelocityCommand`` in the body frame (FLU)."""

    def __init__(self, cfg: ControlConfig | None = None, use_rates: bool = False) -> None:
        self.cfg = cfg or ControlConfig()
        self.use_rates = use_rates
        xy, z, yaw = _gains(self.cfg)
        self.pid_x = PID(xy)
        self.pid_y = PID(xy)
        self.pid_z = PID(z)
        self.pid_yaw = PID(yaw, angular=True)
        self.last_error: np.ndarray | None = None  # (ex, ey, ez, eyaw) camera frame
        self.last_v_cam: np.ndarray | None = None
        self.last_feedforward_cam: np.ndarray | None = None  # (vx, vy, vz, yaw rate) added, camera axes
        self.observer = DisturbanceObserver(self.cfg.vel_loop_tau_s)
        self.yaw_observer = DisturbanceObserver(self.cfg.yaw_loop_tau_s, n_axes=1, angular=True, **YAW_OBSERVER)
        self.last_observer_state: np.ndarray | None = None  # (2, 3) [p, v, b] per planar camera axis
        self.last_yaw_observer_state: np.ndarray | None = None  # (1, 3) [yaw, yaw rate, b]
        self._u_xy = np.zeros(2)  # planar command sent last (camera axes)
        self._u_yaw = 0.0

    @property
    def target(self) -> Target:
        return Target.from_config(self.cfg)

    def set_config(self, cfg: ControlConfig) -> None:
        """New gains / limits / target; integrators carried over (bumpless)."""
        self.cfg = cfg
        self.observer.tau_s = float(cfg.vel_loop_tau_s)
        self.yaw_observer.tau_s = float(cfg.yaw_loop_tau_s)
        xy, z, yaw = _gains(cfg)
        self.pid_x.set_gains(xy)
        self.pid_y.set_gains(xy)
        self.pid_z.set_gains(z)
        self.pid_yaw.set_gains(yaw)

    def reset(self) -> None:
        for p in (self.pid_x, self.pid_y, self.pid_z, self.pid_yaw):
            p.reset()
        self.last_error = None
        self.last_v_cam = None
        self.observer.reset()
        self.yaw_observer.reset()
        self.last_observer_state = None
        self.last_yaw_observer_state = None
        self._u_xy = np.zeros(2)
        self._u_yaw = 0.0

    def update(self, result, t_us: int, target: Target | None = None,
               feedforward_cam: tuple | None = None) -> VelocityCommand:
        """One command from a WindowResult (hover when it has no valid, finite pose).

        ``feedforward_cam``: optional ``(v_cam_mps (3,), yaw_rate_radps)``, the camera frame's own
        velocity over the ground in camera axes and its yaw rate (module docstring).
        """
        pose = pose_from_result(result)
        if pose is None:
            return VelocityCommand.hover_at(int(t_us))
        return self.update_pose(pose[0], pose[1], t_us, target, rates_from_result(result),
                                feedforward_cam=feedforward_cam)

    def update_pose(self, p_cam, yaw_rad: float, t_us: int, target: Target | None = None,
                    rates: tuple[np.ndarray, float] | None = None,
                    feedforward_cam: tuple | None = None) -> VelocityCommand:
        """One command from a camera-frame position (m) and yaw of T_cam_body (rad).

        ``rates`` (camera-frame velocity, yaw rate), e.g. from the EKF, feed the
        derivative terms; without them the PIDs differentiate the measurement
        (low-pass filtered). ``feedforward_cam`` = ``(v_cam_mps (3,), yaw_rate_radps)``
        of the moving camera frame, added before the limits (module docstring).
        """
        tgt = target or self.target
        p = np.asarray(p_cam, dtype=float).reshape(-1)
        if p.shape[0] != 3 or not np.all(np.isfinite(p)) or not np.all(np.abs(p) < MAX_RANGE_M) \
                or not math.isfinite(yaw_rad) \
                or not all(math.isfinite(v) for v in (tgt.x_m, tgt.y_m, tgt.z_m, tgt.yaw_rad)):
            return VelocityCommand.hover_at(int(t_us))
        t_s = int(t_us) * 1e-6
        v = (None, None, None)
        w = None
        if rates is not None and self.use_rates:
            v, w = rates[0], rates[1]
        ff = _feedforward_terms(feedforward_cam, p)
        fx = fy = fz = fw = 0.0
        if ff is not None:
            fx, fy, fz, fw = ff
        self.last_feedforward_cam = None if ff is None else np.array(ff)
        dob = self.cfg.dob_gain
        cx = cy = 0.0  # disturbance compensation (camera axes)
        if dob > 0:
            xo = self.observer.update(p[:2], t_s, self._u_xy, (fx, fy))
            self.last_observer_state = xo
            v = (xo[0, 1] - fx, xo[1, 1] - fy, v[2])  # relative velocity for the planar derivative
            cx, cy = -dob * self.observer.tau_s * xo[0, 2], -dob * self.observer.tau_s * xo[1, 2]
        cw = 0.0
        if self.cfg.dob_yaw_gain > 0:
            xw = self.yaw_observer.update([yaw_rad], t_s, [self._u_yaw], [fw])
            self.last_yaw_observer_state = xw
            w = xw[0, 1] - fw
            cw = -self.cfg.dob_yaw_gain * self.yaw_observer.tau_s * xw[0, 2]
        vx_c = self.pid_x.update(tgt.x_m, p[0], t_s, v[0])
        vy_c = self.pid_y.update(tgt.y_m, p[1], t_s, v[1])
        vz_c = self.pid_z.update(tgt.z_m, p[2], t_s, v[2])
        wz = self.pid_yaw.update(tgt.yaw_rad, yaw_rad, t_s, w)
        self.last_error = np.array([tgt.x_m - p[0], tgt.y_m - p[1], tgt.z_m - p[2], wrap_pi(tgt.yaw_rad - yaw_rad)])
        fx, fy = fx + cx, fy + cy  # the compensation is limited together with PID + feed-forward
        # planar norm limit in the camera frame (rotation-invariant) on PID + feed-forward; tell the PIDs
        tx, ty = vx_c + fx, vy_c + fy
        n = math.hypot(tx, ty)
        if n > self.cfg.max_vel_xy_mps:
            k = self.cfg.max_vel_xy_mps / n
            tx, ty = tx * k, ty * k
            self.pid_x.clamp_output(tx - fx)
            self.pid_y.clamp_output(ty - fy)
        vx_c, vy_c = tx, ty
        self._u_xy = np.array([tx, ty])
        vz_c += fz
        if abs(vz_c) > self.cfg.max_vel_z_mps:
            self.pid_z.clamp_output(math.copysign(self.cfg.max_vel_z_mps, vz_c) - fz)
        wz += fw + cw
        if abs(wz) > self.cfg.max_yaw_rate_radps:
            self.pid_yaw.clamp_output(math.copysign(self.cfg.max_yaw_rate_radps, wz) - fw - cw)
            wz = math.copysign(self.cfg.max_yaw_rate_radps, wz)
        self._u_yaw = wz
        self.last_v_cam = np.array([vx_c, vy_c, vz_c])
        vb = cam_to_body(self.last_v_cam, yaw_rad)
        vx, vy, vz, wz = limit_command(vb[0], vb[1], vb[2], wz, self.cfg)
        return VelocityCommand(int(t_us), vx, vy, vz, wz, VehicleAction.NONE, False)
