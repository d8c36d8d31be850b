"""``evperiscope eval control``: closed-loop tracking in 10-15 mph wind and seeded takeoff-track-land runs.

Protocol:

1. **Tracking**: the ``wind`` scenario (UAV held 1.5 m above the ground robot's
   camera) flown closed loop; after the track is handed over and ``settle_s``
   has passed, ``--duration`` seconds (default 60) of tracking are scored:
   RMSE of the true ``T_cam_body`` position against the target
   (0, 0, 1.5 m) and of its yaw against the target yaw, one row per gain
   preset (``field`` = the original gains, ``wind`` = tuned, ``gust`` = with
   the disturbance observer) and mean wind
   speed (default 4.5, 5.6 and 6.7 m/s = 10, 12.5 and 15 mph), beside the
   paper's 0.125 m / 0.916 deg (and the targets 0.06 m / 0.5 deg).
2. **Landing**: ``--runs`` (default 100) seeds of the ``takeoff-land``
   scenario's conditions (stationary ground robot, its own 1.5 m/s wind with
   turbulence; ``--landing-wind`` to change it) with the UAV starting landed
   on the docking pad over the camera (``closed_loop.place_on_pad``): take off
   -> acquire -> track (``--track-s`` s) -> land on the pad. Success = touchdown within the
   14 cm docking ring's capture: horizontal error of the UAV body origin from
   the pad centre (the camera axis) under 0.07 m at touchdown. Reported:
   success rate, touchdown error median / p90 / max and a histogram, time from
   the landing request to touchdown.
3. Over every run: commands that were NaN or outside the limits (target 0)
   and the worst hover latency after a track loss (target <= 1 window).

``--quick`` runs 10 landings and 20 s of tracking at 5.6 m/s with the gust gains.

Running it: ``--jobs N`` flies runs in N worker processes; ``--results
FILE.jsonl`` appends one JSON line per finished run (its protocol, seed and
numbers), and ``--resume`` skips the runs of the same protocol already in
that file and reports over all of them (an interrupted or split run is
continued / merged). Progress (run k/N, result, ETA) goes to stderr. Event
rendering stops at PX4's land command (``fly(render_after_land=False)``: the
vehicle lands on its own, only the dynamics decide the touchdown);
``--skip-takeoff-render`` also leaves PX4's own climb unrendered (the pipeline
then acquires from cold at the takeoff altitude).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from ..report import Report

PAPER_POS_M, PAPER_YAW_DEG = 0.125, 0.916
TARGET_POS_M, TARGET_YAW_DEG = 0.06, 0.5
CAPTURE_M = 0.07
MPH = 0.44704


@dataclass(frozen=True)
class ControlProtocol:
    """The options of one ``eval control`` protocol (the command line's flags, same names and defaults)."""

    runs: int = 100
    duration: float = 60.0
    winds: str = "4.5,5.6,6.7"
    track_s: float = 4.0
    seed: int = 0
    scenario: str = "wind"
    landing_scenario: str = "takeoff-land"
    gains: str = "field,wind,gust"
    landing_gains: str = "wind"
    landing_wind: float | None = None
    part: str = "all"
    quick: bool = False
    mavlink: bool = False
    jobs: int = 1
    results: str | None = None
    resume: bool = False
    report_only: bool = False
    skip_takeoff_render: bool = False


def _config(gains: str):
    import dataclasses

    from ..config import Config
    from ..control.controller import with_gains

    cfg = Config()
    return dataclasses.replace(cfg, control=with_gains(cfg.control, gains))


def _common(s: dict) -> dict:
    return {"n_nan_commands": int(s["n_nan_commands"]), "n_out_of_limit_commands": int(s["n_out_of_limit_commands"]),
            "hover_latency_windows_max": int(s["hover_latency_windows_max"]), "track_losses": int(s["track_losses"]),
            "wall_s": float(s["wall_s"]), "final_state": s["final_state"]}


def _tracking_job(job: dict) -> dict:
    """One tracking run (a worker process may run it): the JSON record of its result."""
    from ..control.closed_loop import fly

    kw = {"wind_mps": float(job["wind_mps"])}
    s = fly(job["scenario"], seed=job["seed"], duration_s=job["duration_s"] + 40.0, mavlink=job["mavlink"],
            config=_config(job["gains"]), sim_kwargs=kw, stop_after_touchdown_s=0.5, score_s=job["duration_s"])
    tr = s["tracking"]
    return {**job, **_common(s), **tr, "scored_s": tr["samples"] * 0.005}


def _landing_job(job: dict) -> dict:
    """One takeoff-track-land run from the docking pad: the JSON record of its result."""
    from ..control.closed_loop import fly

    kw = {} if job["wind_mps"] is None else {"wind_mps": float(job["wind_mps"])}
    s = fly(job["scenario"], seed=job["seed"], duration_s=60.0, land_after_s=job["track_s"], mavlink=job["mavlink"],
            config=_config(job["gains"]), sim_kwargs=kw, stop_after_touchdown_s=0.5, start_on_pad=True,
            render_after_land=False, render_takeoff=not job["skip_takeoff_render"])
    ld = s["landing"]
    return {**job, **_common(s), "touchdown": bool(ld["touchdown"]),
            "error_m": ld.get("touchdown_error_m", float("nan")),
            "time_to_land_s": ld.get("time_to_land_s", float("nan")),
            "aborts": sum("abort" in tr[3] or "lost" in tr[3] for tr in s["transitions"])}


def _run_job(job: dict) -> dict:
    try:
        return (_tracking_job if job["kind"] == "tracking" else _landing_job)(job)
    except Exception as exc:  # a crashed run is reported as such, the batch goes on
        return {**job, "error": f"{type(exc).__name__}: {exc}"}


PROTOCOL_KEYS = ("kind", "scenario", "seed", "gains", "wind_mps", "duration_s", "track_s", "mavlink",
                 "skip_takeoff_render")


def _key(rec: dict) -> tuple:
    return tuple(json.dumps(rec.get(k)) for k in PROTOCOL_KEYS)


def _load_results(path) -> list[dict]:
    from pathlib import Path

    from ..errors import InputError

    p = Path(path)
    if not p.exists():
        return []
    lines = p.read_text(encoding="utf-8").splitlines()
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines):
                continue  # a last line cut short by an interrupted run
            raise InputError(f"{p}:{i}: not a JSON line") from None
    return out


