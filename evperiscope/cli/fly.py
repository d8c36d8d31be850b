"""``evperiscope fly SCENARIO``: simulator + pipeline + controller in closed loop."""

from __future__ import annotations

import argparse
import dataclasses
import json

MISSION = """\
the mission (control.mission.Mission), one command per 5 ms window:
  idle -> takeoff    ARM and TAKEOFF: the autopilot climbs to control.takeoff_altitude_m by itself
  -> acquiring       hover until the track has been stable for 0.25 s
  -> tracking        OFFBOARD, then the PID's velocity setpoints toward control.target_*_m
  -> landing         (--land-after) the target is lowered to control.landing_altitude_m; after holding
                     within tolerance for control.landing_hold_s, LAND; past control.landing_timeout_s,
                     hover and go back to tracking
  -> landed
  The first window without a valid pose commands a hover; after control.pose_loss_grace_s the mission
  falls back to acquiring. A command is never NaN and stays within the velocity limits.
command links:
  default            the simulated vehicle, in process
  --mavlink          a simulated PX4-like vehicle over MAVLink on loopback UDP: SET_POSITION_TARGET_LOCAL_NED
                     in MAV_FRAME_BODY_NED, repeated at 50 Hz by the link's own thread; OFFBOARD only after
                     1 s of streaming; ARM, TAKEOFF and LAND resent until acknowledged
  --log-mcap FILE    every command as geometry_msgs/TwistStamped on /cmd/velocity (FLU body frame)
"""


def register(sub) -> None:
    p = sub.add_parser(
        "fly", help="fly a simulated scenario closed loop (takeoff, track, land)",
        description="Run the simulator, the pipeline and the PID controller in closed loop at 200 Hz of "
                    "simulated time (faster than real time unless --realtime). The mission takes off, "
                    "acquires the track, hands control to the ground robot, and lands when --land-after "
                    "is given.",
        epilog=MISSION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name (evperiscope simulate --list)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated seconds (default 60)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="simulator seed (default 0)")
    p.add_argument("--realtime", action="store_true", help="pace the simulation to the wall clock")
    p.add_argument("--land-after", type=float, default=None, metavar="S",
                   help="request the landing after S seconds of tracking (default: track only)")
    p.add_argument("--from-pad", action="store_true",
                   help="start landed on the docking pad over the camera (stationary ground robot)")
    p.add_argument("--mavlink", action="store_true",
                   help="send the commands over MAVLink on loopback UDP to the simulated PX4-like vehicle")
    p.add_argument("--mavlink-port", type=int, default=None, metavar="PORT",
                   help="loopback UDP port of the MAVLink link (default: a free port)")
    p.add_argument("--attitude", action="store_true",
                   help="feed the pipeline the UAV's own roll/pitch every window (fixes the wind tilt far away, "
                        "where the image cannot see it): with --mavlink, PX4's ATTITUDE stream as received "
                        "by the link (the simulated vehicle sends it at 50 Hz with EKF2-like bias + noise; "
                        "its boot time is mapped onto the event clock); without --mavlink, the simulated "
                        "UAV's VIO (latency, rate, noise). Off by default")
    p.add_argument("--log-mcap", default=None, metavar="FILE",
                   help="write every command as TwistStamped on /cmd/velocity into FILE.mcap")
    p.add_argument("--config", default=None, metavar="FILE", help="TOML config or original ROS 2 YAML")
    p.add_argument("--gains", default=None, choices=["field", "wind", "gust"],
                   help="apply a named gain preset over the config: field (the original system's), wind "
                        "(stiffer planar/vertical gains for gusty wind) or gust (wind + disturbance observer, "
                        "stiffer yaw, 0.8 m/s planar limit)")
    p.add_argument("--rrd", default=None, metavar="FILE", help="record the run into a Rerun .rrd file")
    p.add_argument("--serve", action="store_true", help="serve a live Rerun viewer (127.0.0.1)")
    p.add_argument("--tune", action="store_true", help="open the viser tuning panel (127.0.0.1)")
    p.add_argument("--image-every", type=int, default=None, metavar="N",
                   help="log decay / mask images every N windows (viz)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..errors import InputError
    from ..runtime.closed_loop import fly

    if not args.duration > 0:
        raise InputError(f"--duration must be positive, got {args.duration}")
    cfg = load_config(args.config)
    if args.gains:
        from ..control.controller import with_gains

        cfg = dataclasses.replace(cfg, control=with_gains(cfg.control, args.gains))
    observers = []
    control = None
    if args.rrd or args.serve or args.tune:
        from ..runtime import RunControl
        from ..viz.session import build_observers  # viz; imported only when asked for

        from ..sim.simulator import Simulator

        control = RunControl()
        cam = Simulator.from_scenario(args.scenario, seed=args.seed, duration_s=1.0).camera
        kw = {"rrd": args.rrd, "serve": args.serve, "tune": args.tune, "camera": cam, "config": cfg,
              "control": control, "name": f"fly {args.scenario}"}
        if args.image_every is not None:
            kw["image_every"] = args.image_every
        observers = list(build_observers(**kw))
    summary = fly(args.scenario, seed=args.seed, duration_s=args.duration, realtime=args.realtime,
                  observers=observers, mavlink=args.mavlink, mcap_log=args.log_mcap, config=cfg,
                  land_after_s=args.land_after, control=control, mavlink_port=args.mavlink_port,
                  start_on_pad=args.from_pad, attitude=args.attitude)
    if args.json:
        print(json.dumps(summary, indent=2, default=_jsonable))
    else:
        print(format_summary(summary))
    return 0


def _jsonable(v):
    if hasattr(v, "tolist"):
        return v.tolist()
    return str(v)


def format_summary(s: dict) -> str:
    tr = s["tracking"]
    ld = s["landing"]
    lines = [f"fly {s['scenario']} (seed {s['seed']}{', MAVLink loopback' if s['mavlink'] else ''}): "
             f"{s['sim_s']:.1f} s simulated in {s['wall_s']:.1f} s ({s['realtime_factor']:.2f}x real time)"]
    for t_us, src, dst, why in s["transitions"]:
        lines.append(f"  {src:>9} -> {dst:<9} {why}")
    lines.append(f"final state: {s['final_state']}; valid pose in {100 * s['valid_pose_fraction']:.1f} % of windows")
    if tr["samples"]:
        lines.append(f"tracking RMSE: {tr['rmse_pos_m']:.3f} m position, {tr['rmse_yaw_deg']:.2f} deg yaw "
                     f"({tr['samples']} windows; paper 0.125 m / 0.916 deg)")
    if ld["touchdown"]:
        lines.append(f"touchdown error: {ld['touchdown_error_m'] * 100:.1f} cm from the pad centre"
                     + (f", {ld['time_to_land_s']:.1f} s after the landing request" if "time_to_land_s" in ld else ""))
    if "attitude_samples" in s:
        src = "MAVLink ATTITUDE" if s.get("attitude") == "mavlink" else "simulated VIO"
        extra = ""
        if "mavlink_attitude_received" in s:
            extra = (f"; {s['mavlink_attitude_received']} received, "
                     f"{s['mavlink_attitude_rejected']} ignored as malformed")
        lines.append(f"attitude input ({src}): fused in {s['attitude_samples']} windows{extra}")
    lines.append(f"commands: {s['n_nan_commands']} NaN, {s['n_out_of_limit_commands']} out of limits; "
                 f"{s['track_losses']} track losses, hover within {s['hover_latency_windows_max']} window(s)")
    return "\n".join(lines)
