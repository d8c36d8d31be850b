"""``evperiscope bench sim``: simulator speed (x real time) across altitudes and at night.

For each case a :class:`~evperiscope.sim.simulator.Simulator` is built and warmed
up (numba kernels are compiled and cached, the first sky key frames computed),
then ``--seconds`` of simulated time are stepped (events only: no file is
written), the same span is stepped again with event rendering off
(``Simulator.set_render_events(False)``: flight and the UAV's sensors only, what a
closed loop pays after the land command) and, separately, written to an MCAP in a
temporary directory (the full ``evperiscope simulate`` path). Speed is simulated
seconds per second: ``x rt (cpu)`` uses the process CPU time (what one core costs,
robust to a shared machine), ``x rt (wall)`` the wall clock of this run.

``--baseline DIR`` measures another source tree of the project (e.g. an older
commit unpacked with ``git archive <rev> evperiscope | tar -x -C DIR``) in a
subprocess, interleaved case by case with this one, and reports the speed-up
measured in the same run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..errors import InputError
from ..report import Report

CASES = [("hover-0.5m", "0.5 m"), ("hover-2m", "2 m"), ("hover-6m", "6 m"), ("night", "night (1.5 m, LEDs)")]


def measure(scenario: str, seconds: float, seed: int = 0, write: bool = True, events_off: bool = True) -> dict:
    from ..sim.simulator import Simulator

    sim = Simulator.from_scenario(scenario, seed=seed, duration_s=2 * seconds + 0.2)
    for _ in range(8):  # warm up: kernels, sky key frames, caches
        sim.step()
    n = max(1, int(round(seconds * 1e6 / sim.window_us)))
    c0, w0 = time.process_time(), time.perf_counter()
    n_ev = 0
    for _ in range(n):
        n_ev += int(sim.step().events.shape[0])
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    sim_s = n * sim.window_us * 1e-6
    res = {"scenario": scenario, "sim_s": sim_s, "events": n_ev, "mevps": n_ev / sim_s / 1e6,
           "x_rt_cpu": sim_s / max(cpu, 1e-9), "x_rt_wall": sim_s / max(wall, 1e-9),
           "ms_per_window_cpu": cpu / n * 1e3}
    if events_off and hasattr(sim, "set_render_events"):
        sim.set_render_events(False)
        c0 = time.process_time()
        for _ in range(n):
            sim.step()
        res["off_x_rt_cpu"] = sim_s / max(time.process_time() - c0, 1e-9)
    if write:
        sim2 = Simulator.from_scenario(scenario, seed=seed, duration_s=seconds + 0.2)
        for _ in range(8):
            sim2.step()
        with tempfile.TemporaryDirectory() as d:
            c0, w0 = time.process_time(), time.perf_counter()
            summ = sim2.run_to_mcap(Path(d) / "bench.mcap", duration_s=seconds, progress=False)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            res["write_x_rt_cpu"] = summ["duration_s"] / max(cpu, 1e-9)
            res["write_x_rt_wall"] = summ["duration_s"] / max(wall, 1e-9)
            res["mcap_mb_per_s"] = (Path(d) / "bench.mcap").stat().st_size / 1e6 / summ["duration_s"]
    return res


def time_step_us(n_steps: int = 2000, dt_s: float = 0.005, with_wind: bool = True, seed: int = 0) -> dict:
    """The cost of :meth:`~evperiscope.sim.dynamics.Quadrotor.step` (and of a wind sample).

    Returns ``dict(step_us=..., wind_us=..., n_steps=...)``: mean wall time per call in microseconds,
    measured after a warm-up (numba compiled), hovering at 2 m in a 12 mph wind.
    """
    import numpy as np

    from ..messages import VelocityCommand
    from ..sim.dynamics import Quadrotor
    from ..sim.wind import MPH, WindModel

    q = Quadrotor(p_world0=(0.0, 0.0, 2.0), landed=False, rng=np.random.default_rng(seed))
    wind = WindModel(12.0 * MPH, seed=seed) if with_wind else None
    cmd = VelocityCommand(vx_mps=0.2)
    winds = np.zeros((n_steps, 3))
    for i in range(50):
        q.step(dt_s, cmd, None)
    t0 = time.perf_counter()
    if wind is not None:
        for i in range(n_steps):
            winds[i] = wind.sample(i * dt_s, (0.0, 0.0, 2.0))
    t1 = time.perf_counter()
    for i in range(n_steps):
        q.step(dt_s, cmd, winds[i])
    t2 = time.perf_counter()
    return dict(step_us=(t2 - t1) / n_steps * 1e6, wind_us=(t1 - t0) / n_steps * 1e6 if wind else 0.0,
                n_steps=n_steps)


_BASELINE = """
import json, sys
sys.path.insert(0, sys.argv[1])
import evperiscope.bench.sim as b
assert b.__file__.startswith(sys.argv[1]), b.__file__
print(json.dumps(b.measure(sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), write=False)))
"""


def measure_baseline(root: str, scenario: str, seconds: float, seed: int = 0) -> dict:
    """:func:`measure` (no writing) of the source tree ``root``, in a subprocess."""
    r = subprocess.run([sys.executable, "-c", _BASELINE, str(root), scenario, repr(seconds), str(seed)],
                       capture_output=True, text=True, timeout=3600)
    if r.returncode != 0:
        raise InputError(f"baseline run failed in {root}: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def report(seconds: float = 1.0, cases: str = ",".join(c for c, _ in CASES), write: bool = True, seed: int = 0,
           baseline: str | None = None) -> Report:
    """Simulator speed for each of the comma-separated ``cases``; ``baseline``: another source tree, measured
    in the same run for a speed-up ratio."""
    import os

    if baseline is not None and not (Path(baseline) / "evperiscope" / "sim" / "simulator.py").is_file():
        raise InputError(f"--baseline {baseline}: no evperiscope/sim/simulator.py under it")
    rep = Report("evperiscope bench sim: simulator speed")
    cols = ["scenario", "events Mev/s", "ms/window (cpu)", "x rt (cpu)", "x rt (wall)", "x rt events off (cpu)",
            "x rt + mcap (cpu)", "mcap MB/s"]
    if baseline is not None:
        cols += ["baseline ms/window (cpu)", "speed-up (same run)"]
    t = rep.table("speed per scenario (x real time; > 1 is faster than real time)", cols)
    labels = dict(CASES)
    results = []
    nan = float("nan")
    for name in [c.strip() for c in cases.split(",") if c.strip()]:
        base = measure_baseline(baseline, name, seconds, seed) if baseline is not None else None
        r = measure(name, seconds, seed, write=write)
        row = [f"{name} ({labels[name]})" if name in labels else name, r["mevps"], r["ms_per_window_cpu"],
               r["x_rt_cpu"], r["x_rt_wall"], r.get("off_x_rt_cpu", nan), r.get("write_x_rt_cpu", nan),
               r.get("mcap_mb_per_s", nan)]
        if base is not None:
            r["baseline"] = base
            r["speedup_cpu"] = base["ms_per_window_cpu"] / max(r["ms_per_window_cpu"], 1e-9)
            row += [base["ms_per_window_cpu"], r["speedup_cpu"]]
            if base["events"] != r["events"]:
                rep.notes.append(f"{name}: baseline made {base['events']} events, this tree {r['events']} "
                                 "(outputs differ between the trees)")
        results.append(r)
        t.add(*row)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rep.notes.append(f"{seconds:g} s simulated per case after an 8-window warm-up; "
                     f"load average during the run {load:.1f} on {os.cpu_count()} cores (wall figures suffer from it)")
    rep.notes.append("requirement: at least real time on one core at 2 m (x rt cpu >= 1 for hover-2m)")
    if baseline is None:
        rep.notes.append("no before/after ratio in this run: pass --baseline DIR (an older source tree) to measure one")
    rep.data["cases"] = results
    return rep
