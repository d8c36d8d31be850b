"""``evperiscope eval mapping``: the orchard row mapped by the UGV camera, the UGV LiDAR and the periscope.

The protocol and its metrics: :mod:`evperiscope.eval.mapping`.
"""

from __future__ import annotations

from ..mapping.periscope import REGISTRATIONS
from ..report import Report
from ..sim.world import ORCHARD_FIELD_MARGIN_M, ORCHARD_OUTER_ROWS
from ..sim.world_sensors import LIDAR_MODELS

HELP = "orchard mapping: occupied volume of UGV LiDAR / UGV camera / periscope, precision and recall vs truth"


def add_arguments(p) -> None:
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and UAV motion (default 0)")
    p.add_argument("--rate", type=float, default=5.0, help="depth camera integration rate, Hz (default 5)")
    p.add_argument("--stride", type=int, default=2, help="integrate every n-th depth pixel in u and v (default 2)")
    p.add_argument("--lidar", default="vlp16,os0-128",
                   help="comma-separated UGV LiDAR models, each mapped on its own (default vlp16,os0-128; "
                        f"choices {', '.join(LIDAR_MODELS)})")
    p.add_argument("--lidar-rate", type=float, default=None,
                   help="LiDAR sweep rate, Hz (default: each model's own, 10)")
    p.add_argument("--voxel", type=float, default=0.1, help="voxel size, m (default 0.1)")
    p.add_argument("--speed", type=float, default=0.8, help="UGV speed, m/s (default 0.8)")
    p.add_argument("--ugv-pose", choices=("truth", "lio"), default="truth",
                   help="UGV pose the maps are registered with: truth (default: isolates what each sensor sees) or "
                        "lio (the UGV's LiDAR odometry model)")
    p.add_argument("--rrd", metavar="FILE.rrd", default=None,
                   help="record the periscope map through the Rerun bridge: height-coloured voxel tiles sent "
                        "incrementally, the depth frustum, UAV and UGV poses and trajectories")
    p.add_argument("--rrd-map", choices=REGISTRATIONS, default="fixed",
                   help="which periscope registration --rrd records (default fixed)")
    p.add_argument("--outer-rows", type=int, default=ORCHARD_OUTER_ROWS,
                   help=f"orchard rows beyond the mapped four on each side (default {ORCHARD_OUTER_ROWS}: the block "
                        "reaches past the LiDAR's range; 0 = only the four mapped rows)")
    p.add_argument("--field-margin", type=float, default=ORCHARD_FIELD_MARGIN_M,
                   help=f"how far the grass field reaches beyond the mapped block, m (default {ORCHARD_FIELD_MARGIN_M:g};"
                        " 0 = the field ends at the area of interest)")


def run(args) -> Report:
    from ..eval.mapping import report

    return report(seed=args.seed, rate_hz=args.rate, stride=args.stride, lidar=args.lidar,
                  lidar_rate_hz=args.lidar_rate, voxel_m=args.voxel, speed_mps=args.speed, ugv_pose=args.ugv_pose,
                  rrd=args.rrd, rrd_map=args.rrd_map, outer_rows=args.outer_rows, field_margin_m=args.field_margin)
