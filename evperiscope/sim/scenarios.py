"""Named simulation scenarios and their scripted command profiles.

A :class:`Scenario` is a frozen description (flight profile, lighting, wind,
intruder, occlusions, world); every field can be overridden
(``Simulator.from_scenario(name, seed=..., duration_s=..., camera=..., geometry=..., **fields)``
or :func:`get_scenario` with keyword overrides), so recordings with other lenses,
geometries, trajectories and noise levels are one call away.

The scripted profile plays the pilot / companion computer: a position hold
above the ground robot's camera with small, smooth wander (what a PX4 hovering
on VIO looks like from below), sent as body-frame velocity setpoints at 200 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ..errors import InputError
from ..messages import VehicleAction, VelocityCommand


@dataclass(frozen=True)
class Scenario:
    name: str
    help: str
    duration_s: float = 60.0
    profile: str = "hover"
    """'hover' (hold above the camera), 'takeoff-land', 'follow' (UGV drives, UAV follows)."""
    altitude_m: float = 2.0
    """Hover height of the UAV body above the event camera (m)."""
    yaw_deg: float = 20.0
    """Yaw of the UAV relative to the UGV (deg)."""
    wander_m: float = 0.04
    """Amplitude of the slow hover wander (m)."""
    night: bool = False
    wind_mps: float = 1.5
    """Mean wind at 6.1 m (m/s); 10-15 mph = 4.5-6.7 m/s."""
    wind_dir_deg: float = 30.0
    turbulence: bool = True
    intruder: bool = False
    occlusion: str | None = None
    """None, 'one' (a propeller hidden) or 'all' (total occlusion)."""
    occlusion_start_s: float = 3.0
    occlusion_duration_s: float = 2.0
    occluded_rotor: int = 1
    world: str | None = None
    """Name of a :meth:`evperiscope.sim.world.World.scene` (trees, grass) for depth rendering."""
    ugv_speed_mps: float = 0.0
    clouds: float = 0.45
    """Cloud cover 0-1."""
    sun: bool = True
    shot_noise_hz: float | None = None
    """Override of the sensor's shot-noise rate per pixel (None: 0.3 Hz by day, 5 Hz at night)."""
    depth: bool = True
    """Render the UAV's depth camera when the scenario has a world."""


_HOVER = "Table 1 protocol: stationary UGV, UAV hovering {h} m above the camera with small motions"

SCENARIOS: dict[str, Scenario] = {}


def _add(s: Scenario) -> None:
    SCENARIOS[s.name] = s


for _h in (0.5, 1.0, 2.0, 4.0, 6.0):
    _n = f"hover-{_h:g}m"
    _add(Scenario(_n, _HOVER.format(h=f"{_h:g}"), altitude_m=_h, wander_m=0.02 + 0.01 * _h))
_add(Scenario("wind", "hover at 1.5 m in 12.5 mph (5.6 m/s) wind with Dryden turbulence and gusts",
              altitude_m=1.5, wind_mps=5.6, wander_m=0.03))
_add(Scenario("night", "hover at 1.5 m at night: dark sky, LED propellers with PWM flicker, 5 Hz shot noise",
              altitude_m=1.5, night=True, sun=False, clouds=0.3))
_add(Scenario("intruder", "hover at 1.5 m while a second quadrotor circles 3 m above the camera",
              altitude_m=1.5, intruder=True))
_add(Scenario("occlusion", "hover at 1.5 m; the front-right propeller is hidden from 3 s to 5 s",
              altitude_m=1.5, occlusion="one", occlusion_start_s=3.0, occlusion_duration_s=2.0,
              duration_s=20.0))
_add(Scenario("blackout", "hover at 1.5 m; all four propellers hidden for exactly 1 s from 3 s, then visible",
              altitude_m=1.5, occlusion="all", occlusion_start_s=3.0, occlusion_duration_s=1.0,
              duration_s=20.0))
_add(Scenario("takeoff-land", "take off 1 m beside the UGV, fly over the camera at 1.5 m, descend to 0.5 m, "
              "return and land", profile="takeoff-land", altitude_m=1.5, duration_s=40.0))
_add(Scenario("orchard", "UGV drives along a row of trees at 0.4 m/s, UAV follows 1.5 m above the camera "
              "(depth camera renders the trees)", profile="follow", world="orchard", altitude_m=1.5,
              ugv_speed_mps=0.4, duration_s=60.0))
