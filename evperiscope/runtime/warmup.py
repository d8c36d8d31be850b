"""The warm-up: every compiled kernel a pipeline will reach, loaded before its first real window."""

from __future__ import annotations

import time

import numpy as np

WARM_UP_WINDOWS = 40
"""Synthetic windows :func:`warm_up` steps: a cold start, acquisition, first pose and tracking."""


def warm_up(pipeline, windows: int = WARM_UP_WINDOWS) -> float:
    """Load every compiled kernel ``pipeline`` will reach, before its first real window; returns seconds.

    numba compiles (or loads from its cache) each kernel on its first call, which costs a run's first
    windows and its first acquisition (first pose, first EKF update, first rim fits) several windows'
    budget: a live source or a real-time replay would fall behind right when the UAV is found. The
    warm-up runs a throw-away pipeline with the same camera, config and mode through the run loop over a
    seeded synthetic hover (``sim.synthetic``'s propeller stream, 1.5 m: sparse then dense windows, with
    an attitude input after the first pose); ``pipeline`` itself is not touched, so its outputs are the
    same with or without it.
    """
    from ..pipeline import Pipeline
    from .loop import RunLoop
    from .sources import WindowSource

    t0 = time.perf_counter()
    scratch = Pipeline(pipeline.config, pipeline.camera, detect_only=pipeline.detect_only,
                       compiled_ekf=pipeline.compiled_ekf)
    RunLoop(scratch).run(WindowSource(_hover_ticks(pipeline, int(windows))))
    return time.perf_counter() - t0


def _hover_ticks(pipeline, windows: int):
    """The warm-up's windows: a seeded synthetic hover at 1.5 m, the dense scatter in the last two."""
    from ..estimation.attitude import AttitudeSample
    from ..events import Window
    from ..geometry import T_from_pose
    from ..sim.synthetic import PropellerEvents
    from .loop import Tick

    T = T_from_pose(0.05, -0.03, 1.5, 0.02, -0.01, 0.3)
    g = pipeline.config.geometry
    gens = [PropellerEvents(pipeline.camera, g, rate, noise_frac=0.05, seed=1 + i)
            for i, rate in enumerate((1e6, 2e7))]
    w_us = int(pipeline.config.perception.window_us)
    t_us = 1_000_000
    g_body = T[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # gravity in the body for a camera looking up
    for k in range(windows):
        gen = gens[1] if k >= windows - 2 else gens[0]
        ev = gen.events(t_us, t_us + w_us, T)
        att = AttitudeSample(t_us + w_us, g_body) if k >= 25 else None  # tracking by then
        yield Tick(Window(k, t_us, t_us + w_us, ev), attitude=att)
        t_us += w_us


__all__ = ["WARM_UP_WINDOWS", "warm_up"]
