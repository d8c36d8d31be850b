"""What the run loops hand to observers (Rerun bridge, viser panel, exporters).

Data flows one way: the run loop (``runtime.RunLoop``, which ``run``, ``fly``,
``eval`` and ``bench`` configure) builds one :class:`Frame` per window and calls
every observer. Observers never reach back into the pipeline; live changes go
through ``runtime.RunControl``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class RunInfo:
    """Static facts about a run, given once to ``Observer.on_start``."""

    name: str
    camera: Any  # CameraModel
    config: Any  # Config
    source: Any = None  # SourceInfo, or None for the simulator
    has_ground_truth: bool = False
    closed_loop: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Frame:
    """Everything known about one window."""

    window: Any  # events.Window
    result: Any  # pipeline.WindowResult
    command: Any = None  # messages.VelocityCommand or None
    mission_state: str | None = None
    truth_T_cam_body: Any = None  # 4x4 ndarray or None
    extra: dict[str, Any] = field(default_factory=dict)  # sim state, map updates, ...
    step_s: float = 0.0  # wall time of Pipeline.step on this window
    step_cpu_s: float = 0.0  # the run loop thread's CPU time of that step


class Observer:
    """Base class: every hook is optional."""

    def on_start(self, info: RunInfo) -> None:
        pass

    def on_window(self, frame: Frame) -> None:
        pass

    def on_log(self, t_us: int, level: str, text: str) -> None:
        """State transitions, warnings, tuning changes (level: info|warn|error)."""

    def on_config(self, t_us: int, config: Any, changed: dict[str, Any]) -> None:
        """A new config took effect before the window starting at ``t_us``."""

    def close(self) -> None:
        pass


class ObserverGroup(Observer):
    """Fan out to several observers."""

    def __init__(self, observers: list[Observer] | None = None) -> None:
        self.observers = list(observers or [])

    def on_start(self, info: RunInfo) -> None:
        for o in self.observers:
            o.on_start(info)

    def on_window(self, frame: Frame) -> None:
        for o in self.observers:
            o.on_window(frame)

    def on_log(self, t_us: int, level: str, text: str) -> None:
        for o in self.observers:
            o.on_log(t_us, level, text)

    def on_config(self, t_us: int, config: Any, changed: dict[str, Any]) -> None:
        for o in self.observers:
            o.on_config(t_us, config, changed)

    def close(self) -> None:
        for o in self.observers:
            o.close()
