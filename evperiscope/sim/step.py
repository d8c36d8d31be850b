"""What one simulator step returns, and the simulation clock."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import CameraModel
from ..messages import VelocityCommand

T0_US = 1_700_000_000_000_000
"""Simulation clock origin (an epoch-like stamp, like a real bag)."""
WINDOW_US = 5000


@dataclass
class DepthSample:
    t_us: int
    image: np.ndarray
    """float32 HxW metres, NaN = no return."""
    cam: CameraModel
    T_world_cam: np.ndarray


@dataclass
class StepOutput:
    t0_us: int
    t1_us: int
    events: np.ndarray = field(repr=False)
    T_cam_body: np.ndarray = field(repr=False)
    T_world_uav: np.ndarray = field(repr=False)
    T_world_ugv: np.ndarray = field(repr=False)
    vio: object = None
    depth: DepthSample | None = None
    gps: object = None
    mode: str = ""
    done: bool = False
    cmd: VelocityCommand | None = None
    v_world_uav: np.ndarray | None = field(default=None, repr=False)
    omega_body_uav: np.ndarray | None = field(default=None, repr=False)
    rotor_rpm: np.ndarray | None = field(default=None, repr=False)
    T_world_intruder: np.ndarray | None = field(default=None, repr=False)
    ugv_image: DepthSample | None = None
    """UGV forward camera (10 Hz, mono8 shaded by depth: near = bright; grass blocks it), world scenarios only."""
