"""``evperiscope bench fuzz [N]``: mutated recordings of every format through ``info`` and ``run``.

The harness: :mod:`evperiscope.bench.fuzz`.
"""

from __future__ import annotations

from ..errors import InputError
from ..report import Report

ON_REQUEST = True  # minutes of subprocess runs: only when named

HELP = "mutated files of every format through info and run: clean / warning / error / traceback / hang / crash / balloon"


def add_arguments(p) -> None:
    from ..bench.fuzz_samples import FORMATS

    p.add_argument("n", nargs="?", type=int, default=50, help="mutations per format (default %(default)s)")
    p.add_argument("--formats", default=",".join(FORMATS),
                   help="comma-separated formats (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="base seed: case k has the case seed SEED * 1000000 + k")
    p.add_argument("--case", type=int, action="append", metavar="CASE_SEED",
                   help="run exactly this case seed (repeatable) instead of N cases")
    p.add_argument("--timeout", type=float, default=20.0, help="seconds per command before it is a hang (default %(default)s)")
    p.add_argument("--headroom-mb", type=int, default=1024,
                   help="memory cap above the clean files' peak, MiB (default %(default)s)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default %(default)s)")
    p.add_argument("--keep", metavar="DIR", help="save every file with a traceback / hang / crash / balloon here")
    p.add_argument("--show", type=int, default=20, help="failing cases listed (default %(default)s)")


def run(args) -> Report:
    from ..bench.fuzz import report
    from ..bench.fuzz_samples import FORMATS

    formats = [f.strip() for f in str(args.formats).split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise InputError(f"unknown format {bad[0] if bad else '(none)'!r} for --formats; known: {', '.join(FORMATS)}")
    if args.n < 0 or args.jobs < 1 or not args.timeout > 0 or args.headroom_mb < 0:
        raise InputError("N and --headroom-mb must be >= 0, --jobs >= 1 and --timeout > 0")
    return report(n=args.n, formats=formats, seed=args.seed, timeout_s=args.timeout, headroom_mb=args.headroom_mb,
                  jobs=args.jobs, keep=args.keep, show=args.show, cases=args.case)
