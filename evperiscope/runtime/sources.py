"""Sources of the run loop: each yields one :class:`~evperiscope.runtime.loop.Tick` per window.

``ticks(t_from_us, window_us)`` is called again after a seek (``seekable``
sources only) or a change of the window length; the others ignore both.
"""

from __future__ import annotations

import time
from typing import Any, Iterable, Iterator

from ..events import Window, iter_windows
from .loop import Tick
from .truth import truth_lookup


class RecordingSource:
    """An opened :class:`~evperiscope.io.base.EventSource` sliced into exact windows up to ``t_end_us``.

    ``ground_truth``: ``(t_us, T)`` looked up per window (:func:`truth_lookup`); ``attitude``: the attitude
    input handed to every ``Pipeline.step`` (an AttitudeTable: estimation/attitude.py).
    """

    seekable = True

    def __init__(self, source, t_end_us: int | None = None, ground_truth=None, attitude=None) -> None:
        self.source = source
        self.t_end_us = t_end_us
        self.ground_truth = ground_truth
        self.attitude = attitude

    def ticks(self, t_from_us: int | None, window_us: int) -> Iterator[Tick]:
        chunks = self.source.chunks(t_from_us, self.t_end_us)  # readers repair the order (io contract)
        for win in iter_windows(chunks, window_us, t0_us=t_from_us, t_end_us=self.t_end_us):
            yield Tick(win, truth_lookup(self.ground_truth, win.t1_us), self.attitude)


class WindowSource:
    """Ready windows (or ticks): synthetic streams, stored benchmark windows."""

    seekable = False

    def __init__(self, items: Iterable[Any]) -> None:
        self.items = items

    def ticks(self, t_from_us: int | None, window_us: int) -> Iterator[Tick]:
        for item in self.items:
            yield item if isinstance(item, Tick) else Tick(item)


class SimulatorSource:
    """The simulator in open loop: ``Simulator.step()`` per window, its exact ``T_cam_body`` as the truth.

    Ends after the simulator's last window or at ``until_us``. ``attitude=True``: the attitude input is the
    simulated UAV's VIO (its latency, rate and noise, never the truth), the last sample held. ``sim_s`` sums
    the wall time of the simulator's steps.
    """

    seekable = False

    def __init__(self, sim, attitude: bool = False, until_us: int | None = None) -> None:
        self.sim = sim
        self.attitude = attitude
        self.until_us = until_us
        self.sim_s = 0.0

    def ticks(self, t_from_us: int | None, window_us: int) -> Iterator[Tick]:
        from ..estimation.attitude import AttitudeSample

        att = None
        k = 0
        while True:
            a = time.perf_counter()
            out = self.sim.step()
            if self.attitude and out.vio is not None:
                att = AttitudeSample.from_rotation(out.vio["t_us"], out.vio["T_odom_body"][:3, :3])
            self.sim_s += time.perf_counter() - a
            yield Tick(Window(k, out.t0_us, out.t1_us, out.events), out.T_cam_body, att)
            k += 1
            if out.done or (self.until_us is not None and out.t1_us >= self.until_us):
                return


__all__ = ["RecordingSource", "SimulatorSource", "WindowSource"]
