"""MAVLink command link to a PX4 flight controller in offboard mode (pymavlink).

What goes over the wire (common.xml definitions):

- **Setpoints**: ``SET_POSITION_TARGET_LOCAL_NED`` with
  ``coordinate_frame = MAV_FRAME_BODY_NED`` (8) -- the frame PX4 (and MAVSDK's
  ``set_velocity_body``) uses for a body-frame velocity: the velocity is
  rotated by the vehicle's current yaw only (forward/right/down of the level,
  heading-aligned frame) -- and ``type_mask = 1479`` (ignore x, y, z, the
  accelerations and yaw: only vx, vy, vz and yaw_rate are used).
  Our commands are FLU (``VelocityCommand``); MAVLink body frames are FRD, so
  ``vx`` is kept and ``vy``, ``vz`` and ``yaw_rate`` change sign.
- **Heartbeat** of this link at ``heartbeat_hz`` (default 2 Hz, PX4 wants >= 1 Hz
  from an offboard controller; type MAV_TYPE_ONBOARD_CONTROLLER).
- **Streaming**: a sender thread repeats the latest setpoint at
  ``setpoint_rate_hz`` (default 50 Hz) whatever the pipeline does, so a stalled
  pipeline never trips PX4's offboard timeout (0.5 s, ``COM_OF_LOSS_T``) --
  the vehicle keeps flying the last setpoint, which after a failsafe is a
  hover. Each :meth:`MavlinkLink.send` also goes out at once (low latency),
  so in the 200 Hz closed loop every window's setpoint is on the wire.
- **Offboard handshake**: ``VehicleAction.OFFBOARD`` is held back until
  setpoints have streamed for ``offboard_warmup_s`` (1 s; PX4 refuses the
  switch without a live > 2 Hz stream), then ``MAV_CMD_DO_SET_MODE`` with
  ``param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` and ``param2 = 6`` (PX4 custom
  main mode OFFBOARD).
- **Actions**: ``ARM`` / ``DISARM`` -> ``MAV_CMD_COMPONENT_ARM_DISARM``;
  ``TAKEOFF`` -> ``PARAM_SET MIS_TAKEOFF_ALT`` then ``MAV_CMD_NAV_TAKEOFF`` with
  NaN position / altitude (PX4: use the current position and MIS_TAKEOFF_ALT);
  ``LAND`` -> ``MAV_CMD_NAV_LAND`` (land where it is). Commands are sent one
  at a time; each waits for its ``COMMAND_ACK`` (resent with an increasing
  ``confirmation`` every 0.5 s, at most 5 times).

- **Attitude in**: PX4's ``ATTITUDE`` (msg 30: ``time_boot_ms``, roll, pitch,
  yaw in rad, body FRD in NED) is kept as the latest
  :class:`~evperiscope.estimation.attitude.AttitudeSample`
  (:meth:`MavlinkLink.latest_attitude`, via ``AttitudeSample.from_mavlink``:
  gravity in the FLU body frame), stamped in the *pipeline's clock* (the
  event windows' microseconds). Time mapping ``t_us = time_boot_ms * 1000 +
  offset_us``: an explicit ``attitude_offset_us`` when the caller knows it
  (:meth:`MavlinkLink.set_attitude_offset_us`), else learned one-way: at each
  arrival ``clock_us() - time_boot_ms * 1000`` (``clock_us``: the pipeline
  clock now; default the host's Unix time in us) and the offset is the
  minimum over the last ``attitude_sync_window`` messages (the least delayed
  one; the estimate is late by the minimum transport delay). A PX4 reboot
  (``time_boot_ms`` going back more than 1 s) restarts the estimate. Angles
  that are not finite, and messages that do not parse, are ignored.

- **Peer lock**: the link sends nothing until the first ``HEARTBEAT`` of an
  autopilot (``autopilot`` not MAV_AUTOPILOT_INVALID, ``type`` not GCS); it then
  locks onto that message's system / component id and, over UDP, its source
  address (:attr:`MavlinkLink.peer`). Setpoints and commands go to that address
  only; datagrams from any other address and messages from any other system /
  component are dropped (counted in :attr:`MavlinkLink.n_ignored`).

By default the link listens on ``udpin:127.0.0.1:14540`` (the port PX4 SITL
sends its offboard-API stream to), bound to loopback only; a ``udpout`` URL to a
loopback address is bound to 127.0.0.1 too, and no other socket can share the
link's address (:func:`pin_udp_socket`).
"""

from __future__ import annotations

