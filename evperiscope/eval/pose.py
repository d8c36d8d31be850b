"""``evperiscope eval pose``: the paper's Table 1 protocol on the simulator's hover scenarios.

For each altitude, the simulator's ``hover-<h>m`` scenario runs in memory (step
API, no file) and the pipeline estimates ``T_cam_body`` every 5 ms window. The
error against the exact ground truth is taken from ``--settle`` seconds after
the first valid pose on; RMSE and std of X, Y, Z (m) and roll, pitch, yaw (deg)
are printed beside the paper's values (which were measured against VIO) and
the target (half the paper's value), with the share of windows holding a
valid pose after the first acquisition.

``--unseen`` runs the same protocol on recordings this project never tuned
on: another lens (a 5-coefficient pinhole), another frame and propeller size,
other yaw, wind, wander and seeds.

``--robustness`` runs the robustness checks of the issue instead (each on the
default and the unseen setup): ``intruder`` (the longest stretch of windows whose
valid pose is more than 0.3 m or 30 deg off the tracked UAV: locked onto the
other one or lost in between; target <= 1 s), ``blackout`` (from the end of the
1 s total occlusion to the first valid pose within 0.1 m and 10 deg; target
<= 0.5 s), ``acquisition`` (``--acq-seeds`` runs of the ``takeoff-land`` flight
into view: yaw error of the first valid pose and the windows whose yaw is more
than 90 deg off; target 0), ``pad`` (``--pad-seeds`` take-offs from the docking
pad over the camera, scripted: the first discs fill the image; same measures),
and NaN in any output (target none).
"""

from __future__ import annotations

import math

import numpy as np

from ..observe import Observer

PAPER = {  # facts.md: RMSE (std) of X, Y, Z (m), roll, pitch, yaw (deg)
    0.5: ((0.014, 0.006), (0.027, 0.007), (0.017, 0.005), (1.975, 0.915), (1.894, 1.137), (1.342, 0.103)),
    1.0: ((0.065, 0.029), (0.086, 0.015), (0.023, 0.014), (2.250, 1.856), (1.970, 1.522), (1.611, 0.155)),
    2.0: ((0.084, 0.015), (0.125, 0.024), (0.129, 0.019), (2.744, 2.419), (5.162, 3.645), (1.944, 0.320)),
    4.0: ((0.142, 0.040), (0.434, 0.035), (0.493, 0.032), (4.248, 3.131), (9.432, 9.344), (4.752, 0.576)),
    6.0: ((0.364, 0.084), (0.546, 0.051), (0.665, 0.055), (7.260, 6.914), (8.760, 6.537), (8.500, 0.868)),
}
AXES = ("X", "Y", "Z", "roll", "pitch", "yaw")


def unseen_setup():
    """Camera, geometry and scenario overrides the project never tuned on."""
    from ..camera import CameraModel
    from ..geometry import QuadGeometry

    cam = CameraModel(640, 480, np.array([[420.0, 0.0, 331.5], [0.0, 418.0, 236.0], [0.0, 0.0, 1.0]]),
                      np.array([-0.28, 0.09, 0.0008, -0.0005, -0.012]), "pinhole", "unseen-pinhole")
    geo = QuadGeometry(front_half_span_m=0.15, rear_half_span_m=0.125, longitudinal_offset_m=0.11,
                       prop_radius_m=0.1016, n_rotors=4)
    overrides = dict(yaw_deg=-130.0, wind_mps=3.0, wind_dir_deg=200.0)
    return cam, geo, overrides


