"""The run loop over a recording: source -> windows -> pipeline -> observers.

:class:`Runner` streams any :class:`~evperiscope.io.base.EventSource` through
:func:`evperiscope.events.iter_windows` and the :class:`~evperiscope.pipeline.Pipeline`,
and hands one :class:`~evperiscope.observe.Frame` per window to the observers.
:class:`RunControl` is the thread-safe remote (pause, resume, single step,
speed, seek, new config) that a GUI thread may use; its requests are applied
between two windows, never inside one.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .events import iter_windows
from .observe import Frame, Observer, ObserverGroup, RunInfo


WARM_UP_WINDOWS = 40
"""Synthetic windows :func:`warm_up` steps: a cold start, acquisition, first pose and tracking."""


def warm_up(pipeline, windows: int = WARM_UP_WINDOWS) -> float:
    """Load every compiled kernel ``pipeline`` will reach, before its first real window; returns seconds.

    numba compiles (or loads from its cache) each kernel on its first call: without this, a run's first
    windows and its first acquisition (first pose, first EKF update, first rim fits) took 10-35 ms each,
    7 of a 5 ms window's budget (measured: about 75 ms over four windows of a fresh process). A live
    source or a real-time replay then falls behind right when the UAV is found. The warm-up steps a
    throw-away pipeline with the same camera, config and mode over a seeded synthetic hover (the
    benchmark's propeller stream, 1.5 m: sparse then dense windows, with an attitude input after the
    first pose); ``pipeline`` itself is not touched, so its outputs are the same with or without it.
    """
    from .bench.pipeline import PropellerEvents
    from .estimation.attitude import AttitudeSample
    from .events import Window
    from .geometry import T_from_pose
    from .pipeline import Pipeline

    t0 = time.perf_counter()
    scratch = Pipeline(pipeline.config, pipeline.camera, detect_only=pipeline.detect_only,
                       compiled_ekf=pipeline.compiled_ekf)
    T = T_from_pose(0.05, -0.03, 1.5, 0.02, -0.01, 0.3)
    g = pipeline.config.geometry
    gens = [PropellerEvents(pipeline.camera, g, rate, noise_frac=0.05, seed=1 + i)
            for i, rate in enumerate((1e6, 2e7))]
    w_us = int(pipeline.config.perception.window_us)
    t_us = 1_000_000
    g_body = T[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # gravity in the body for a camera looking up
    for k in range(int(windows)):
        gen = gens[1] if k >= windows - 2 else gens[0]  # the dense scatter in the last two windows
        ev = gen.events(t_us, t_us + w_us, T)
        att = AttitudeSample(t_us + w_us, g_body) if k >= 25 else None  # tracking by then
        scratch.step(Window(k, t_us, t_us + w_us, ev), attitude=att)
        t_us += w_us
    return time.perf_counter() - t0


class RunControl:
    """Thread-safe remote control of a :class:`Runner` (applied between windows)."""

    def __init__(self, paused: bool = False, speed: float = 1.0) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._paused = bool(paused)
        self._speed = float(speed)
        self._steps = 0
        self._seek: int | None = None
        self._config: Any = None
        self._stop = False

    # -- commands (any thread)
    def pause(self) -> None:
        with self._cond:
            self._paused = True
            self._cond.notify_all()

    def resume(self) -> None:
        with self._cond:
            self._paused = False
            self._cond.notify_all()

    def step_once(self) -> None:
        """While paused: process exactly one more window."""
        with self._cond:
            self._steps += 1
            self._cond.notify_all()

    def set_speed(self, x: float) -> None:
        """Replay speed for realtime pacing (1 = real time; <= 0 or inf = as fast as possible)."""
        with self._cond:
            self._speed = float(x)
            self._cond.notify_all()

    def seek(self, t_us: int) -> None:
        with self._cond:
            self._seek = int(t_us)
            self._cond.notify_all()

    def submit_config(self, cfg: Any) -> None:
        """A new frozen Config, used from the next window on."""
        with self._cond:
            self._config = cfg
            self._cond.notify_all()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._paused = False
            self._cond.notify_all()

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    @property
    def speed(self) -> float:
        with self._lock:
            return self._speed

    @property
    def stopped(self) -> bool:
        with self._lock:
            return self._stop

    # -- used by the run loop
    def take_config(self):
        with self._lock:
            cfg, self._config = self._config, None
            return cfg

    def take_seek(self) -> int | None:
        with self._lock:
            s, self._seek = self._seek, None
            return s

    def wait_turn(self, timeout_s: float = 0.05) -> bool:
        """Block while paused (returns True when a window may be processed)."""
        with self._cond:
            while self._paused and self._steps == 0 and not self._stop and self._seek is None \
                    and self._config is None:
                self._cond.wait(timeout_s)
            if self._stop or self._seek is not None or self._config is not None:
                # a pending seek or config is handled before any (stepped) window: a config submitted
                # and then a step, while paused, applies to that stepped window (it was one window late
                # when the step arrived before the run loop woke up)
                return False
            if self._paused:
                if self._steps > 0:
                    self._steps -= 1
                    return True
                return False  # woken for a seek / config while paused: handle it, no window
            return True


def truth_lookup(ground_truth, t_us: int, tol_us: int = 20_000):
    """Nearest ground-truth pose (4x4) to ``t_us`` within ``tol_us``, or None."""
    if ground_truth is None:
        return None
    ts, Ts = ground_truth
    if len(ts) == 0:
        return None
    j = int(np.searchsorted(ts, t_us))
    best = None
    for c in (j - 1, j):
        if 0 <= c < len(ts) and (best is None or abs(int(ts[c]) - t_us) < abs(int(ts[best]) - t_us)):
            best = c
    if best is None or abs(int(ts[best]) - t_us) > tol_us:
        return None
    return Ts[best]


GT_TOPIC = "/ground_truth/T_cam_body"


def gt_sidecar(path) -> Path:
    """``FILE.gt.tum`` beside ``FILE.mcap`` / ``FILE.db3`` / ``FILE.bag``: the simulator writes the same T_cam_body there."""
    path = Path(path)
    return path.with_name(path.stem + ".gt.tum")


def read_ground_truth(path, topic: str = GT_TOPIC):
    """(t_us, T) from a recording's ground-truth topic (ROS 2 or ROS 1 bag), or None when absent or unreadable.

    For the default topic a ``FILE.gt.tum`` sidecar is read instead when it exists (the simulator writes
    both, equal to 1e-8): reading the topic decompresses every chunk of the bag (about 0.4 s per second of
    recording at 6 Mev/s), the sidecar takes milliseconds, so a long simulated bag starts at once.
    """
    if topic == GT_TOPIC and gt_sidecar(path).is_file():
        from .errors import EVPeriscopeError
        from .io.tum import read_tum
        try:
            ts, Ts = read_tum(gt_sidecar(path))
        except (OSError, ValueError, EVPeriscopeError):  # a broken sidecar: the topic below
            ts = None
        if ts is not None and len(ts):
            return np.asarray(ts, dtype=np.int64), np.asarray(Ts, dtype=np.float64)
    try:
        from .io import ros1, ros2  # io-ros
    except ImportError:
        return None
    reader = ros1 if ros1.is_ros1_bag(path) else ros2  # .bag (or its magic): ROS 1; else ROS 2
    try:
        ts, Ts = reader.read_poses(path, topic)
    except Exception:  # noqa: BLE001 - absent topic or another container: no ground truth
        return None
    if ts is None or len(ts) == 0:
        return None
    return np.asarray(ts, dtype=np.int64), np.asarray(Ts, dtype=np.float64)


@dataclass
class RunSummary:
    windows: int = 0
    events: int = 0
    valid_poses: int = 0
    t_first_us: int | None = None
    t_last_us: int | None = None
    wall_s: float = 0.0
    stage_ms: dict[str, list[float]] = field(default_factory=dict)


class Runner:
    """Run a pipeline over a source, feeding observers (see module docstring).

    ``run()`` opens the source (as a context manager) and closes it at the end.
    """

    def __init__(self, source, pipeline, observers: list[Observer] | None = None,
                 control: RunControl | None = None, realtime: bool = False, t_start_us: int | None = None,
                 t_end_us: int | None = None, ground_truth=None, name: str | None = None,
                 progress: bool = False, attitude=None, warm: bool | None = None) -> None:
        self.source = source
        self.pipeline = pipeline
        self.observers = ObserverGroup(list(observers or []))
        self.control = control
        self.realtime = realtime
        self.t_start_us = t_start_us
        self.t_end_us = t_end_us
        self.ground_truth = ground_truth
        self.name = name or str(getattr(source, "path", "run"))
        self.progress = progress
        self.attitude = attitude
        """Optional attitude input handed to every ``pipeline.step`` (an AttitudeTable: estimation/attitude.py)."""
        self.warm = warm
        """:func:`warm_up` before the first window: None (default) = when it matters, a real-time replay or
        a live source; True / False = always / never."""

    def _is_live(self) -> bool:
        from .io.live import LiveEventSource

        return isinstance(self.source, LiveEventSource)

    def _wants_warm_up(self) -> bool:
        if self.warm is not None:
            return bool(self.warm)
        return bool(self.realtime) or self._is_live()

    def _log(self, t_us: int, level: str, text: str) -> None:
        self.observers.on_log(t_us, level, text)

    def run(self) -> dict:
        summ = RunSummary()
        wall0 = time.perf_counter()
        warm = self._wants_warm_up()
        # a live source: before it opens (its reader would queue, and drop, events meanwhile); a file:
        # after on_start, so what a tuning panel sends meanwhile is stamped at the recording's start
        warm_s = warm_up(self.pipeline) if warm and self._is_live() else None
        with self.source as src:
            info = None
            try:
                # the time range from the file's summary (no scan of the events before the first window);
                # sources without quick_info (duck-typed) give their info()
                quick = getattr(src, "quick_info", None)
                info = quick() if quick is not None else src.info()
            except Exception:  # noqa: BLE001 - info is optional for the loop
                info = None
            self.observers.on_start(RunInfo(name=self.name, camera=self.pipeline.camera,
                                            config=self.pipeline.config, source=info,
                                            has_ground_truth=self.ground_truth is not None))
            if warm and warm_s is None:
                warm_s = warm_up(self.pipeline)
            if warm_s is not None:
                self._log(int(info.t_start_us or 0) if info is not None else 0, "info",
                          f"compiled kernels warmed up in {warm_s * 1e3:.0f} ms before the first window")
            bar = None
            if self.progress:
                from tqdm import tqdm

                total = None
                if info is not None and info.t_start_us is not None and info.t_end_us is not None:
                    a = self.t_start_us if self.t_start_us is not None else info.t_start_us
                    b = self.t_end_us if self.t_end_us is not None else info.t_end_us
                    total = max(0, (b - a)) / 1e6
                bar = tqdm(total=total, unit="s", desc="run", leave=False, dynamic_ncols=True,
                           bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}]")
            try:
                t_from = self.t_start_us
                while True:
                    restart = self._run_from(src, t_from, summ, bar)
                    if restart is None:
                        break
                    t_from = restart
            finally:
                if bar is not None:
                    bar.close()
                self.observers.close()
        summ.wall_s = time.perf_counter() - wall0
        med = {k: float(np.median(v)) for k, v in summ.stage_ms.items() if v}
        return {"windows": summ.windows, "events": summ.events, "valid_poses": summ.valid_poses,
                "valid_fraction": summ.valid_poses / summ.windows if summ.windows else 0.0,
                "t_first_us": summ.t_first_us, "t_last_us": summ.t_last_us, "wall_s": summ.wall_s,
                "median_ms": med}

    def _run_from(self, src, t_from_us, summ: RunSummary, bar) -> int | None:
        """Process windows from ``t_from_us``; returns a seek target to restart from, or None at the end."""
        pl = self.pipeline
        ctl = self.control
        w_us = pl.config.perception.window_us
        chunks = src.chunks(t_from_us, self.t_end_us)  # readers repair the order (io contract)
        windows = iter_windows(chunks, w_us, t0_us=t_from_us, t_end_us=self.t_end_us)
        pace_wall0 = None
        pace_t0 = None
        last_state = None
        for win in windows:
            if ctl is not None:
                while True:
                    s = ctl.take_seek()
                    if s is not None:
                        pl.reset()
                        self._log(s, "info", f"seek to {s * 1e-6:.3f} s")
                        return s
                    cfg = ctl.take_config()
                    if cfg is not None:
                        changed = pl.set_config(cfg)
                        self.observers.on_config(win.t0_us, cfg, changed)
                        self._log(win.t0_us, "info", "config: " + ", ".join(
                            f"{k} {a} -> {b}" for k, (a, b) in changed.items()) if changed else "config: unchanged")
                        if cfg.perception.window_us != w_us:
                            return win.t0_us  # re-slice the stream with the new window length
                    if ctl.stopped:
                        return None
                    if ctl.wait_turn():
                        break
                    if ctl.stopped:
                        return None
            if self.realtime:
                speed = ctl.speed if ctl is not None else 1.0
                if speed > 0 and np.isfinite(speed):
                    now = time.perf_counter()
                    if pace_wall0 is None:
                        pace_wall0, pace_t0 = now, win.t1_us
                    target = pace_wall0 + (win.t1_us - pace_t0) * 1e-6 / speed
                    if target > now:
                        time.sleep(min(target - now, 1.0))
                    elif now - target > 0.5:
                        pace_wall0, pace_t0 = now, win.t1_us  # far behind: re-anchor instead of racing
            res = pl.step(win) if self.attitude is None else pl.step(win, attitude=self.attitude)
            if last_state is not None and res.track_state != last_state:
                self._log(win.t1_us, "warn" if res.track_state in ("lost", "coasting") else "info",
                          f"track {last_state} -> {res.track_state}")
            last_state = res.track_state
            summ.windows += 1
            summ.events += len(win)
            summ.valid_poses += int(res.pose_valid)
            summ.t_first_us = win.t0_us if summ.t_first_us is None else summ.t_first_us
            summ.t_last_us = win.t1_us
            for k, v in res.timings_ms.items():
                summ.stage_ms.setdefault(k, []).append(v)
            truth = truth_lookup(self.ground_truth, win.t1_us)
            self.observers.on_window(Frame(window=win, result=res, truth_T_cam_body=truth))
            if bar is not None and summ.windows % 50 == 0:
                bar.n = (win.t1_us - (summ.t_first_us or win.t0_us)) / 1e6
                bar.refresh()
        return None


__all__ = ["RunControl", "Runner", "truth_lookup", "read_ground_truth"]
