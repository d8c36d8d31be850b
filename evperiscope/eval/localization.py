"""Localization under occlusion (the paper's Fig. 6, in simulation).

The UGV is driven ("teleoperated", pure pursuit) around a loop through the
tall grass of scene ``foliage``. Estimates of its trajectory:

* UGV forward-camera VIO (:class:`~evperiscope.sim.world_sensors.UgvVio`): loses
  visual tracking when grass fills its view;
* LiDAR odometry (:class:`~evperiscope.sim.world_sensors.LidarOdometry`) whose
  noise grows as grass hides the structure (fraction of non-grass returns from
  the simulated OS0-128 sweep);
* GPS (:class:`~evperiscope.sim.world_sensors.UgvGps`), antenna below the grass;
* EVPeriscope: the UAV's own VIO above the grass re-expressed in the UGV frame
  through the relative pose (estimated online, or the fixed setpoint).

Each is compared with ground truth as ATE RMSE after a rigid SE(3) Umeyama
alignment (no scale), the way ``evo_ape --align`` does. :func:`report` runs the
protocol and returns its :class:`~evperiscope.report.Report`.
"""

from __future__ import annotations

import numpy as np

from ..geometry import ate_rmse, euler_zyx_from_rot
from ..mapping.periscope import (EstimateNoise, ImuAttitude, TrackingMotion, VioDrift, VioMapFrame, WindSpec,
                                 registration_pose, ugv_from_uav)
from ..mapping.tracker import PurePursuit
from ..mapping.ugv import Unicycle
from ..report import Report
from ..rig import T_UGV_EVCAM
from ..sim.world import HIT_GRASS, World
from ..sim.world_sensors import LidarOdometry, UgvGps, UgvLidar, UgvVio

SOURCES = ("UGV VIO (forward camera)", "LiDAR odometry", "GPS", "EVPeriscope (estimated relpose)",
           "EVPeriscope (fixed setpoint)")


def run_loop(seed: int = 0, speed_mps: float = 0.6, dt_s: float = 0.05, lidar_rate_hz: float = 5.0) -> dict:
    """Drive the foliage loop; returns {'t': (N,), 'truth': (N,3), source: (N,3) positions, 'meta': {...}}.

    Every source is sampled at its own rate and held (zero-order) between samples.
    """
    world = World.scene("foliage")
    x0, y0 = world.drive_path[0]
    p1 = world.drive_path[1]
    ugv = Unicycle(x0, y0, float(np.arctan2(p1[1] - y0, p1[0] - x0)))
    driver = PurePursuit(world.drive_path, speed_mps=speed_mps, lookahead_m=0.8)
    vio = UgvVio(seed=seed + 1)
    lo = LidarOdometry(rate_hz=lidar_rate_hz, seed=seed + 2)
    lidar = UgvLidar(n_columns=512, seed=seed + 3)
    gps = UgvGps(seed=seed + 4)
    motion = TrackingMotion(WindSpec(), seed=seed + 5)
    est = EstimateNoise(seed=seed + 6)
    imu = ImuAttitude(seed=seed + 7)
    uvio = VioDrift(seed=seed + 8)
    every = {"vio": max(1, round(1 / (vio.rate_hz * dt_s))), "lo": max(1, round(1 / (lidar_rate_hz * dt_s))),
             "gps": max(1, round(1 / (gps.rate_hz * dt_s)))}
    cur = {}
    out = {k: [] for k in ("t", "truth") + SOURCES}
    lost, structure = [], []
    k = 0
    while not driver.done(ugv.pose) and k < 20000:
        ugv.step(dt_s, driver.command(ugv.pose))
        T = ugv.T_world_ugv
        T_cb = motion.step(dt_s, T)
        T_w_uav = T @ T_UGV_EVCAM @ T_cb
        T_o_uav = uvio.step(dt_s, T_w_uav)
        T_cb_est = est.step(dt_s, T_cb)
        rp = imu.step(dt_s, T_cb)
        if k % every["vio"] == 0:
            cur[SOURCES[0]] = vio.update(world, T, every["vio"] * dt_s)[:3, 3]
            lost.append(vio.lost)
        if k % every["lo"] == 0:
            _, _, hit, cls = lidar.scan(world, T)
            frac = float(np.mean(hit & (cls != HIT_GRASS)))
            structure.append(frac)
            cur[SOURCES[1]] = lo.update(T, frac)[:3, 3]
        if k % every["gps"] == 0:
            cur[SOURCES[2]] = np.array([*gps.sample(T, every["gps"] * dt_s), 0.0])
        cur[SOURCES[3]] = ugv_from_uav(T_o_uav, registration_pose("estimated", T_cb, T_cb_est, rp))[:3, 3]
        cur[SOURCES[4]] = ugv_from_uav(T_o_uav, registration_pose("fixed", T_cb, T_cb_est, rp))[:3, 3]
        out["t"].append(k * dt_s)
        out["truth"].append(T[:3, 3].copy())
        for s in SOURCES:
            out[s].append(np.array(cur[s], dtype=float))
        k += 1
    res = {k2: np.asarray(v) for k2, v in out.items()}
    res["meta"] = {"vio_lost_frac": float(np.mean(lost)) if lost else 0.0,
                   "lidar_structure_frac": float(np.mean(structure)) if structure else float("nan"),
                   "duration_s": k * dt_s, "loop_length_m": driver.length_m}
    return res