def run_hover(altitude_m: float, seed: int, duration_s: float, cfg, camera=None, geometry=None,
              settle_s: float = 0.25, overrides: dict | None = None, attitude: bool = False) -> dict:
    """Run one hover in memory; returns errors (N, 6) (m, deg), validity counts and timings.

    ``attitude``: feed the pipeline the UAV's VIO attitude (the simulator's :class:`VioSensor`:
    its latency, rate and noise, never the truth) as the attitude input.
    """
    from ..pipeline import Pipeline
    from ..runtime import RunLoop, SimulatorSource
    from ..sim.simulator import Simulator

    name = f"hover-{altitude_m:g}m"
    sim = Simulator.from_scenario(name, seed=seed, duration_s=duration_s, camera=camera, geometry=geometry,
                                  **(overrides or {}))
    if geometry is not None:
        cfg = cfg.replace(geometry={k: getattr(geometry, k) for k in (
            "front_half_span_m", "rear_half_span_m", "longitudinal_offset_m", "prop_radius_m", "n_rotors")})
    source = SimulatorSource(sim, attitude=attitude)
    errors = _HoverErrors(settle_s)
    loop = RunLoop(Pipeline(cfg, sim.camera), [errors])
    loop.run(source)
    first = errors.first
    return {"errors": np.array(errors.errs).reshape(-1, 6), "windows": loop.windows, "after_first": errors.n_after,
            "valid_after_first": errors.valid_after, "first_pose_s": None if first is None else
            (first - sim.t_start_us) * 1e-6, "median_ms": float(np.median(errors.totals)) if errors.totals
            else math.nan, "nan": errors.nan_seen, "sim_s": source.sim_s, "pipeline_s": errors.pipeline_s,
            "attitude_samples": errors.n_att}


class _HoverErrors(Observer):
    """The Table 1 measures of one hover, per window: pose errors from ``settle_s`` after the first valid pose."""

    def __init__(self, settle_s: float) -> None:
        self.settle_us = settle_s * 1e6
        self.errs: list[np.ndarray] = []
        self.totals: list[float] = []
        self.nan_seen = False
        self.first: int | None = None
        self.n_after = self.valid_after = self.n_att = 0
        self.pipeline_s = 0.0

    def on_window(self, frame) -> None:
        from ..geometry import pose_from_T, wrap_angle

        r, t1_us = frame.result, frame.window.t1_us
        self.n_att += int(r.attitude_used)
        self.pipeline_s += frame.step_s
        self.totals.append(r.timings_ms["total"])
        if r.pose_valid:
            if not np.all(np.isfinite(r.T_cam_body)):
                self.nan_seen = True
            if self.first is None:
                self.first = t1_us
        if self.first is not None:
            self.n_after += 1
            self.valid_after += int(r.pose_valid)
            if r.pose_valid and t1_us - self.first >= self.settle_us:
                d = pose_from_T(r.T_cam_body) - pose_from_T(frame.truth_T_cam_body)
                d[3:] = np.degrees(wrap_angle(d[3:]))
                self.errs.append(d)


def _aggregate(results: list[dict]) -> dict:
    """RMSE / std per axis, valid share and median time over the runs of one altitude."""
    e = np.concatenate([r["errors"] for r in results]) if results else np.zeros((0, 6))
    n_after = sum(r["after_first"] for r in results)
    v_after = sum(r["valid_after_first"] for r in results)
    med = [r["median_ms"] for r in results]
    return {"rmse": np.sqrt(np.mean(e ** 2, axis=0)) if len(e) else np.full(6, math.nan),
            "std": np.std(e, axis=0) if len(e) else np.full(6, math.nan),
            "valid_pct": 100.0 * v_after / n_after if n_after else 0.0, "n": int(len(e)),
            "median_ms": float(np.nanmedian(med)) if med else math.nan, "meets": [],
            "first_pose_s": [r["first_pose_s"] for r in results], "nan": any(r["nan"] for r in results),
            "attitude_samples": int(sum(r.get("attitude_samples", 0) for r in results))}


def _pm(r: float, s: float, digits: int) -> str:
    if not math.isfinite(r):
        return "-"
    return f"{r:.{digits}f} +- {s:.{digits}f}"