def _execute(jobs: list[dict], n_jobs: int, sink) -> list[dict]:
    """Run ``jobs`` (in ``n_jobs`` processes), calling ``sink(record)`` as each finishes; progress on stderr."""
    done: list[dict] = []
    t0 = time.perf_counter()
    n = len(jobs)

    def report(rec: dict) -> None:
        done.append(rec)
        sink(rec)
        el = time.perf_counter() - t0
        eta = el / len(done) * (n - len(done))
        if "error" in rec:
            what = f"FAILED: {rec['error']}"
        elif rec["kind"] == "tracking":
            what = f"tracking {rec['gains']} {rec['wind_mps']:g} m/s: {rec['rmse_pos_m']:.3f} m, " \
                   f"{rec['rmse_yaw_deg']:.2f} deg"
        else:
            what = (f"landing seed {rec['seed']}: touchdown {100 * rec['error_m']:.1f} cm" if rec["touchdown"]
                    else f"landing seed {rec['seed']}: no touchdown ({rec['final_state']})")
        print(f"eval control: [{len(done)}/{n}] {what} ({rec.get('wall_s', float('nan')):.0f} s; "
              f"elapsed {el / 60:.1f} min, ETA {eta / 60:.1f} min)", file=sys.stderr, flush=True)

    if n_jobs <= 1 or len(jobs) <= 1:
        for job in jobs:
            report(_run_job(job))
        return done
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("spawn")) as ex:
        futs = [ex.submit(_run_job, j) for j in jobs]
        try:
            for f in as_completed(futs):
                report(f.result())
        except KeyboardInterrupt:
            for f in futs:
                f.cancel()
            raise
    return done


