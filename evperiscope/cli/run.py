"""``evperiscope run SOURCE``: the pipeline over a recording, with exports and optional viewers."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "track the propellers of a recording and estimate T_cam_body (exports TUM / CSV, optional viewers)"

DETAILS = """\
sources:
  a recording        .mcap, .db3 or a ROS 2 bag folder, .bag (ROS 1), .h5, .aedat4, .raw
  dv://HOST:PORT     a DV Network TCP server output (dv://7777 = 127.0.0.1:7777; not encrypted: tunnel it)
  camera[:SERIAL]    an iniVation camera on USB
  A live source has no camera info (give --calib) and no time range (--start / --end do not apply);
  Ctrl-C ends it and the exports are still written. A dv:// stream ends after --stall-s seconds without
  a complete packet, when the writer disconnects or sends a malformed stream (--reconnect: connect again).
calibration:
  --calib, else the recording's sensor_msgs/CameraInfo, else the built-in DVXplorer Micro fisheye;
  the first line printed says which.
exports:
  --export-tum        one line per window with a valid pose: t x y z qx qy qz qw (T_cam_body; t in s on
                      the recording's clock, position in m, camera frame: OpenCV, looking up)
  --export-centroids  one line per window: t_s (the window's end), then u0,v0 .. u3,v3 of the propellers
                      FL FR RR RL once ordered, the detected centroids before (rectified pixels; nan where
                      one is missing)
ground truth: a /ground_truth/T_cam_body topic (PoseStamped or Odometry) is shown in the viewers.
"""


def register(sub) -> None:
    p = sub.add_parser("run", help=HELP, description=HELP, epilog=DETAILS,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="recording (.mcap, .db3 or bag folder, .bag (ROS 1), .h5, .aedat4, .raw), "
                                  "dv://HOST:PORT or camera[:SERIAL] (see below)")
    p.add_argument("--calib", help="calibration file (OpenCV XML/YAML or ROS camera_info YAML); "
                                   "default: the recording's camera_info, else the DVXplorer Micro default")
    p.add_argument("--config", help="TOML config or the original ROS 2 parameter YAML")
    p.add_argument("--topic", help="event topic (default: the first event topic found)")
    p.add_argument("--export-tum", metavar="OUT.txt", help="write the estimated T_cam_body trajectory (TUM format)")
    p.add_argument("--export-centroids", metavar="OUT.csv",
                   help="write the detected centroids per window (t_s, u0, v0, u1, v1, ...; nan where missing)")
    p.add_argument("--attitude-topic", metavar="TOPIC",
                   help="the UAV's gravity-aligned attitude in the bag (nav_msgs/Odometry or PoseStamped, e.g. "
                        "/uav/vio/odom): fused into the EKF's roll/pitch (estimation.attitude_sigma_deg)")
    p.add_argument("--rotors", type=int, help="number of rotors = k of k-means (1 or 2: detection only)")
    p.add_argument("--detect-only", action="store_true", help="detection and tracking only, no pose")
    p.add_argument("--start", type=float, metavar="S", help="start this many seconds into the recording")
    p.add_argument("--end", type=float, metavar="S", help="stop this many seconds into the recording")
    p.add_argument("--realtime", action="store_true",
                   help="pace the replay at recording speed (implied by --tune: its speed control sets the pace)")
    p.add_argument("--rrd", metavar="FILE", help="write a Rerun recording")
    p.add_argument("--serve", action="store_true", help="serve a live Rerun viewer (127.0.0.1)")
    p.add_argument("--tune", action="store_true", help="open the viser tuning panel (127.0.0.1)")
    p.add_argument("--paused", action="store_true",
                   help="with --tune: start paused before the first window (Resume / Single step in the panel)")
    p.add_argument("--image-every", type=int, default=None, metavar="N",
                   help="log the decay image and mask every N windows (viewers)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--stall-s", type=float, metavar="S",
                   help="dv:// stream: end after S seconds without a complete packet (default 10)")
    p.add_argument("--reconnect", action="store_true",
                   help="dv:// stream: connect again after a stall, a disconnect or a malformed stream")
    p.set_defaults(func=main)


def _camera(args, src):
    from ..camera import default_camera, load_calibration

    if args.calib:
        return load_calibration(args.calib), f"calibration {args.calib}"
    try:
        cam = src.camera_info()
    except Exception:  # noqa: BLE001 - a recording without usable camera_info falls back to the default
        cam = None
    if cam is not None:
        return cam, "the recording's camera_info"
    return default_camera(), "the default DVXplorer Micro calibration"


def _check_flags(args) -> None:
    """Refuse flag values no run can use before anything is opened: --rotors outside 1..16, a
    non-finite or negative --start / --end."""
    import math

    from ..errors import InputError
    from ..geometry import MAX_ROTORS

    if args.rotors is not None and not 1 <= args.rotors <= MAX_ROTORS:
        raise InputError(f"--rotors must be 1..{MAX_ROTORS}, got {args.rotors}")
    for flag, v in (("--start", args.start), ("--end", args.end)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise InputError(f"{flag} must be a finite, non-negative number of seconds, got {v}")


def _open(args):
    """The source (closed), its quick summary, the config and the camera (with where it came from)."""
    from ..config import load_config
    from ..errors import CalibrationError, InputError
    from ..io.base import open_source
    from ..io.live_base import LiveEventSource

    _check_flags(args)
    cfg = load_config(args.config)
    if args.rotors is not None:
        cfg = cfg.replace(geometry={"n_rotors": args.rotors})
    src = open_source(args.source, topic=args.topic, **_live_options(args))
    live = isinstance(src, LiveEventSource)
    src.open()
    try:
        cam, cam_from = _camera(args, src)
        info = src.quick_info()  # time range from the file's summary: no scan of the events before the run
        if info.width and info.height and (info.width, info.height) != (cam.width, cam.height):
            if args.calib:
                raise CalibrationError(f"calibration is {cam.width}x{cam.height} but the recording's sensor is "
                                       f"{info.width}x{info.height}")
            cam_from += f" (its model scaled from {cam.width}x{cam.height} to the sensor's " \
                        f"{info.width}x{info.height}; give --calib for this camera's own)"
            cam = cam.with_size(info.width, info.height)
    except BaseException:
        src.close()
        raise
    if not live:
        src.close()  # a live source stays connected: what arrives before the run starts is not lost
    return src, info, cfg, cam, cam_from


def _live_options(args) -> dict:
    """``--stall-s`` / ``--reconnect`` for a dv:// source (an error for any other)."""
    from ..errors import InputError
    from ..io.live import is_live_url

    given = args.stall_s is not None or args.reconnect
    if not given:
        return {}
    if not (is_live_url(args.source) and not str(args.source).strip().startswith("camera")):
        raise InputError("--stall-s and --reconnect apply to a dv://HOST:PORT source only")
    opts = {"reconnect": bool(args.reconnect)}
    if args.stall_s is not None:
        opts["stall_timeout_s"] = args.stall_s
    return opts


def _time_range(args, info):
    """``--start`` / ``--end`` as absolute microseconds (None: the recording's own ends)."""
    from ..errors import InputError

    t0 = info.t_start_us
    t_start = t_end = None
    if args.start is not None:
        if t0 is None:
            raise InputError("--start needs a recording with a known start time")
        t_start = int(t0 + args.start * 1e6)
    if args.end is not None:
        if t0 is None:
            raise InputError("--end needs a recording with a known start time")
        t_end = int(t0 + args.end * 1e6)
    if t_start is not None and t_end is not None and t_end <= t_start:
        raise InputError(f"--end ({args.end} s) must come after --start ({args.start} s)")
    return t_start, t_end


def _describe(info) -> str:
    """The recording's size for the first line: events (or messages) and duration."""
    if getattr(info, "exact", True):
        what = f"{info.n_events or '?'} events"
    elif "event_messages" in info.extra:  # a bag's summary: messages counted, events estimated (info counts)
        what = f"{info.extra['event_messages']} event messages (about {info.n_events:,} events)"
    else:  # HDF5 / AEDAT4 / RAW quick summaries: no message count
        what = f"about {info.n_events:,} events"
    if info.t_start_us is not None and info.t_end_us is not None:
        what += f" over {info.duration_s:.2f} s"
    return what


def _observers_and_controller(args, cfg, cam, control):
    """The exporters and viewers the flags ask for; with a viewer, the command preview as the controller."""
    from ..runtime.exporters import TumCsvExporter

    observers = []
    if args.export_tum or args.export_centroids:
        observers.append(TumCsvExporter(args.export_tum, args.export_centroids, cfg.geometry.n_rotors))
    if not (args.rrd or args.serve or args.tune):
        return observers, None
    from ..control.preview import CommandPreview
    from ..viz.session import build_observers

    observers += build_observers(rrd=args.rrd, serve=args.serve, tune=args.tune,
                                 image_every=args.image_every, camera=cam, config=cfg, control=control,
                                 name=Path(args.source).name)
    return observers, CommandPreview(cfg)


def main(args) -> int:
    src, info, cfg, cam, cam_from = _open(args)
    try:
        return _run(args, src, info, cfg, cam, cam_from)
    finally:
        if getattr(src, "connected", False):
            src.close()  # a live source left connected by an error before its run


def _run(args, src, info, cfg, cam, cam_from) -> int:
    from ..errors import InputError
    from ..pipeline import Pipeline
    from ..runtime import RunControl, Runner, read_ground_truth

    pipeline = Pipeline(cfg, cam, detect_only=args.detect_only)
    t_start, t_end = _time_range(args, info)
    attitude = None
    if args.attitude_topic:
        from ..estimation.attitude import AttitudeLoader
        from ..io.attitude import attitude_pose_stream

        attitude = AttitudeLoader(*attitude_pose_stream(args.source, args.attitude_topic))  # read while running
    # a bag of any kind (by the reader that opened it: a recorder's unindexed FILE.bag.active too) may hold
    # the ground-truth topic; other formats have none
    is_bag = any(k in str(info.format) for k in ("mcap", "db3", "rosbag1"))
    gt = read_ground_truth(args.source) if is_bag else None
    if args.paused and not args.tune:
        raise InputError("--paused needs --tune (the panel's Resume and Single step buttons)")
    control = RunControl(paused=args.paused)
    observers, preview = _observers_and_controller(args, cfg, cam, control)
    print(f"evperiscope run: {Path(args.source).name}: {info.format}, {_describe(info)}, "
          f"camera from {cam_from}, {cfg.geometry.n_rotors} rotors"
          + (", ground truth found" if gt is not None else "")
          + (f", attitude input {args.attitude_topic} ({attitude.expected} messages)" if attitude is not None else ""),
          file=sys.stderr)
    runner = Runner(src, pipeline, observers, control=control, realtime=args.realtime or args.tune,
                    t_start_us=t_start, t_end_us=t_end, ground_truth=gt, name=Path(args.source).name,
                    progress=not args.no_progress and sys.stderr.isatty(), attitude=attitude, controller=preview)
    try:
        summary = runner.run()
    finally:
        if attitude is not None:
            attitude.close()
    med = summary["median_ms"]
    print(f"{summary['windows']} windows, {summary['events']} events, valid pose in "
          f"{100 * summary['valid_fraction']:.1f} % of windows, median {med.get('total', float('nan')):.3f} ms "
          f"per window, {summary['wall_s']:.1f} s wall", file=sys.stderr)
    if args.export_tum:
        print(f"wrote {summary['valid_poses']} poses to {args.export_tum}", file=sys.stderr)
    if args.export_centroids:
        print(f"wrote {summary['windows']} rows to {args.export_centroids}", file=sys.stderr)
    return 0
