"""``evperiscope bench io``: decode (and encode / write) throughput per recording format."""

from __future__ import annotations

from ..report import Report

HELP = "decode throughput (events/s) per format: EventArray, EventPacket codecs, Prophesee RAW, HDF5, AEDAT4"


def add_arguments(p) -> None:
    p.add_argument("--events", type=int, default=1_000_000, help="synthetic events per format (default %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per figure, best kept (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="RNG seed of the synthetic events")
    p.add_argument("--no-real", action="store_true", help="skip the real recordings even when present")


def run(args) -> Report:
    from ..bench.io import report

    return report(n_events=args.events, repeats=args.repeats, seed=args.seed,
                  real=not getattr(args, "no_real", False))