def report(opt: ControlProtocol = ControlProtocol()) -> Report:
    """Fly (or read back from ``opt.results``) the tracking and landing runs and tabulate them."""
    from ..control.controller import GAIN_PRESETS
    from ..errors import InputError

    runs = 10 if opt.quick else opt.runs
    dur = 20.0 if opt.quick else opt.duration
    try:
        winds = [5.6] if opt.quick else [float(w) for w in str(opt.winds).split(",") if w.strip()]
    except ValueError:
        raise InputError(f"--winds must be comma-separated numbers, got {opt.winds!r}") from None
    gains = ["gust"] if opt.quick else [g.strip() for g in str(opt.gains).split(",") if g.strip()]
    for g in gains + [opt.landing_gains]:
        if g not in GAIN_PRESETS:
            raise InputError(f"unknown gain preset {g!r}; choose from {', '.join(GAIN_PRESETS)}")
    part = opt.part
    if runs < 0 or not dur > 0 or (part != "landing" and not winds):
        raise InputError("--runs must be >= 0, --duration > 0 and --winds non-empty")
    n_jobs = int(opt.jobs)
    if n_jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {n_jobs}")
    results_path = opt.results
    resume = bool(opt.resume)
    report_only = bool(opt.report_only)
    if (resume or report_only) and not results_path:
        raise InputError("--resume / --report-only need --results FILE.jsonl")
    resume = resume or report_only
    skip_takeoff = bool(opt.skip_takeoff_render)

    jobs: list[dict] = []
    if part in ("all", "tracking"):
        for g in gains:
            for i, w in enumerate(winds):
                jobs.append({"kind": "tracking", "scenario": opt.scenario, "seed": opt.seed + i, "gains": g,
                             "wind_mps": float(w), "duration_s": float(dur), "track_s": None,
                             "mavlink": bool(opt.mavlink), "skip_takeoff_render": None})
    if part in ("all", "landing"):
        for k in range(runs):
            jobs.append({"kind": "landing", "scenario": opt.landing_scenario, "seed": opt.seed + 1000 + k,
                         "gains": opt.landing_gains,
                         "wind_mps": None if opt.landing_wind is None else float(opt.landing_wind),
                         "duration_s": None, "track_s": float(opt.track_s), "mavlink": bool(opt.mavlink),
                         "skip_takeoff_render": skip_takeoff})
    wanted = {_key(j): j for j in jobs}
    have: dict[tuple, dict] = {}
    if resume:
        for rec in _load_results(results_path):
            if "error" not in rec and _key(rec) in wanted:
                have[_key(rec)] = rec  # the last record of a run wins
    todo = [] if report_only else [j for j in jobs if _key(j) not in have]
    if resume:
        print(f"eval control: {len(have)} of {len(jobs)} runs taken from {results_path}, {len(todo)} to fly",
              file=sys.stderr, flush=True)

    fh = open(results_path, "a", encoding="utf-8") if results_path else None

    def sink(rec: dict) -> None:
        if fh is not None:
            fh.write(json.dumps(rec, default=float) + "\n")
            fh.flush()

    wall0 = time.perf_counter()
    try:
        fresh = _execute(todo, n_jobs, sink)
    finally:
        if fh is not None:
            fh.close()
    by_key = dict(have)
    failed = []
    for rec in fresh:
        if "error" in rec:
            failed.append(rec)
        else:
            by_key[_key(rec)] = rec
    recs = [by_key.get(_key(j)) for j in jobs]
    return _report(opt, dur, winds, gains, runs, jobs, recs, failed, time.perf_counter() - wall0, n_jobs,
                   len(have))


