"""``evperiscope convert IN OUT``: convert a recording (format by the output extension).

Events go to ``.mcap`` (dv_ros2_msgs/EventArray), ``.h5``/``.hdf5`` (the
original tool's layout), ``.aedat4`` or ``.raw`` (Prophesee EVT 3.0);
``--poses TOPIC`` writes a PoseStamped / Odometry topic as a TUM trajectory
(``.txt`` / ``.tum``). Streams in chunks with bounded memory.
"""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("convert", help="convert a recording between MCAP, HDF5, AEDAT4, RAW and TUM poses",
                       description="Convert a recording; the output format follows the extension: .mcap "
                                   "(dv_ros2_msgs/EventArray), .h5/.hdf5 (the original tool's layout), .aedat4, "
                                   ".raw (Prophesee EVT 3.0), or .tum/.txt with --poses TOPIC. Streams in chunks.")
    p.add_argument("input", help="recording: .mcap, .db3 (or bag folder), .bag (ROS 1, read only), .h5, .aedat4, .raw")
    p.add_argument("output", help="output file: .mcap, .h5, .hdf5, .aedat4, .raw, or .tum/.txt with --poses")
    p.add_argument("--topic", help="event topic / stream of the input (default: the only one)")
    p.add_argument("--poses", metavar="TOPIC", help="write this PoseStamped/Odometry topic as a TUM trajectory")
    p.add_argument("--event-topic", default="/dvs/events", help="event topic name in an MCAP output (default %(default)s)")
    p.add_argument("--packet-ms", type=float, default=5.0, help="EventArray message length in an MCAP output (ms)")
    p.add_argument("--strict", action="store_true", help="treat truncation and other data warnings as errors")
    p.add_argument("--progress", action="store_true", default=None,
                   help="show a progress bar on stderr (default: only on a terminal)")
    p.set_defaults(func=run)


def run(args) -> int:
    import warnings

    from ..errors import DataWarning, InputError
    from ..io.convert import convert

    if not args.packet_ms > 0:
        raise InputError(f"--packet-ms must be positive, got {args.packet_ms}")
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("error" if args.strict else "always", DataWarning)
        try:
            s = convert(args.input, args.output, topic=args.topic, poses=args.poses, strict=args.strict,
                        progress_bar=show, packet_us=int(round(args.packet_ms * 1000)), event_topic=args.event_topic)
        except DataWarning as w:
            raise InputError(str(w)) from None
    seen = set()
    for w in caught:
        if issubclass(w.category, DataWarning) and str(w.message) not in seen:
            seen.add(str(w.message))
            print(f"warning: {w.message}", file=sys.stderr)
    what = f"{s['n_poses']:,} poses" if "n_poses" in s else f"{s['n_events']:,} events"
    print(f"wrote {s['output']} ({s['format']}): {what}")
    return 0
