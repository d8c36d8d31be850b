"""``evperiscope bench pipeline``: its command-line arguments (the benchmark: :mod:`evperiscope.bench.pipeline`)."""

from __future__ import annotations

HELP = "per-stage pipeline timings at 0.2, 1, 5, 20, 100 Mev/s and the speed-up over the paper's baseline"


def add_arguments(parser) -> None:
    from ..bench.pipeline import BLOCK

    parser.add_argument("--windows", type=int, default=150,
                        help="timed windows per rate (default 150; fewer at 100 Mev/s: a third)")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.2, 1, 5, 20, 100],
                        help="event rates in Mev/s (default 0.2 1 5 20 100)")
    parser.add_argument("--altitude", type=float, default=1.5, help="hover altitude of the synthetic UAV (m)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the straightforward baseline")
    parser.add_argument("--inline", action="store_true",
                        help="generate each window just before it is timed (the generator's numpy work then "
                             "evicts the pipeline's state from the caches between windows, like a reader "
                             "decoding on the same core); default: each rate's timed windows are generated "
                             "first and stepped in turns of %d windows by ours and the baseline" % BLOCK)


def run(args):
    from ..bench.pipeline import run as run_pipeline

    return run_pipeline(args)
