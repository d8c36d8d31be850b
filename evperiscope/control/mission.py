"""The takeoff -> acquire -> track -> land mission, one step per 5 ms window.

States (``Mission.state``) and transitions; every transition is logged
(``Mission.transitions`` and each ``on_log`` callback / observer):

- ``idle``: nothing commanded. :meth:`Mission.start` (or the first step when
  ``autostart``) -> ``takeoff``, emitting ``ARM`` then ``TAKEOFF`` (one action
  per command, on two consecutive windows); a vehicle that already flies
  (hold / offboard, not landed) skips the takeoff.
- ``takeoff``: the UAV climbs to ``takeoff_altitude_m`` on its own (PX4
  takeoff); commands are zero-velocity hovers (they also prime the offboard
  setpoint stream). Done when the vehicle reports hold (PX4 loiters once the
  takeoff altitude is reached) or an altitude within 10 % of the takeoff
  altitude (without vehicle state: when a valid pose is that high), or after
  ``takeoff_timeout_s`` -> ``acquiring``.
- ``acquiring``: hover while the pipeline runs until ``result.stable`` and
  ``result.pose_valid`` hold for ``acquire_confirm_s`` (0.25 s: the EKF's
  first estimates settle before anyone flies on them) -> ``tracking``; the
  first command of tracking
  carries ``OFFBOARD`` (control handed to the ground robot).
- ``tracking``: PID velocity commands towards the configured target.
  :meth:`request_land` (or ``land_after_s`` of tracking) -> ``landing``.
- ``landing``: the target height is lowered from its tracking value to
  ``landing_altitude_m`` at ``landing_descent_mps``; once it is there, the UAV
  must stay within ``landing_tol_xy_m`` / ``landing_tol_z_m`` of it for
  ``landing_hold_s`` (leaving the tolerance restarts the hold; a pose loss
  shorter than ``pose_loss_grace_s`` does not) -> ``LAND`` action, ``landed``.
  After ``landing_timeout_s`` without completing: abort -> ``tracking``
  (hover on that window, target back at the tracking height).
- ``landed``: final; hover commands only.

Failsafe (any controlled state): on the **first** window whose pose is not
valid (``pose_valid`` False, non-finite, or older than the grace period) the
command is a hover (zero velocity) -- so hover is commanded within one window
of losing the track. Within the grace period the state is kept (PID state
too, so a short dropout resumes smoothly); past ``pose_loss_grace_s`` the
mission goes back to ``acquiring`` (controller reset), from tracking and from
landing alike. A coasting track (EKF prediction only) is flown for at most the
grace period, then treated as lost.

Divergence abort (``divergence_m``, 0.5 m): in tracking or landing, a
horizontal error beyond 0.5 m that still grew by 0.1 m over the last 0.5 s
means the commands push the UAV away -- what a yaw estimate 180 deg off does
(the front / rear ambiguity of the propeller ordering) -- so the mission
hovers, goes back to acquiring and sets ``reset_estimator`` (the closed loop
restarts the pipeline, which orders the propellers afresh).

Every command leaves through :func:`~evperiscope.control.controller.limit_command`:
it is never NaN and never outside the limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

from ..config import ControlConfig
from ..messages import VehicleAction, VelocityCommand
from .controller import Target, VelocityController, limit_command, pose_from_result, rates_from_result

STATES = ("idle", "takeoff", "acquiring", "tracking", "landing", "landed")


@dataclass(frozen=True)
class VehicleState:
    """What the vehicle reports about itself (simulator or MAVLink heartbeat / telemetry)."""

    mode: str = "unknown"
    armed: bool = False
    altitude_m: float | None = None
    """Height above the take-off point (m), if known."""
    landed: bool = False


@dataclass
class Transition:
    t_us: int
    src: str
    dst: str
    reason: str


LogFn = Callable[[int, str, str], None]


class Mission:
    """State machine around a :class:`VelocityController`: ``step(result, t_us) -> VelocityCommand``."""

    def __init__(self, cfg: ControlConfig | None = None, *, autostart: bool = True,
                 land_after_s: float | None = None, takeoff_timeout_s: float = 20.0,
                 max_landing_attempts: int = 3, acquire_confirm_s: float = 0.25,
                 divergence_m: float | None = 0.5,
                 on_log: LogFn | list[LogFn] | None = None) -> None:
        self.cfg = cfg or ControlConfig()
        self.controller = VelocityController(self.cfg)
        self.autostart = autostart
        self.land_after_s = land_after_s
        self.takeoff_timeout_s = takeoff_timeout_s
        self.acquire_confirm_s = acquire_confirm_s
        self.divergence_m = divergence_m
        self._err_hist: list[tuple[int, float]] = []
        self.reset_estimator = False
        """Set when the mission wants the pipeline restarted (divergence abort); the run loop clears it."""
        self._acquired_since_us: int | None = None
        self.max_landing_attempts = max_landing_attempts
        self.on_log: list[LogFn] = [] if on_log is None else (list(on_log) if isinstance(on_log, list) else [on_log])
        self.state = "idle"
        self.transitions: list[Transition] = []
        self._pending: list[VehicleAction] = []
        self._t_state_us = 0
        self._last_valid_us: int | None = None
        self._coast_since_us: int | None = None
        self._offboard_sent = False
        self._land_requested = False
        self._landing_attempts = 0
        self._land_z0 = self.cfg.target_z_m
        self._hold_since_us: int | None = None
        self._tracking_since_us: int | None = None
        self.lost = False
        self.last_command: VelocityCommand | None = None
        self._target = Target.from_config(self.cfg)
        self._ff = None

    # ---------------------------------------------------------------- API
    @property
    def target(self) -> Target:
        """The current set point (the landing target is lowered over time)."""
        return self._target

    def set_config(self, cfg: ControlConfig) -> None:
        self.cfg = cfg
        self.controller.set_config(cfg)
        if self.state != "landing":
            self._target = Target.from_config(cfg)

    def start(self, t_us: int) -> None:
        if self.state == "idle":
            self._pending = [VehicleAction.ARM, VehicleAction.TAKEOFF]
            self._goto("takeoff", t_us, "start")

    def request_land(self) -> None:
        """Ask for a landing; taken at the next tracking window."""
        self._land_requested = True

    def step(self, result, t_us: int, vehicle_state: VehicleState | None = None,
             feedforward_cam: tuple | None = None) -> VelocityCommand:
        """One command for the window ending at ``t_us``.

        ``feedforward_cam``: optional ``(v_cam_mps (3,), yaw_rate_radps)``, the camera frame's own
        velocity over the ground in camera axes and its yaw rate (the ground robot's motion,
        :func:`~evperiscope.control.controller.feedforward_from_ugv`); added to the PID output in
        tracking and landing (hovers stay zero). See :mod:`evperiscope.control.controller`.
        """
        t_us = int(t_us)
        self._ff = feedforward_cam
        cmd = self._step(result, t_us, vehicle_state)
        if self._pending and cmd.action == VehicleAction.NONE:
            cmd = replace(cmd, action=self._pending.pop(0))
        vx, vy, vz, wz = limit_command(cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps, self.cfg)
        cmd = VelocityCommand(t_us, vx, vy, vz, wz, cmd.action, cmd.hover)
        self.last_command = cmd
        return cmd

    # ---------------------------------------------------------------- internals
    def _diverging(self, p, t_us: int) -> bool:
        """The horizontal error grew past ``divergence_m`` and by 0.1 m over the last 0.5 s.

        That is what a wrong yaw (e.g. the front / rear ambiguity of the ordering, 180 deg off) does: the
        body-frame command points away from the target and the error grows under a saturated command.
        """
        tgt = Target.from_config(self.cfg)
        e = math.hypot(p[0] - tgt.x_m, p[1] - tgt.y_m)
        hist = self._err_hist
        hist.append((t_us, e))
        while hist and t_us - hist[0][0] > 500_000:
            hist.pop(0)
        if self.divergence_m is None or e < self.divergence_m or len(hist) < 2:
            return False
        t_old, e_old = hist[0]
        return t_us - t_old >= 450_000 and e - e_old > 0.1


    def _log(self, t_us: int, level: str, text: str) -> None:
        for fn in self.on_log:
            fn(t_us, level, text)

    def _goto(self, dst: str, t_us: int, reason: str) -> None:
        src = self.state
        self.transitions.append(Transition(t_us, src, dst, reason))
        self._log(t_us, "warn" if "abort" in reason or "lost" in reason else "info",
                  f"mission: {src} -> {dst} ({reason})")
        self.state = dst
        self._t_state_us = t_us
        if dst == "acquiring":
            self.controller.reset()
            self._hold_since_us = None
            self._err_hist = []
        if dst == "tracking":
            self._tracking_since_us = t_us
            self._target = Target.from_config(self.cfg)
        if dst == "landing":
            self._landing_attempts += 1
            self._land_requested = False
            self._land_z0 = self._target.z_m
            self._hold_since_us = None

    def _pose_ok(self, result, t_us: int):
        """(pose or None, lost_beyond_grace)."""
        grace_us = int(self.cfg.pose_loss_grace_s * 1e6)
        pose = pose_from_result(result)
        if pose is not None:
            t_res = getattr(result, "t1_us", t_us)
            if t_res is not None and t_us - int(t_res) > grace_us:
                pose = None  # stale
        if pose is not None and getattr(result, "track_state", "tracking") == "coasting":
            if self._coast_since_us is None:
                self._coast_since_us = t_us
            if t_us - self._coast_since_us > grace_us:
                pose = None
        elif pose is not None:
            self._coast_since_us = None
        if pose is not None:
            self._last_valid_us = t_us
            if self.lost:
                self.lost = False
            return pose, False
        if not self.lost:
            self.lost = True
        last = self._last_valid_us
        beyond = last is None or (t_us - last) > grace_us
        return None, beyond

    def _step(self, result, t_us: int, vs: VehicleState | None) -> VelocityCommand:
        """The command of the current state (before the pending actions and the limits)."""
        st = self.state
        if st == "idle":
            return self._step_idle(t_us, vs)
        if st == "landed":
            return VelocityCommand.hover_at(t_us)
        if st == "takeoff":
            return self._step_takeoff(result, t_us, vs)
        if st == "acquiring":
            return self._step_acquiring(result, t_us)
        return self._step_closed(result, t_us)

    def _step_idle(self, t_us: int, vs: VehicleState | None) -> VelocityCommand:
        if self.autostart:
            self.start(t_us)
            if vs is not None and not vs.landed and vs.mode in ("hold", "offboard"):
                self._pending.clear()  # PX4 refuses a takeoff in the air: skip it
                self._goto("acquiring", t_us, "already airborne")
        return VelocityCommand.hover_at(t_us)

    def _step_takeoff(self, result, t_us: int, vs: VehicleState | None) -> VelocityCommand:
        cfg = self.cfg
        done = False
        in_state_s = (t_us - self._t_state_us) * 1e-6
        if vs is not None and vs.mode not in ("", "unknown"):
            # PX4 switches to hold (loiter) once the takeoff altitude is reached
            done = vs.mode in ("hold", "offboard") and not vs.landed and in_state_s >= 0.5
        elif vs is not None and vs.altitude_m is not None and math.isfinite(vs.altitude_m):
            done = vs.altitude_m >= 0.9 * cfg.takeoff_altitude_m
        else:
            pose = pose_from_result(result)
            done = pose is not None and pose[0][2] >= 0.9 * cfg.takeoff_altitude_m - 0.35
        if done:
            self._goto("acquiring", t_us, "takeoff altitude reached")
        elif t_us - self._t_state_us > self.takeoff_timeout_s * 1e6:
            self._goto("acquiring", t_us, "takeoff timeout")
        return VelocityCommand.hover_at(t_us)

    def _step_acquiring(self, result, t_us: int) -> VelocityCommand:
        pose, _ = self._pose_ok(result, t_us)
        ok = pose is not None and getattr(result, "stable", False) and pose[0][2] > 0.1
        if not ok:
            self._acquired_since_us = None
        elif self._acquired_since_us is None:
            self._acquired_since_us = t_us
        if ok and t_us - self._acquired_since_us >= self.acquire_confirm_s * 1e6:
            self._goto("tracking", t_us, "track stable: control handed to the ground robot")
            if not self._offboard_sent:
                self._pending.append(VehicleAction.OFFBOARD)
                self._offboard_sent = True
            self.controller.reset()
            return self.controller.update_pose(pose[0], pose[1], t_us, self._target, rates_from_result(result),
                                               feedforward_cam=self._ff)
        return VelocityCommand.hover_at(t_us)

    def _step_closed(self, result, t_us: int) -> VelocityCommand:
        """Tracking and landing: the closed loop on the pose, with the loss failsafe and the divergence abort."""
        cfg = self.cfg
        hover = VelocityCommand.hover_at(t_us)
        pose, beyond = self._pose_ok(result, t_us)
        if pose is None:
            if beyond:
                self._goto("acquiring", t_us, f"pose lost > {cfg.pose_loss_grace_s:g} s: failsafe hover")
            return hover
        if self._diverging(pose[0], t_us):
            self.reset_estimator = True
            self._goto("acquiring", t_us, "divergence abort: moving away from the target under full command "
                                          "(yaw estimate wrong?): hover, re-acquire")
            return hover
        if self.state == "tracking":
            if self.land_after_s is not None and self._tracking_since_us is not None \
                    and t_us - self._tracking_since_us >= self.land_after_s * 1e6 \
                    and self._landing_attempts < self.max_landing_attempts:
                self._land_requested = True
            if not self._land_requested:
                return self.controller.update_pose(pose[0], pose[1], t_us, self._target, rates_from_result(result),
                                                   feedforward_cam=self._ff)
            self._goto("landing", t_us, "landing requested")
        return self._step_landing(result, pose, t_us)

    def _step_landing(self, result, pose, t_us: int) -> VelocityCommand:
        """The descent: the target lowered over time, PX4's land once held within tolerance at the bottom."""
        cfg = self.cfg
        dt_s = (t_us - self._t_state_us) * 1e-6
        if dt_s > cfg.landing_timeout_s:
            self._goto("tracking", t_us, f"landing abort: timeout {cfg.landing_timeout_s:g} s")
            self.controller.reset()
            return VelocityCommand.hover_at(t_us)
        z_t = max(cfg.landing_altitude_m, self._land_z0 - cfg.landing_descent_mps * dt_s)
        tracking_t = Target.from_config(cfg)
        self._target = Target(tracking_t.x_m, tracking_t.y_m, z_t, tracking_t.yaw_rad)
        p = pose[0]
        at_bottom = z_t <= cfg.landing_altitude_m + 1e-9
        inside = (math.hypot(p[0] - tracking_t.x_m, p[1] - tracking_t.y_m) <= cfg.landing_tol_xy_m
                  and abs(p[2] - cfg.landing_altitude_m) <= cfg.landing_tol_z_m)
        if at_bottom and inside:
            if self._hold_since_us is None:
                self._hold_since_us = t_us
            elif t_us - self._hold_since_us >= cfg.landing_hold_s * 1e6:
                self._goto("landed", t_us, f"held within tolerance for {cfg.landing_hold_s:g} s: PX4 land")
                return VelocityCommand.hover_at(t_us, VehicleAction.LAND)
        else:
            self._hold_since_us = None
        return self.controller.update_pose(p, pose[1], t_us, self._target, rates_from_result(result),
                                           feedforward_cam=self._ff)
