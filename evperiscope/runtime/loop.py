"""The one run loop: source -> windows -> Pipeline -> controller -> link -> observers.

Every mode is a configuration of :class:`RunLoop`:

- a **source** yields one :class:`Tick` per window (the window, its ground
  truth, its attitude input, what the observers get in ``Frame.extra``):
  a recording (:class:`~evperiscope.runtime.sources.RecordingSource`), the
  simulator in open loop (:class:`~evperiscope.runtime.sources.SimulatorSource`)
  or in closed loop (``runtime.closed_loop``), synthetic windows
  (:class:`~evperiscope.runtime.sources.WindowSource`);
- the :class:`~evperiscope.pipeline.Pipeline` steps the window (the loop
  records the step's wall and thread CPU time in the frame);
- an optional **controller** turns the frame into a command (the command
  preview of a replay, the mission of a flight: ``control``);
- the **observers** get the frame (Rerun, viser, exporters, metrics);
- an optional **stop** predicate ends the run after the observers;
- an optional **link** takes the command to the vehicle (which, in closed
  loop, makes the next window).

Between two windows the loop applies what a :class:`RunControl` asks for
(pause, single step, seek, a new config) and paces a real-time run at the
control's speed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from ..observe import Frame, Observer, ObserverGroup, RunInfo
from .remote import RunControl


@dataclass
class Tick:
    """What a source hands to the loop for one window."""

    window: Any  # events.Window
    truth_T_cam_body: Any = None  # 4x4 ndarray or None
    attitude: Any = None  # Pipeline.step's attitude input, or None
    extra: dict[str, Any] = field(default_factory=dict)


class Pacer:
    """Real-time pacing: window ``t1`` is processed no earlier than its time at ``speed`` x real time.

    ``speed`` <= 0 or infinite: as fast as possible. Far behind (0.5 s), the pace re-anchors instead of
    racing to catch up.
    """

    def __init__(self) -> None:
        self._wall0: float | None = None
        self._t0_us = 0

    def wait(self, t1_us: int, speed: float) -> None:
        if not (speed > 0 and np.isfinite(speed)):
            return
        now = time.perf_counter()
        if self._wall0 is None:
            self._wall0, self._t0_us = now, t1_us
        target = self._wall0 + (t1_us - self._t0_us) * 1e-6 / speed
        if target > now:
            time.sleep(min(target - now, 1.0))
        elif now - target > 0.5:
            self._wall0, self._t0_us = now, t1_us


_GO = object()
""":meth:`RunLoop._hand_over`: process the window."""


class RunLoop:
    """Drive a source's windows through the pipeline, a controller, the observers and a link.

    ``controller``: ``command(frame) -> VelocityCommand`` (it may set ``frame.mission_state`` and add to
    ``frame.extra``), optionally ``on_config(t_us, config, changed)`` and ``reset_requested() -> bool``
    (the pipeline is then reset, e.g. after the mission's divergence abort).
    ``link``: ``send(command, frame)``, after the observers and the stop test.
    ``stop``: ``stop(frame) -> bool``, tested after the observers: True ends the run.
    ``log_tracks``: log every change of the track state (``on_log``).
    """

    def __init__(self, pipeline, observers: Iterable[Observer] | ObserverGroup = (), *, controller=None,
                 link=None, control: RunControl | None = None, realtime: bool = False,
                 stop: Callable[[Frame], bool] | None = None, log_tracks: bool = False) -> None:
        self.pipeline = pipeline
        self.observers = observers if isinstance(observers, ObserverGroup) else ObserverGroup(list(observers))
        self.controller = controller
        self.link = link
        self.control = control
        self.realtime = realtime
        self.stop = stop
        self.log_tracks = log_tracks
        self.windows = 0
        """Windows stepped so far."""

    def log(self, t_us: int, level: str, text: str) -> None:
        self.observers.on_log(t_us, level, text)

    def start(self, info: RunInfo) -> None:
        self.observers.on_start(info)

    def close(self) -> None:
        self.observers.close()

    def run(self, source, t_from_us: int | None = None) -> None:
        """Every window of ``source`` from ``t_from_us``; a seek or a new window length restarts the source."""
        while True:
            t_from_us = self._run_from(source, t_from_us)
            if t_from_us is None:
                return

    def _run_from(self, source, t_from_us: int | None) -> int | None:
        """Windows from ``t_from_us``; returns the time to restart from, or None at the end."""
        w_us = self.pipeline.config.perception.window_us
        pacer = Pacer()
        self._last_track = None
        for tick in source.ticks(t_from_us, w_us):
            if self.control is not None:
                go = self._hand_over(tick.window, source, w_us)
                if go is not _GO:
                    return go
            if self.realtime:
                pacer.wait(tick.window.t1_us, self.control.speed if self.control is not None else 1.0)
            frame = self.step(tick)
            if self.stop is not None and self.stop(frame):
                return None
            if self.link is not None:
                self.link.send(frame.command, frame)
        return None

    def step(self, tick: Tick) -> Frame:
        """One window through the pipeline, the controller and the observers."""
        pl = self.pipeline
        win = tick.window
        t0, c0 = time.perf_counter(), time.thread_time()
        res = pl.step(win) if tick.attitude is None else pl.step(win, attitude=tick.attitude)
        c1, t1 = time.thread_time(), time.perf_counter()
        self.windows += 1
        if self.log_tracks:
            self._log_track(win.t1_us, res.track_state)
        frame = Frame(window=win, result=res, truth_T_cam_body=tick.truth_T_cam_body, extra=tick.extra,
                      step_s=t1 - t0, step_cpu_s=c1 - c0)
        ctl = self.controller
        if ctl is not None:
            frame.command = ctl.command(frame)
            reset = getattr(ctl, "reset_requested", None)
            if reset is not None and reset():
                pl.reset()
                self.log(win.t1_us, "warn", "pipeline reset (mission divergence abort)")
        self.observers.on_window(frame)
        return frame

    def _log_track(self, t_us: int, state: str) -> None:
        last = self._last_track
        if last is not None and state != last:
            self.log(t_us, "warn" if state in ("lost", "coasting") else "info", f"track {last} -> {state}")
        self._last_track = state

    def _hand_over(self, win, source, w_us: int):
        """Apply the control's requests before ``win``: :data:`_GO`, or a restart time, or None (stop)."""
        ctl = self.control
        while True:
            s = ctl.take_seek()
            if s is not None:
                if getattr(source, "seekable", False):
                    self.pipeline.reset()
                    self.log(s, "info", f"seek to {s * 1e-6:.3f} s")
                    return s
                self.log(win.t0_us, "warn", "seek: this source cannot seek")
            cfg = ctl.take_config()
            if cfg is not None:
                self.set_config(win.t0_us, cfg)
                if cfg.perception.window_us != w_us and getattr(source, "seekable", False):
                    return win.t0_us  # re-slice the stream with the new window length
            if ctl.stopped:
                return None
            if ctl.wait_turn():
                return _GO
            if ctl.stopped:
                return None

    def set_config(self, t_us: int, cfg) -> None:
        """Hand a new frozen config to the pipeline and the controller, before the window at ``t_us``."""
        changed = self.pipeline.set_config(cfg)
        changed = changed if isinstance(changed, dict) else {}
        on_config = getattr(self.controller, "on_config", None)
        if on_config is not None:
            on_config(t_us, cfg, changed)
        self.observers.on_config(t_us, cfg, changed)
        self.log(t_us, "info", "config: " + ", ".join(
            f"{k} {a} -> {b}" for k, (a, b) in changed.items()) if changed else "config: unchanged")


__all__ = ["Pacer", "RunLoop", "Tick"]