LOCK_POS_M, LOCK_YAW_DEG = 0.3, 30.0
"""A valid pose this far off the tracked UAV counts as locked elsewhere (intruder check)."""
REACQ_POS_M, REACQ_YAW_DEG = 0.1, 10.0
"""After the blackout, the track is back with a valid pose this close."""


def _pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error m, absolute yaw error deg)."""
    from ..geometry import pose_from_T, wrap_angle

    d = pose_from_T(T_est) - pose_from_T(T_true)
    return float(np.linalg.norm(d[:3])), float(abs(np.degrees(wrap_angle(d[5]))))


def run_robustness_case(case: str, cfg, camera=None, geometry=None, overrides: dict | None = None, seed: int = 0,
                        duration_s: float | None = None) -> dict:
    """One robustness run (``intruder``, ``blackout`` or ``acquisition``) in memory; returns its measures."""
    from ..pipeline import Pipeline
    from ..runtime import RunLoop, SimulatorSource
    from ..sim.simulator import Simulator

    scen = {"intruder": "intruder", "blackout": "blackout", "acquisition": "takeoff-land", "pad": "takeoff-land"}[case]
    dur = duration_s if duration_s is not None else {"intruder": 8.0, "blackout": 6.0, "acquisition": 12.0,
                                                     "pad": 8.0}[case]
    # takeoff-land's flight plan is laid out over its own 40 s: run that, stop after ``dur``
    long = case in ("acquisition", "pad")
    sim = Simulator.from_scenario(scen, seed=seed, duration_s=None if long else dur,
                                  camera=camera, geometry=geometry, **(overrides or {}))
    if case == "pad":
        from ..runtime.closed_loop import place_on_pad

        place_on_pad(sim)  # take off from the docking pad over the camera: the first discs are huge
    stop_us = sim.t_start_us + int(round(dur * 1e6))
    if geometry is not None:
        cfg = cfg.replace(geometry={k: getattr(geometry, k) for k in (
            "front_half_span_m", "rear_half_span_m", "longitudinal_offset_m", "prop_radius_m", "n_rotors")})
    end_us = sim.t_start_us + int(round((sim.scenario.occlusion_start_s + sim.scenario.occlusion_duration_s) * 1e6))
    m = _RobustnessMeasures(case, sim.t_start_us, end_us)
    loop = RunLoop(Pipeline(cfg, sim.camera), [m])
    loop.run(SimulatorSource(sim, until_us=stop_us))
    first = m.first
    return {"case": case, "windows": loop.windows, "valid": m.valid, "nan": m.nan_seen,
            "longest_off_s": m.longest_off * sim.window_us * 1e-6,
            "first_pose_s": None if first is None else first[0],
            "first_yaw_err_deg": None if first is None else first[1], "flipped_windows": m.flipped,
            "reacquired_s": m.t_back}


class _RobustnessMeasures(Observer):
    """Per window of a robustness run: NaN, the stretch off the UAV, the first pose, the reacquisition."""

    def __init__(self, case: str, t_start_us: int, end_us: int) -> None:
        self.case = case
        self.t_start_us = t_start_us
        self.end_us = end_us  # the end of the blackout
        self.nan_seen = False
        self.run_off = self.longest_off = 0
        self.first = None  # (t_s, yaw error) of the first valid pose
        self.flipped = self.valid = 0
        self.t_back = None

    def on_window(self, frame) -> None:
        r, t1_us = frame.result, frame.window.t1_us
        for a in (r.T_cam_body, r.state, r.cov, r.reprojected):
            if a is not None and not np.all(np.isfinite(a)):
                self.nan_seen = True
        off = False
        if r.pose_valid and r.T_cam_body is not None and np.all(np.isfinite(r.T_cam_body)):
            self.valid += 1
            e_p, e_y = _pose_error(r.T_cam_body, frame.truth_T_cam_body)
            off = e_p > LOCK_POS_M or e_y > LOCK_YAW_DEG
            self.flipped += int(e_y > 90.0)
            if self.first is None:
                self.first = ((t1_us - self.t_start_us) * 1e-6, e_y)
            if self.case == "blackout" and self.t_back is None and t1_us >= self.end_us and e_p <= REACQ_POS_M \
                    and e_y <= REACQ_YAW_DEG and r.track_state == "tracking":
                self.t_back = (t1_us - self.end_us) * 1e-6
        self.run_off = self.run_off + 1 if off else 0
        self.longest_off = max(self.longest_off, self.run_off)


def run_robustness(args, cfg):
    from ..report import Report

    rep = Report("evperiscope eval pose --robustness: intruder, blackout, acquisition, NaN")
    tab = rep.table("robustness (simulated; default and unseen setups)",
                    ["setup", "check", "seed", "measure", "value", "target", "meets"])
    data = []
    all_ok = True
    setups = [("default", None, None, None, 0)]
    cam, geo, ov = unseen_setup()
    ov = {k: v for k, v in ov.items() if k != "wind_mps"}  # the scenarios' own wind
    setups.append(("unseen", cam, geo, ov, 100))
    for name, cam, geo, ov, s0 in setups:
        rows = []
        r = run_robustness_case("intruder", cfg, cam, geo, ov, s0)
        rows.append((r, "intruder", s0, "longest stretch off the UAV (s)", r["longest_off_s"], "<= 1",
                     r["longest_off_s"] <= 1.0))
        r = run_robustness_case("blackout", cfg, cam, geo, ov, s0)
        ok = r["reacquired_s"] is not None and r["reacquired_s"] <= 0.5
        rows.append((r, "blackout", s0, "reacquired after the 1 s occlusion (s)",
                     math.nan if r["reacquired_s"] is None else r["reacquired_s"], "<= 0.5", ok))
        for case, seeds in (("acquisition", range(max(0, int(args.acq_seeds)))),
                            ("pad", range(1000, 1000 + max(0, int(args.pad_seeds))))):
            for j in seeds:
                r = run_robustness_case(case, cfg, cam, geo, ov, s0 + j)
                fy = math.nan if r["first_yaw_err_deg"] is None else r["first_yaw_err_deg"]
                rows.append((r, case, s0 + j, "first pose yaw error (deg) / windows > 90 deg off",
                             f"{fy:.1f} / {r['flipped_windows']}", "< 90 / 0",
                             r["first_yaw_err_deg"] is not None and fy < 90 and r["flipped_windows"] == 0))
        for r, check, seed, what, val, target, ok in rows:
            tab.add(name, check, seed, what, val, target, "yes" if ok else "NO")
            all_ok &= bool(ok)
            data.append({"setup": name, **r, "meets": bool(ok)})
        nan_any = any(r["nan"] for r, *_ in rows)
        tab.add(name, "nan", "-", "any NaN in pose, state, covariance, reprojection", "yes" if nan_any else "no",
                "no", "NO" if nan_any else "yes")
        all_ok &= not nan_any
    rep.data = {"runs": data, "all_targets_met": all_ok}
    rep.notes.append(f"off the UAV = a valid pose more than {LOCK_POS_M:g} m or {LOCK_YAW_DEG:g} deg from the "
                     f"tracked UAV's ground truth; reacquired = tracking again within {REACQ_POS_M:g} m and "
                     f"{REACQ_YAW_DEG:g} deg; unseen = the --unseen lens, frame and yaw with the scenarios' own wind")
    return rep


def run(args):
    from ..config import load_config
    from ..report import Report

    cfg = load_config(getattr(args, "config", None))
    if getattr(args, "robustness", False):
        return run_robustness(args, cfg)
    highest = max(args.altitudes)
    if cfg.estimation.max_altitude_m < highest * 1.3:
        cfg = cfg.replace(estimation={"max_altitude_m": highest * 1.3 + 0.5})
    cam = geo = None
    overrides = None
    title = "evperiscope eval pose: Table 1 protocol on simulated hovers"
    seeds = list(args.seeds)
    if args.unseen:
        cam, geo, overrides = unseen_setup()
        title += " (unseen lens, frame, yaw, wind)"
        seeds = [s + 100 for s in seeds]
    rep = Report(title)
    tab = rep.table("RMSE +- std against exact ground truth (m, deg); paper = Table 1 (against VIO); "
                    "target = paper / 2", ["alt m", "row", *AXES, "valid %", "ms/win"])
    data = {}
    all_pass = True
    modes = [False, True] if getattr(args, "attitude", False) else [False]
    all_aided = True
    dig = [3, 3, 3, 2, 2, 2]
    for h in args.altitudes:
        paper = PAPER.get(round(h, 1))
        target = [p[0] / 2 for p in paper] if paper is not None else None
        rows = {}
        for aided in modes:
            agg = _aggregate([run_hover(h, seed, args.duration, cfg, cam, geo, args.settle, overrides,
                                        attitude=aided) for seed in seeds])
            if target is not None:
                agg["meets"] = [bool(agg["rmse"][i] <= target[i]) for i in range(6)]
                agg["valid_ok"] = agg["valid_pct"] >= 99.0 or h > 4.0
            rows[aided] = agg
            tab.add(f"{h:g}", "aided" if aided else "ours",
                    *[_pm(agg["rmse"][i], agg["std"][i], dig[i]) for i in range(6)], round(agg["valid_pct"], 2),
                    round(agg["median_ms"], 3))
        if target is not None:
            tab.add(f"{h:g}", "paper", *[_pm(p[0], p[1], dig[i]) for i, p in enumerate(paper)], "", "")
            tab.add(f"{h:g}", "target", *[f"{t:.{dig[i]}f}" for i, t in enumerate(target)], ">= 99" if h <= 4 else "",
                    "")
            for aided in modes:
                r = rows[aided]
                tab.add(f"{h:g}", "meets aided" if aided else "meets", *["yes" if p else "NO" for p in r["meets"]],
                        "yes" if r["valid_ok"] else "NO", "")
            all_pass &= all(rows[False]["meets"]) and rows[False]["valid_ok"]
            if True in rows:
                all_aided &= all(rows[True]["meets"]) and rows[True]["valid_ok"]
        d = {k: v for k, v in rows[False].items() if k != "valid_ok"}
        if True in rows:
            d["aided"] = {k: v for k, v in rows[True].items() if k != "valid_ok"}
        data[f"{h:g}"] = d
    rep.data = {"altitudes": data, "duration_s": args.duration, "seeds": seeds, "unseen": bool(args.unseen),
                "all_targets_met": all_pass}
    if True in modes:
        rep.data["all_targets_met_aided"] = all_aided
        e = cfg.estimation
        rep.notes.append(f"aided = with the attitude input: the simulated UAV's VIO roll/pitch (30 Hz, 35 ms latency, "
                         f"0.1 deg noise; not the truth), sigma {e.attitude_sigma_deg:g} deg, max age "
                         f"{e.attitude_max_age_s:g} s; ours = vision only (the reported default)")
    rep.notes.append(f"{args.duration:g} s per altitude and seed (the paper: 60 s; use --duration 60), seeds "
                     f"{seeds}; errors from {args.settle:g} s after the first valid pose; valid % counts the "
                     "windows with a valid pose after the first acquisition")
    if cfg.estimation.max_altitude_m != load_config(getattr(args, "config", None)).estimation.max_altitude_m:
        rep.notes.append(f"estimation.max_altitude_m raised to {cfg.estimation.max_altitude_m:g} m for the "
                         "highest altitude (the field default rejects first poses above 5 m)")
    rep.notes.append("the paper compares against the UAV's VIO, we against exact simulator ground truth")
    rep.notes.append("robustness (intruder, blackout, acquisition, NaN): evperiscope eval pose --robustness")
    return rep
