"""Simulator + pipeline + mission in closed loop, one 5 ms window at a time (``evperiscope fly``).

:func:`fly` configures the run loop (:class:`~evperiscope.runtime.loop.RunLoop`):
the **source** (:class:`ClosedLoopSource`) is the simulator's current window,
rendered (raw pixels) from the true state; the
:class:`~evperiscope.pipeline.Pipeline` estimates ``T_cam_body``; the
**controller** is the :class:`~evperiscope.control.mission.Mission`, which
computes the body-frame command; the **link** (:class:`SimulatedVehicle`)
takes it into the simulator, which makes the next window: directly
(:class:`~evperiscope.control.link.SimLink`) or, with ``mavlink=True``, over
MAVLink on loopback UDP through a
:class:`~evperiscope.control.sim_vehicle.SimVehicle` (the same messages a
PX4 would get). Every window becomes an :class:`~evperiscope.observe.Frame`
(command, mission state, truth) for the observers.

Simulated time advances 5 ms per window, as fast as the machine allows;
``realtime=True`` paces it to the wall clock.

``attitude=True`` feeds the pipeline the UAV's own roll/pitch
(``Pipeline.step(window, attitude=...)``): over MAVLink, PX4's ``ATTITUDE``
as received by the link (:meth:`~evperiscope.control.mavlink_link.MavlinkLink.latest_attitude`;
the sim vehicle sends it at 50 Hz of simulated time with an EKF2-like error,
stamped on the simulated clock, and the link learns the offset from its
arrivals against the simulated time); without MAVLink, the simulator's VIO
(latency, rate and noise, never the truth), as ``evperiscope eval pose
--attitude`` does. Off by default (the default run is unchanged).

The returned summary holds the metrics ``evperiscope eval control`` reports:
tracking RMSE (truth ``T_cam_body`` against the target, while tracking,
after ``settle_s``), commands that were NaN or outside the limits, hover
latency after a track loss, touchdown error (horizontal distance of the UAV
body origin from the camera axis = the docking pad centre, at touchdown),
time to land.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ..config import Config
from ..events import Window
from ..messages import VehicleAction, VelocityCommand
from ..control.controller import feedforward_from_ugv, within_limits
from ..control.link import McapCommandLog, SimLink
from ..control.mission import Mission, VehicleState
from ..control.pid import wrap_pi
from ..observe import Frame, Observer, ObserverGroup, RunInfo
from .loop import RunLoop, Tick
from .warmup import warm_up


def _yaw_of(T) -> float:
    return float(math.atan2(T[1, 0], T[0, 0]))


def _quad_of(sim):
    for name in ("quad", "uav", "quadrotor", "vehicle"):
        q = getattr(sim, name, None)
        if q is not None and hasattr(q, "mode"):
            return q
    return None


def _px4_setpoint_semantics(quad, takeoff_altitude_m: float | None = None) -> None:
    """Make the simulated vehicle treat setpoints like PX4: they never switch the mode by themselves.

    (The simulator's quadrotor can switch hold -> offboard on the first setpoint, which suits scripted
    recordings; in closed loop the mission requests OFFBOARD explicitly, and before that the vehicle
    must keep holding its position, as PX4 does.)
    """
    import dataclasses

    params = getattr(quad, "params", None)
    if params is not None and dataclasses.is_dataclass(params) and hasattr(params, "auto_offboard"):
        changes = {"auto_offboard": False}
        if takeoff_altitude_m is not None and hasattr(params, "takeoff_alt_m"):
            changes["takeoff_alt_m"] = float(takeoff_altitude_m)  # PX4's MIS_TAKEOFF_ALT
        quad.params = dataclasses.replace(params, **changes)


def place_on_pad(sim, pad_height_m: float = 0.10) -> None:
    """Put the simulated UAV, landed and disarmed, on a docking pad centred on the camera axis.

    The pad's top is ``pad_height_m`` above the camera (the camera looks up through the pad's centre);
    the vehicle's contact surface becomes the pad, so a landing touches down on it. For a stationary
    ground robot (the pad does not move).
    """
    from ..geometry import make_T, rot_z
    from ..sim.dynamics import Quadrotor
    from ..rig import T_ugv_cam

    q = sim.quad
    start = np.asarray(getattr(sim, "ugv_start", np.zeros(3)), dtype=float)
    T_world_cam = make_T(rot_z(float(getattr(sim, "ugv_yaw", 0.0))), (start[0], start[1], 0.0)) @ T_ugv_cam()
    cam = T_world_cam[:3, 3]
    z_pad = float(cam[2]) + pad_height_m
    p0 = np.array([cam[0], cam[1], z_pad + q.params.gear_height_m])
    new = Quadrotor(q.params, p0, float(q.yaw), landed=True, rng=np.random.default_rng(int(sim.seed) + 1))
    new.set_ground(z_pad)
    sim.quad = new


class _Stats:
    def __init__(self, settle_s: float, score_s: float | None) -> None:
        self.settle_us = int(settle_s * 1e6)
        self.score_end_us = None if score_s is None else self.settle_us + int(round(score_s * 1e6))
        self.err_pos: list[float] = []
        self.err_xyz: list[np.ndarray] = []
        self.err_yaw: list[float] = []
        self.n_bad = 0
        self.n_nan = 0
        self.hover_latency: list[int] = []
        self._lost_at: int | None = None
        self._prev_valid = False
        self.t_tracking_us: int | None = None
        self.t_landing_us: int | None = None
        self.t_land_cmd_us: int | None = None
        self.touchdown: dict[str, float] | None = None
        self.windows_by_state: dict[str, int] = {}
        self.valid = 0


def fly(scenario: str = "hover", seed: int = 0, duration_s: float | None = 60.0, realtime: bool = False,
        observers=(), mavlink: bool = False, mcap_log: str | None = None, *, config: Config | None = None,
        land_after_s: float | None = None, settle_s: float = 3.0, stop_after_touchdown_s: float | None = 1.0,
        score_s: float | None = None, start_on_pad: bool = False, control=None, progress: bool = False,
        sim_kwargs: dict[str, Any] | None = None, mavlink_port: int | None = None,
        ugv_driver=None, ugv_feedforward: bool = True, render_after_land: bool = True,
        render_takeoff: bool = True, attitude: bool = False) -> dict[str, Any]:
    """Fly ``scenario`` closed loop for ``duration_s`` of simulated time; return the summary dict.

    ``land_after_s``: request the landing after that long in tracking (None: track only).
    ``score_s``: score (and, without a landing, fly) only that long of tracking after ``settle_s``.
    ``start_on_pad``: the UAV starts landed on the docking pad over the camera (:func:`place_on_pad`).
    ``control``: an optional ``runtime.RunControl`` (pause / step / new config from a GUI).
    ``ugv_driver``: optional ``callable(frame) -> (v_mps, omega_radps) | None`` called every window; a
    pair drives the simulated UGV (``Simulator.set_ugv_velocity``; mapping's navigation stack). It is called
    before the observers, and may add entries (map updates) to ``frame.extra`` for them.
    ``ugv_feedforward``: the driver's last ``(v, omega)`` (what the UGV executes over the next window) is
    handed to ``Mission.step`` as ``feedforward_cam`` (``controller.feedforward_from_ugv``: cam X = UGV
    forward), so the UAV moves with the robot instead of lagging it; False = PID only. A driver with a
    ``feedforward_command`` attribute that is not None (set at each call) feeds that ``(v, omega)`` forward
    instead (e.g. the command the UGV will execute a little later, so the UAV's own response lag is led).
    ``render_after_land=False``: once the mission has commanded PX4's land mode, the simulator only
    flies (``Simulator.set_render_events(False)``: no events, the pipeline sees empty windows): PX4
    lands on its own, so the touchdown is the same, and the most expensive windows (the UAV closest to
    the camera) are not rendered. ``render_takeoff=False``: no events either while PX4 climbs on its own
    (idle / takeoff: the mission steers nothing then); rendering starts when the mission enters
    acquiring, with a freshly started event sensor (the pipeline acquires from cold at the takeoff
    altitude). Both are what ``evperiscope eval control``'s landing runs use; a simulator without
    ``set_render_events`` renders every window.
    ``attitude``: give the pipeline the UAV's own attitude every window (module docstring: from the
    MAVLink ``ATTITUDE`` stream with ``mavlink=True``, else from the simulated VIO); the summary then
    counts the fused samples (``attitude_samples``).
    """
    from ..pipeline import Pipeline
    from ..sim.simulator import Simulator

    cfg = config or Config()
    sim = Simulator.from_scenario(scenario, seed=seed, duration_s=duration_s, **(sim_kwargs or {}))
    if start_on_pad:
        place_on_pad(sim)
    pipe = Pipeline(cfg, sim.camera)
    if realtime or mavlink:
        warm_up(pipe)  # no first-call compile stalls on the wall clock (the pipeline itself is untouched)
    window_us = int(getattr(sim, "window_us", 5000))
    log = McapCommandLog(mcap_log) if mcap_log else None
    obs = ObserverGroup([*observers, *([_CommandLogObserver(log)] if log is not None else []), *([_WindowBar(
        None if duration_s is None else int(round(duration_s * 1e6)) // window_us)] if progress else [])])
    mission = Mission(cfg.control, land_after_s=land_after_s, on_log=obs.on_log)
    vehicle = SimulatedVehicle(sim, cfg, obs.on_log, mavlink, mavlink_port, seed, attitude,
                               render_takeoff, render_after_land)
    st = _Stats(settle_s, score_s)
    loop = RunLoop(pipe, obs, controller=_Pilot(mission, vehicle, st, cfg, ugv_driver, ugv_feedforward),
                   link=vehicle, control=control, realtime=realtime,
                   stop=_Stop(st, vehicle, duration_s, stop_after_touchdown_s, land_after_s))
    loop.start(RunInfo(name=f"fly {scenario} (seed {seed})", camera=sim.camera, config=cfg, source=None,
                         has_ground_truth=True, closed_loop=True,
                         extra={"scenario": scenario, "seed": seed, "mavlink": mavlink}))
    wall0 = time.perf_counter()
    try:
        vehicle.start()
        loop.run(ClosedLoopSource(vehicle))
    finally:
        try:
            vehicle.close()
        finally:
            loop.close()
    wall_s = time.perf_counter() - wall0
    out_summary = _summary(st, mission, loop.windows, loop.windows * vehicle.window_us * 1e-6, wall_s, scenario,
                           seed, mavlink, vehicle.link)
    if vehicle.att_src is not None:
        out_summary.update(vehicle.att_src.summary())
    return out_summary


class SimulatedVehicle:
    """The link of the closed loop: each command steps the simulated vehicle one window (``out``).

    Directly (:class:`~evperiscope.control.link.SimLink`) or, with ``mavlink``, over MAVLink on loopback UDP
    through a :class:`~evperiscope.control.sim_vehicle.SimVehicle`. Before each step it switches the event
    rendering as ``render_takeoff`` / ``render_after_land`` ask; :meth:`state` is the mission's vehicle state.
    """

    def __init__(self, sim, cfg: Config, on_log, mavlink: bool, mavlink_port: int | None, seed: int,
                 attitude: bool, render_takeoff: bool, render_after_land: bool) -> None:
        self.sim = sim
        self.link = self.vehicle = None
        self.sim_clock = [int(sim.t_us)]  # the simulated time the vehicle last reported (us): the link's clock
        if mavlink:
            from ..control.sim_vehicle import connect_loopback

            att_kw = dict(clock_us=lambda: self.sim_clock[0],
                          vehicle_kwargs={"seed": int(seed) + 17}) if attitude else {}
            self.link, self.vehicle = connect_loopback(mavlink_port, takeoff_altitude_m=cfg.control.takeoff_altitude_m,
                                                       on_log=on_log, **att_kw)
            on_log(int(sim.t_us), "info", f"mavlink: connected over {self.link.url}")
        self.simlink = SimLink(sim)
        self.can_skip = callable(getattr(sim, "set_render_events", None))
        self.render_takeoff = render_takeoff
        self.render_after_land = render_after_land
        self.rendering = True
        if not render_takeoff and self.can_skip:
            sim.set_render_events(False)
            self.rendering = False
        self.quad = _quad_of(sim)
        _px4_setpoint_semantics(self.quad, cfg.control.takeoff_altitude_m)
        self.window_us = int(getattr(sim, "window_us", 5000))
        self.end_t0_us = int(sim.t_us)
        self.att_src = _AttitudeSource(self.link, self.vehicle) if attitude else None
        self.ugv_velocity = None  # the UGV driver's (v, omega) for the next window, or None
        self.land_commanded = False  # the mission has commanded PX4's land mode (set by the controller)
        self.out = None
        self.z_ground = 0.0

    def start(self) -> None:
        """The first window (a hover command) and the altitude reference."""
        sim, quad = self.sim, self.quad
        self.end_t0_us = int(sim.t_us)
        out = self.out = self.simlink.send(VelocityCommand.hover_at(int(sim.t_us)))
        # altitude reference = home: the body origin resting on the ground (PX4 reports height above home)
        gear = getattr(getattr(quad, "params", None), "gear_height_m", None)
        if quad is not None and getattr(quad, "landed", False):
            self.z_ground = float(out.T_world_uav[2, 3])
        else:
            self.z_ground = float(gear) if gear is not None else float(out.T_world_uav[2, 3])
        if self.att_src is not None:
            self.att_src.report(out, quad, self.z_ground, self.sim_clock)

    @property
    def landed(self) -> bool:
        quad = self.quad
        return bool(getattr(quad, "landed", False)) if quad is not None else (
            str(getattr(self.out, "mode", "")) in ("disarmed", "armed"))

    def state(self) -> VehicleState:
        """The vehicle state at the current window: from the MAVLink telemetry, or straight from the simulator."""
        if self.vehicle is not None:
            return self.link.vehicle_state()
        out = self.out
        alt = float(out.T_world_uav[2, 3]) - self.z_ground
        return VehicleState(str(getattr(out, "mode", "unknown")), bool(getattr(self.quad, "armed", True)),
                            alt, self.landed)

    def send(self, cmd: VelocityCommand, frame=None) -> None:
        """The command to the vehicle: the simulator steps the next window."""
        sim, quad = self.sim, self.quad
        if self.ugv_velocity is not None:
            sim.set_ugv_velocity(*self.ugv_velocity)
        if self.can_skip:
            want = (self.render_takeoff or frame.mission_state not in ("idle", "takeoff")) \
                and (self.render_after_land or not self.land_commanded)
            if want != self.rendering:
                sim.set_render_events(want)
                self.rendering = want
        if self.vehicle is None:
            self.out = self.simlink.send(cmd)
            return
        link, vehicle = self.link, self.vehicle
        link.send(cmd)
        vehicle.poll(timeout_s=0.05, until_stamp_ms=link.last_stamp_ms())
        out = self.out = self.simlink.send(vehicle.command_for_sim(int(frame.window.t1_us)))
        p = out.T_world_uav[:3, 3]
        landed_now = bool(getattr(quad, "landed", False)) if quad is not None else False
        v = getattr(quad, "v_world", None) if quad is not None else None
        if self.att_src is None:
            vehicle.update_state(float(p[2]) - self.z_ground, landed_now, p, v, str(getattr(out, "mode", "")))
        else:
            self.sim_clock[0] = int(out.t1_us)  # before the ATTITUDE goes out: arrival >= its stamp
            vehicle.update_state(float(p[2]) - self.z_ground, landed_now, p, v, str(getattr(out, "mode", "")),
                                 **self.att_src.state_kwargs(out, quad))

    def close(self) -> None:
        try:
            if self.link is not None:
                self.link.close()
        finally:
            if self.vehicle is not None:
                self.vehicle.close()


class ClosedLoopSource:
    """The simulator in closed loop: the vehicle's current window, which the previous command made."""

    seekable = False

    def __init__(self, vehicle: SimulatedVehicle) -> None:
        self.vehicle = vehicle

    def ticks(self, t_from_us: int | None, window_us: int):
        k = 0
        att_src = self.vehicle.att_src
        while True:
            out = self.vehicle.out
            att = att_src.sample(out) if att_src is not None else None
            extra = {"T_world_uav": out.T_world_uav, "T_world_ugv": out.T_world_ugv,
                     "mode": getattr(out, "mode", None), "target": None,
                     "vio": getattr(out, "vio", None), "depth": getattr(out, "depth", None),
                     "gps": getattr(out, "gps", None)}
            yield Tick(Window(k, int(out.t0_us), int(out.t1_us), out.events), out.T_cam_body, att, extra)
            k += 1


class _Pilot:
    """The controller of the closed loop: the mission, fed the vehicle's state and the UGV's motion.

    Per window: the mission's command, the flight's score (:func:`_account`) and the UGV driver (before
    the observers, so what it adds to ``frame.extra`` is logged).
    """

    def __init__(self, mission: Mission, vehicle: SimulatedVehicle, st: _Stats, cfg: Config, ugv_driver,
                 ugv_feedforward: bool) -> None:
        self.mission = mission
        self.vehicle = vehicle
        self.st = st
        self.cfg = cfg
        self.ugv_driver = ugv_driver
        self.ugv_feedforward = ugv_feedforward
        self.ff = None  # feed-forward of the UGV's own motion (the driver's last command)
        self._reset = False

    def command(self, frame: Frame) -> VelocityCommand:
        mission, vehicle, result = self.mission, self.vehicle, frame.result
        if vehicle.att_src is not None:
            vehicle.att_src.used += int(bool(getattr(result, "attitude_used", False)))
        t_us = int(frame.window.t1_us)
        landed = vehicle.landed
        vs = vehicle.state()
        prev_state = mission.state
        cmd = mission.step(result, t_us, vs, feedforward_cam=self.ff)
        self._reset = mission.reset_estimator
        mission.reset_estimator = False
        _account(self.st, mission, prev_state, result, cmd, vehicle.out, t_us, landed, self.cfg)
        vehicle.land_commanded = self.st.t_land_cmd_us is not None
        frame.command = cmd
        frame.mission_state = mission.state
        frame.extra["target"] = mission.target
        vw = self.ugv_driver(frame) if self.ugv_driver is not None else None
        vehicle.ugv_velocity = vw
        if vw is not None and self.ugv_feedforward:
            lead = getattr(self.ugv_driver, "feedforward_command", None)
            self.ff = feedforward_from_ugv(*(vw if lead is None else lead))
        return cmd

    def reset_requested(self) -> bool:
        """The mission's divergence abort asks for a fresh estimator."""
        return self._reset

    def on_config(self, t_us: int, cfg: Config, changed) -> None:
        self.mission.set_config(cfg.control)
        self.cfg = cfg


class _Stop:
    """The end of a flight, tested after the observers: touchdown + a while, the simulator's end, the score."""

    def __init__(self, st: _Stats, vehicle: SimulatedVehicle, duration_s: float | None,
                 stop_after_touchdown_s: float | None, land_after_s: float | None) -> None:
        self.st = st
        self.vehicle = vehicle
        self.duration_us = None if duration_s is None else int(round(duration_s * 1e6))
        self.stop_after_touchdown_s = stop_after_touchdown_s
        self.land_after_s = land_after_s

    def __call__(self, frame: Frame) -> bool:
        st, t_us = self.st, int(frame.window.t1_us)
        if st.touchdown is not None and self.stop_after_touchdown_s is not None \
                and t_us - st.touchdown["t_us"] >= self.stop_after_touchdown_s * 1e6:
            return True
        end_us = None if self.duration_us is None else self.vehicle.end_t0_us + self.duration_us
        if getattr(self.vehicle.out, "done", False) or (end_us is not None and t_us >= end_us):
            return True
        return self.land_after_s is None and st.score_end_us is not None and st.t_tracking_us is not None \
            and t_us - st.t_tracking_us >= st.score_end_us


class _CommandLogObserver(Observer):
    """Each window's command into the MCAP command log."""

    def __init__(self, log: McapCommandLog) -> None:
        self.log = log

    def on_window(self, frame: Frame) -> None:
        self.log.send(frame.command)

    def close(self) -> None:
        self.log.close()


class _WindowBar(Observer):
    """A tqdm bar in windows."""

    def __init__(self, total: int | None) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="win", leave=False)

    def on_window(self, frame: Frame) -> None:
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


