"""``evperiscope eval pose``: its command-line arguments (the protocol: :mod:`evperiscope.eval.pose`)."""

from __future__ import annotations

HELP = "Table 1 protocol: pose RMSE per altitude on simulated hovers vs the paper (and an unseen-sensor variant)"


def add_arguments(parser) -> None:
    parser.add_argument("--duration", type=float, default=2.0,
                        help="simulated seconds per altitude and seed (default 2; the paper's protocol: 60)")
    parser.add_argument("--altitudes", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0, 6.0],
                        help="hover altitudes in m (each must have a hover-<h>m scenario)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="simulator seeds (default 0)")
    parser.add_argument("--settle", type=float, default=0.25,
                        help="seconds after the first valid pose before errors count (default 0.25)")
    parser.add_argument("--config", help="pipeline config (TOML or ROS 2 YAML); default: the defaults")
    parser.add_argument("--unseen", action="store_true",
                        help="other lens (pinhole, 5 coefficients), other frame and propellers, other yaw/wind/seeds")
    parser.add_argument("--attitude", action="store_true",
                        help="also run each altitude with the attitude input (the simulated UAV's VIO roll/pitch, "
                             "with its latency and noise) and print those rows ('aided') beside the vision-only ones")
    parser.add_argument("--robustness", action="store_true",
                        help="instead of Table 1: intruder lock, reacquisition after a 1 s blackout, 180 deg "
                             "acquisition errors, NaN (default and unseen setups)")
    parser.add_argument("--acq-seeds", type=int, default=3,
                        help="--robustness: takeoff-land acquisitions per setup (default 3)")
    parser.add_argument("--pad-seeds", type=int, default=3,
                        help="--robustness: take-offs from the docking pad over the camera per setup (seeds from "
                             "1000; default 3)")


def run(args):
    from ..eval.pose import run as run_pose

    return run_pose(args)