class _TeleopLoop:
    """``ugv_driver`` of :func:`run_loop_closed`: drives the loop (pure pursuit on the true pose, i.e. a
    teleoperator who sees the robot) once the mission tracks, and samples every localization source."""

    def __init__(self, world: World, seed: int, speed_mps: float, lidar_rate_hz: float, control=None):
        x0, y0, _ = world.ugv_start
        self.world = world
        self.driver = PurePursuit(((x0, y0),) + tuple(world.drive_path), speed_mps=speed_mps, lookahead_m=0.8)
        self.vio = UgvVio(seed=seed + 1)
        self.lo = LidarOdometry(rate_hz=lidar_rate_hz, seed=seed + 2)
        self.lidar = UgvLidar(n_columns=512, seed=seed + 3)
        self.gps = UgvGps(seed=seed + 4)
        self.control = control
        self.dt_us = 50_000
        self.period_us = {"vio": int(1e6 / self.vio.rate_hz), "lo": int(1e6 / lidar_rate_hz),
                          "gps": int(1e6 / self.gps.rate_hz)}
        self.next_us = {k: 0 for k in self.period_us}
        self.next_cmd_us = 0
        self.cmd = (0.0, 0.0)
        self.t0_us = None
        self._map_frame = VioMapFrame()
        self._T_map_uav = None
        self._T_cb_est = None
        self.cur: dict = {}
        self.out = {k: [] for k in ("t", "truth") + SOURCES}
        self.lost: list[bool] = []
        self.structure: list[float] = []
        self.est_valid = 0
        self.samples = 0
        self.uav_in_crown = 0

    def __call__(self, frame):
        ex = frame.extra or {}
        t_us = int(frame.window.t1_us)
        self._T_map_uav = self._map_frame.update(ex)
        est = getattr(frame.result, "T_cam_body", None)
        if est is not None and getattr(frame.result, "pose_valid", True):
            self._T_cb_est = np.asarray(est)
        if frame.mission_state != "tracking" or self._T_map_uav is None:
            return (0.0, 0.0) if self.t0_us is not None else None
        if self.t0_us is None:
            self.t0_us = t_us
        if t_us < self.next_cmd_us:
            return self.cmd
        self.next_cmd_us = t_us + self.dt_us
        T = np.asarray(ex["T_world_ugv"])
        pose = np.array([T[0, 3], T[1, 3], float(np.arctan2(T[1, 0], T[0, 0]))])
        if self.driver.done(pose):
            if self.control is not None:
                self.control.stop()
            self.cmd = (0.0, 0.0)
            return self.cmd
        c = self.driver.command(pose)
        self.cmd = (c.v_mps, c.omega_radps)
        if self.world.point_in_solid(np.asarray(ex["T_world_uav"])[:3, 3], 0.2)[0]:
            self.uav_in_crown += 1
        for k, dt_us in self.period_us.items():
            if t_us < self.next_us[k]:
                continue
            self.next_us[k] = t_us + dt_us
            if k == "vio":
                self.cur[SOURCES[0]] = self.vio.update(self.world, T, dt_us * 1e-6)[:3, 3]
                self.lost.append(self.vio.lost)
            elif k == "lo":
                _, _, hit, cls = self.lidar.scan(self.world, T)
                frac = float(np.mean(hit & (cls != HIT_GRASS)))
                self.structure.append(frac)
                self.cur[SOURCES[1]] = self.lo.update(T, frac)[:3, 3]
            else:
                self.cur[SOURCES[2]] = np.array([*self.gps.sample(T, dt_us * 1e-6), 0.0])
        rp = euler_zyx_from_rot(self._T_map_uav[:3, :3])[:2]  # roll/pitch: the UAV's gravity-aligned VIO
        self.samples += 1
        if self._T_cb_est is not None:
            self.est_valid += 1
            self.cur[SOURCES[3]] = ugv_from_uav(self._T_map_uav,
                                                registration_pose("estimated", None, self._T_cb_est, rp))[:3, 3]
        self.cur[SOURCES[4]] = ugv_from_uav(self._T_map_uav, registration_pose("fixed", None, None, rp))[:3, 3]
        if all(s in self.cur for s in SOURCES):
            self.out["t"].append((t_us - self.t0_us) * 1e-6)
            self.out["truth"].append(T[:3, 3].copy())
            for s in SOURCES:
                self.out[s].append(np.array(self.cur[s], dtype=float))
        return self.cmd


