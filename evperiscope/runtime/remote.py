"""The thread-safe remote of a run loop: pause, resume, single step, speed, seek, new config.

A GUI thread (the tuning panel) calls the commands; the run loop
(:class:`~evperiscope.runtime.loop.RunLoop`) applies them between two windows,
never inside one.
"""

from __future__ import annotations

import threading
from typing import Any


class RunControl:
    """Thread-safe remote control of a run loop (applied between windows)."""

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
                # and then a step, while paused, applies to that stepped window
                return False
            if self._paused:
                if self._steps > 0:
                    self._steps -= 1
                    return True
                return False  # woken for a seek / config while paused: handle it, no window
            return True