import ipaddress
import math
import os
import select
import socket
import threading
import time
from collections import deque
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from ..errors import EVPeriscopeError  # noqa: E402
from ..estimation.attitude import AttitudeSample  # noqa: E402
from ..messages import VehicleAction, VelocityCommand  # noqa: E402
from .mission import VehicleState  # noqa: E402

DEFAULT_URL = "udpin:127.0.0.1:14540"

# PX4 custom modes: custom_mode = main << 16 | sub << 24
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD = 1, 2, 3, 4, 5, 6
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 1, 2, 3, 4, 5, 6

MODE_CODES = {
    "manual": (PX4_MAIN_MANUAL, 0),
    "posctl": (PX4_MAIN_POSCTL, 0),
    "takeoff": (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
    "hold": (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    "land": (PX4_MAIN_AUTO, PX4_AUTO_LAND),
    "offboard": (PX4_MAIN_OFFBOARD, 0),
}

FRAME = mavlink2.MAV_FRAME_BODY_NED
TYPE_MASK_VELOCITY_YAWRATE = (
    mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE)  # = 1479


def _host_clock_us() -> int:
    """Host Unix time in us (the default pipeline clock for the learned ATTITUDE offset)."""
    return time.time_ns() // 1000


class LinkError(EVPeriscopeError):
    """The MAVLink vehicle cannot be reached or refused a command."""


def drain_messages(conn, handle) -> None:
    """Hand every message already waiting on a pymavlink connection to ``handle``, without blocking."""
    while True:
        try:
            msg = conn.recv_match(blocking=False)
        except (OSError, ValueError):
            return
        if msg is None:
            return
        handle(msg)


def pin_udp_socket(conn) -> None:
    """Keep a UDP connection's socket to its own address and peer; other connections are left as they are.

    ``udpin``: SO_REUSEADDR (set by pymavlink for the bind) is cleared, so no other socket can
    bind the same address later and take the vehicle's datagrams. ``udpout``: bound to 127.0.0.1
    when its peer is on loopback (unbound, the kernel would bind 0.0.0.0 at the first send) and
    connected to the peer, so it hears that peer only (the kernel drops other senders).
    """
    if not isinstance(conn, mavutil.mavudp) or conn.broadcast:
        return
    if conn.udp_server:
        conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)
        return
    host, port = conn.destination_addr
    addr = (socket.gethostbyname(host), int(port))
    if ipaddress.ip_address(addr[0]).is_loopback:
        conn.port.bind(("127.0.0.1", 0))
    conn.port.connect(addr)
    conn.destination_addr = addr


def is_autopilot_heartbeat(msg) -> bool:
    """A ``HEARTBEAT`` of a flight controller (not of a ground station or an onboard computer)."""
    return (msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
            and msg.type != mavlink2.MAV_TYPE_GCS)


def px4_custom_mode(name: str) -> int:
    main, sub = MODE_CODES[name]
    return (main << 16) | (sub << 24)


def px4_mode_name(custom_mode: int) -> str:
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    for name, (m, s) in MODE_CODES.items():
        if m == main and (s == sub or (s == 0 and main != PX4_MAIN_AUTO)):
            return name
    return f"px4:{main}.{sub}"


def flu_to_frd(vx: float, vy: float, vz: float, yaw_rate: float) -> tuple[float, float, float, float]:
    """Body FLU (ours) -> body FRD (MAVLink): y, z and the yaw rate change sign."""
    return vx, -vy, -vz, -yaw_rate


def setpoint_message(cmd: VelocityCommand, time_boot_ms: int, target_system: int = 1,
                     target_component: int = 1) -> mavlink2.MAVLink_set_position_target_local_ned_message:
    """The SET_POSITION_TARGET_LOCAL_NED carrying a body-frame velocity + yaw rate."""
    vx, vy, vz, wz = flu_to_frd(cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, FRAME, TYPE_MASK_VELOCITY_YAWRATE,
        0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, wz)


def command_from_setpoint(msg, t_us: int = 0) -> VelocityCommand | None:
    """Inverse of :func:`setpoint_message` (the vehicle side): FRD body velocity -> FLU command.

    None when the frame or type mask is not a body-frame velocity + yaw-rate setpoint.
    """
    if msg.coordinate_frame not in (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED):
        return None
    vel_ignored = msg.type_mask & (mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
                                   | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
                                   | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
    if vel_ignored:
        return None
    vals = (msg.vx, msg.vy, msg.vz, msg.yaw_rate)
    if not all(math.isfinite(v) for v in vals):
        return None
    wz = 0.0 if msg.type_mask & mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else -msg.yaw_rate
    return VelocityCommand(int(t_us), float(msg.vx), float(-msg.vy), float(-msg.vz), float(wz))


class MavlinkLink:
    """CommandLink over MAVLink to a PX4 vehicle (see the module docstring)."""

    def __init__(self, url: str = DEFAULT_URL, *, takeoff_altitude_m: float = 1.5,
                 setpoint_rate_hz: float = 50.0, heartbeat_hz: float = 2.0, offboard_warmup_s: float = 1.0,
                 wait_heartbeat_s: float = 10.0, ack_timeout_s: float = 0.5, max_retries: int = 5,
                 source_system: int = 255, source_component: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER,
                 on_log: Callable[[int, str, str], None] | None = None,
                 clock_us: Callable[[], int] | None = None, attitude_offset_us: int | None = None,
                 attitude_sync_window: int = 250) -> None:
        """``clock_us``: the pipeline's clock now, in us (default: host Unix time), for the learned
        ``ATTITUDE`` time offset; ``attitude_offset_us``: a known offset instead (pipeline us at PX4
        boot); ``attitude_sync_window``: how many recent arrivals the learned offset is the minimum of."""
        if setpoint_rate_hz <= 2.0:
            raise LinkError(f"setpoint rate must exceed PX4's 2 Hz offboard minimum, got {setpoint_rate_hz}")
        self.url = url
        self.takeoff_altitude_m = float(takeoff_altitude_m)
        self.setpoint_period_s = 1.0 / setpoint_rate_hz
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.offboard_warmup_s = offboard_warmup_s
        self.ack_timeout_s = ack_timeout_s
        self.max_retries = max_retries
        self.on_log = on_log
        self._lock = threading.RLock()
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                                   source_component=source_component, dialect="common")
            pin_udp_socket(self.conn)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        self._udp = isinstance(self.conn, mavutil.mavudp)
        if self._udp and self.conn.udp_server:
            self.conn.clients.clear()  # nobody hears the link before the lock
        self.peer: tuple | None = None  # (source address or None, system id, component id) once locked
        self.n_ignored = 0  # datagrams and messages dropped: not from the locked autopilot
        self._t0 = time.monotonic()
        self._setpoint = VelocityCommand.hover_at(0)
        self._stamp_ms = 0
        self._t0_cmd_us: int | None = None
        self._stream_since: float | None = None
        self._last_sp_sent = -math.inf
        self._last_hb_sent = -math.inf
        self._actions: deque[VehicleAction] = deque()
        self._inflight: dict | None = None
        self._mode = "unknown"
        self._armed = False
        self._altitude_m: float | None = None
        self._landed_state = 0
        self._clock_us = clock_us or _host_clock_us
        self._att_offset_fixed = None if attitude_offset_us is None else int(attitude_offset_us)
        self._att_sync: deque[int] = deque(maxlen=max(1, int(attitude_sync_window)))
        self._att: AttitudeSample | None = None
        self._att_boot_ms = -1
        self._att_cond = threading.Condition(self._lock)
        self.n_attitude = 0  # ATTITUDE messages accepted
        self.n_attitude_rejected = 0  # malformed / non-finite ATTITUDE messages ignored
        self.acks: list[tuple[int, int]] = []  # (command, result)
        self.n_setpoints_sent = 0
        self.failed: list[str] = []
        self._stop = threading.Event()
        self._closed = False
        self.target_system = 1
        self.target_component = 1
        if wait_heartbeat_s > 0 and not self._wait_lock(wait_heartbeat_s):
            self.conn.close()
            raise LinkError(f"no MAVLink heartbeat from an autopilot on {url} within {wait_heartbeat_s:g} s")
        self._thread = threading.Thread(target=self._loop, name="mavlink-link", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ CommandLink
    def send(self, cmd: VelocityCommand) -> None:
        with self._lock:
            if cmd.t_us:
                if self._t0_cmd_us is None:
                    self._t0_cmd_us = int(cmd.t_us)
                self._stamp_ms = (int(cmd.t_us) - self._t0_cmd_us) // 1000 + 1
            else:
                self._stamp_ms = int((time.monotonic() - self._t0) * 1000)
            self._setpoint = cmd
            if cmd.action != VehicleAction.NONE:
                self._actions.append(cmd.action)
            self._send_setpoint(time.monotonic())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ vehicle view
    def vehicle_state(self) -> VehicleState:
        with self._lock:
            landed = self._landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
            return VehicleState(self._mode, self._armed, self._altitude_m, landed)

    @property
    def idle(self) -> bool:
        """No action waiting or in flight."""
        with self._lock:
            return not self._actions and self._inflight is None

    def last_stamp_ms(self) -> int:
        with self._lock:
            return self._stamp_ms

    # ------------------------------------------------------------ attitude in
    def latest_attitude(self) -> AttitudeSample | None:
        """The last ``ATTITUDE`` received, as gravity in the FLU body frame, stamped in pipeline us; or None."""
        with self._lock:
            return self._att

    def attitude_boot_ms(self) -> int:
        """PX4 ``time_boot_ms`` of :meth:`latest_attitude` (-1: none yet)."""
        with self._lock:
            return self._att_boot_ms

    def attitude_offset_us(self) -> int | None:
        """The current mapping ``t_pipeline_us - time_boot_ms * 1000`` (None: nothing learned yet)."""
        with self._lock:
            if self._att_offset_fixed is not None:
                return self._att_offset_fixed
            return min(self._att_sync) if self._att_sync else None

    def set_attitude_offset_us(self, offset_us: int | None) -> None:
        """Fix the ``ATTITUDE`` time offset (pipeline us at PX4 boot); None returns to the learned one."""
        with self._lock:
            self._att_offset_fixed = None if offset_us is None else int(offset_us)

    def wait_attitude(self, min_boot_ms: int, timeout_s: float) -> bool:
        """Block (at most ``timeout_s`` of wall time) until an ``ATTITUDE`` with ``time_boot_ms >= min_boot_ms``
        has been received; True when it has."""
        with self._att_cond:
            return self._att_cond.wait_for(lambda: self._att_boot_ms >= min_boot_ms, timeout=max(0.0, timeout_s))

    # ------------------------------------------------------------ internals
    def _log(self, level: str, text: str) -> None:
        if self.on_log is not None:
            self.on_log(int(self._setpoint.t_us), level, text)

    def _send_setpoint(self, now: float) -> None:
        msg = setpoint_message(self._setpoint, self._stamp_ms, self.target_system, self.target_component)
        self.conn.mav.send(msg)
        self.n_setpoints_sent += 1
        self._last_sp_sent = now
        if self._stream_since is None:
            self._stream_since = now

    def _send_heartbeat(self, now: float) -> None:
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                                     0, 0, mavlink2.MAV_STATE_ACTIVE)
        self._last_hb_sent = now

    def _command_long(self, command: int, params: list[float], confirmation: int) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.target_system, self.target_component, command, confirmation, *p)

    def _start_action(self, action: VehicleAction, now: float) -> bool:
        """Send the MAVLink command of one action; False when it must wait (offboard warm-up)."""
        nan = float("nan")
        if action == VehicleAction.ARM:
            cmd, params = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1.0]
        elif action == VehicleAction.DISARM:
            cmd, params = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [0.0]
        elif action == VehicleAction.TAKEOFF:
            self.conn.mav.param_set_send(self.target_system, self.target_component, b"MIS_TAKEOFF_ALT",
                                         self.takeoff_altitude_m, mavlink2.MAV_PARAM_TYPE_REAL32)
            cmd, params = mavlink2.MAV_CMD_NAV_TAKEOFF, [nan, 0.0, 0.0, nan, nan, nan, nan]
        elif action == VehicleAction.LAND:
            cmd, params = mavlink2.MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, nan, nan, nan, nan]
        elif action == VehicleAction.OFFBOARD:
            if self._stream_since is None or now - self._stream_since < self.offboard_warmup_s:
                return False
            cmd = mavlink2.MAV_CMD_DO_SET_MODE
            params = [float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_OFFBOARD), 0.0]
        else:
            return True
        self._inflight = {"action": action, "command": cmd, "params": params, "sent": now, "tries": 1}
        self._command_long(cmd, params, 0)
        return True

    def _wait_lock(self, timeout_s: float) -> bool:
        """Receive until an autopilot's heartbeat locks the link (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while self.peer is None:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._wait_readable(min(left, 0.05))
            self._receive()
        return True

    def _wait_readable(self, timeout_s: float) -> None:
        try:
            select.select([self.conn.port.fileno()], [], [], timeout_s)
        except (AttributeError, OSError, ValueError):
            time.sleep(timeout_s)

    def _receive(self) -> None:
        """Handle everything waiting: over UDP datagram by datagram, each from a known source address."""
        if not self._udp:
            drain_messages(self.conn, lambda msg: self._accept(msg, None))
            return
        while True:
            try:
                data, addr = self.conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
            except OSError:  # drained (EAGAIN), or an ICMP refusal / socket error: next round
                return
            if self.peer is not None and addr != self.peer[0]:
                self.n_ignored += 1
                continue
            parser = mavlink2.MAVLink(None)  # a datagram holds whole messages: no bytes carried to the next
            parser.robust_parsing = True
            try:
                msgs = parser.parse_buffer(data) or []
            except (mavlink2.MAVError, ValueError, IndexError, TypeError):
                self.n_ignored += 1
                continue
            for msg in msgs:
                self._accept(msg, addr)

    def _accept(self, msg, addr) -> None:
        """Lock onto the first autopilot heartbeat; afterwards pass on only that system / component's messages."""
        if msg.get_type() in ("BAD_DATA", "UNKNOWN"):
            self.n_ignored += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.peer is None:
            if not is_autopilot_heartbeat(msg):
                self.n_ignored += 1
                return
            self.peer = (addr, *src)
            self.target_system, self.target_component = src
            if self._udp and self.conn.udp_server:
                self.conn.clients.add(addr)
        elif src != self.peer[1:]:
            self.n_ignored += 1
            return
        self._on_message(msg)

    def _on_message(self, msg) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.type == mavlink2.MAV_TYPE_GCS or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return
            self._armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            self._mode = px4_mode_name(msg.custom_mode)
        elif t == "COMMAND_ACK":
            self.acks.append((msg.command, msg.result))
            inf = self._inflight
            if inf is not None and msg.command == inf["command"]:
                if msg.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    return
                if msg.result != mavlink2.MAV_RESULT_ACCEPTED:
                    text = f"mavlink: {inf['action'].value} refused (MAV_RESULT {msg.result})"
                    self.failed.append(text)
                    self._log("error", text)
                else:
                    self._log("info", f"mavlink: {inf['action'].value} accepted")
                self._inflight = None
        elif t == "EXTENDED_SYS_STATE":
            self._landed_state = msg.landed_state
        elif t == "LOCAL_POSITION_NED":
            self._altitude_m = -float(msg.z)
        elif t == "ATTITUDE":
            self._on_attitude(msg)

    def _on_attitude(self, msg) -> None:
        """Keep one ``ATTITUDE`` (lock held): learn the time offset, stamp it in pipeline us, convert FRD -> FLU."""
        try:
            boot_ms = int(msg.time_boot_ms)
            roll, pitch = float(msg.roll), float(msg.pitch)
        except (AttributeError, TypeError, ValueError, OverflowError):
            self.n_attitude_rejected += 1
            return
        if not (math.isfinite(roll) and math.isfinite(pitch)) or boot_ms < 0:
            self.n_attitude_rejected += 1
            return
        if self._att_boot_ms >= 0 and boot_ms < self._att_boot_ms - 1000:
            self._att_sync.clear()  # PX4 rebooted: its clock restarted
        try:
            self._att_sync.append(int(self._clock_us()) - boot_ms * 1000)
        except (TypeError, ValueError, OverflowError):
            pass
        offset = self._att_offset_fixed
        if offset is None:
            if not self._att_sync:
                self.n_attitude_rejected += 1
                return
            offset = min(self._att_sync)
        self._att = AttitudeSample.from_mavlink(boot_ms * 1000 + offset, roll, pitch)
        self._att_boot_ms = boot_ms
        self.n_attitude += 1
        self._att_cond.notify_all()

    def _loop(self) -> None:
        fd = self.conn.port.fileno() if hasattr(self.conn, "port") else None
        while not self._stop.is_set():
            if fd is not None:
                try:
                    select.select([fd], [], [], 0.002)
                except (OSError, ValueError):
                    break
            else:
                time.sleep(0.002)
            with self._lock:
                if self._closed:
                    break
                self._receive()
                if self.peer is None:
                    continue  # nothing goes out before an autopilot is locked onto
                now = time.monotonic()
                inf = self._inflight
                if inf is not None and now - inf["sent"] > self.ack_timeout_s:
                    if inf["tries"] >= self.max_retries:
                        text = f"mavlink: no COMMAND_ACK for {inf['action'].value} after {inf['tries']} tries"
                        self.failed.append(text)
                        self._log("error", text)
                        self._inflight = None
                    else:
                        self._command_long(inf["command"], inf["params"], inf["tries"])
                        inf["tries"] += 1
                        inf["sent"] = now
                if self._inflight is None and self._actions:
                    if self._start_action(self._actions[0], now):
                        self._actions.popleft()
                if now - self._last_sp_sent >= self.setpoint_period_s:
                    self._send_setpoint(now)
                if now - self._last_hb_sent >= self.heartbeat_period_s:
                    self._send_heartbeat(now)
