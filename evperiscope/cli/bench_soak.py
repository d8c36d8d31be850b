"""``evperiscope bench soak``: memory of a long live run (a command on its own, not part of ``bench``).

The measurement: :mod:`evperiscope.bench.soak`.
"""

from __future__ import annotations

from ..report import Report

HELP = ("replay a live loopback DV stream at real time through run --rrd --serve, sample its RSS every second "
        "(target: under 20 MB growth after the first minute)")
ON_REQUEST = True
"""Not run by a plain ``evperiscope bench`` (it lasts as long as asked)."""


def add_arguments(p) -> None:
    p.add_argument("--minutes", type=float, default=30.0, help="length of the stream (default 30)")
    p.add_argument("--recording", help="recording to replay in laps (default: recordings/hover-2m_0.2s.mcap)")
    p.add_argument("--warmup-s", type=float, default=60.0,
                   help="growth is measured from this many seconds in (default 60; a third of a shorter soak)")
    p.add_argument("--out-dir", help="keep the run's log and .rrd here (default: a temporary directory)")


def run(args) -> Report:
    from ..bench.soak import soak

    return soak(minutes=args.minutes, recording=args.recording, warmup_s=args.warmup_s, out_dir=args.out_dir)