def _report(opt: ControlProtocol, dur, winds, gains, runs, jobs, recs, failed, wall, n_jobs, n_resumed) -> Report:
    rep = Report("evperiscope eval control: closed-loop tracking and landing")
    n_nan = n_bad = worst_hover = 0
    for r in recs:
        if r is not None:
            n_nan += r["n_nan_commands"]
            n_bad += r["n_out_of_limit_commands"]
            worst_hover = max(worst_hover, r["hover_latency_windows_max"])
    tracking = [r for j, r in zip(jobs, recs) if j["kind"] == "tracking" and r is not None]
    if any(j["kind"] == "tracking" for j in jobs):
        t = rep.table(f"Tracking 1.5 m above the camera, {dur:g} s scored per wind (truth vs target)",
                      ["gains", "wind (m/s)", "wind (mph)", "pos RMSE (m)", "x (m)", "y (m)", "z (m)",
                       "yaw RMSE (deg)", "max pos err (m)", "paper pos (m)", "paper yaw (deg)", "target met"])
        for r in tracking:
            met = r["rmse_pos_m"] <= TARGET_POS_M and r["rmse_yaw_deg"] <= TARGET_YAW_DEG
            t.add(r["gains"], r["wind_mps"], r["wind_mps"] / MPH, r["rmse_pos_m"], *r["rmse_xyz_m"],
                  r["rmse_yaw_deg"], r["max_pos_m"], PAPER_POS_M, PAPER_YAW_DEG, "yes" if met else "no")
    lrecs = [r for j, r in zip(jobs, recs) if j["kind"] == "landing"]
    land: dict = {}
    if lrecs:
        flown = [r for r in lrecs if r is not None]
        errs_a = np.array([r["error_m"] if r["touchdown"] else np.nan for r in flown], dtype=float)
        fin = errs_a[np.isfinite(errs_a)]
        ttl_a = np.array([r["time_to_land_s"] for r in flown], dtype=float)
        ttl_f = ttl_a[np.isfinite(ttl_a)]
        n_ok = int(np.sum(fin < CAPTURE_M))
        wall_runs = np.array([r["wall_s"] for r in flown], dtype=float)
        land = {"runs": runs, "flown": len(flown), "success": n_ok,
                "success_rate": (n_ok / len(flown)) if flown else float("nan"),
                "touchdowns": int(fin.size),
                "median_error_m": float(np.median(fin)) if fin.size else float("nan"),
                "p90_error_m": float(np.percentile(fin, 90)) if fin.size else float("nan"),
                "max_error_m": float(fin.max()) if fin.size else float("nan"),
                "median_time_to_land_s": float(np.median(ttl_f)) if ttl_f.size else float("nan"),
                "max_time_to_land_s": float(ttl_f.max()) if ttl_f.size else float("nan"),
                "median_wall_s_per_run": float(np.median(wall_runs)) if wall_runs.size else float("nan"),
                "aborts": int(sum(r["aborts"] for r in flown))}
        wdesc = "the scenario's wind" if opt.landing_wind is None else f"{opt.landing_wind:g} m/s wind"
        of = f"{len(flown)} of {runs}" if len(flown) < runs else f"{runs}"
        lt = rep.table(f"{of} seeded takeoff-track-land runs ({opt.landing_scenario}, {wdesc}, "
                       f"{opt.landing_gains} gains; capture: error < {CAPTURE_M} m)",
                       ["success", "rate", "median err (m)", "p90 err (m)", "max err (m)",
                        "median time to land (s)", "max time to land (s)", "target met"])
        met = len(flown) == runs and land["success_rate"] >= 0.99 and land["median_error_m"] < 0.03
        lt.add(f"{land['success']}/{len(flown)}", land["success_rate"], land["median_error_m"], land["p90_error_m"],
               land["max_error_m"], land["median_time_to_land_s"], land["max_time_to_land_s"],
               "yes" if met else "no")
        edges = [0.0, 0.01, 0.02, 0.03, 0.05, 0.07, 0.10, math.inf]
        ht = rep.table("Touchdown error distribution", ["error (m)", "runs"])
        for a, b in zip(edges[:-1], edges[1:]):
            ht.add(f"[{a:.2f}, {b:.2f})" if math.isfinite(b) else f">= {a:.2f}",
                   int(np.sum((fin >= a) & (fin < b))))
        ht.add("no touchdown", int(len(flown) - fin.size))
        if len(flown) < runs:
            ht.add("not flown / failed", runs - len(flown))
    ct = rep.table("Commands over every run",
                   ["NaN commands", "out-of-limit commands", "worst hover latency (windows)"])
    ct.add(n_nan, n_bad, worst_hover)
    n_tr = sum(j["kind"] == "tracking" for j in jobs)
    flown_now = "report only, nothing flown" if opt.report_only else \
        f"wall time {wall:.1f} s on this machine, {n_jobs} job(s)"
    rep.notes.append(f"{flown_now} ({n_tr} tracking runs, {len(jobs) - n_tr} landing runs; "
                     f"{n_resumed} taken from --results)")
    for r in failed:
        rep.notes.append(f"run FAILED ({r['kind']} seed {r['seed']}): {r['error']}")
    rep.notes.append("tracking error = true T_cam_body position minus the target (0, 0, 1.5 m), scored while "
                     "tracking from 3 s after the hand-over; touchdown error = horizontal distance of the UAV "
                     "body origin from the camera axis (pad centre) when the vehicle reports landed; events "
                     "are not rendered after the land command (PX4 lands on its own)"
                     + (", nor during PX4's takeoff" if opt.skip_takeoff_render else ""))
    rep.data = {"tracking": tracking, "landing": land, "landing_runs": [r for r in lrecs if r is not None],
                "n_nan_commands": n_nan, "n_out_of_limit_commands": n_bad,
                "worst_hover_latency_windows": worst_hover, "wall_s": wall, "failed_runs": failed}
    return rep
