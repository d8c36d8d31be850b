"""``evperiscope simulate SCENARIO --out FILE.mcap``: write a simulated recording like a real bag.

Also ``--list`` (the scenarios) and ``--decay-png FILE.png`` (simulate a short
while and save the decay image of the events: the README's figures).
"""

from __future__ import annotations

import argparse
import json
import sys

TOPICS = """\
topics of a simulated recording:
  /dvs/events                 dv_ros2_msgs/msg/EventArray, packets of 1-4 ms (not aligned with the 5 ms windows)
  /dvs/camera_info            the camera calibration (equidistant for fisheye), once a second
  /ground_truth/T_cam_body    the true UAV pose in the camera frame, 200 Hz; also /ground_truth/uav, /ground_truth/ugv
                              (and /ground_truth/intruder) in the world frame; the same truth goes to FILE.gt.tum
  /uav/vio/odom, /uav/gps/pose  the UAV's drifting VIO (30 Hz, with latency) and metre-level GPS (10 Hz)
  /uav/depth/image, /ugv/camera/image  depth (32FC1, 30 Hz) and grey images (10 Hz) with their camera_info,
                              when the scenario has a world (orchard, foliage)
  /cmd/velocity               the setpoints the UAV received
The clock starts at 1,700,000,000 s; the same seed gives the same recording, byte for byte.
"""


def register(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a scenario to an MCAP recording (events, truth, VIO, depth, GPS)",
                       description="Simulate a scenario to an MCAP recording written exactly like a real bag: "
                                   "DVXplorer-like events on raw pixels, camera info, ground truth T_cam_body "
                                   "(plus FILE.gt.tum), VIO odometry, GPS and depth images.",
                       epilog=TOPICS, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", help="scenario name (see --list)")
    p.add_argument("--out", help="output .mcap file")
    p.add_argument("--duration", type=float, default=None, help="seconds to simulate (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="random seed (the same seed gives the same recording)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--calib", default=None, help="camera calibration file to simulate another lens "
                                                 "(OpenCV XML/YAML or ROS camera_info YAML)")
    p.add_argument("--geometry", default=None, metavar="F,R,A,RADIUS",
                   help="another quadrotor: front half-span, rear half-span, longitudinal offset, prop radius (m)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a scenario field, e.g. --set altitude_m=3 --set wind_mps=5.6 --set night=true "
                        "(repeatable; fields: see evperiscope.sim.scenarios.Scenario)")
    p.add_argument("--decay-png", default=None, metavar="FILE.png",
                   help="instead of a recording, simulate --decay-at seconds and save a decay image PNG")
    p.add_argument("--decay-at", type=float, default=0.5, help="time of the decay image (s, default 0.5)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import InputError
    from ..sim.scenarios import SCENARIOS, list_scenarios

    if args.list:
        w = max(len(n) for n, _ in list_scenarios())
        for name, help_ in list_scenarios():
            print(f"{name.ljust(w)}  {help_}")
        return 0
    if not args.scenario:
        raise InputError(f"a scenario is required; choose one of: {', '.join(SCENARIOS)}")
    if args.scenario not in SCENARIOS:
        raise InputError(f"unknown scenario {args.scenario!r}; choose one of: {', '.join(SCENARIOS)}")
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be positive, got {args.duration}")
    from ..sim.recording import decay_png
    from ..sim.simulator import Simulator

    camera = None
    if args.calib:
        from ..camera import load_calibration

        camera = load_calibration(args.calib)
    geometry = _geometry(args.geometry) if args.geometry else None
    overrides = _overrides(args.set)
    if args.decay_png:
        dur = SCENARIOS[args.scenario].duration_s if args.duration is None else args.duration
        sim = Simulator.from_scenario(args.scenario, seed=args.seed, duration_s=max(dur, args.decay_at + 0.01),
                                      camera=camera, geometry=geometry, **overrides)
        res = decay_png(sim, args.decay_png, t_s=args.decay_at)
        print(json.dumps(res) if args.json else f"wrote {res['path']} ({res['n_events']} events in the last 100 ms)")
        return 0
    if not args.out:
        raise InputError("--out FILE.mcap is required (or --decay-png FILE.png, or --list)")
    sim = Simulator.from_scenario(args.scenario, seed=args.seed, duration_s=args.duration, camera=camera,
                                  geometry=geometry, **overrides)
    summary = sim.run_to_mcap(args.out, progress=not args.no_progress and sys.stderr.isatty())
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {summary['path']}: {summary['duration_s']:.2f} s of {summary['scenario']} (seed {summary['seed']}), "
              f"{summary['n_events']} events ({summary['event_rate_mevps']:.2f} Mev/s), "
              f"{summary['x_realtime']:.2f}x real time; truth in {summary['tum']}")
    return 0


def _geometry(text: str):
    from ..errors import InputError
    from ..geometry import QuadGeometry

    try:
        f, r, a, rad = (float(x) for x in text.split(","))
    except ValueError:
        raise InputError(f"--geometry needs four comma-separated numbers F,R,A,RADIUS in metres, got {text!r}") from None
    return QuadGeometry(front_half_span_m=f, rear_half_span_m=r, longitudinal_offset_m=a, prop_radius_m=rad)


def _overrides(items: list[str]) -> dict:
    """Parse FIELD=VALUE scenario overrides, converting to each field's type."""
    import dataclasses

    from ..errors import InputError
    from ..sim.scenarios import Scenario

    types = {f.name: f.type for f in dataclasses.fields(Scenario)}
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or key not in types or key in ("name", "help"):
            raise InputError(f"--set needs FIELD=VALUE with a scenario field; got {item!r}; fields: "
                             f"{', '.join(k for k in types if k not in ('name', 'help'))}")
        t = str(types[key])
        v = val.strip()
        try:
            if v.lower() in ("none", "null") and "None" in t:
                out[key] = None
            elif t.startswith("bool"):
                if v.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError
                out[key] = v.lower() in ("1", "true", "yes")
            elif t.startswith("float"):
                out[key] = float(v)
            elif t.startswith("int"):
                out[key] = int(v)
            else:
                out[key] = v
        except ValueError:
            raise InputError(f"--set {key}: cannot read {v!r} as {t}") from None
    return out