class _AttitudeSource:
    """The attitude input of the closed loop: the MAVLink link's latest ``ATTITUDE`` or the simulated VIO."""

    def __init__(self, link, vehicle, wait_s: float = 0.05) -> None:
        self.link = link
        self.vehicle = vehicle
        self.wait_s = wait_s
        self.used = 0  # windows that fused a sample
        self._vio_sample = None
        self.n_waits_timed_out = 0

    def sample(self, out):
        """The sample for the window ending at ``out.t1_us`` (None: none yet). Over MAVLink, first wait (at most
        ``wait_s`` of wall time) for the ``ATTITUDE`` the vehicle sent last, so the run does not depend on
        the receiver thread's timing."""
        if self.link is not None:
            sent = self.vehicle.attitude_boot_ms
            if sent >= 0 and not self.link.wait_attitude(sent, self.wait_s):
                self.n_waits_timed_out += 1
            return self.link.latest_attitude()
        from ..estimation.attitude import AttitudeSample

        vio = getattr(out, "vio", None)
        if vio is not None:
            self._vio_sample = AttitudeSample.from_rotation(vio["t_us"], vio["T_odom_body"][:3, :3])
        return self._vio_sample

    @staticmethod
    def state_kwargs(out, quad) -> dict[str, Any]:
        """``SimVehicle.update_state``'s attitude arguments for the state at ``out.t1_us`` (FLU/ENU)."""
        w = getattr(out, "omega_body_uav", None)
        if w is None and quad is not None:
            w = getattr(quad, "omega_body", None)
        return {"R_world_body": out.T_world_uav[:3, :3], "omega_body": w, "t_us": int(out.t1_us)}

    def report(self, out, quad, z_ground: float, sim_clock: list) -> None:
        """Before the first window (MAVLink): the vehicle learns the initial state and starts its ATTITUDE
        stream; ``sim_clock[0]`` (the link's clock) becomes the simulated time first."""
        vehicle = self.vehicle
        if vehicle is None:
            return
        sim_clock[0] = int(out.t1_us)
        p = out.T_world_uav[:3, 3]
        landed = bool(getattr(quad, "landed", False)) if quad is not None else False
        v = getattr(quad, "v_world", None) if quad is not None else None
        vehicle.update_state(float(p[2]) - z_ground, landed, p, v, str(getattr(out, "mode", "")),
                             **self.state_kwargs(out, quad))

    def summary(self) -> dict[str, Any]:
        s: dict[str, Any] = {"attitude": "mavlink" if self.link is not None else "vio",
                             "attitude_samples": int(self.used)}
        if self.link is not None:
            s["mavlink_attitude_received"] = int(self.link.n_attitude)
            s["mavlink_attitude_rejected"] = int(self.link.n_attitude_rejected)
            s["mavlink_attitude_wait_timeouts"] = int(self.n_waits_timed_out)
        return s


