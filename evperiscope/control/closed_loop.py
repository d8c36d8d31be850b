"""Simulator + pipeline + mission in closed loop, one 5 ms window at a time (``evperiscope fly``).

Per window: the simulator renders the window's events (raw pixels) from the
true state -> :class:`~evperiscope.pipeline.Pipeline` estimates ``T_cam_body``
-> :class:`~evperiscope.control.mission.Mission` computes the body-frame
command -> the command link takes it into the simulator for the next window:
directly (:class:`~evperiscope.control.link.SimLink`) or, with
``mavlink=True``, over MAVLink on loopback UDP through a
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
from ..observe import Frame, ObserverGroup, RunInfo
from .controller import feedforward_from_ugv, within_limits
from .link import McapCommandLog, SimLink
from .mission import Mission, VehicleState
from .pid import wrap_pi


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
    from ..sim.simulator import T_ugv_cam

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
        from ..runtime import warm_up

        warm_up(pipe)  # no first-call compile stalls on the wall clock (the pipeline itself is untouched)
    obs = ObserverGroup(list(observers))
    mission = Mission(cfg.control, land_after_s=land_after_s, on_log=obs.on_log)
    log = McapCommandLog(mcap_log) if mcap_log else None
    link = vehicle = None
    sim_clock = [int(sim.t_us)]  # the simulated time the vehicle last reported (us): the link's clock
    if mavlink:
        from .sim_vehicle import connect_loopback

        att_kw = dict(clock_us=lambda: sim_clock[0], vehicle_kwargs={"seed": int(seed) + 17}) if attitude else {}
        link, vehicle = connect_loopback(mavlink_port, takeoff_altitude_m=cfg.control.takeoff_altitude_m,
                                         on_log=obs.on_log, **att_kw)
        obs.on_log(int(sim.t_us), "info", f"mavlink: connected over {link.url}")
    simlink = SimLink(sim)
    can_skip = callable(getattr(sim, "set_render_events", None))
    rendering = True
    if not render_takeoff and can_skip:
        sim.set_render_events(False)
        rendering = False
    quad = _quad_of(sim)
    _px4_setpoint_semantics(quad, cfg.control.takeoff_altitude_m)
    st = _Stats(settle_s, score_s)
    obs.on_start(RunInfo(name=f"fly {scenario} (seed {seed})", camera=sim.camera, config=cfg, source=None,
                         has_ground_truth=True, closed_loop=True,
                         extra={"scenario": scenario, "seed": seed, "mavlink": mavlink}))
    window_us = int(getattr(sim, "window_us", 5000))
    end_us = None if duration_s is None else int(sim.t_us) + int(round(duration_s * 1e6))
    wall0 = time.perf_counter()
    t_first = int(sim.t_us)
    out = simlink.send(VelocityCommand.hover_at(int(sim.t_us)))
    # altitude reference = home: the body origin resting on the ground (PX4 reports height above home)
    gear = getattr(getattr(quad, "params", None), "gear_height_m", None)
    if quad is not None and getattr(quad, "landed", False):
        z_ground = float(out.T_world_uav[2, 3])
    else:
        z_ground = float(gear) if gear is not None else float(out.T_world_uav[2, 3])
    att_src = _AttitudeSource(link, vehicle) if attitude else None
    if att_src is not None:
        att_src.report(out, quad, z_ground, sim_clock)
    index = 0
    cmd = None
    bar = None
    ff = None  # feed-forward of the UGV's own motion (the driver's last command)
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=None if end_us is None else (end_us - t_first) // window_us, unit="win", leave=False)
    try:
        while True:
            if control is not None:
                if control.stopped:
                    break
                new_cfg = control.take_config()
                if new_cfg is not None:
                    changed = pipe.set_config(new_cfg)
                    mission.set_config(new_cfg.control)
                    cfg = new_cfg
                    obs.on_config(int(out.t1_us), new_cfg, changed if isinstance(changed, dict) else {})
                if not control.wait_turn():
                    continue
            window = Window(index, int(out.t0_us), int(out.t1_us), out.events)
            if att_src is None:
                result = pipe.step(window)
            else:
                result = pipe.step(window, attitude=att_src.sample(out))
                att_src.used += int(bool(getattr(result, "attitude_used", False)))
            t_us = int(out.t1_us)
            # vehicle state: from the MAVLink telemetry, or straight from the simulator
            landed = bool(getattr(quad, "landed", False)) if quad is not None else (
                str(getattr(out, "mode", "")) in ("disarmed", "armed"))
            alt = float(out.T_world_uav[2, 3]) - z_ground
            if vehicle is not None:
                vs = link.vehicle_state()
            else:
                vs = VehicleState(str(getattr(out, "mode", "unknown")), bool(getattr(quad, "armed", True)),
                                  alt, landed)
            prev_state = mission.state
            cmd = mission.step(result, t_us, vs, feedforward_cam=ff)
            if mission.reset_estimator:
                mission.reset_estimator = False
                pipe.reset()
                obs.on_log(t_us, "warn", "pipeline reset (mission divergence abort)")
            _account(st, mission, prev_state, result, cmd, out, t_us, landed, cfg)
            frame = Frame(window=window, result=result, command=cmd, mission_state=mission.state,
                          truth_T_cam_body=out.T_cam_body,
                          extra={"T_world_uav": out.T_world_uav, "T_world_ugv": out.T_world_ugv,
                                 "mode": getattr(out, "mode", None), "target": mission.target,
                                 "vio": getattr(out, "vio", None), "depth": getattr(out, "depth", None),
                                 "gps": getattr(out, "gps", None)})
            # the driver runs before the observers so what it adds to frame.extra (map updates) is logged
            vw = ugv_driver(frame) if ugv_driver is not None else None
            obs.on_window(frame)
            if vw is not None:
                sim.set_ugv_velocity(*vw)
                if ugv_feedforward:
                    lead = getattr(ugv_driver, "feedforward_command", None)
                    ff = feedforward_from_ugv(*(vw if lead is None else lead))
            if log is not None:
                log.send(cmd)
            if bar is not None:
                bar.update(1)
            index += 1
            if st.touchdown is not None and stop_after_touchdown_s is not None \
                    and t_us - st.touchdown["t_us"] >= stop_after_touchdown_s * 1e6:
                break
            if getattr(out, "done", False) or (end_us is not None and t_us >= end_us):
                break
            if land_after_s is None and st.score_end_us is not None and st.t_tracking_us is not None \
                    and t_us - st.t_tracking_us >= st.score_end_us:
                break
            # the command goes to the vehicle for the next window
            if can_skip:
                want = (render_takeoff or mission.state not in ("idle", "takeoff")) \
                    and (render_after_land or st.t_land_cmd_us is None)
                if want != rendering:
                    sim.set_render_events(want)
                    rendering = want
            if vehicle is not None:
                link.send(cmd)
                vehicle.poll(timeout_s=0.05, until_stamp_ms=link.last_stamp_ms())
                vcmd = vehicle.command_for_sim(t_us)
                out = simlink.send(vcmd)
                p = out.T_world_uav[:3, 3]
                landed_now = bool(getattr(quad, "landed", False)) if quad is not None else False
                v = getattr(quad, "v_world", None) if quad is not None else None
                if att_src is None:
                    vehicle.update_state(float(p[2]) - z_ground, landed_now, p, v, str(getattr(out, "mode", "")))
                else:
                    sim_clock[0] = int(out.t1_us)  # before the ATTITUDE goes out: arrival >= its stamp
                    vehicle.update_state(float(p[2]) - z_ground, landed_now, p, v, str(getattr(out, "mode", "")),
                                         **att_src.state_kwargs(out, quad))
            else:
                out = simlink.send(cmd)
            if realtime:
                ahead = (int(out.t1_us) - t_first) * 1e-6 - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        if link is not None:
            link.close()
        if vehicle is not None:
            vehicle.close()
        obs.close()
    wall_s = time.perf_counter() - wall0
    sim_s = index * window_us * 1e-6
    out_summary = _summary(st, mission, index, sim_s, wall_s, scenario, seed, mavlink, link)
    if att_src is not None:
        out_summary.update(att_src.summary())
    return out_summary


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