def run_loop_closed(seed: int = 0, speed_mps: float = 0.35, duration_s: float = 110.0,
                    lidar_rate_hz: float = 5.0, gains: str = "gust") -> dict:
    """:func:`run_loop` with EVPeriscope's relative pose from the event pipeline, in closed loop.

    Control's ``fly`` runs scenario ``foliage`` (event simulator with 10-15 mph wind, UAV VIO; pipeline;
    mission/PID with the UGV feed-forward) while the UGV is driven around the loop (pure pursuit on its true
    pose, at ``speed_mps``: the UAV's planar command limit is 0.5 m/s). The EVPeriscope sources are the
    simulator's UAV VIO re-expressed in the UGV frame through the pipeline's ``T_cam_body`` (position, yaw;
    roll/pitch from the VIO) or through the fixed setpoint. The UGV's own sensors are the same models as
    :func:`run_loop`. ``gains``: the UAV controller's preset (control's ``with_gains``; default gust, as
    ``eval navigation``). Same return shape as :func:`run_loop`.
    """
    import dataclasses

    from ..config import Config
    from ..control.closed_loop import fly
    from ..control.controller import with_gains
    from ..runtime import RunControl

    world = World.scene("foliage")
    control = RunControl()
    drv = _TeleopLoop(world, seed, speed_mps, lidar_rate_hz, control)
    wind = float(np.random.default_rng(seed).uniform(10, 15)) * 0.44704
    cfg = Config()
    cfg = dataclasses.replace(cfg, control=with_gains(cfg.control, gains))
    summary = fly("foliage", seed=seed, duration_s=duration_s, ugv_driver=drv, sim_kwargs={"wind_mps": wind},
                  control=control, config=cfg)
    res = {k: np.asarray(v) for k, v in drv.out.items()}
    res["meta"] = {"vio_lost_frac": float(np.mean(drv.lost)) if drv.lost else 0.0,
                   "lidar_structure_frac": float(np.mean(drv.structure)) if drv.structure else float("nan"),
                   "duration_s": float(res["t"][-1]) if len(res["t"]) else 0.0,
                   "loop_length_m": drv.driver.length_m, "closed_loop": True, "wind_mph": wind / 0.44704, "gains": gains,
                   "completed": bool(control.stopped), "pipeline_pose_frac": drv.est_valid / max(1, drv.samples),
                   "uav_in_crown_frac": drv.uav_in_crown / max(1, drv.samples),
                   "fly_tracking": summary.get("tracking"), "realtime_factor": summary.get("realtime_factor"),
                   "track_losses": summary.get("track_losses")}
    return res


