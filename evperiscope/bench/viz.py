"""``evperiscope bench viz``: what the Rerun recording costs.

Measured in one run, on the same windows:

1. the pipeline alone (``Runner`` over the recording, no observer);
2. the pipeline while logging everything at full rate (every window's decay
   image, mask, overlays, poses, covariance, series) into an ``.rrd``
   (target: at most 3x the pipeline alone);
3. a replay of the recording with logging at ``--image-every 10`` compared
   with the recording's own duration (target: at least 2x faster than real time);
4. series logging, one ``rr.log`` per row vs buffered ``rr.send_columns``,
   and what the Rerun SDK costs per call for an image and a 2D overlay;
5. where the image cost goes: the decay capture on the run loop's thread (a copy of the
   state vs the uint8 image at once), the mask (dense vs its box),
   the JPEG of the decay image, the 1-bit PNG of the mask (per logged window);
6. the event reader alone (MCAP, the recording's events in Mev/s, with and
   without its background thread), its ``info()`` scan (every event counted:
   ``evperiscope info``) and ``quick_info()`` (the summary: what ``Runner.run()``
   and ``evperiscope run`` read before the first window);
7. map logging (``--map-frames``): depth frames of the ``orchard`` scene
   integrated into a voxel map alone vs with the map layer logging the changed
   tiles, the UAV pose and the depth image into an ``.rrd``.

The recording is simulated (``Simulator.run_to_mcap``) into a temporary
folder and replayed through the MCAP reader, like a real bag; when the
simulator is unavailable the bench falls back to seeded synthetic events in
memory and says so in the report.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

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


def _source_factory(args, tmp: Path, notes: list[str]):
    """A callable returning a fresh EventSource, its ground truth, and a label."""
    from ..camera import default_camera
    from ..viz.synthetic import ArraySource, synthetic_events

    if not args.synthetic:
        try:
            from ..io.base import open_source
            from ..runtime import read_ground_truth
            from ..sim.simulator import Simulator

            sim = Simulator.from_scenario(args.scenario, seed=args.seed, duration_s=args.duration)
            path = tmp / f"{args.scenario}.mcap"
            t0 = time.perf_counter()
            sim.run_to_mcap(path, duration_s=args.duration, progress=False)
            notes.append(f"simulated {args.scenario} ({args.duration:g} s, seed {args.seed}) in "
                         f"{time.perf_counter() - t0:.1f} s; replayed from {path.name} through the MCAP reader")
            gt = read_ground_truth(path)
            cam = sim.camera

            def make():
                return open_source(path)
            make.path = path
            return make, gt, cam, f"simulated {args.scenario}"
        except Exception as exc:  # noqa: BLE001 - the bench must survive a missing / broken simulator
            notes.append(f"simulator unavailable ({type(exc).__name__}: {exc}); "
                         "using synthetic propeller events in memory instead")
    cam = default_camera()
    ev, gt = synthetic_events(args.duration, cam, seed=args.seed)
    return (lambda: ArraySource(ev, cam)), gt, cam, "synthetic events"


def _timed_run(make_source, cam, gt, observers, t_end_us=None) -> tuple[float, dict]:
    """(wall s, summary) of one Runner pass; the summary gains ``cpu_s`` (every thread of the process) and
    ``loop_cpu_s`` (the run loop's own thread)."""
    from ..config import Config
    from ..pipeline import Pipeline
    from ..runtime import Runner

    runner = Runner(make_source(), Pipeline(Config(), cam), observers, ground_truth=gt, t_end_us=t_end_us)
    t0, c0, l0 = time.perf_counter(), time.process_time(), time.thread_time()
    summ = runner.run()
    summ["cpu_s"], summ["loop_cpu_s"] = time.process_time() - c0, time.thread_time() - l0
    return time.perf_counter() - t0, summ


def _reader_rates(path: Path, repeats: int = 2) -> dict:
    """Mev/s (wall and CPU) of the MCAP reader alone over ``path``, with and without its thread; info() and
    quick_info() (each on a freshly opened source, after the reads above: kernels loaded)."""
    from ..io.base import open_source

    out: dict = {}
    for label, kw in (("thread", {}), ("no thread", {"prefetch": False})):
        best_w = best_c = float("inf")
        n = 0
        for _ in range(repeats):
            src = open_source(path, **kw)
            t0, c0 = time.perf_counter(), time.process_time()
            with src:
                n = sum(c.shape[0] for c in src.chunks())
            best_w = min(best_w, time.perf_counter() - t0)
            best_c = min(best_c, time.process_time() - c0)
        out[label] = {"events": n, "wall_s": best_w, "cpu_s": best_c}
    for key in ("info", "quick_info"):
        src = open_source(path)
        with src:
            t0, c0 = time.perf_counter(), time.process_time()
            getattr(src, key)()
            out[key] = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    return out


def _image_costs(make_source, cam, n_max: int = 120) -> dict:
    """ms per logged window of the image path's steps, over the recording's first windows (the run loop's
    steps in its own thread's CPU time: the reader thread does not count)."""
    from ..config import Config
    from ..events import iter_windows
    from ..pipeline import Pipeline
    from ..viz.imaging import DecayJpeg, decay_source, encode_mask, mask_source

    pl = Pipeline(Config(), cam)
    items, snap_s, scaled_s, box_s, dense_s = [], [], [], [], []
    tt = time.thread_time
    with make_source() as src:
        for win in iter_windows(src.chunks(), pl.config.perception.window_us):
            r = pl.step(win)
            # odd windows: the bridge's way (the uint8 image at once, capture(scaled=True)); even ones: a copy
            # of the state (what other viewers take); each the first read of the state after the step
            scaled = bool(len(items) % 2)
            t0 = tt()
            d = decay_source(r, scaled=scaled)
            t1 = tt()
            (scaled_s if scaled else snap_s).append(t1 - t0)
            t0 = tt()
            box = mask_source(r)  # the mask's box before the dense mask exists (the bridge's way)
            png_box = encode_mask(box) if box is not None else None
            t1 = tt()
            m = getattr(r, "mask", None)
            png_dense = encode_mask(m) if m is not None else None
            t2 = tt()
            if box is not None and m is not None and not isinstance(box, np.ndarray):
                box_s.append(t1 - t0)
                dense_s.append(t2 - t1)
                if png_box != png_dense:
                    raise RuntimeError("bench viz: the mask box's PNG differs from the dense mask's")
            items.append((d, None if m is None else np.array(m)))
            if len(items) >= n_max:
                break
    n = max(len(items), 1)

    def med(v):
        return 1e3 * float(np.median(v)) if v else float("nan")

    out = {"windows": len(items), "snapshot_ms": med(snap_s), "scaled_capture_ms": med(scaled_s),
           "mask_box_ms": med(box_s), "mask_dense_ms": med(dense_s)}
    for key, colormap in (("jpeg", True), ("grey_jpeg", False)):  # the u8 scaling is included in both
        jpeg = DecayJpeg(colormap=colormap)
        t0 = time.process_time()
        sizes = [len(jpeg.encode(d) or b"") for d, _ in items]
        out[f"{key}_ms"] = 1e3 * (time.process_time() - t0) / n
        out[f"{key}_kb"] = float(np.mean(sizes)) / 1e3 if sizes else 0.0
    t1 = time.process_time()
    masks = [len(encode_mask(m)) for _, m in items if m is not None]
    t2 = time.process_time()
    out.update({"mask_ms": 1e3 * (t2 - t1) / max(len(masks), 1),
                "mask_kb": float(np.mean(masks)) / 1e3 if masks else 0.0})
    return out


def _map_logging(n_frames: int, tmp: Path) -> dict:
    """Map frames/s: depth integration alone vs integration + tile update + MapLayer logging to an .rrd."""
    from types import SimpleNamespace

    from ..geometry import make_T
    from ..mapping.occupancy import MapConfig, VoxelMap
    from ..sim.world import World
    from ..sim.world_sensors import uav_depth_sensor
    from ..viz.map_logger import tile_update
    from ..viz.rerun_bridge import RerunObserver

    world = World.scene("orchard")
    sensor = uav_depth_sensor(seed=0)
    frames = []
    for i in range(n_frames + 1):
        T_w_uav = make_T(np.eye(3), (-2.0 + 0.08 * i, 0.05 * np.sin(i), 1.85))  # 0.8 m/s at 10 Hz
        d, T_w_cam = sensor.render(world, T_w_uav)
        frames.append((d, T_w_cam, T_w_uav))

    def fresh():
        return VoxelMap.around(world.bounds, (-0.3, 5.5), MapConfig(max_range_m=8.0))

    warm = fresh()
    warm.integrate_depth(frames[0][0], sensor.cam, frames[0][1])  # compile / warm up, not timed
    tile_update(warm, None)
    res = {}
    for label in ("integration alone", "+ map layer logging"):
        vmap = fresh()
        obs = RerunObserver(tmp / "map.rrd", image_every=1) if label != "integration alone" else None
        tiles = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for i, (d, T_w_cam, T_w_uav) in enumerate(frames[1:]):
            st = vmap.integrate_depth(d, sensor.cam, T_w_cam)
            if obs is not None:
                upd = tile_update(vmap, st)
                tiles += len(upd["tiles"]) if upd else 0
                extra = {"T_world_uav": T_w_uav, "depth": SimpleNamespace(image=d, cam=sensor.cam, T_world_cam=T_w_cam)}
                if upd:
                    extra["map_tiles"] = upd
                obs.log_extra(100_000 * (i + 1), extra, window=20 * (i + 1))  # 10 Hz on the 5 ms window clock
        if obs is not None:
            obs.close()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        res[label] = {"fps_wall": n_frames / wall, "fps_cpu": n_frames / cpu, "ms_wall": 1e3 * wall / n_frames,
                      "tiles_per_frame": tiles / n_frames if obs is not None else 0.0,
                      "rrd_mb": (tmp / "map.rrd").stat().st_size / 1e6 if obs is not None else 0.0}
    return res


def run(args):
    from ..report import Report

    rep = Report("evperiscope bench viz: Rerun logging cost")
    notes = rep.notes
    with tempfile.TemporaryDirectory(prefix="evp-bench-viz-") as d:
        tmp = Path(d)
        make_source, gt, cam, label = _source_factory(args, tmp, notes)
        try:
            from ..viz.rerun_bridge import RerunObserver
            from .rerun_logging import measure_image_logging, measure_series_logging
        except ImportError as exc:
            notes.append(f"rerun is not importable ({exc}); nothing to measure")
            return rep
        # warm-up (numba kernels, caches), not timed
        with make_source() as s:
            info = s.quick_info()
        t_start = info.t_start_us
        duration_s = info.duration_s
        _timed_run(make_source, cam, gt, [], t_end_us=(t_start + 100_000) if t_start is not None else None)

        full_rrd = tmp / "full.rrd"
        dec_rrd = tmp / "decimated.rrd"
        runs: dict[str, list] = {"base": [], "full": [], "dec": []}
        for _ in range(max(1, int(args.repeats))):  # interleaved, best of --repeats
            runs["base"].append(_timed_run(make_source, cam, gt, []))
            full_obs = RerunObserver(full_rrd, image_every=1)
            runs["full"].append(_timed_run(make_source, cam, gt, [full_obs]))
            dec_obs = RerunObserver(dec_rrd, image_every=args.image_every)
            runs["dec"].append(_timed_run(make_source, cam, gt, [dec_obs]))
        best = {k: min(v, key=lambda r: r[0]) for k, v in runs.items()}
        (base_s, summ), (full_s, full_summ), (dec_s, dec_summ) = best["base"], best["full"], best["dec"]
        n = max(summ["windows"], 1)
        rec_s = duration_s if duration_s > 0 else n * 0.005

        ratio = full_s / base_s if base_s > 0 else float("nan")
        rt_factor = rec_s / dec_s if dec_s > 0 else float("nan")
        t = rep.table(f"{label}: {n} windows of 5 ms ({summ['events'] / max(rec_s, 1e-9) / 1e6:.1f} Mev/s), "
                      f"recording {rec_s:.2f} s",
                      ["run", "wall s", "ms / window", "vs pipeline", "x real time", "rrd MB", "target", "ok"])
        t.add("pipeline alone", base_s, 1e3 * base_s / n, 1.0, rec_s / base_s, "-", "-", "-")
        t.add("+ Rerun, everything at full rate (grey decay JPEG)", full_s, 1e3 * full_s / n, ratio, rec_s / full_s,
              full_rrd.stat().st_size / 1e6, "<= 3x pipeline", bool(ratio <= 3.0))
        t.add(f"+ Rerun, --image-every {args.image_every} (inferno)", dec_s, 1e3 * dec_s / n, dec_s / base_s, rt_factor,
              dec_rrd.stat().st_size / 1e6, ">= 2x real time", bool(rt_factor >= 2.0))
        import os

        n_cpu = os.cpu_count() or 1
        tc = rep.table(f"CPU time of the same runs ({n_cpu} cores): what an idle machine could reach",
                       ["run", "CPU ms / window (all threads)", "run loop thread", "idle estimate x real time"])
        idle = {}
        for key, label_, sm in (("base", "pipeline alone", summ), ("full", "+ everything at full rate", full_summ),
                                ("dec", f"+ --image-every {args.image_every}", dec_summ)):
            bound = max(sm["loop_cpu_s"], sm["cpu_s"] / n_cpu)  # the run loop's thread, or every core busy
            idle[key] = rec_s / bound if bound > 0 else float("nan")
            tc.add(label_, 1e3 * sm["cpu_s"] / n, 1e3 * sm["loop_cpu_s"] / n, idle[key])
        notes.append("idle estimate: recording length / max(run-loop thread CPU, all-thread CPU / cores), an upper "
                     "bound on an idle machine (it ignores the GIL and memory bandwidth); full rate vs pipeline by "
                     f"the same estimate: {idle['base'] / idle['full']:.2f}x")
        rep.data.update({"cpu_ms_per_window": {k: 1e3 * v[1]["cpu_s"] / n for k, v in best.items()},
                         "loop_cpu_ms_per_window": {k: 1e3 * v[1]["loop_cpu_s"] / n for k, v in best.items()},
                         "idle_estimate_x_realtime": idle})
        t2 = rep.table("Rerun SDK cost (this machine), per row", ["what", "us / row", "speed-up"])
        m = measure_series_logging(2000)
        t2.add("scalar series: rr.log per row (set_time + log)", m["log_us"], 1.0)
        t2.add("scalar series: rr.send_columns, one batch", m["columns_us"], m["log_us"] / m["columns_us"])
        mi = measure_image_logging(300)
        t2.add("16 kB JPEG: rr.log per image", mi["image_log_us"], 1.0)
        t2.add("16 kB JPEG: rr.send_columns, one batch", mi["image_columns_us"],
               mi["image_log_us"] / mi["image_columns_us"])
        t2.add("4 points 2D: rr.log per row", mi["points_log_us"], 1.0)
        t2.add("4 points 2D: rr.send_columns, one batch", mi["points_columns_us"],
               mi["points_log_us"] / mi["points_columns_us"])
        notes.append("the bridge buffers series, transforms, the covariance ellipsoid, the images and their 2D "
                     "overlays (styles logged once, static) and sends them with rr.send_columns every 400 windows "
                     "(when streaming to a viewer: series every 20 windows, images within 0.1 s)")
        ic = _image_costs(make_source, cam)
        t3 = rep.table(f"image path, CPU per logged window ({ic['windows']} windows)", ["step", "thread", "ms", "kB"])
        t3.add("decay capture: a copy of the state (even windows, median)", "run loop",
               ic["snapshot_ms"], "-")
        t3.add("decay capture: its uint8 image at once (the bridge; odd windows, median)", "run loop",
               ic["scaled_capture_ms"], "-")
        t3.add("mask: dense mask built + 1-bit PNG (median)", "run loop + worker", ic["mask_dense_ms"], "-")
        t3.add("mask: foreground box copied + same PNG (the bridge; median)", "run loop + worker",
               ic["mask_box_ms"], "-")
        t3.add("decay image: inferno colormap + JPEG q75 (decimated runs)", "image worker", ic["jpeg_ms"],
               ic["jpeg_kb"])
        t3.add("decay image: grey JPEG q75 (full rate)", "image worker", ic["grey_jpeg_ms"], ic["grey_jpeg_kb"])
        t3.add("mask: 1-bit PNG", "image worker", ic["mask_ms"], ic["mask_kb"])
        rd = _reader_rates(path) if (path := getattr(make_source, "path", None)) is not None else None
        if rd is not None:
            n_ev = rd["thread"]["events"]
            t4 = rep.table(f"event reader alone: {path.suffix} file, {n_ev} events", ["reader", "wall s", "Mev/s wall",
                                                                                     "Mev/s CPU"])
            for k in ("thread", "no thread"):
                t4.add(f"McapEventSource ({k})", rd[k]["wall_s"], n_ev / rd[k]["wall_s"] / 1e6,
                       n_ev / rd[k]["cpu_s"] / 1e6)
            t4.add("info(): every event counted (evperiscope info)", rd["info"]["wall_s"],
                   n_ev / rd["info"]["wall_s"] / 1e6, n_ev / rd["info"]["cpu_s"] / 1e6)
            t4.add("quick_info(): the MCAP summary (Runner, evperiscope run)", rd["quick_info"]["wall_s"], "-", "-")
            rep.data["reader"] = {k: {**v, "mev_s_wall": n_ev / v["wall_s"] / 1e6,
                                      "mev_s_cpu": n_ev / max(v["cpu_s"], 1e-9) / 1e6} for k, v in rd.items()}
            notes.append("Runner.run() reads source.quick_info() before the first window (the MCAP summary and its "
                         "first / last event chunks, no scan): the replay figures above include it, as "
                         "`evperiscope run` does; the full info() scan is only `evperiscope info`'s")
        if args.map_frames > 0:
            mp = _map_logging(int(args.map_frames), tmp)
            a, b = mp["integration alone"], mp["+ map layer logging"]
            t5 = rep.table(f"map logging: {args.map_frames} orchard depth frames 640x360 into 0.1 m voxels, "
                           "changed 2 m tiles + UAV pose + half-size depth image every 5th frame",
                           ["run", "frames/s wall", "frames/s CPU", "ms / frame", "tiles / frame", "rrd MB"])
            t5.add("integration alone", a["fps_wall"], a["fps_cpu"], a["ms_wall"], "-", "-")
            t5.add("+ map layer logging", b["fps_wall"], b["fps_cpu"], b["ms_wall"], b["tiles_per_frame"], b["rrd_mb"])
            rep.data["map_logging"] = mp
            rep.data["map_logging_ms_per_frame"] = b["ms_wall"] - a["ms_wall"]
        rep.data["image_costs"] = ic
        notes.append(f"full-rate run: {full_obs.viz_ms_total / n:.2f} ms / window of logging on the run loop's "
                     "thread (series buffering, text, waiting for the image worker, which builds, encodes and "
                     "logs the JPEG decay image, 1-bit PNG mask and 2D overlays)")
        base_rt = rec_s / base_s if base_s > 0 else float("nan")
        if not rt_factor >= 2.0:
            import os

            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
            notes.append(f"replay target missed: the pipeline alone replays at {base_rt:.2f}x real time here "
                         f"(load average {load:.1f} on {os.cpu_count()} cores), so no logging setting can reach 2x; "
                         f"logging at --image-every {args.image_every} adds "
                         f"{1e3 * (dec_s - base_s) / n:+.2f} ms / window to it")
        rep.data.update({"pipeline_x_realtime": base_rt, "windows": n, "recording_s": rec_s, "pipeline_s": base_s, "full_rate_s": full_s,
                         "decimated_s": dec_s, "image_every": args.image_every, "full_vs_pipeline": ratio,
                         "decimated_x_realtime": rt_factor, "full_ok": bool(ratio <= 3.0),
                         "decimated_ok": bool(rt_factor >= 2.0), "source": label,
                         "series_log_us": m["log_us"], "series_columns_us": m["columns_us"],
                         "rrd_full_mb": full_rrd.stat().st_size / 1e6, "rrd_decimated_mb": dec_rrd.stat().st_size / 1e6})
    return rep
