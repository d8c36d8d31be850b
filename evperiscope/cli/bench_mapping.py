"""``evperiscope bench mapping``: depth frames integrated per second, and the rest of the mapping stack.

The measurement: :mod:`evperiscope.bench.mapping`.
"""

from __future__ import annotations

from ..report import Report

HELP = "depth frames (640x360) integrated per second on one core (target >= 30), plus render/LiDAR/planning timings"


def add_arguments(p) -> None:
    p.add_argument("--frames", type=int, default=40, help="depth frames to integrate (default 40)")


def run(args) -> Report:
    from ..bench.mapping import report

    return report(frames=args.frames)
