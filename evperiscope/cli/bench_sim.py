"""``evperiscope bench sim``: simulator speed (x real time) across altitudes and at night.

The measurement: :mod:`evperiscope.bench.sim`.
"""

from __future__ import annotations

from ..bench.sim import CASES, report
from ..report import Report

HELP = "simulator speed (x real time, one core) at 0.5, 2 and 6 m and at night"


def add_arguments(p) -> None:
    p.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per case (default %(default)s)")
    p.add_argument("--cases", default=",".join(c for c, _ in CASES),
                   help="comma-separated scenarios (default: %(default)s)")
    p.add_argument("--no-write", action="store_true", help="skip the MCAP-writing measurement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--baseline", metavar="DIR", default=None,
                   help="another source tree (containing evperiscope/) to measure in the same run for a speed-up ratio")


def run(args) -> Report:
    return report(seconds=args.seconds, cases=args.cases, write=not args.no_write, seed=args.seed,
                  baseline=args.baseline)
