"""The command preview: the run loop's controller on a replay, which flies nothing."""

from __future__ import annotations

from typing import Any

from ..config import Config
from ..messages import VelocityCommand
from .controller import VelocityController


class CommandPreview:
    """What the velocity controller would command for each replayed window (the loop's ``frame.command``).

    A replay (``evperiscope run``) flies nothing, but the commands the PID controller
    (:class:`~evperiscope.control.controller.VelocityController`, the run's ``control`` config) computes
    from each window's estimate are what a tuning session needs to see. As the controller of the run loop
    it follows config changes (the panel's PID gains and target apply at the next window) and restarts
    the controller when the time goes back (a seek).
    """

    def __init__(self, config: Any = None) -> None:
        self.cfg = config if config is not None else Config()
        self.controller = VelocityController(self.cfg.control)
        self._last_t_us: int | None = None

    def on_config(self, t_us, config, changed) -> None:
        if config is not None:
            self.cfg = config
            self.controller.set_config(config.control)

    def command(self, frame) -> VelocityCommand:
        t_us = int(frame.result.t1_us)
        if self._last_t_us is not None and t_us <= self._last_t_us:
            self.controller.reset()
        self._last_t_us = t_us
        return self.controller.update(frame.result, t_us)


__all__ = ["CommandPreview"]