def _account(st: _Stats, mission: Mission, prev_state: str, result, cmd: VelocityCommand, out, t_us: int,
             landed: bool, cfg: Config) -> None:
    vals = (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps)
    if not all(math.isfinite(v) for v in vals):
        st.n_nan += 1
    if not within_limits(cmd, cfg.control):
        st.n_bad += 1
    state = mission.state
    st.windows_by_state[state] = st.windows_by_state.get(state, 0) + 1
    valid = bool(getattr(result, "pose_valid", False))
    st.valid += valid
    controlled = prev_state in ("tracking", "landing")
    if controlled and st._prev_valid and not valid:
        st._lost_at = t_us
    if st._lost_at is not None and (cmd.hover or not controlled):
        st.hover_latency.append(int(round((t_us - st._lost_at) / 5000)))
        st._lost_at = None
    st._prev_valid = valid
    if state == "tracking" and st.t_tracking_us is None:
        st.t_tracking_us = t_us
    if state == "landing" and st.t_landing_us is None:
        st.t_landing_us = t_us
    if cmd.action == VehicleAction.LAND and st.t_land_cmd_us is None:
        st.t_land_cmd_us = t_us
    T = out.T_cam_body
    if state == "tracking" and prev_state == "tracking" and st.t_tracking_us is not None \
            and t_us - st.t_tracking_us >= st.settle_us and T is not None \
            and (st.score_end_us is None or t_us - st.t_tracking_us < st.score_end_us):
        tgt = mission.target
        e = np.asarray(T[:3, 3], dtype=float) - np.array([tgt.x_m, tgt.y_m, tgt.z_m])
        st.err_xyz.append(e)
        st.err_pos.append(float(np.linalg.norm(e)))
        st.err_yaw.append(wrap_pi(_yaw_of(T) - tgt.yaw_rad))
    if st.t_land_cmd_us is not None and st.touchdown is None and landed and T is not None:
        st.touchdown = {"t_us": t_us, "error_m": float(math.hypot(T[0, 3], T[1, 3])),
                        "dx_m": float(T[0, 3]), "dy_m": float(T[1, 3])}


