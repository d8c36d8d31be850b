"""``evperiscope info FILE``: what a recording holds.

Topics, message types and counts, the number of events (ON / OFF, triggers
apart), time range, sensor size and event rate. ``--json`` prints the same as
one JSON object; ``--strict`` turns data warnings (truncation, out-of-sensor
events, reordering) into an error. Every event is counted (exact figures);
``--quick`` reads only what gives the figures without scanning (MCAP statistics
and chunk index, a ROS 2 sqlite bag's index, a ROS 1 bag's index, HDF5 dataset lengths and end rows,
AEDAT4's file data table, a Prophesee RAW file's header, first block and tail):
the time range without a scan, the event count an estimate marked as such.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import sys
import warnings

QUICK = """\
what --quick reads, per format (the time range is exact for a time-sorted stream):
  MCAP      the statistics and chunk index: message counts, first / last event messages, events per byte
  .db3      the sqlite index and blob lengths (the blobs are not read)
  ROS 1     the bag index, and the first / last event messages by record time
  HDF5      the datasets' row count and their first / last 4096 rows
  AEDAT4    the file data table at the end of the file (packet time ranges and element counts)
  RAW       the header, the first 1 MiB and the last 64 KiB
A file without a usable summary (a cut MCAP, RAW or ROS 1 bag, an AEDAT4 without its table) is counted
as usual. Warnings (truncation, dropped or re-sorted events) go to stderr; --strict makes them an error.
"""


def register(sub) -> None:
    p = sub.add_parser("info", help="summarize a recording (topics, counts, time range, sensor size)",
                       description="Topics, message types and counts, the number of events (ON / OFF, "
                                   "triggers apart), time range, sensor size and event rate of a recording.",
                       epilog=QUICK, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="recording: .mcap, .db3 (or bag folder), .bag (ROS 1), .h5, .aedat4, .raw")
    p.add_argument("--topic", help="event topic / stream (default: the only one)")
    p.add_argument("--strict", action="store_true", help="treat truncation and other data warnings as errors")
    p.add_argument("--json", action="store_true", help="print a machine-readable JSON object on stdout")
    p.add_argument("--quick", action="store_true",
                   help="summary only, without counting every event: the event count is an estimate "
                        "marked 'about' (see below)")
    p.add_argument("--progress", action="store_true", default=None,
                   help="show a progress bar on stderr (default: only on a terminal)")
    p.set_defaults(func=run)


def source_info(path, topic=None, strict=False, progress_bar=False, quick=False):
    """The :class:`~evperiscope.io.base.SourceInfo` of a recording (library function behind the command).

    ``quick``: the source's ``quick_info()`` (summary only where the format has one; ``exact`` False then).
    """
    from ..errors import DataWarning, InputError
    from ..io.base import open_source

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        with open_source(path, topic=topic, strict=strict) as src:
            kw = {}
            if "progress_bar" in inspect.signature(src.info).parameters:
                kw["progress_bar"] = progress_bar
            inf = src.quick_info() if quick else src.info(**kw)
    msgs = [str(w.message) for w in caught if issubclass(w.category, DataWarning)]
    for m in msgs:
        if m not in inf.warnings:
            inf.warnings.append(m)
    if strict and inf.warnings:
        raise InputError(inf.warnings[0])
    return inf


def _fmt_int(n) -> str:
    return f"{int(n):,}"


def _fmt_t(t_us) -> str:
    if t_us is None:
        return "-"
    s, us = divmod(int(t_us), 1_000_000)
    return f"{s}.{us:06d} s"


def render(inf) -> str:
    lines = [f"file         {inf.path}", f"format       {inf.format}" + (f" ({inf.encoding})" if inf.encoding else "")]
    if inf.event_topic:
        lines.append(f"event topic  {inf.event_topic}")
    size = f"{inf.width} x {inf.height}" if inf.width and inf.height else "unknown"
    lines.append(f"sensor size  {size} px")
    if getattr(inf, "exact", True):
        lines.append(f"events       {_fmt_int(inf.n_events)}  (ON {_fmt_int(inf.n_on)}, OFF {_fmt_int(inf.n_off)})")
    else:
        lines.append(f"events       about {_fmt_int(inf.n_events)}  (from the summary, not counted: run without "
                     "--quick for exact counts)")
    trig = f"triggers     {_fmt_int(inf.n_triggers)}"
    rise, fall = inf.extra.get("trigger_edges_rising"), inf.extra.get("trigger_edges_falling")
    if rise or fall:
        trig += f" pulses  ({_fmt_int(rise + fall)} edges: {_fmt_int(rise)} rising, {_fmt_int(fall)} falling)"
    if getattr(inf, "exact", True):
        lines.append(trig + "  (not counted as events)")
    lines.append(f"time range   {_fmt_t(inf.t_start_us)} .. {_fmt_t(inf.t_end_us)}  ({inf.duration_s:.6f} s)")
    lines.append(f"event rate   {'about ' if not getattr(inf, 'exact', True) else ''}"
                 f"{inf.event_rate_hz / 1e6:.3f} Mev/s")
    if "n_imu" in inf.extra:
        lines.append(f"imu samples  {_fmt_int(inf.extra['n_imu'])}")
    if inf.extra.get("camera"):
        lines.append(f"camera       {inf.extra['camera']}")
    hdr = inf.extra.get("header") or {}
    shown = [f"{k} {hdr[k]}" for k in ("plugin_name", "serial_number", "system_ID", "Date") if k in hdr]
    if shown:
        lines.append(f"raw header   {'; '.join(shown)}")
    oob = inf.extra.get("out_of_bounds")
    if oob:
        lines.append(f"dropped      {_fmt_int(oob)} events outside the sensor")
    if inf.topics:
        lines.append("")
        w = max(len("topic"), *(len(t.name) for t in inf.topics))
        wt = max(len("type"), *(len(t.msgtype) for t in inf.topics))
        what = "messages" if inf.format in ("mcap", "ros2-db3", "ros2", "rosbag1") else "samples"
        lines.append(f"{'topic'.ljust(w)}  {'type'.ljust(wt)}  {what.rjust(8)}")
        lines.append(f"{'-' * w}  {'-' * wt}  --------")
        for t in inf.topics:
            c = "-" if t.count is None or t.count < 0 else _fmt_int(t.count)
            lines.append(f"{t.name.ljust(w)}  {t.msgtype.ljust(wt)}  {c.rjust(8)}")
    return "\n".join(lines)


def to_json(inf) -> dict:
    d = dataclasses.asdict(inf)
    d["duration_s"] = inf.duration_s
    d["event_rate_hz"] = inf.event_rate_hz
    from ..report import _json

    return _json(d)


def run(args) -> int:
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    inf = source_info(args.file, topic=args.topic, strict=args.strict, progress_bar=show, quick=args.quick)
    for m in inf.warnings:
        print(f"warning: {m}", file=sys.stderr)
    if args.json:
        json.dump(to_json(inf), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(render(inf))
    return 0
