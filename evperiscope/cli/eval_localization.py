"""``evperiscope eval localization``: localization under occlusion (the paper's Fig. 6, in simulation).

The UGV drives a loop through tall grass (scene ``foliage``); its forward-camera
VIO, LiDAR odometry, GPS and EVPeriscope (the UAV's VIO through the relative
pose) are scored against ground truth as ATE RMSE after SE(3) Umeyama
alignment. ``--plot FILE.png`` draws the aligned trajectories.
"""

from __future__ import annotations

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
    from ..eval.localization import report

    return report(seed=args.seed, closed_loop=bool(getattr(args, "closed_loop", False)), gains=args.gains,
                  plot_path=args.plot)