_add(Scenario("foliage", "UGV in tall grass beside a tree, UAV hovering 1.5 m above the camera "
              "(depth camera sees grass and tree)", profile="follow", world="foliage", altitude_m=1.5,
              ugv_speed_mps=0.0, duration_s=60.0))


def list_scenarios() -> list[tuple[str, str]]:
    """(name, one-line help) of every scenario, in listing order."""
    return [(s.name, s.help) for s in SCENARIOS.values()]


def get_scenario(name: str, **overrides) -> Scenario:
    """The named scenario with field overrides; unknown names raise a one-line InputError."""
    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    s = SCENARIOS[name]
    known = {f.name for f in fields(Scenario)}
    bad = [k for k in overrides if k not in known]
    if bad:
        raise InputError(f"unknown scenario field(s) {', '.join(bad)}; known: {', '.join(sorted(known))}")
    return replace(s, **{k: v for k, v in overrides.items() if v is not None})


# ---------------------------------------------------------------- scripted profile

class ScriptedPilot:
    """Position hold (PX4-like P loop on position, output body-frame velocity) along the scenario's plan."""

    def __init__(self, scn: Scenario, seed: int, cam_world0: np.ndarray, yaw0_rad: float):
        self.scn = scn
        rng = np.random.default_rng(seed + 7919)
        self.freqs = rng.uniform(0.05, 0.25, (3, 3))
        self.phases = rng.uniform(0, 2 * np.pi, (3, 3))
        self.amps = np.array([1.0, 1.0, 0.5])[:, None] * rng.uniform(0.4, 1.0, (3, 3)) / 1.8
        self.yaw_target = yaw0_rad
        self.cam0 = np.asarray(cam_world0, dtype=float)
        self.start_xy = None
        self._sent = set()

    def wander(self, t_s: float) -> np.ndarray:
        w = self.scn.wander_m
        return w * (self.amps * np.sin(2 * np.pi * self.freqs * t_s + self.phases)).sum(axis=1)

    def _track(self, t_us: int, p, v, yaw, target, v_ff=(0.0, 0.0, 0.0), vmax=1.0) -> VelocityCommand:
        kp = 1.2
        vw = kp * (np.asarray(target) - p) + np.asarray(v_ff)
        nxy = math.hypot(vw[0], vw[1])
        if nxy > vmax:
            vw[:2] *= vmax / nxy
        vw[2] = min(max(float(vw[2]), -0.6), 0.8)  # np.clip's value, without its per-call overhead
        c, s = math.cos(yaw), math.sin(yaw)
        bx, by = c * vw[0] + s * vw[1], -s * vw[0] + c * vw[1]
        err = (self.yaw_target - yaw + math.pi) % (2 * math.pi) - math.pi
        return VelocityCommand(int(t_us), float(bx), float(by), float(vw[2]), min(max(1.0 * err, -0.5), 0.5))

    def command(self, t_us: int, t_s: float, quad, cam_world: np.ndarray, v_ugv=(0.0, 0.0, 0.0)):
        scn = self.scn
        p, v, yaw = quad.p_world, quad.v_world, quad.yaw
        above = cam_world + np.array([0.0, 0.0, scn.altitude_m])
        if scn.profile in ("hover", "follow"):
            return self._track(t_us, p, v, yaw, above + self.wander(t_s), v_ff=v_ugv)
        # takeoff-land
        T = scn.duration_s
        if self.start_xy is None:
            self.start_xy = p[:2].copy()
        mode = quad.mode
        if t_s < 0.5:
            return None
        if "arm" not in self._sent:
            self._sent.add("arm")
            return VelocityCommand(int(t_us), action=VehicleAction.ARM)
        if "takeoff" not in self._sent and t_s >= 1.0:
            self._sent.add("takeoff")
            return VelocityCommand(int(t_us), action=VehicleAction.TAKEOFF)
        if mode in ("armed", "takeoff", "disarmed") and "land" not in self._sent:
            return None
        if t_s < T - 12.0:
            return self._track(t_us, p, v, yaw, above + self.wander(t_s), vmax=0.6)
        if t_s < T - 8.0:
            low = cam_world + np.array([0.0, 0.0, 0.5])
            return self._track(t_us, p, v, yaw, low, vmax=0.4)
        if t_s < T - 4.0:
            back = np.array([self.start_xy[0], self.start_xy[1], cam_world[2] + 0.6])
            return self._track(t_us, p, v, yaw, back, vmax=0.6)
        if "land" not in self._sent:
            self._sent.add("land")
            return VelocityCommand(int(t_us), action=VehicleAction.LAND)
        return None
