"""``evperiscope bench viz``: its command-line arguments (the benchmark: :mod:`evperiscope.bench.viz`)."""

from __future__ import annotations

HELP = "cost of Rerun logging: full rate vs the pipeline alone, replay at --image-every 10 vs real time"


def add_arguments(p) -> None:
    p.add_argument("--scenario", default="hover-1m", help="simulator scenario (default hover-1m)")
    p.add_argument("--duration", type=float, default=1.5, metavar="S", help="simulated seconds (default 1.5)")
    p.add_argument("--image-every", type=int, default=10, metavar="N", help="image decimation of the replay (10)")
    p.add_argument("--synthetic", action="store_true", help="skip the simulator: synthetic events in memory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1, metavar="R",
                   help="interleaved runs of each setting, the fastest kept (default 1)")
    p.add_argument("--map-frames", type=int, default=20, metavar="N",
                   help="depth frames of the map-logging figure (0 skips it; default 20)")


def run(args):
    from ..bench.viz import run as run_viz

    return run_viz(args)
