"""The simulator: scenario + flight + scene + propellers + sensor, one 5 ms window per step.

>>> sim = Simulator.from_scenario("hover-2m", seed=0, duration_s=1.0)
>>> out = sim.step()            # None = the scenario's scripted pilot
>>> out.events, out.T_cam_body  # raw distorted pixels, truth at the window end

Composition per window ``[t0, t1)``:

1. readout ticks of the window (5 kHz, jittered) give the sensor interval
   ``(a, b]`` (last tick of the previous window, last tick of this one);
2. the rotor angles and speeds at ``t0`` (sim-flight's :class:`Quadrotor`) define
   each blade's closed-form motion; the vehicle is stepped to ``t1`` with the
   command (body-frame :class:`VelocityCommand`) and the wind;
3. the slow field at ``b``: sky and clouds (key-framed), the sun, the UAV's
   silhouette (and the intruder's, and occluders) composited anti-aliased;
4. blade intervals of every visible disc pixel not hidden by something nearer;
5. the sensor model turns the ramps and intervals into events.

The rig follows the contract: the event camera sits 0.35 m above the UGV base
with ``T_ugv_cam`` = identity rotation (cam X = UGV forward, Y = left, Z = up).
Simulation clock starts at ``T0_US`` = 1_700_000_000_000_000.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import CameraModel, camera_rays, default_camera
from ..errors import InputError
from ..events import empty_events
from ..geometry import QuadGeometry, invert_T, make_T, rot_z
from ..messages import VelocityCommand
from ..rig import T_ugv_cam  # noqa: F401  (re-export: control imports it from here)
from ..rig import T_UGV_EVCAM as _T_UGV_CAM
from .propellers import PropellerParams, Rotor, disc_bboxes, disc_rim_points, rotor_overrides
from .recording import record
from .scenarios import Scenario, ScriptedPilot, get_scenario, list_scenarios  # noqa: F401  (re-export)
from .scene import DiscOccluder, Lighting, Sky, composite, render_silhouette, silhouette_points, uav_parts
from .sensor_kernels import fill_window
from .sensor_model import EventSensor, SensorParams
from .step import T0_US, WINDOW_US, DepthSample, StepOutput


def _wind_model(scn: Scenario, seed: int):
    try:
        from .wind import WindModel
    except ImportError:
        return None
    return WindModel(scn.wind_mps, math.radians(scn.wind_dir_deg), turbulence=scn.turbulence,
                     gusts=scn.turbulence, seed=seed)


def _uav_sensors(seed: int):
    try:
        from .sensors import GpsSensor, VioSensor
    except ImportError:
        return None, None
    try:
        return VioSensor(seed=seed), GpsSensor(seed=seed + 1)
    except TypeError:  # pragma: no cover (contract drift)
        return None, None


class Simulator:
    """A running simulation; see the module docstring."""

    def __init__(self, scenario: Scenario, seed: int = 0, camera: CameraModel | None = None,
                 geometry: QuadGeometry | None = None, sensor_params: SensorParams | None = None,
                 prop_params: PropellerParams | None = None, lighting: Lighting | None = None):
        self.scenario = scn = scenario
        self.seed = int(seed)
        self.camera = camera or default_camera()
        self.geometry = geometry or QuadGeometry()
        self.window_us = WINDOW_US
        self.t_start_us = T0_US
        self.t_us = T0_US
        self.duration_s = float(scn.duration_s)
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise InputError(f"duration must be positive, got {scn.duration_s}")
        self.n_windows = int(math.ceil(self.duration_s * 1e6 / self.window_us))
        self.k = 0
        rng = np.random.default_rng(self.seed)
        self._init_world(scn)
        cam0 = self._T_world_cam(0.0)[:3, 3]
        self._init_uavs(scn, cam0)
        self.vio, self.gps = _uav_sensors(self.seed + 4)
        self._init_depth_cameras(scn)
        self._init_scene(scn, lighting, sensor_params, prop_params)
        self.rays = np.ascontiguousarray(camera_rays(self.camera), dtype=np.float64)
        self.parts = uav_parts(self.geometry)
        n_pix = self.camera.width * self.camera.height
        self._S0 = np.zeros(n_pix, np.float32)
        self._S1 = np.zeros(n_pix, np.float32)
        self._valid = np.zeros(n_pix, np.int64)
        self._disc_scratch = np.full(n_pix, -1, np.int64)  # rotor_overrides' nearest-disc scratch
        self._last_tick = None
        self._occluder_center = None
        self.full_scan = False
        """Scan every pixel every window (reference for the sparse scan; slower, same events)."""
        self._pwm_phase = rng.uniform(0, 1e6 / max(self.prop_params.led_pwm_hz, 1.0), 8)
        self._render_events = True

    def _init_world(self, scn: Scenario) -> None:
        """The scenario's world (trees, grass), the UGV's start and drive path."""
        self.world = None
        ugv0 = np.zeros(3)
        self.ugv_path = None
        if scn.world:
            from .world import World

            self.world = World.scene(scn.world, seed=self.seed)
            ugv0 = np.array(self.world.ugv_start, dtype=float)
            if scn.ugv_speed_mps > 0 and self.world.drive_path:
                self.ugv_path = np.asarray(self.world.drive_path, dtype=float)
        self.ugv_start = ugv0
        self.ugv_yaw = 0.0
        self._ugv_drive = None  # (x, y, yaw, t_s, v, omega) once set_ugv_velocity() is used

    def _init_uavs(self, scn: Scenario, cam0: np.ndarray) -> None:
        """The UAV (and the intruder), the scripted pilot and the wind; the hover settled in the wind."""
        from .dynamics import Quadrotor, QuadrotorParams

        qp = QuadrotorParams(geometry=self.geometry)
        yaw0 = math.radians(scn.yaw_deg)
        if scn.profile == "takeoff-land":
            p0 = cam0 + np.array([1.0, 0.0, 0.0])
            p0[2] = qp.gear_height_m
            self.quad = Quadrotor(qp, p0, yaw0, landed=True, rng=np.random.default_rng(self.seed + 1))
        else:
            p0 = cam0 + np.array([0.0, 0.0, scn.altitude_m])
            self.quad = Quadrotor(qp, p0, yaw0, landed=False, rng=np.random.default_rng(self.seed + 1))
        self.pilot = ScriptedPilot(scn, self.seed, cam0, yaw0)
        self.intruder = None
        if scn.intruder:
            pi0 = cam0 + np.array([1.5, 0.0, 3.0])
            self.intruder = Quadrotor(QuadrotorParams(geometry=self.geometry), pi0, 1.2, landed=False,
                                      rng=np.random.default_rng(self.seed + 2))
        self.wind = _wind_model(scn, self.seed + 3) if scn.wind_mps > 0 else None
        # settle the hover in the wind before t = 0 (the velocity loop's integrators take the wind up),
        # so a recording starts in a steady hover rather than with a gust-like transient
        self._flight_t0_s = 0.0
        if scn.profile != "takeoff-land" and self.wind is not None:
            self._flight_t0_s = 12.0
            n_settle = int(self._flight_t0_s / 0.005)
            for i in range(n_settle):
                c = self.pilot.command(T0_US, 0.0, self.quad, cam0)
                self.quad.step(0.005, c, self.wind.sample(i * 0.005, self.quad.p_world))

    def _init_depth_cameras(self, scn: Scenario) -> None:
        """The UAV's depth camera and the UGV's forward camera (world scenarios with depth)."""
        self.depth_sensor = None
        if self.world is not None and scn.depth:
            from .world_sensors import DepthCamera, uav_depth_sensor

            d = uav_depth_sensor(self.seed + 5)
            self.depth_sensor = DepthCamera(d.cam.with_size(320, 180), d.T_mount_cam, d.max_range_m,
                                            d.noise_coeff_per_m, self.seed + 5)
        self._next_depth_us = T0_US
        self.ugv_camera = None
        if self.world is not None and scn.depth:
            from .world_sensors import DepthCamera, ugv_camera_sensor

            u = ugv_camera_sensor(self.seed + 8)
            self.ugv_camera = DepthCamera(u.cam.with_size(320, 180), u.T_mount_cam, u.max_range_m,
                                          u.noise_coeff_per_m, self.seed + 8)
        self._next_ugv_cam_us = T0_US

    def _init_scene(self, scn: Scenario, lighting, sensor_params, prop_params) -> None:
        """Lighting, sky, the event sensor and the propeller model."""
        self.lighting = lighting or (Lighting.night() if scn.night else Lighting())
        if not scn.sun or scn.night:
            self.lighting = _replace(self.lighting, sun=False)
        self.lighting = _replace(self.lighting, cloud_cover=scn.clouds)
        sp = sensor_params or (SensorParams().night() if scn.night else SensorParams())
        if scn.shot_noise_hz is not None:
            sp = _replace(sp, shot_noise_hz=float(scn.shot_noise_hz))
        self.sensor_params = sp
        self.prop_params = prop_params or (PropellerParams(led=True, blade_intensity=self.lighting.body_intensity)
                                           if scn.night else PropellerParams())
        R_world_cam = self._T_world_cam(0.0)[:3, :3]
        self.sky = Sky(self.camera, R_world_cam, self.lighting, seed=self.seed + 6,
                       pose_fn=lambda t_rel_us: self._T_world_cam(t_rel_us * 1e-6))
        self.sensor = EventSensor(self.camera.width, self.camera.height, sp, seed=self.seed + 7, origin_us=T0_US)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_scenario(cls, name: str, seed: int = 0, duration_s: float | None = None,
                      camera: CameraModel | None = None, geometry: QuadGeometry | None = None,
                      sensor_params: SensorParams | None = None, prop_params: PropellerParams | None = None,
                      **overrides) -> "Simulator":
        """The named scenario (see :func:`list_scenarios`) with overrides of any :class:`Scenario` field."""
        scn = get_scenario(name, duration_s=duration_s, **overrides)
        return cls(scn, seed=seed, camera=camera, geometry=geometry, sensor_params=sensor_params,
                   prop_params=prop_params)

    # ------------------------------------------------------------------ rig
    def _ugv_xy(self, t_s: float) -> np.ndarray:
        if self.ugv_path is None:
            return self.ugv_start[:2].copy()
        d = self.scenario.ugv_speed_mps * t_s
        path = self.ugv_path
        seg = np.diff(path, axis=0)
        lens = np.hypot(seg[:, 0], seg[:, 1])
        cum = np.concatenate(([0.0], np.cumsum(lens)))
        d = min(d, cum[-1])
        i = int(np.clip(np.searchsorted(cum, d, side="right") - 1, 0, len(seg) - 1))
        f = (d - cum[i]) / max(lens[i], 1e-9)
        return path[i] + f * seg[i]

    def _T_world_ugv(self, t_s: float) -> np.ndarray:
        if self._ugv_drive is not None:
            x, y, yaw = self._ugv_unicycle_at(t_s)
            return make_T(rot_z(yaw), (x, y, 0.0))
        xy = self._ugv_xy(t_s)
        return make_T(rot_z(self.ugv_yaw), (xy[0], xy[1], 0.0))

    # UGV velocity hook (mapping): drive the UGV as a unicycle instead of the scripted path
    def set_ugv_velocity(self, v_mps: float, omega_radps: float) -> None:
        """Command the UGV base (forward speed m/s, yaw rate rad/s, held until the next call).

        The first call switches the UGV from the scenario's scripted path to a
        unicycle starting at its current pose. The sky (clouds, sun) follows the
        camera heading at each 100 ms sky key frame.
        """
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            raise InputError("UGV velocity command must be finite")
        t_s = (self.t_us - self.t_start_us) * 1e-6
        if self._ugv_drive is None:
            xy = self._ugv_xy(t_s)
            x, y, yaw = float(xy[0]), float(xy[1]), float(self.ugv_yaw)
        else:
            x, y, yaw = self._ugv_unicycle_at(t_s)
        self._ugv_drive = (x, y, yaw, t_s, float(v_mps), float(omega_radps))

    def _ugv_unicycle_at(self, t_s: float) -> tuple[float, float, float]:
        x, y, yaw, t0, v, w = self._ugv_drive
        dt = t_s - t0
        if abs(w) > 1e-9:
            y1 = yaw + w * dt
            return x + v / w * (math.sin(y1) - math.sin(yaw)), y - v / w * (math.cos(y1) - math.cos(yaw)), y1
        return x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw

    def _T_world_cam(self, t_s: float) -> np.ndarray:
        return self._T_world_ugv(t_s) @ _T_UGV_CAM

    @property
    def done(self) -> bool:
        return self.k >= self.n_windows

    # ------------------------------------------------------------------ event rendering on / off
    @property
    def render_events(self) -> bool:
        """Whether :meth:`step` renders events (see :meth:`set_render_events`)."""
        return self._render_events

    def set_render_events(self, enabled: bool) -> None:
        """Turn event rendering off (or back on) from the next :meth:`step`.

        Off, a step only flies the vehicles and samples the VIO / GPS / depth /
        UGV sensors; ``out.events`` is empty and the scene, blades and event
        sensor cost nothing (a closed loop that no longer needs events, e.g.
        after the land command, runs many times faster). The flight, the truth
        poses and the other sensors are exactly those of a rendering run with the
        same seed. Turned back on, the event sensor restarts like at t = 0 (pixel
        references reset to the scene at that window, no burst of stale events);
        the events from then on differ from those of a run that never stopped.
        """
        enabled = bool(enabled)
        if enabled and not self._render_events:
            self.sensor.restart()  # re-initialised from the scene on the next rendered window
        self._render_events = enabled

    # ------------------------------------------------------------------ step
    def step(self, cmd: VelocityCommand | None = None) -> StepOutput:
        """Advance one 5 ms window. ``cmd`` (body frame) overrides the scripted pilot.

        ``out.events`` is empty while event rendering is off (:meth:`set_render_events`).
        """
        sens = self.sensor
        t0 = self.t_us
        t1 = t0 + self.window_us
        t_s = (t0 - self.t_start_us) * 1e-6
        t1_s = (t1 - self.t_start_us) * 1e-6
        ks = sens.tick_index_range(t0, t1)
        ticks = sens.tick_times_rel(ks)
        Tp = sens.params.readout_period_us
        a = self._last_tick if self._last_tick is not None else (float(ticks[0]) - Tp if ticks.size else
                                                                 t0 - T0_US - Tp)
        b = float(ticks[-1]) if ticks.size else a
        # ---------------------------------------------------------- flight
        quad = self.quad
        ang0, rpm0 = quad.rotor_angle_rad, quad.rotor_rpm
        T_world_cam0 = self._T_world_cam(t_s)
        if cmd is None:
            v_ugv = (self._T_world_cam(t_s + 0.1)[:3, 3] - T_world_cam0[:3, 3]) / 0.1
            cmd = self.pilot.command(t0, t_s, quad, T_world_cam0[:3, 3], v_ugv)
        wind = self.wind.sample(t_s + self._flight_t0_s, quad.p_world) if self.wind is not None else None
        quad.step(self.window_us * 1e-6, cmd, wind)
        i_state = None
        if self.intruder is not None:
            iq = self.intruder
            i_state = (iq.rotor_angle_rad, iq.rotor_rpm)
            c = T_world_cam0[:3, 3]
            rel = iq.p_world - c
            ang = math.atan2(rel[1], rel[0])
            tgt = c + np.array([1.5 * math.cos(ang + 0.25), 1.5 * math.sin(ang + 0.25), 3.0])
            vw = 1.2 * (tgt - iq.p_world)
            cy, sy = math.cos(iq.yaw), math.sin(iq.yaw)
            icmd = VelocityCommand(t0, cy * vw[0] + sy * vw[1], -sy * vw[0] + cy * vw[1], float(vw[2]), 0.3)
            iwind = self.wind.sample(t_s + self._flight_t0_s, iq.p_world) if self.wind is not None else None
            iq.step(self.window_us * 1e-6, icmd, iwind)
        # ---------------------------------------------------------- geometry at t1
        T_world_ugv = self._T_world_ugv(t1_s)
        T_world_cam = T_world_ugv @ _T_UGV_CAM
        T_cam_world = invert_T(T_world_cam)
        T_world_body = quad.T_world_body
        T_cam_body = T_cam_world @ T_world_body
        if self._render_events:
            ev = self._render(t0, a, b, ticks, T_cam_world, T_cam_body, ang0, rpm0, i_state, t1_s)
        else:
            ev = empty_events(0)
            self._last_tick = b
        # ---------------------------------------------------------- UAV sensors
        vio = gps = depth = None
        if self.vio is not None:
            vio = self.vio.sample(t1_s, T_world_body, quad.v_world, quad.omega_body, t_us=t1)
        if self.gps is not None:
            gps = self.gps.sample(t1_s, T_world_body, quad.v_world, t_us=t1)
        if self.depth_sensor is not None and t1 >= self._next_depth_us:
            img, T_wc = self.depth_sensor.render(self.world, T_world_body)
            depth = DepthSample(t1, img, self.depth_sensor.cam, T_wc)
            self._next_depth_us += int(1e6 / 30.0)
        ugv_image = None
        if self.ugv_camera is not None and t1 >= self._next_ugv_cam_us:
            d, T_wc = self.ugv_camera.render(self.world, T_world_ugv)
            gray = np.where(np.isfinite(d), np.clip(255.0 * (1.0 - d / self.ugv_camera.max_range_m), 0, 255), 230.0)
            ugv_image = DepthSample(t1, gray.astype(np.uint8), self.ugv_camera.cam, T_wc)
            self._next_ugv_cam_us += 100_000
        self.t_us = t1
        self.k += 1
        return StepOutput(t0, t1, ev, T_cam_body, T_world_body, T_world_ugv, vio, depth, gps, quad.mode,
                          self.done, cmd, quad.v_world, quad.omega_body, quad.rotor_rpm,
                          None if self.intruder is None else self.intruder.T_world_body, ugv_image)

    def _render(self, t0: int, a: float, b: float, ticks: np.ndarray, T_cam_world: np.ndarray,
                T_cam_body: np.ndarray, ang0, rpm0, i_state, t1_s: float) -> np.ndarray:
        """Events of the window: scene at ``b``, blade intervals in ``(a, b]``, sensor readout."""
        sens = self.sensor
        t1 = t0 + self.window_us
        regions: list = []
        L = self.lighting
        W = self.camera.width
        n_pix = W * self.camera.height
        bodies = [(T_cam_body, ang0, rpm0, 0)]
        if self.intruder is not None:
            bodies.append((T_cam_world @ self.intruder.T_world_body, i_state[0], i_state[1], 1))
        bodies.sort(key=lambda b_: -b_[0][2, 3])  # far to near
        layers = []  # (coverage patch, linear intensity, depth) in compositing order
        rotors, rotor_depth = [], []
        for T_cb, ang, rpm, which in bodies:
            depth = T_cb[2, 3]
            Rcp = T_cb[:3, :3]
            for i, pos in enumerate(self.geometry.rotor_positions_body):
                rotors.append(Rotor(Rcp @ pos + T_cb[:3, 3], Rcp, self.geometry.prop_radius_m, float(ang[i]),
                                    int(self.geometry.spin_directions[i]), float(rpm[i]) * 2 * math.pi / 60,
                                    float(t0 - T0_US), self.prop_params, float(self._pwm_phase[(4 * which + i) % 8])))
                rotor_depth.append(depth)
        occluders = self._occluders(t1_s, T_cam_body)
        # every outline point of the window in one projection call (element-wise: the same pixels as one call each)
        shapes = [(silhouette_points(T_cb, self.parts), self.parts) for T_cb, _, _, _ in bodies]
        shapes += [(silhouette_points(occ.T_cam_obj, occ_parts), occ_parts)
                   for occ in occluders for occ_parts in [occ.parts()]]
        pts = [p for p, _ in shapes] + [disc_rim_points(rotors)]
        uv = self.camera.project(np.concatenate(pts))
        cuts = np.cumsum([p.shape[0] for p in pts])[:-1]
        uvs = np.split(uv, cuts)
        for k, (p_k, parts_k) in enumerate(shapes):
            patch = render_silhouette(self.camera, None, parts_k, projected=(p_k, uvs[k]))
            if patch is not None:
                regions.append(_patch_box(patch))
                if k < len(bodies):
                    layers.append((patch, L.body_intensity, bodies[k][0][2, 3] - 0.01))
                else:
                    layers.append((patch, L.occluder_intensity, float(occluders[k - len(bodies)].center_cam[2])))
        boxes = disc_bboxes(self.camera, rotors, projected=(pts[-1], uvs[-1]))
        regions.extend(bx for bx in boxes if bx is not None)
        # ---------------------------------------------------------- slow field (lazy: only the scanned pixels)
        sky_key = self.sky.key(b)
        scan = sens.plan(a, b, regions, sky_key, full_scan=self.full_scan)
        S0, S1 = self._S0, self._S1
        wid = sens.window_index + 1
        if scan is None:
            self.sky.field(b, out=S1)
            self._valid[:] = wid
        else:
            k, K0, K1, T0k, T1k = sky_key
            ka, K0a, K1a, T0a, T1a = self.sky.key(a)
            # sky at b for the scanned pixels, and at a for those not computed in the previous window
            fill_window(scan, K0, K1, (b - T0k) / (T1k - T0k), S1, self._valid, wid, K0a, K1a,
                        (a - T0a) / (T1a - T0a), S0)
        masks = []  # (depth, flat bool mask) of everything composited so far
        for patch, intensity, depth in layers:
            occ_idx = composite(S1, W, patch, intensity, L.dark)
            if occ_idx is not None:
                m = np.zeros(n_pix, bool)
                m[occ_idx] = True
                masks.append((depth, m))
        rot_occ = []
        for depth in rotor_depth:
            ms = [m for d, m in masks if d < depth]
            rot_occ.append(None if not ms else (ms[0] if len(ms) == 1 else np.logical_or.reduce(ms)))
        prop = rotor_overrides(self.camera, self.rays, rotors, S1, rot_occ, a, b, L.dark_level, boxes=boxes,
                               scratch=self._disc_scratch)
        if not sens.initialized:
            sens.initialize(S1, b)
            S0[:] = S1
        ev = sens.readout(t0, t1, S0, S1, a, b, ticks, prop, scan) if ticks.size else empty_events(0)
        self._S0, self._S1 = S1, S0
        self._last_tick = b
        return ev

    def _occluders(self, t_s: float, T_cam_body: np.ndarray) -> list[DiscOccluder]:
        scn = self.scenario
        if scn.occlusion is None:
            return []
        t_in, dur = scn.occlusion_start_s, scn.occlusion_duration_s
        slide = 0.2  # seconds to slide fully in / out
        if t_s < t_in - slide or t_s > t_in + dur + slide:
            self._occluder_center = None
            return []
        R_prop = self.geometry.prop_radius_m
        if self._occluder_center is None:
            if scn.occlusion == "one":
                pos = self.geometry.rotor_positions_body[scn.occluded_rotor % self.geometry.n_rotors]
                target = T_cam_body[:3, :3] @ pos + T_cam_body[:3, 3]
                extent = 2.0 * R_prop
            else:
                target = T_cam_body[:3, 3].copy()
                extent = float(np.max(np.linalg.norm(self.geometry.rotor_positions_body, axis=1))) + 2.2 * R_prop
            frac = 0.4  # the occluder sits at 40 % of the distance to the UAV
            self._occluder_center = (target * frac, extent * frac)
        center, radius = self._occluder_center
        # slide in from the side (+x in the image) before t_in, out after t_in + dur
        if t_s < t_in:
            f = (t_in - t_s) / slide
        elif t_s > t_in + dur:
            f = (t_s - t_in - dur) / slide
        else:
            f = 0.0
        offset = np.array([f * 2.2 * radius, 0.0, 0.0])
        return [DiscOccluder(center + offset, radius)]

    # ------------------------------------------------------------------ recording
    def run_to_mcap(self, path, duration_s: float | None = None, progress: bool = True) -> dict:
        """Simulate to ``path`` (.mcap) like a real bag (see the module docstring of :mod:`evperiscope.sim`)."""
        return record(self, path, duration_s=duration_s, progress=progress)


def _patch_box(patch) -> tuple[int, int, int, int]:
    u0, v0, cov = patch
    return (u0, v0, u0 + cov.shape[1], v0 + cov.shape[0])


def _replace(obj, **kw):
    from dataclasses import replace

    return replace(obj, **kw)
