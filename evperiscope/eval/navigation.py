"""``evperiscope eval navigation``: seeded ``foliage`` runs, UGV to a waypoint behind a tree through tall grass.

Scene ``foliage`` with a seed-jittered tree and waypoint, wind 10-15 mph. By default every run is the full
closed loop (:func:`run_closed_loop`): control's ``fly`` loop (event simulator with wind, depth and VIO ->
pipeline -> mission/PID -> UAV velocity commands, all at 200 Hz; the UGV's commanded velocity fed forward to
the controller) with :class:`ClosedLoopDriver` as its ``ugv_driver``: the UAV's depth (5 Hz) is integrated
into the shared voxel map with the UAV's VIO pose; the UGV localizes in that map through EVPeriscope's
relative pose from the pipeline (``--relpose estimated``) or the tracking setpoint (``fixed``, the paper's);
1 Hz: 2.5D grid + A*; 2 Hz: motion-primitive plan; 20 Hz: Kanayama tracker -> (v, omega) ->
``Simulator.set_ugv_velocity`` (UGV capped at 0.35 m/s: the UAV's planar command limit is 0.5 m/s).
``--localization fused`` (default): the UGV's pose is an EKF
(:class:`~evperiscope.mapping.localization.UgvPoseFilter`) of its own wheel odometry + gyro
(:class:`~evperiscope.mapping.ugv.WheelOdometry`) and that periscope pose, with the UAV VIO's drift as a bias
state: the planner uses the pose as the map sees it, the goal test the pose with the drift removed
(``periscope``: the periscope pose alone). The yaw rate sent is slew-limited and reaches the UGV
``feedforward_lead_s`` after the UAV's feed-forward (the UAV's yaw response lag is led).
``--jobs N`` runs seeds in N worker processes; ``--jsonl FILE`` keeps one JSON line per finished run and
resumes from it.

``--uav-model`` is the fast MODEL path (:func:`run_once`): the UAV's true motion about the setpoint is
:class:`~evperiscope.mapping.periscope.TrackingMotion` and EVPeriscope's estimate
:class:`~evperiscope.mapping.periscope.EstimateNoise`; no events, pipeline or controller run.

Success: true UGV position within 0.3 m of the waypoint within the time limit, with no collision (UGV
footprint vs trunks, UAV vs crowns and trunks). Tracking RMSE (closed loop): truth ``T_cam_body`` against the
mission target while the UGV navigates.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import euler_zyx_from_rot
from ..mapping.navigator import Navigator, ugv_pose_in_map
from ..mapping.periscope import (EstimateNoise, ImuAttitude, TrackingMotion, VioDrift, VioMapFrame, WindSpec,
                                 registration_pose)
from ..mapping.ugv import UgvParams, Unicycle
from ..rig import T_BODY_DEPTHCAM, T_UGV_EVCAM
from ..sim.world import World
from ..sim.world_sensors import uav_depth_sensor

MPH = 0.44704
LOCALIZATIONS = ("fused", "periscope")
"""UGV pose for the planner and the goal test: ``fused`` (the periscope pose + the UGV's wheel odometry and gyro
in :class:`~evperiscope.mapping.localization.UgvPoseFilter`), ``periscope`` (the UAV VIO through the relative
pose alone)."""


def run_once(seed: int, relpose: str = "fixed", depth_rate_hz: float = 5.0, timeout_s: float = 60.0,
             observer=None) -> dict:
    """One seeded navigation run; returns its metrics. ``observer(step_dict)`` is called at each depth frame."""
    world = World.scene("foliage", seed=seed)
    rng = np.random.default_rng(10_000 + seed)
    wind = WindSpec(speed_mps=float(rng.uniform(10, 15)) * MPH, direction_rad=float(rng.uniform(-np.pi, np.pi)))
    motion = TrackingMotion(wind, seed=seed * 11 + 1)
    est = EstimateNoise(seed=seed * 11 + 2)
    imu = ImuAttitude(seed=seed * 11 + 3)
    vio = VioDrift(seed=seed * 11 + 4)
    cam = uav_depth_sensor(seed=seed * 11 + 5)
    params = UgvParams()
    nav = Navigator(world.bounds, world.waypoint, params=params)
    x0, y0, yaw0 = world.ugv_start
    ugv = Unicycle(x0, y0, yaw0, params)
    goal = nav.goal
    dt = 0.05
    every_depth = max(1, int(round(1.0 / (depth_rate_hz * dt))))
    path_len = 0.0
    prev_xy = np.array([x0, y0])
    collided = False
    reached = False
    uav_pos_err, uav_yaw_err = [], []
    n_steps = int(timeout_s / dt)
    k = 0
    for k in range(n_steps):
        t = k * dt
        T_w_ugv = ugv.T_world_ugv
        T_cb = motion.step(dt, T_w_ugv)
        T_w_uav = T_w_ugv @ T_UGV_EVCAM @ T_cb
        T_o_uav = vio.step(dt, T_w_uav)
        T_cb_est = est.step(dt, T_cb)
        imu_rp = imu.step(dt, T_cb)
        pose = ugv_pose_in_map(T_o_uav, registration_pose(relpose, T_cb, T_cb_est, imu_rp))
        uav_pos_err.append(float(np.linalg.norm(T_cb[:3, 3] - np.array([0.0, 0.0, 1.5]))))
        uav_yaw_err.append(float(np.arctan2(T_cb[1, 0], T_cb[0, 0])))
        if world.ugv_collides(ugv.pose[:2], params.radius_m)[0] or world.point_in_solid(T_w_uav[:3, 3], 0.2)[0]:
            collided = True
            break
        if nav.reached(pose):
            reached = True
            break
        if k % every_depth == 0:
            d, _ = cam.render(world, T_w_uav)
            stats = nav.add_depth(d, cam.cam, T_o_uav @ T_BODY_DEPTHCAM)
            if observer is not None:
                observer({"t_s": t, "T_world_uav": T_w_uav, "T_world_ugv": T_w_ugv, "depth": d, "map": nav.map,
                          "stats": stats, "camera": cam.cam, "T_uav_depthcam": T_BODY_DEPTHCAM,
                          "trajectory": nav.trajectory, "path": nav.path, "goal": goal,
                          "T_cam_body": T_cb, "T_cam_body_est": T_cb_est})
        ugv.step(dt, nav.command(t, pose, ugv.v))
        xy = ugv.pose[:2]
        path_len += float(np.hypot(*(xy - prev_xy)))
        prev_xy = xy.copy()
    final_err = float(np.hypot(*(goal - ugv.pose[:2])))
    success = (not collided) and final_err <= 0.3
    te = nav.tracking_errors
    return {"seed": seed, "success": bool(success), "collided": bool(collided), "reached_estimate": reached,
            "final_error_m": final_err, "path_length_m": path_len, "time_s": (k + 1) * dt,
            "uav_tracking_rmse_m": float(np.sqrt(np.mean(np.square(uav_pos_err)))),
            "uav_yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(np.square(uav_yaw_err))))),
            "ugv_tracking_rmse_m": float(np.sqrt(np.mean(np.square(te)))) if te else float("nan"),
            "wind_mph": wind.speed_mps / MPH, "timings_s": nav.timings_s,
            "map_volume_m3": nav.map.occupied_volume_m3()}


class ClosedLoopDriver:
    """``ugv_driver`` for :func:`evperiscope.control.closed_loop.fly`: map, plan and drive the simulated UGV.

    Per window (200 Hz) it receives the fly loop's frame: the UAV depth image (30 Hz, integrated at
    ``depth_rate_hz``) and VIO (map frame = the VIO odom frame expressed in the world, known from the take-off
    pose), and EVPeriscope's relative pose from the pipeline (``relpose="estimated"``) or the tracking setpoint
    (``"fixed"``). It waits for the mission to reach ``tracking``, then commands the UGV at 20 Hz.

    It also scores the run: the UAV's tracking error (truth ``T_cam_body`` against the mission target) while the
    UGV navigates (from ``settle_s`` after its first command, as control's ``fly`` scores tracking, to the goal),
    the true UGV path, and collisions (UGV footprint vs
    trunks, UAV vs crowns and trunks). With ``control`` (a ``runtime.RunControl`` handed to ``fly``) it ends the
    run ``hold_s`` after the goal is reached (by the UGV's own estimate) or at a collision.
    """

    def __init__(self, sim_world, relpose: str = "estimated", depth_rate_hz: float = 5.0,
                 max_speed_mps: float = 0.35, map_feed=None, control=None, hold_s: float = 0.5,
                 ugv_radius_m: float | None = None, settle_s: float = 3.0, localization: str = "fused",
                 odometry_seed: int = 0, max_yaw_accel_radps2: float | None = 0.5,
                 feedforward_lead_s: float = 0.15):
        from ..mapping.localization import UgvPoseFilter
        from ..mapping.primitives import PrimitiveConfig
        from ..mapping.ugv import WheelOdometry

        if localization not in LOCALIZATIONS:
            raise InputError(f"unknown UGV localization {localization!r}; choose from {', '.join(LOCALIZATIONS)}")
        self.world = sim_world
        self.relpose = relpose
        self.localization = localization
        fused = localization == "fused"
        # fused: the smooth filtered pose meets a tight tolerance; the closest approach ends a pass beside it
        self.nav = Navigator(sim_world.bounds, sim_world.waypoint,
                             primitive_config=PrimitiveConfig(max_speed_mps=max_speed_mps),
                             goal_tolerance_m=0.05 if fused else 0.1, pass_tolerance_m=0.15 if fused else None)
        self.goal_map = np.asarray(sim_world.waypoint, dtype=np.float64)
        self.odometry = WheelOdometry(seed=odometry_seed) if fused else None
        self.filter = UgvPoseFilter() if fused else None
        self.max_yaw_accel = max_yaw_accel_radps2
        # the UGV executes each command feedforward_lead_s after the UAV's feed-forward gets it (fly reads
        # feedforward_command), so the UAV's yaw response lag is led, not followed
        from collections import deque

        self._lead = deque(maxlen=max(0, int(round(feedforward_lead_s / 0.005))) + 1)
        self.feedforward_command = None
        self.depth_period_us = int(1e6 / depth_rate_hz)
        self._next_depth_us = 0
        self._next_cmd_us = 0
        self._map_frame = VioMapFrame()
        self._T_map_uav = None
        self._cmd = (0.0, 0.0)  # the tracker's command (20 Hz)
        self._out = (0.0, 0.0)  # what the UGV is sent (200 Hz; the yaw rate slew-limited)
        self._t_odo_us = None
        self.pose_raw = None  # the periscope's own UGV pose (UAV VIO through the relative pose)
        self.pose_goal = None  # the pose the goal test used
        self.t0_us = None
        self.reached_t_us = None
        self.pose = None
        self.ugv_xy = []
        self.nav_xy = []  # true UGV positions from the first command on
        self.map_feed = map_feed  # viz.map_logger.ClosedLoopMapFeed: map tiles / plans into frame.extra
        self.control = control
        self.hold_us = int(hold_s * 1e6)
        self.settle_us = int(settle_s * 1e6)
        self.radius_m = UgvParams().radius_m if ugv_radius_m is None else float(ugv_radius_m)
        self.collided = None  # None or "ugv" / "uav"
        self.err_xyz: list[np.ndarray] = []
        self.err_yaw: list[float] = []
        self.n_depth = 0
        self.t_last_us = None
        self._stats = None
        self.est_error_at_goal_m = None  # scoring only: |pose the goal test used - truth| when reached

    def __call__(self, frame):
        self._stats = None
        out = self._step(frame)
        if self.map_feed is not None:
            self.map_feed.update(frame, self.nav, self._stats)
        return out

    def _score(self, frame, t_us: int) -> None:
        ex = frame.extra or {}
        T_wu = np.asarray(ex["T_world_ugv"])
        T_wa = np.asarray(ex["T_world_uav"])
        if self.world.ugv_collides(T_wu[:2, 3], self.radius_m)[0]:
            self.collided = self.collided or "ugv"
        if self.world.point_in_solid(T_wa[:3, 3], 0.2)[0]:
            self.collided = self.collided or "uav"
        if self.t0_us is None or self.reached_t_us is not None:
            return
        self.nav_xy.append(T_wu[:2, 3].copy())
        T = frame.truth_T_cam_body
        tgt = ex.get("target")
        if T is not None and tgt is not None and frame.mission_state == "tracking" \
                and t_us - self.t0_us >= self.settle_us:
            T = np.asarray(T)
            self.err_xyz.append(T[:3, 3] - np.array([tgt.x_m, tgt.y_m, tgt.z_m]))
            self.err_yaw.append(float(np.angle(np.exp(1j * (np.arctan2(T[1, 0], T[0, 0]) - tgt.yaw_rad)))))

    def _step(self, frame):
        ex = frame.extra or {}
        t_us = int(frame.window.t1_us)
        self.t_last_us = t_us
        # the map frame: the UAV's VIO, anchored at its known pose over the dock at the start
        self._T_map_uav = self._map_frame.update(ex)
        self.ugv_xy.append(np.asarray(ex["T_world_ugv"])[:2, 3].copy())
        self._score(frame, t_us)
        if self.control is not None and (self.collided or (
                self.reached_t_us is not None and t_us - self.reached_t_us >= self.hold_us)):
            self.control.stop()
        if frame.mission_state != "tracking" or self._T_map_uav is None:
            self.feedforward_command = None
            self._lead.clear()
            if self.t0_us is not None:
                self._out = (0.0, 0.0)
                return self._out
            return None
        if self.t0_us is None:
            self.t0_us = t_us
        d = ex.get("depth")
        if d is not None and t_us >= self._next_depth_us:
            self._next_depth_us = t_us + self.depth_period_us
            self._stats = self.nav.add_depth(d.image, d.cam, self._T_map_uav @ T_BODY_DEPTHCAM)
            self.n_depth += 1
        if t_us >= self._next_cmd_us:
            self._next_cmd_us = t_us + 50_000
            self._tick(frame, t_us)
        return self._smoothed(t_us)

    def _tick(self, frame, t_us: int) -> None:
        """20 Hz: localize (periscope pose; fused with the UGV's odometry), goal test, tracker command."""
        ex = frame.extra or {}
        est = getattr(frame.result, "T_cam_body", None)
        # roll/pitch from the UAV's gravity-aligned VIO attitude (Table I: the event camera's are its weakest axes)
        rp = euler_zyx_from_rot(self._T_map_uav[:3, :3])[:2]
        if self.relpose == "estimated" and est is not None:
            T_cb = registration_pose("estimated", None, np.asarray(est), rp)
        else:
            T_cb = registration_pose("fixed", None, None, rp)
        self.pose_raw = ugv_pose_in_map(self._T_map_uav, T_cb)
        if self.filter is not None:
            # the UGV's wheel odometry + gyro (a sensor model fed the simulator's UGV pose) predicts, the
            # periscope pose corrects; the planner works in the map (drifted with the VIO, like the pose it
            # sees), the goal test on the pose with the estimated VIO drift removed
            T_wu = np.asarray(ex["T_world_ugv"])
            dt = 0.0 if self._t_odo_us is None else (t_us - self._t_odo_us) * 1e-6
            d = self.odometry.update((T_wu[0, 3], T_wu[1, 3], np.arctan2(T_wu[1, 0], T_wu[0, 0])), dt)
            self._t_odo_us = t_us
            self.filter.predict(d, dt)
            self.filter.update(self.pose_raw)
            self.pose = self.filter.map_pose
            self.nav.goal = self.goal_map + self.filter.bias[:2]
            self.pose_goal = self.filter.pose
        else:
            self.pose = self.pose_goal = self.pose_raw
        if self.reached_t_us is not None or self.nav.reached(self.pose):
            if self.reached_t_us is None:
                self.reached_t_us = t_us
                T_wu = np.asarray(ex["T_world_ugv"])
                self.est_error_at_goal_m = float(np.hypot(self.pose_goal[0] - T_wu[0, 3],
                                                          self.pose_goal[1] - T_wu[1, 3]))
            self._cmd = (0.0, 0.0)
        else:
            c = self.nav.command((t_us - self.t0_us) * 1e-6, self.pose, self._cmd[0])
            self._cmd = (c.v_mps, c.omega_radps)

    def _smoothed(self, t_us: int) -> tuple[float, float]:
        """The command of this window: the tracker's speed, its yaw rate slew-limited (``max_yaw_accel``)
        so the UAV above is not asked for yaw-rate steps it can only lag. It is the feed-forward now
        (``feedforward_command``) and reaches the UGV ``feedforward_lead_s`` later (the returned pair)."""
        v, w = self._cmd
        if self.max_yaw_accel is not None:
            dw = self.max_yaw_accel * 0.005  # per 5 ms window
            w0 = self._out[1]
            w = float(np.clip(w, w0 - dw, w0 + dw))
        self._out = (float(v), float(w))
        if self._lead.maxlen <= 1:
            self.feedforward_command = None
            return self._out
        if not self._lead:
            self._lead.extend([(0.0, 0.0)] * (self._lead.maxlen - 1))
        self._lead.append(self._out)
        self.feedforward_command = self._out
        return self._lead[0]

    def metrics(self) -> dict:
        """Scores of the run so far (see the class docstring)."""
        e = np.array(self.err_xyz) if self.err_xyz else np.zeros((0, 3))
        ey = np.array(self.err_yaw)
        xy = np.array(self.nav_xy) if self.nav_xy else np.zeros((0, 2))
        end = self.reached_t_us if self.reached_t_us is not None else self.t_last_us
        return {
            "reached": self.reached_t_us is not None,
            "collided": self.collided is not None, "collision": self.collided,
            "nav_time_s": (end - self.t0_us) * 1e-6 if self.t0_us is not None and end is not None else float("nan"),
            "path_length_m": float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(xy) > 1 else 0.0,
            "uav_tracking_rmse_m": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if len(e) else float("nan"),
            "uav_tracking_rmse_xyz_m": np.sqrt(np.mean(e ** 2, axis=0)).tolist() if len(e) else [float("nan")] * 3,
            "uav_tracking_mean_xyz_m": e.mean(axis=0).tolist() if len(e) else [float("nan")] * 3,
            "uav_yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(ey ** 2)))) if ey.size else float("nan"),
            "tracking_samples": int(len(e)), "depth_frames": self.n_depth, "localization": self.localization,
            "est_error_at_goal_m": self.est_error_at_goal_m,
            "filter_rejected": self.filter.n_rejected if self.filter is not None else None,
            "ugv_tracking_rmse_m": (float(np.sqrt(np.mean(np.square(self.nav.tracking_errors))))
                                    if self.nav.tracking_errors else float("nan")),
        }


def run_closed_loop(seed: int = 0, duration_s: float = 75.0, relpose: str = "estimated",
                    rrd: str | None = None, depth_rate_hz: float = 5.0, hold_s: float = 0.5,
                    feedforward: bool = True, gains: str = "gust", localization: str = "fused") -> dict:
    """One seeded ``foliage`` run of the full loop; returns its metrics (JSON-serialisable).

    Simulator (events, wind 10-15 mph, depth, VIO) + pipeline + mission (control's ``fly``) +
    map/planner/tracker (:class:`ClosedLoopDriver`) driving the simulated UGV. The run ends ``hold_s`` after
    the UGV's estimate reaches the goal, at a collision, or after ``duration_s`` of simulated time.
    ``feedforward``: the UGV's commanded (v, omega) goes to the UAV controller as feed-forward (control's
    ``fly(ugv_feedforward=True)``); False = PID only (the UAV lags the moving UGV).
    ``gains``: the controller's gain preset (control's ``with_gains``: field / wind / gust; default gust, the
    preset that meets the control issue's tracking targets in 10-15 mph wind).
    ``localization``: the UGV pose of the planner and the goal test (:data:`LOCALIZATIONS`; default fused).
    ``rrd``: record the run (pipeline entities, map tiles, UAV / UGV trajectories, depth frustum, plans) there.
    """
    import time

    from ..control.closed_loop import fly
    from ..runtime import RunControl

    world = World.scene("foliage", seed=seed)
    observers, feed = [], None
    if rrd:
        from ..viz.map_logger import ClosedLoopMapFeed  # viz only when asked
        from ..viz.rerun_bridge import RerunObserver

        observers, feed = [RerunObserver(rrd, image_every=10)], ClosedLoopMapFeed()
    control = RunControl()
    drv = ClosedLoopDriver(world, relpose=relpose, depth_rate_hz=depth_rate_hz, map_feed=feed, control=control,
                           hold_s=hold_s, localization=localization, odometry_seed=seed * 11 + 6)
    wind = float(np.random.default_rng(seed).uniform(10, 15)) * MPH
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    import dataclasses

    from ..config import Config
    from ..control.controller import with_gains

    cfg = Config()
    cfg = dataclasses.replace(cfg, control=with_gains(cfg.control, gains))
    summary = fly("foliage", seed=seed, duration_s=duration_s, ugv_driver=drv, sim_kwargs={"wind_mps": wind},
                  observers=observers, control=control, ugv_feedforward=feedforward, config=cfg)
    xy = np.array(drv.ugv_xy)
    goal = np.asarray(world.waypoint)
    final = float(np.hypot(*(xy[-1] - goal))) if len(xy) else float("nan")
    m = drv.metrics()
    return {"seed": seed, "mode": "closed-loop", "relpose": relpose, "duration_s": duration_s, "feedforward": bool(feedforward),
            "gains": gains, "success": bool(final <= 0.3 and not m["collided"]), "final_error_m": final, **m,
            "wind_mph": wind / MPH, "time_to_tracking_s": summary.get("time_to_tracking_s"),
            "sim_s": summary.get("sim_s"), "wall_s": time.perf_counter() - wall0,
            "cpu_s": time.process_time() - cpu0, "realtime_factor": summary.get("realtime_factor"),
            "valid_pose_fraction": summary.get("valid_pose_fraction"), "track_losses": summary.get("track_losses"),
            "final_state": summary.get("final_state"), "n_nan_commands": summary.get("n_nan_commands"),
            "transitions": [[(t - drv.t0_us) * 1e-6 if drv.t0_us else None, a, b, why]
                            for t, a, b, why in summary.get("transitions", [])],
            "fly_tracking": summary.get("tracking")}
