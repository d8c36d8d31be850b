"""``evperiscope eval localization``: localization under occlusion (the paper's Fig. 6, in simulation).

The UGV drives a loop through tall grass (scene ``foliage``); its forward-camera
VIO, LiDAR odometry, GPS and EVPeriscope (the UAV's VIO through the relative
pose) are scored against ground truth as ATE RMSE after SE(3) Umeyama
alignment. ``--plot FILE.png`` draws the aligned trajectories.
"""

from __future__ import annotations

from ..mapping.localization import SOURCES, evaluate, plot, run_loop, run_loop_closed
from ..report import Report

HELP = "localization under occlusion (Fig. 6): ATE RMSE of UGV VIO, LiDAR odometry, GPS and EVPeriscope"


def add_arguments(p) -> None:
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="write the trajectory plot here")
    p.add_argument("--closed-loop", action="store_true",
                   help="EVPeriscope's relative pose from the event pipeline in the full closed loop (control's fly: "
                        "event simulator + pipeline + mission, UGV driven round the loop at 0.35 m/s; ~2 CPU-min "
                        "per simulated minute) instead of the Table-I-sized noise model")
    p.add_argument("--gains", choices=("field", "wind", "gust"), default="gust",
                   help="--closed-loop: the UAV controller's gain preset (default gust, as eval navigation)")


def run(args) -> Report:
    closed = bool(getattr(args, "closed_loop", False))
    res = run_loop_closed(seed=args.seed, gains=args.gains) if closed else run_loop(seed=args.seed)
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
    if args.plot:
        plot(res, m, args.plot)
        rep.notes.append(f"plot written to {args.plot}")
    rep.data = {s: {"ate_rmse_m": m[s]["ate_rmse_m"], "max_err_m": m[s]["max_err_m"]} for s in SOURCES}
    rep.data["meta"] = {k: v for k, v in meta.items()}
    return rep