def evaluate(res: dict) -> dict:
    """ATE RMSE per source (planar x, y; SE(3) alignment in the plane) and the aligned trajectories."""
    ref = res["truth"][:, :2]
    out = {}
    for s in SOURCES:
        rmse, aligned = ate_rmse(res[s][:, :2], ref)
        out[s] = {"ate_rmse_m": rmse, "aligned": aligned,
                  "max_err_m": float(np.max(np.linalg.norm(aligned - ref, axis=1)))}
    return out


_COLORS = {"truth": (0, 0, 0), SOURCES[0]: (40, 40, 220), SOURCES[1]: (200, 120, 0), SOURCES[2]: (150, 150, 150),
           SOURCES[3]: (40, 170, 40), SOURCES[4]: (180, 60, 180)}


def plot(res: dict, metrics: dict, path, world: World | None = None, size=(900, 640)) -> None:
    """Write a PNG of the trajectories (aligned), start o, end x, trees and grass, with an ATE legend (OpenCV)."""
    import cv2

    world = world or World.scene("foliage")
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    allp = np.concatenate([res["truth"][:, :2]] + [metrics[s]["aligned"] for s in SOURCES])
    lo = np.percentile(allp, 1, axis=0) - 1.5
    hi = np.percentile(allp, 99, axis=0) + 1.5
    panel_w = W - 300
    sc = min(panel_w / (hi[0] - lo[0]), (H - 40) / (hi[1] - lo[1]))

    def px(p):
        p = np.asarray(p).reshape(-1, 2)
        return np.stack([20 + (p[:, 0] - lo[0]) * sc, H - 20 - (p[:, 1] - lo[1]) * sc], axis=1).astype(np.int32)

    for g in world.grass:
        a, b = px([g.x_min_m, g.y_min_m])[0], px([g.x_max_m, g.y_max_m])[0]
        cv2.rectangle(img, (int(a[0]), int(b[1])), (int(b[0]), int(a[1])), (200, 235, 200), -1)
    for t in world.trees:
        c = px([t.x_m, t.y_m])[0]
        cv2.circle(img, (int(c[0]), int(c[1])), max(2, int(t.crown_radius_m * sc)), (120, 190, 120), -1)
        cv2.circle(img, (int(c[0]), int(c[1])), max(2, int(t.trunk_radius_m * sc)), (30, 70, 100), -1)
    # 1 m grid ticks
    for gx in range(int(np.floor(lo[0])), int(np.ceil(hi[0])) + 1):
        x = px([gx, lo[1]])[0][0]
        cv2.line(img, (int(x), H - 20), (int(x), H - 26 if gx % 5 else H - 34), (0, 0, 0), 1)
    for gy in range(int(np.floor(lo[1])), int(np.ceil(hi[1])) + 1):
        y = px([lo[0], gy])[0][1]
        cv2.line(img, (20, int(y)), (26 if gy % 5 else 34, int(y)), (0, 0, 0), 1)
    series = [("truth", res["truth"][:, :2])] + [(s, metrics[s]["aligned"]) for s in SOURCES]
    for name, p in series:
        q = px(p)
        cv2.polylines(img, [q], False, _COLORS[name], 2 if name != SOURCES[2] else 1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in q[0]), 6, _COLORS[name], 2, cv2.LINE_AA)
        e = q[-1]
        cv2.drawMarker(img, (int(e[0]), int(e[1])), _COLORS[name], cv2.MARKER_TILTED_CROSS, 12, 2)
    x0 = W - 290
    cv2.putText(img, "UGV loop through tall grass", (x0, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "ATE RMSE (SE(3)-aligned)", (x0, 52), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    yy = 85
    for name, _ in series:
        cv2.line(img, (x0, yy - 5), (x0 + 25, yy - 5), _COLORS[name], 3)
        label = "ground truth" if name == "truth" else f"{name}"
        cv2.putText(img, label, (x0 + 32, yy), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        if name != "truth":
            cv2.putText(img, f"{metrics[name]['ate_rmse_m']:.2f} m", (x0 + 32, yy + 17), cv2.FONT_HERSHEY_SIMPLEX,
                        0.42, _COLORS[name], 1, cv2.LINE_AA)
        yy += 42
    cv2.putText(img, "o start  x end   ticks: 1 m", (x0, yy + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def report(seed: int = 0, closed_loop: bool = False, gains: str = "gust", plot_path=None) -> Report:
    """Run the loop (the noise model, or ``closed_loop``: the event pipeline) and score every source."""
    closed = bool(closed_loop)
    res = run_loop_closed(seed=seed, gains=gains) if closed else run_loop(seed=seed)
    m = evaluate(res)
    rep = Report("evperiscope eval localization: UGV loop through tall grass (foliage)"
                 + (", closed loop (relative pose from the event pipeline)" if closed else
                    ", MODEL relative pose and UAV motion"))
    t = rep.table("ATE RMSE against ground truth (SE(3)-aligned, planar)", ["estimate", "ate_rmse_m", "max_err_m"])
    for s in SOURCES:
        t.add(s, m[s]["ate_rmse_m"], m[s]["max_err_m"])
    meta = res["meta"]
    rep.notes.append(f"loop {meta['loop_length_m']:.1f} m in {meta['duration_s']:.1f} s; forward-camera VIO lost "
                     f"{100 * meta['vio_lost_frac']:.0f} % of the time; {100 * meta['lidar_structure_frac']:.1f} % of "
                     "LiDAR returns reach structure beyond the grass")
    if closed:
        ft = meta.get("fly_tracking") or {}
        rep.notes.append(f"closed loop: the EVPeriscope rows use the simulator's UAV VIO and the pipeline's T_cam_body "
                         f"({100 * meta['pipeline_pose_frac']:.0f} % of samples had a pipeline pose); UAV tracking "
                         f"{ft.get('rmse_pos_m', float('nan')):.3f} m / {ft.get('rmse_yaw_deg', float('nan')):.2f} deg; "
                         f"wind {meta['wind_mph']:.1f} mph; {meta.get('gains', 'field')} gains; loop {'completed' if meta['completed'] else 'NOT completed'}")
        rep.notes.append("the UGV's own sensors (VIO, LiDAR odometry, GPS) are the error models of "
                         "evperiscope/sim/world_sensors.py")
    else:
        rep.notes.append("sensor error models are documented in evperiscope/sim/world_sensors.py and "
                         "evperiscope/mapping/periscope.py (the relative-pose estimate is a Table-I-sized noise model; "
                         "--closed-loop uses the event pipeline instead)")
    if plot_path:
        plot(res, m, plot_path)
        rep.notes.append(f"plot written to {plot_path}")
    rep.data = {s: {"ate_rmse_m": m[s]["ate_rmse_m"], "max_err_m": m[s]["max_err_m"]} for s in SOURCES}
    rep.data["meta"] = {k: v for k, v in meta.items()}
    return rep
