"""``Runner``: the run loop over a recording or a live stream (``evperiscope run``, ``demo``, the panel).

The source is any :class:`~evperiscope.io.base.EventSource`; the loop
(:class:`~evperiscope.runtime.loop.RunLoop`) gets it as a
:class:`~evperiscope.runtime.sources.RecordingSource`, with an optional
controller (the command preview of a replay), the observers, a
:class:`~evperiscope.runtime.remote.RunControl` and real-time pacing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..observe import Observer, RunInfo
from .loop import RunLoop
from .remote import RunControl
from .sources import RecordingSource
from .warmup import warm_up


class _Reservoir:
    """A uniform sample of at most ``cap`` values (all of them below ``cap``): a long live run's
    timings in bounded memory; the median is exact up to ``cap`` windows (about 5 min of 5 ms windows)."""

    def __init__(self, cap: int = 1 << 16, seed: int = 0) -> None:
        self.values = np.empty(cap)
        self.n = 0
        self.rng = np.random.default_rng(seed)

    def add(self, v: float) -> None:
        cap = self.values.shape[0]
        if self.n < cap:
            self.values[self.n] = v
        else:
            j = int(self.rng.integers(0, self.n + 1))
            if j < cap:
                self.values[j] = v
        self.n += 1

    def median(self) -> float:
        return float(np.median(self.values[:min(self.n, self.values.shape[0])]))


@dataclass
class RunStats(Observer):
    """Counts and per-stage timings of a run (the summary ``Runner.run`` returns)."""

    windows: int = 0
    events: int = 0
    valid_poses: int = 0
    t_first_us: int | None = None
    t_last_us: int | None = None
    stage_ms: dict[str, _Reservoir] = field(default_factory=dict)

    def on_window(self, frame) -> None:
        win, res = frame.window, frame.result
        self.windows += 1
        self.events += len(win)
        self.valid_poses += int(res.pose_valid)
        self.t_first_us = win.t0_us if self.t_first_us is None else self.t_first_us
        self.t_last_us = win.t1_us
        for k, v in res.timings_ms.items():
            r = self.stage_ms.get(k)
            if r is None:
                r = self.stage_ms[k] = _Reservoir()
            r.add(v)

    def summary(self, wall_s: float) -> dict:
        med = {k: r.median() for k, r in self.stage_ms.items() if r.n}
        return {"windows": self.windows, "events": self.events, "valid_poses": self.valid_poses,
                "valid_fraction": self.valid_poses / self.windows if self.windows else 0.0,
                "t_first_us": self.t_first_us, "t_last_us": self.t_last_us, "wall_s": wall_s,
                "median_ms": med}


class Progress(Observer):
    """A tqdm bar on stderr in seconds of the run's time, updated every ``every`` windows."""

    def __init__(self, total_s: float | None, desc: str = "run", every: int = 50) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total_s, unit="s", desc=desc, leave=False, dynamic_ncols=True,
                        bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}]")
        self.every = every
        self._n = 0
        self._t_first_us: int | None = None

    def on_window(self, frame) -> None:
        win = frame.window
        self._n += 1
        if self._t_first_us is None:
            self._t_first_us = win.t0_us
        if self._n % self.every == 0:
            self.bar.n = (win.t1_us - self._t_first_us) / 1e6
            self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


class Runner:
    """Run a pipeline over a source, feeding observers (see module docstring).

    ``run()`` opens the source (as a context manager) and closes it at the end.
    """

    def __init__(self, source, pipeline, observers: list[Observer] | None = None,
                 control: RunControl | None = None, realtime: bool = False, t_start_us: int | None = None,
                 t_end_us: int | None = None, ground_truth=None, name: str | None = None,
                 progress: bool = False, attitude=None, warm: bool | None = None, controller=None) -> None:
        self.source = source
        self.pipeline = pipeline
        self.observers = list(observers or [])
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
        self.controller = controller
        """Optional controller stage (``control.preview.CommandPreview`` on a replay)."""

    def _is_live(self) -> bool:
        from ..io.live_base import LiveEventSource

        return isinstance(self.source, LiveEventSource)

    def _wants_warm_up(self) -> bool:
        if self.warm is not None:
            return bool(self.warm)
        return bool(self.realtime) or self._is_live()

    def run(self) -> dict:
        stats = RunStats()
        wall0 = time.perf_counter()
        warm = self._wants_warm_up()
        # a live source: before it opens (its reader would queue, and drop, events meanwhile); a file:
        # after on_start, so what a tuning panel sends meanwhile is stamped at the recording's start
        warm_s = warm_up(self.pipeline) if warm and self._is_live() else None
        with self.source as src:
            info = _source_info(src)
            bar = [Progress(self._total_s(info))] if self.progress else []
            loop = RunLoop(self.pipeline, [stats, *bar, *self.observers], controller=self.controller,
                           control=self.control, realtime=self.realtime, log_tracks=True)
            try:
                loop.start(RunInfo(name=self.name, camera=self.pipeline.camera, config=self.pipeline.config,
                                   source=info, has_ground_truth=self.ground_truth is not None))
                if warm and warm_s is None:
                    warm_s = warm_up(self.pipeline)
                if warm_s is not None:
                    loop.log(int(info.t_start_us or 0) if info is not None else 0, "info",
                             f"compiled kernels warmed up in {warm_s * 1e3:.0f} ms before the first window")
                loop.run(RecordingSource(src, self.t_end_us, self.ground_truth, self.attitude), self.t_start_us)
            finally:
                loop.close()
        return stats.summary(time.perf_counter() - wall0)

    def _total_s(self, info) -> float | None:
        if info is None or info.t_start_us is None or info.t_end_us is None:
            return None
        a = self.t_start_us if self.t_start_us is not None else info.t_start_us
        b = self.t_end_us if self.t_end_us is not None else info.t_end_us
        return max(0, (b - a)) / 1e6


def _source_info(src):
    """The time range from the file's summary (no scan of the events before the first window); sources
    without ``quick_info`` (duck-typed) give their ``info()``; None when neither works."""
    try:
        quick = getattr(src, "quick_info", None)
        return quick() if quick is not None else src.info()
    except Exception:  # noqa: BLE001 - info is optional for the loop
        return None


__all__ = ["Progress", "RunStats", "Runner"]
