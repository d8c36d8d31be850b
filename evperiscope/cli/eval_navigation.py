"""``evperiscope eval navigation``: seeded ``foliage`` runs, UGV to a waypoint behind a tree through tall grass.

The protocol: :mod:`evperiscope.eval.navigation` (one run) and :mod:`evperiscope.eval.navigation_batch`.
"""

from __future__ import annotations

import argparse

from ..eval.navigation import LOCALIZATIONS
from ..report import Report

HELP = "closed-loop navigation through foliage: success rate, path length, time, tracking RMSE over seeded runs"


def add_arguments(p) -> None:
    p.add_argument("--runs", type=int, default=20, help="number of seeded runs (default 20)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--relpose", choices=("fixed", "estimated"), default=None,
                   help="UAV-to-UGV transform used to localize the UGV: estimated (EVPeriscope's pose from the "
                        "pipeline; default of the closed loop) or fixed (the tracking setpoint, the paper's; "
                        "default with --uav-model)")
    p.add_argument("--depth-rate", type=float, default=5.0, help="depth integration rate, Hz (default 5)")
    p.add_argument("--timeout", type=float, default=None,
                   help="simulated time limit of one run, s (default 60, acquisition included; "
                        "the same with --uav-model)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes for the runs (default 1)")
    p.add_argument("--jsonl", metavar="FILE.jsonl", default=None,
                   help="append each finished run here as a JSON line; runs already in the file (same mode, "
                        "relpose, seed, timeout) are read back instead of re-run (resume)")
    p.add_argument("--gains", choices=("field", "wind", "gust"), default="gust",
                   help="the UAV controller's gain preset in the closed loop (default gust: the preset that meets "
                        "the control targets in 10-15 mph wind; field = the original node's gains)")
    p.add_argument("--localization", choices=LOCALIZATIONS, default="fused",
                   help="closed loop: the UGV pose of the planner and the goal test: fused (the periscope pose "
                        "and the UGV's wheel odometry + gyro in an EKF; default) or periscope (the UAV VIO "
                        "through the relative pose alone)")
    p.add_argument("--no-feedforward", action="store_true",
                   help="closed loop: UAV controller without the UGV-velocity feed-forward (PID only)")
    p.add_argument("--uav-model", action="store_true",
                   help="fast MODEL path instead of the closed loop: the UAV's motion about its setpoint and "
                        "EVPeriscope's pose error are noise models (no event simulator, pipeline or controller)")
    p.add_argument("--closed-loop", action="store_true", help=argparse.SUPPRESS)  # accepted: the closed loop is the default
    p.add_argument("--rrd", metavar="FILE.rrd", default=None,
                   help="record the first run (map tiles, UAV/UGV poses and trajectories, depth frustum, plans; "
                        "in closed loop also every pipeline entity) to a Rerun file")


def run(args) -> Report:
    from ..eval.navigation_batch import report

    return report(n_runs=args.runs, seed=args.seed, relpose=args.relpose, depth_rate_hz=args.depth_rate,
                  timeout_s=args.timeout, jobs=args.jobs, jsonl=args.jsonl, gains=args.gains,
                  localization=args.localization, feedforward=not args.no_feedforward,
                  uav_model=bool(getattr(args, "uav_model", False)), rrd=args.rrd)