def _summary(st: _Stats, mission: Mission, windows: int, sim_s: float, wall_s: float, scenario: str,
             seed: int, mavlink: bool, link) -> dict[str, Any]:
    ep = np.array(st.err_pos) if st.err_pos else np.zeros(0)
    ey = np.array(st.err_yaw) if st.err_yaw else np.zeros(0)
    exyz = np.array(st.err_xyz) if st.err_xyz else np.zeros((0, 3))
    track = {
        "samples": int(ep.size),
        "rmse_pos_m": float(np.sqrt(np.mean(ep ** 2))) if ep.size else float("nan"),
        "rmse_xyz_m": np.sqrt(np.mean(exyz ** 2, axis=0)).tolist() if exyz.size else [float("nan")] * 3,
        "mean_xyz_m": np.mean(exyz, axis=0).tolist() if exyz.size else [float("nan")] * 3,
        "rmse_yaw_deg": float(np.degrees(np.sqrt(np.mean(ey ** 2)))) if ey.size else float("nan"),
        "mean_yaw_deg": float(np.degrees(np.mean(ey))) if ey.size else float("nan"),
        "max_pos_m": float(ep.max()) if ep.size else float("nan"),
    }
    land: dict[str, Any] = {"requested": st.t_landing_us is not None, "land_commanded": st.t_land_cmd_us is not None,
                            "touchdown": st.touchdown is not None}
    if st.touchdown is not None:
        land["touchdown_error_m"] = st.touchdown["error_m"]
        land["touchdown_dxy_m"] = [st.touchdown["dx_m"], st.touchdown["dy_m"]]
        if st.t_landing_us is not None:
            land["time_to_land_s"] = (st.touchdown["t_us"] - st.t_landing_us) * 1e-6
    out = {
        "scenario": scenario, "seed": seed, "mavlink": mavlink,
        "windows": windows, "sim_s": sim_s, "wall_s": wall_s,
        "realtime_factor": sim_s / wall_s if wall_s > 0 else float("inf"),
        "final_state": mission.state,
        "transitions": [(tr.t_us, tr.src, tr.dst, tr.reason) for tr in mission.transitions],
        "windows_by_state": dict(st.windows_by_state),
        "valid_pose_fraction": st.valid / windows if windows else 0.0,
        "n_nan_commands": st.n_nan, "n_out_of_limit_commands": st.n_bad,
        "hover_latency_windows_max": max(st.hover_latency) if st.hover_latency else 0,
        "track_losses": len(st.hover_latency),
        "time_to_tracking_s": None,
        "tracking": track, "landing": land,
    }
    if mission.transitions:
        t0 = mission.transitions[0].t_us
        if st.t_tracking_us is not None:
            out["time_to_tracking_s"] = (st.t_tracking_us - t0) * 1e-6
    if link is not None:
        out["mavlink_setpoints_sent"] = link.n_setpoints_sent
        out["mavlink_failed"] = list(link.failed)
    return out


__all__ = ["fly"]
