"""``evperiscope eval control``: closed-loop tracking in 10-15 mph wind and seeded takeoff-track-land runs.

The protocol: :mod:`evperiscope.eval.control`.
"""

from __future__ import annotations

import argparse
import dataclasses

from ..report import Report

HELP = "closed-loop tracking RMSE in 10-15 mph wind and seeded takeoff-track-land landing statistics"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=100, metavar="N", help="seeded landing runs (default 100)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="scored tracking time per wind speed (default 60 s)")
    p.add_argument("--winds", default="4.5,5.6,6.7", metavar="MPS,...",
                   help="mean wind speeds of the tracking runs, m/s (default 4.5,5.6,6.7 = 10-15 mph)")
    p.add_argument("--track-s", type=float, default=4.0, metavar="S",
                   help="tracking time before the landing request in each landing run (default 4)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="first seed (default 0)")
    p.add_argument("--scenario", default="wind", help="tracking scenario (default wind)")
    p.add_argument("--landing-scenario", default="takeoff-land", help="landing scenario (default takeoff-land)")
    p.add_argument("--gains", default="field,wind,gust", metavar="PRESET,...",
                   help="gain presets of the tracking runs (default field,wind,gust; see "
                        "control.controller.GAIN_PRESETS)")
    p.add_argument("--landing-gains", default="wind", metavar="PRESET", help="gain preset of the landing runs")
    p.add_argument("--landing-wind", type=float, default=None, metavar="MPS",
                   help="mean wind of the landing runs (default: the landing scenario's own, 1.5 m/s with turbulence)")
    p.add_argument("--part", choices=["all", "tracking", "landing"], default="all",
                   help="run only the tracking or only the landing part (default all)")
    p.add_argument("--quick", action="store_true",
                   help="10 landing runs, 20 s of tracking at 5.6 m/s with the gust gains")
    p.add_argument("--mavlink", action="store_true", help="fly every run over MAVLink on loopback")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes (default 1)")
    p.add_argument("--results", default=None, metavar="FILE.jsonl",
                   help="append one JSON line per finished run to FILE (for --resume / merging)")
    p.add_argument("--resume", action="store_true",
                   help="skip the runs already in --results (same protocol and seed) and report over all")
    p.add_argument("--report-only", action="store_true",
                   help="fly nothing: report over the runs in --results (implies --resume; missing runs listed)")
    p.add_argument("--skip-takeoff-render", action="store_true",
                   help="landing runs: no events while PX4 climbs on its own (faster; acquisition from cold)")


def run(args) -> Report:
    from ..eval.control import ControlProtocol, report

    return report(ControlProtocol(**{f.name: getattr(args, f.name) for f in dataclasses.fields(ControlProtocol)}))
