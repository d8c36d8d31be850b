"""Seeded batches of ``eval navigation`` runs (worker processes, a resumable JSONL file) and their report.

One run is :func:`~evperiscope.eval.navigation.run_closed_loop` (the full closed loop) or
:func:`~evperiscope.eval.navigation.run_once` (the UAV MODEL path); :func:`run_many` runs seeds,
:func:`report` tabulates success, path, time and tracking RMSE.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..report import Report
from .navigation import run_closed_loop, run_once


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def _run_key(r: dict) -> tuple:
    cl = r.get("mode") == "closed-loop"
    gains = r.get("gains", "field") if cl else None  # a record without gains flew the field gains
    loc = r.get("localization", "periscope") if cl else None  # without localization: the periscope pose
    return (r.get("mode"), r.get("relpose"), r.get("seed"), r.get("duration_s"), r.get("feedforward", True), gains,
            loc)


def _load_jsonl(path) -> dict:
    """Runs already in a per-run JSONL file, by (mode, relpose, seed, duration, feed-forward, gains); unreadable
    lines are skipped."""
    import json
    from pathlib import Path

    out = {}
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue  # a line cut by an interrupted run
        if isinstance(r, dict) and "seed" in r:
            out[_run_key(r)] = r
    return out


def _end_line(path) -> None:
    """Terminate a last line cut by an interrupted run, so the next append starts a line of its own."""
    from pathlib import Path

    p = Path(path)
    if p.exists() and p.stat().st_size:
        with open(p, "rb+") as f:
            f.seek(-1, 2)
            if f.read(1) != b"\n":
                f.write(b"\n")


def _closed_loop_job(kw: dict) -> dict:
    """Worker-process entry (top level, picklable): one closed-loop run."""
    return _jsonable(run_closed_loop(**kw))


def _uav_model_job(kw: dict) -> dict:
    r = run_once(kw["seed"], kw["relpose"], kw["depth_rate_hz"], kw["timeout_s"])
    r.update(mode="uav-model", relpose=kw["relpose"], duration_s=kw["timeout_s"], feedforward=True)
    return _jsonable(r)


def run_many(seeds, mode: str = "closed-loop", relpose: str = "estimated", duration_s: float = 75.0,
             depth_rate_hz: float = 5.0, jobs: int = 1, jsonl: str | None = None, rrd: str | None = None,
             progress=None, feedforward: bool = True, gains: str = "gust", localization: str = "fused") -> list[dict]:
    """Run seeds (closed loop or UAV model) in ``jobs`` worker processes; results in seed order.

    ``jsonl``: every finished run is appended there as one JSON line; runs already in the file with the same
    mode, relpose, seed, duration, feed-forward, gains and localization are read back instead of re-run (resume).
    ``rrd`` records the first seed (a fresh run even when the file has it). ``progress(run_dict)`` is called
    as each run finishes.
    """
    import json

    if mode not in ("closed-loop", "uav-model"):
        raise InputError(f"unknown navigation mode {mode!r}")
    seeds = [int(s) for s in seeds]
    done = _load_jsonl(jsonl) if jsonl else {}
    if jsonl:
        _end_line(jsonl)
    results: dict[int, dict] = {}
    todo = []
    for i, s in enumerate(seeds):
        cl = mode == "closed-loop"
        key = (mode, relpose, s, duration_s, bool(feedforward) if cl else True, gains if cl else None,
               localization if cl else None)
        if key in done and not (rrd and i == 0):
            results[s] = done[key] | {"resumed": True}
            continue
        if mode == "closed-loop":
            todo.append((s, _closed_loop_job, {"seed": s, "duration_s": duration_s, "relpose": relpose,
                                               "depth_rate_hz": depth_rate_hz, "feedforward": feedforward,
                                               "gains": gains, "localization": localization,
                                               "rrd": rrd if i == 0 else None}))
        else:
            todo.append((s, _uav_model_job, {"seed": s, "relpose": relpose, "depth_rate_hz": depth_rate_hz,
                                             "timeout_s": duration_s}))

    def finish(s, r):
        results[s] = r
        if jsonl:
            with open(jsonl, "a") as f:
                f.write(json.dumps(r) + "\n")
        if progress is not None:
            progress(r)

    if jobs <= 1 or len(todo) <= 1:
        for s, fn, kw in todo:
            finish(s, fn(kw))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=int(jobs), mp_context=mp.get_context("spawn")) as ex:
            futs = {ex.submit(fn, kw): s for s, fn, kw in todo}
            for f in as_completed(futs):
                finish(futs[f], f.result())
    return [results[s] for s in seeds]


def _nanmean(v):
    v = np.array([np.nan if x is None else x for x in v], dtype=float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def _pooled_rmse(runs, key):
    """RMSE over all runs' samples (each run's RMSE weighted by its sample count)."""
    num = den = 0.0
    for r in runs:
        v, n = r.get(key), r.get("tracking_samples") or 0
        if v is not None and np.isfinite(v) and n:
            num += v * v * n
            den += n
    return float(np.sqrt(num / den)) if den else float("nan")


def _fmt(v):
    return float("nan") if v is None else v


def _closed_loop_report(runs, jsonl: str | None) -> Report:
    rep = Report(f"evperiscope eval navigation: {len(runs)} seeded foliage runs, full closed loop "
                 f"(relpose {runs[0]['relpose'] if runs else '?'}, UGV feed-forward "
                 f"{'on' if (runs[0].get('feedforward', True) if runs else True) else 'off'}, UAV gains "
                 f"{runs[0].get('gains', 'field') if runs else '?'}, UGV localization "
                 f"{runs[0].get('localization', 'periscope') if runs else '?'})")
    t = rep.table("Runs (event simulator + pipeline + mission/PID at 200 Hz + map/A*/primitives/tracker)",
                  ["seed", "success", "final_err_m", "est_err_at_goal_m", "path_m", "nav_time_s", "uav_pos_rmse_m",
                   "uav_yaw_rmse_deg", "uav_mean_x_m", "wind_mph", "cpu_s", "realtime_factor"])
    for r in runs:
        t.add(r["seed"], "yes" if r["success"] else ("COLLISION " + str(r.get("collision")) if r["collided"] else
                                                     ("no" if r.get("reached") else "timeout")),
              _fmt(r["final_error_m"]), _fmt(r.get("est_error_at_goal_m")), _fmt(r["path_length_m"]),
              _fmt(r["nav_time_s"]),
              _fmt(r["uav_tracking_rmse_m"]), _fmt(r["uav_yaw_rmse_deg"]),
              _fmt((r.get("uav_tracking_mean_xyz_m") or [None])[0]), _fmt(r.get("wind_mph")), _fmt(r.get("cpu_s")),
              _fmt(r.get("realtime_factor")))
    ok = [r for r in runs if r["success"]]
    rate = len(ok) / len(runs) if runs else float("nan")
    s = rep.table("Summary", ["success_rate", "collisions", "mean_path_m", "mean_nav_time_s", "uav_pos_rmse_m",
                              "uav_yaw_rmse_deg", "ugv_track_rmse_m"])
    s.add(rate, sum(bool(r["collided"]) for r in runs), _nanmean([r["path_length_m"] for r in ok]),
          _nanmean([r["nav_time_s"] for r in ok]), _pooled_rmse(runs, "uav_tracking_rmse_m"),
          _pooled_rmse(runs, "uav_yaw_rmse_deg"), _pooled_rmse(runs, "ugv_tracking_rmse_m"))
    rep.notes.append(f"success {len(ok)}/{len(runs)} (target >= 95 %: true UGV within 0.3 m of the waypoint, no "
                     "collision); UAV tracking RMSE = truth T_cam_body vs the mission target while the UGV navigates "
                     "(3 s after the first UGV command, when tracking has settled, to the goal), pooled over runs; "
                     "paper 0.125 m / 0.916 deg")
    n_res = sum(bool(r.get("resumed")) for r in runs)
    if n_res:
        rep.notes.append(f"{n_res} run(s) read back from {jsonl} (resume)")
    rep.data = {"mode": "closed-loop", "runs": runs, "success_rate": rate, "target_success_rate": 0.95}
    return rep


def report(n_runs: int = 20, seed: int = 0, relpose: str | None = None, depth_rate_hz: float = 5.0,
           timeout_s: float | None = None, jobs: int = 1, jsonl: str | None = None, gains: str = "gust",
           localization: str = "fused", feedforward: bool = True, uav_model: bool = False,
           rrd: str | None = None) -> Report:
    """``n_runs`` seeded runs from ``seed`` (closed loop, or the ``uav_model`` MODEL path) and their summary.

    ``relpose`` defaults to estimated in the closed loop and fixed with ``uav_model``; ``timeout_s`` (simulated
    time of one run) to 60 s; ``jsonl`` keeps one line per finished run and resumes from it.
    """
    import sys

    model = bool(uav_model)
    relpose = relpose or ("fixed" if model else "estimated")
    timeout = timeout_s if timeout_s is not None else 60.0
    seeds = [seed + i for i in range(n_runs)]
    if not model:
        def progress(r):
            print(f"eval navigation: seed {r['seed']}: {'success' if r['success'] else 'FAIL'} final "
                  f"{_fmt(r['final_error_m']):.2f} m, nav {_fmt(r['nav_time_s']):.1f} s, tracking "
                  f"{_fmt(r['uav_tracking_rmse_m']):.3f} m / {_fmt(r['uav_yaw_rmse_deg']):.2f} deg, "
                  f"cpu {_fmt(r.get('cpu_s')):.0f} s", file=sys.stderr, flush=True)

        runs = run_many(seeds, "closed-loop", relpose, timeout, depth_rate_hz, jobs=jobs, jsonl=jsonl,
                        rrd=rrd, progress=progress, feedforward=feedforward, gains=gains,
                        localization=localization)
        return _closed_loop_report(runs, jsonl)
    if rrd:
        runs = []
        from ..viz.map_logger import MapFeed  # viz only when asked
        from ..viz.rerun_bridge import RerunObserver

        feed = MapFeed(RerunObserver(rrd, image_every=10), name=f"navigation foliage (seed {seed})")
        try:
            r = run_once(seed, relpose, depth_rate_hz, timeout, observer=feed.observer)
        finally:
            feed.close()
        runs.append(_jsonable(r | {"mode": "uav-model", "relpose": relpose, "duration_s": timeout,
                                   "feedforward": True}))
        runs += run_many(seeds[1:], "uav-model", relpose, timeout, depth_rate_hz, jobs=jobs,
                         jsonl=jsonl)
    else:
        runs = run_many(seeds, "uav-model", relpose, timeout, depth_rate_hz, jobs=jobs, jsonl=jsonl)
    runs = [{k: _fmt(v) for k, v in r.items()} for r in runs]
    rep = Report(f"evperiscope eval navigation --uav-model: {n_runs} seeded foliage runs, UAV MODEL "
                 f"(relpose {relpose})")
    t = rep.table("Runs", ["seed", "success", "final_err_m", "path_m", "time_s", "ugv_track_rmse_m",
                           "uav_pos_rmse_m", "uav_yaw_rmse_deg", "wind_mph"])
    for r in runs:
        t.add(r["seed"], "yes" if r["success"] else ("COLLISION" if r["collided"] else "no"), r["final_error_m"],
              r["path_length_m"], r["time_s"], r["ugv_tracking_rmse_m"], r["uav_tracking_rmse_m"],
              r["uav_yaw_rmse_deg"], r["wind_mph"])
    ok = [r for r in runs if r["success"]]
    rate = len(ok) / len(runs) if runs else float("nan")
    s = rep.table("Summary", ["success_rate", "collisions", "mean_path_m", "mean_time_s", "ugv_track_rmse_m",
                              "uav_pos_rmse_m", "uav_yaw_rmse_deg"])
    s.add(rate, sum(r["collided"] for r in runs), float(np.mean([r["path_length_m"] for r in ok])) if ok else float("nan"),
          float(np.mean([r["time_s"] for r in ok])) if ok else float("nan"),
          float(np.sqrt(np.nanmean([r["ugv_tracking_rmse_m"] ** 2 for r in runs]))),
          float(np.sqrt(np.mean([r["uav_tracking_rmse_m"] ** 2 for r in runs]))),
          float(np.sqrt(np.mean([r["uav_yaw_rmse_deg"] ** 2 for r in runs]))))
    rep.notes.append(f"success {len(ok)}/{len(runs)} (target >= 95 %); paper tracking RMSE 0.125 m / 0.916 deg")
    rep.notes.append("MODEL path (--uav-model): the UAV's motion about the setpoint is a wind/tracking-error model "
                     "with Table-I-sized estimate noise, not the event pipeline + controller closed loop; "
                     "uav_*_rmse are that model's errors")
    rep.data = {"mode": "uav-model", "runs": runs, "success_rate": rate, "target_success_rate": 0.95}
    return rep
