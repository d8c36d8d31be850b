"""The simulated quadrotor as a PX4-like MAVLink vehicle on loopback UDP.

:class:`SimVehicle` speaks the part of PX4's MAVLink interface the
:class:`~evperiscope.control.mavlink_link.MavlinkLink` uses, so the closed loop
can be flown over the same link a real UAV uses:

- sends ``HEARTBEAT`` (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, armed flag, PX4
  custom mode), ``EXTENDED_SYS_STATE`` (landed state) and ``LOCAL_POSITION_NED``;
- answers ``COMMAND_LONG`` with ``COMMAND_ACK``: ``COMPONENT_ARM_DISARM``,
  ``NAV_TAKEOFF`` (denied unless armed; altitude from ``MIS_TAKEOFF_ALT``,
  settable with ``PARAM_SET``), ``NAV_LAND``, ``DO_SET_MODE`` (OFFBOARD
  accepted only while a setpoint stream is alive -- like PX4, which refuses
  the switch otherwise -- and AUTO.LOITER / AUTO.LAND);
- accepts ``SET_POSITION_TARGET_LOCAL_NED`` in ``MAV_FRAME_BODY_NED`` /
  ``BODY_OFFSET_NED`` with velocity + yaw rate, converts FRD -> FLU and, in
  offboard mode, hands it to the simulator as a ``VelocityCommand``;
- sends ``ATTITUDE`` (roll, pitch, yaw of body FRD in NED, body rates) at
  ``attitude_hz`` (default 50 Hz, a PX4-like stream rate) once
  :meth:`update_state` is given the simulated UAV's orientation
  (``R_world_body``, ENU/FLU). The angles are not the truth: like PX4's EKF2
  output they carry a constant per-vehicle bias (``attitude_bias_deg``, roll
  and pitch; default drawn once from N(0, 0.1 deg) with ``seed``) plus white
  noise (``attitude_noise_deg``, 0.25 deg std per sample and per angle, yaw
  too), from a seeded RNG. Given ``t_us`` (the simulated time, pipeline us),
  the vehicle's ``time_boot_ms`` follows the *simulated* clock (boot =
  ``boot_t_us``, default the first ``t_us`` seen), so a closed loop running
  faster than real time still sees the simulated sample ages;
- offboard-loss failsafe: in offboard mode, no setpoint for ``offboard_timeout_s``
  (0.5 s of wall-clock time, PX4's ``COM_OF_LOSS_T``) -> hold (zero velocity).

It does not step the simulation itself: the closed loop calls :meth:`poll`,
passes :meth:`command_for_sim` to ``Simulator.step`` and reports the new
state back with :meth:`update_state`. It sends to the link's loopback
address (``udpout:127.0.0.1:14540`` by default), as PX4 SITL does, from a
socket bound to 127.0.0.1 (an ephemeral port) and connected to the link, so it
hears the link only; the link answers to where the heartbeats came from.
"""

from __future__ import annotations

import math
import select
import time
from collections import deque

import numpy as np

from .mavlink_link import (MODE_CODES, command_from_setpoint, drain_messages, mavlink2, mavutil, pin_udp_socket,
                           px4_custom_mode)
from ..geometry import euler_zyx_from_rot
from ..messages import VehicleAction, VelocityCommand

DEFAULT_VEHICLE_URL = "udpout:127.0.0.1:14540"

_R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""World ENU -> NED (x north = ENU y, y east = ENU x, z down)."""
_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
"""Body FRD -> FLU (its own inverse)."""


def frd_ned_attitude(R_world_body) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of PX4's ZYX Euler angles (body FRD in NED) for ``R_world_body``
    (body FLU in world ENU). Roll is the same, pitch changes sign (nose up: FLU pitch < 0, FRD > 0),
    yaw = pi/2 - the ENU yaw."""
    R = _R_NED_ENU @ np.asarray(R_world_body, dtype=float)[:3, :3] @ _R_FLU_FRD
    roll, pitch, yaw = euler_zyx_from_rot(R)
    return float(roll), float(pitch), float(yaw)


class SimVehicle:
    """PX4-like MAVLink responder around the simulated quadrotor."""

    def __init__(self, url: str = DEFAULT_VEHICLE_URL, *, system_id: int = 1, component_id: int = 1,
                 takeoff_altitude_m: float = 2.5, offboard_timeout_s: float = 0.5,
                 heartbeat_hz: float = 2.0, telemetry_hz: float = 50.0, attitude_hz: float = 50.0,
                 attitude_noise_deg: float = 0.25, attitude_bias_deg: tuple[float, float] | None = None,
                 seed: int = 0, boot_t_us: int | None = None) -> None:
        """``attitude_*``: the ``ATTITUDE`` stream and its error model (module docstring; deg, per
        angle); ``seed``: its RNG; ``boot_t_us``: simulated time (us) of ``time_boot_ms = 0``."""
        self.conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id,
                                               dialect="common")
        pin_udp_socket(self.conn)
        self.takeoff_altitude_m = float(takeoff_altitude_m)
        self.offboard_timeout_s = offboard_timeout_s
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.telemetry_period_s = 1.0 / telemetry_hz
        self.mode = "posctl"
        self.armed = False
        self.in_air = False
        self.altitude_m = 0.0
        self.p_ned = (0.0, 0.0, 0.0)
        self.v_ned = (0.0, 0.0, 0.0)
        self._actions: deque[VehicleAction] = deque()
        self._setpoint: VelocityCommand | None = None
        self._setpoint_wall = -math.inf
        self.setpoint_stamp_ms = -1
        self.n_setpoints = 0
        self.received: deque = deque(maxlen=1000)  # recent setpoint messages (tests)
        self.commands: list[tuple[int, int]] = []  # (command, result) answered
        self.failsafes = 0
        self._last_hb = -math.inf
        self._last_tel = -math.inf
        self._t0 = time.monotonic()
        self._boot_ms = 0
        self.attitude_period_s = 1.0 / attitude_hz
        self.attitude_noise_rad = math.radians(float(attitude_noise_deg))
        self._rng = np.random.default_rng(seed)
        bias = self._rng.normal(0.0, 0.1, 2) if attitude_bias_deg is None else attitude_bias_deg
        self.attitude_bias_rad = (math.radians(float(bias[0])), math.radians(float(bias[1])))
        self.boot_t_us = None if boot_t_us is None else int(boot_t_us)
        self.sim_t_us: int | None = None  # the simulated clock, once update_state() gets t_us
        self._R_world_body: np.ndarray | None = None
        self._omega_body: np.ndarray | None = None
        self._last_att = -math.inf  # s, wall clock
        self._last_att_us = -(1 << 62)  # us, simulated clock
        self.attitude_boot_ms = -1  # time_boot_ms of the last ATTITUDE sent
        self.n_attitude_sent = 0
        self.closed = False
        self._send_heartbeat(time.monotonic())

    # ------------------------------------------------------------ loop API
    def poll(self, timeout_s: float = 0.0, until_stamp_ms: int | None = None) -> None:
        """Handle everything received; with ``until_stamp_ms``, wait (at most ``timeout_s``)
        until a setpoint stamped at least that has arrived."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._drain()
            now = time.monotonic()
            self._housekeeping(now)
            if until_stamp_ms is None or self.setpoint_stamp_ms >= until_stamp_ms or now >= deadline:
                if until_stamp_ms is None and now < deadline:
                    self._wait(deadline - now)
                    continue
                return
            self._wait(min(deadline - now, 0.005))

    def command_for_sim(self, t_us: int) -> VelocityCommand:
        """The command the simulator's quadrotor executes this window (one action at a time)."""
        action = self._actions.popleft() if self._actions else VehicleAction.NONE
        sp = self._setpoint
        if self.mode == "offboard" and sp is not None:
            return VelocityCommand(int(t_us), sp.vx_mps, sp.vy_mps, sp.vz_mps, sp.yaw_rate_radps, action)
        return VelocityCommand(int(t_us), 0.0, 0.0, 0.0, 0.0, action, True)

    def update_state(self, altitude_m: float, landed: bool, p_world=None, v_world=None,
                     sim_mode: str | None = None, *, R_world_body=None, omega_body=None,
                     t_us: int | None = None) -> None:
        """Report the simulated vehicle's state (height above home, on the ground or not, and the
        simulated flight controller's own mode, which ends a takeoff or a landing when given).

        ``R_world_body``: the UAV's orientation (3x3 or 4x4, body FLU in world ENU) for the ``ATTITUDE``
        stream; ``omega_body``: its body rates (rad/s, FLU); ``t_us``: the simulated time of this state
        (us, the pipeline's clock), which then drives ``time_boot_ms`` and the attitude rate.
        """
        if t_us is not None:
            self.sim_t_us = int(t_us)
            if self.boot_t_us is None:
                self.boot_t_us = int(t_us)
        if R_world_body is not None:
            self._R_world_body = np.array(R_world_body, dtype=float)[:3, :3]
        if omega_body is not None:
            self._omega_body = np.asarray(omega_body, dtype=float).reshape(3)
        self.altitude_m = float(altitude_m)
        if sim_mode is not None:
            if self.mode == "takeoff" and sim_mode == "hold":
                self.mode = "hold"
            if self.mode == "land" and sim_mode == "disarmed" and landed:
                self.in_air = True  # touchdown handled below
        if p_world is not None:
            self.p_ned = (float(p_world[1]), float(p_world[0]), -float(p_world[2]))
        if v_world is not None:
            self.v_ned = (float(v_world[1]), float(v_world[0]), -float(v_world[2]))
        if self.mode == "takeoff" and self.altitude_m >= 0.95 * self.takeoff_altitude_m:
            self.mode = "hold"  # PX4 loiters after an AUTO.TAKEOFF
        if not landed:
            self.in_air = True
        elif self.in_air and self.mode == "land":
            self.in_air = False
            self.armed = False  # PX4 auto-disarms after landing
            self.mode = "hold"
        self._housekeeping(time.monotonic())

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ internals
    def _wait(self, dt: float) -> None:
        if dt <= 0:
            return
        try:
            select.select([self.conn.port.fileno()], [], [], dt)
        except (OSError, ValueError):
            time.sleep(dt)

    def _drain(self) -> None:
        drain_messages(self.conn, self._handle)

    def _housekeeping(self, now: float) -> None:
        if self.mode == "offboard" and now - self._setpoint_wall > self.offboard_timeout_s:
            self.mode = "hold"  # offboard loss failsafe
            self.failsafes += 1
        if now - self._last_hb >= self.heartbeat_period_s:
            self._send_heartbeat(now)
        if now - self._last_tel >= self.telemetry_period_s:
            self._send_telemetry(now)
        if self._R_world_body is not None and self._attitude_due(now):
            self._send_attitude(now)

    def _attitude_due(self, now: float) -> bool:
        """Is an ``ATTITUDE`` due (``attitude_hz`` of the simulated clock when known, else of the wall clock)?
        Marks it sent when it is."""
        if self.sim_t_us is not None:  # integer us: the simulated epoch (1.7e15 us) defeats float seconds
            if self.sim_t_us - self._last_att_us < int(round(self.attitude_period_s * 1e6)):
                return False
            self._last_att_us = self.sim_t_us
            return True
        if now - self._last_att < self.attitude_period_s:
            return False
        self._last_att = now
        return True

    def _boot_ms_now(self, now: float) -> int:
        """``time_boot_ms``: of the simulated clock once known (update_state's t_us), else of the wall clock."""
        if self.sim_t_us is not None and self.boot_t_us is not None:
            return ((self.sim_t_us - self.boot_t_us) // 1000) & 0xFFFFFFFF
        return int((now - self._t0) * 1000) & 0xFFFFFFFF

    def _send_attitude(self, now: float) -> None:
        """One ``ATTITUDE``: the true FRD/NED angles plus the bias (roll, pitch) and white noise (all three)."""
        roll, pitch, yaw = frd_ned_attitude(self._R_world_body)
        n = self._rng.normal(0.0, self.attitude_noise_rad, 3)
        roll += self.attitude_bias_rad[0] + n[0]
        pitch += self.attitude_bias_rad[1] + n[1]
        yaw = math.remainder(yaw + n[2], math.tau)
        w = np.zeros(3) if self._omega_body is None else self._omega_body
        boot_ms = self._boot_ms_now(now)
        self.conn.mav.attitude_send(boot_ms, roll, pitch, yaw, float(w[0]), float(-w[1]), float(-w[2]))
        self.attitude_boot_ms = boot_ms
        self.n_attitude_sent += 1

    def _send_heartbeat(self, now: float) -> None:
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
                                     px4_custom_mode(self.mode), state)
        self._last_hb = now

    def _send_telemetry(self, now: float) -> None:
        if not self.in_air:
            landed = mavlink2.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == "takeoff":
            landed = mavlink2.MAV_LANDED_STATE_TAKEOFF
        elif self.mode == "land":
            landed = mavlink2.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink2.MAV_LANDED_STATE_IN_AIR
        self.conn.mav.extended_sys_state_send(mavlink2.MAV_VTOL_STATE_UNDEFINED, landed)
        x, y, _ = self.p_ned
        vx, vy, vz = self.v_ned
        self.conn.mav.local_position_ned_send(self._boot_ms_now(now), x, y, -self.altitude_m, vx, vy, vz)
        self._last_tel = now

    def _ack(self, command: int, result: int) -> None:
        self.commands.append((command, result))
        self.conn.mav.command_ack_send(command, result)

    def _handle(self, msg) -> None:
        t = msg.get_type()
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            cmd = command_from_setpoint(msg)
            if cmd is None:
                return
            self.received.append(msg)
            self._setpoint = cmd
            self._setpoint_wall = time.monotonic()
            self.setpoint_stamp_ms = max(self.setpoint_stamp_ms, int(msg.time_boot_ms))
            self.n_setpoints += 1
        elif t == "PARAM_SET":
            pid = msg.param_id.decode() if isinstance(msg.param_id, bytes) else msg.param_id
            pid = pid.rstrip("\x00")
            if pid == "MIS_TAKEOFF_ALT" and math.isfinite(msg.param_value) and msg.param_value > 0:
                self.takeoff_altitude_m = float(msg.param_value)
            self.conn.mav.param_value_send(pid.encode(), msg.param_value, mavlink2.MAV_PARAM_TYPE_REAL32, 1, 0)
        elif t == "COMMAND_LONG":
            self._command(msg)

    def _command(self, msg) -> None:
        c = msg.command
        A, D, U, T = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED,
                      mavlink2.MAV_RESULT_UNSUPPORTED, mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
        if c == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 > 0.5
            if not arm and self.in_air:
                return self._ack(c, D)
            self.armed = arm
            self._actions.append(VehicleAction.ARM if arm else VehicleAction.DISARM)
            return self._ack(c, A)
        if c == mavlink2.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return self._ack(c, D)
            if math.isfinite(msg.param7) and msg.param7 > 0:
                self.takeoff_altitude_m = float(msg.param7)  # (PX4 reads AMSL; we take it as relative)
            self.mode = "takeoff"
            self._actions.append(VehicleAction.TAKEOFF)
            return self._ack(c, A)
        if c == mavlink2.MAV_CMD_NAV_LAND:
            self.mode = "land"
            self._actions.append(VehicleAction.LAND)
            return self._ack(c, A)
        if c == mavlink2.MAV_CMD_DO_SET_MODE:
            if not int(msg.param1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self._ack(c, U)
            main, sub = int(msg.param2), int(msg.param3)
            if (main, 0) == MODE_CODES["offboard"]:
                if time.monotonic() - self._setpoint_wall > self.offboard_timeout_s:
                    return self._ack(c, T)  # no live setpoint stream
                self.mode = "offboard"
                self._actions.append(VehicleAction.OFFBOARD)
                return self._ack(c, A)
            if (main, sub) == MODE_CODES["land"]:
                self.mode = "land"
                self._actions.append(VehicleAction.LAND)
                return self._ack(c, A)
            if (main, sub) == MODE_CODES["hold"]:
                self.mode = "hold"
                return self._ack(c, A)
            return self._ack(c, U)
        return self._ack(c, U)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` right now."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
        return s.getsockname()[1]
    finally:
        s.close()


def connect_loopback(port: int | None = None, *, takeoff_altitude_m: float = 1.5, timeout_s: float = 10.0,
                     on_log=None, vehicle_kwargs: dict | None = None, **link_kwargs):
    """A :class:`SimVehicle` and a :class:`~evperiscope.control.mavlink_link.MavlinkLink` talking over
    127.0.0.1 (the link listens, the vehicle sends to it, like PX4 SITL). Returns ``(link, vehicle)``;
    close both when done. ``vehicle_kwargs`` go to :class:`SimVehicle` (e.g. ``seed``), the rest to
    the link (e.g. ``clock_us``)."""
    import threading

    from .mavlink_link import LinkError, MavlinkLink

    port = port or free_udp_port()
    box: dict = {}

    def _open() -> None:
        try:
            box["link"] = MavlinkLink(f"udpin:127.0.0.1:{port}", takeoff_altitude_m=takeoff_altitude_m,
                                      wait_heartbeat_s=timeout_s, on_log=on_log, **link_kwargs)
        except LinkError as exc:
            box["error"] = exc

    th = threading.Thread(target=_open, name="mavlink-connect", daemon=True)
    th.start()
    time.sleep(0.05)
    vehicle = SimVehicle(f"udpout:127.0.0.1:{port}", **{"heartbeat_hz": 10.0, **(vehicle_kwargs or {})})
    t_end = time.monotonic() + timeout_s + 1.0
    while th.is_alive() and time.monotonic() < t_end:
        vehicle.poll(0.02)
    th.join(timeout=1.0)
    if "link" not in box:
        vehicle.close()
        raise box.get("error") or LinkError(f"MAVLink loopback on port {port} did not connect")
    vehicle.heartbeat_period_s = 0.5
    return box["link"], vehicle
