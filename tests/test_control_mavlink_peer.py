"""The MAVLink link on loopback: every socket on 127.0.0.1, locked onto the first autopilot, deaf to the rest."""

from __future__ import annotations

import os
import socket
import time

import psutil
import pytest

from evperiscope.control.mavlink_link import MavlinkLink, px4_custom_mode
from evperiscope.control.sim_vehicle import SimVehicle, connect_loopback, free_udp_port
from evperiscope.messages import VelocityCommand
from pymavlink.dialects.v20 import common as mav


def _packet(msg, system: int, component: int = 1) -> bytes:
    return msg.pack(mav.MAVLink(None, srcSystem=system, srcComponent=component))


def _px4_heartbeat(mode: str = "posctl", armed: bool = False):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                         px4_custom_mode(mode), mav.MAV_STATE_ACTIVE, 3)


def _gcs_heartbeat():
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3)


def _setpoints_in(sock: socket.socket) -> int:
    """SET_POSITION_TARGET_LOCAL_NED messages waiting on ``sock`` (non-blocking drain)."""
    n, parser = 0, mav.MAVLink(None)
    while True:
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            return n
        n += sum(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in parser.parse_buffer(data) or [])


def _pump(veh, seconds: float) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        veh.poll(0.01)


@pytest.fixture
def intruder():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    yield s
    s.close()


def test_every_socket_is_on_loopback():
    link, veh = connect_loopback(timeout_s=5.0)
    try:
        assert link.conn.port.getsockname()[0] == "127.0.0.1"
        assert veh.conn.port.getsockname()[0] == "127.0.0.1"
        ours = {link.conn.port.getsockname(), veh.conn.port.getsockname()}
        udp = [c for c in psutil.Process(os.getpid()).net_connections(kind="udp") if tuple(c.laddr) in ours]
        assert len(udp) == 2 and all(c.laddr.ip == "127.0.0.1" for c in udp)
        thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # SO_REUSEADDR cannot share the link's port
        thief.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            with pytest.raises(OSError):
                thief.bind(link.conn.port.getsockname())
        finally:
            thief.close()
    finally:
        link.close()
        veh.close()


def test_a_second_sender_gets_no_setpoints_and_cannot_take_the_lock(intruder):
    port = free_udp_port()
    intruder.sendto(_packet(_gcs_heartbeat(), 42), ("127.0.0.1", port))  # a ground station: never locked onto
    link, veh = connect_loopback(port, timeout_s=5.0)
    try:
        assert link.peer == (veh.conn.port.getsockname(), 1, 1)
        for _ in range(5):  # an autopilot elsewhere, then one spoofing the locked ids from another address
            intruder.sendto(_packet(_px4_heartbeat("land", armed=True), 42), ("127.0.0.1", port))
            intruder.sendto(_packet(_px4_heartbeat("land", armed=True), 1), ("127.0.0.1", port))
        n0 = veh.n_setpoints
        link.send(VelocityCommand(1000, 0.1))
        _pump(veh, 0.5)
        assert veh.n_setpoints - n0 >= 10  # the vehicle still gets the stream
        assert _setpoints_in(intruder) == 0
        assert link.peer == (veh.conn.port.getsockname(), 1, 1) and link.target_system == 1
        assert link.n_ignored >= 10 and link.vehicle_state().mode == "posctl" and not link.vehicle_state().armed
    finally:
        link.close()
        veh.close()


def test_other_ids_from_the_locked_address_are_ignored():
    link, veh = connect_loopback(timeout_s=5.0)
    try:
        n0 = link.n_ignored
        for _ in range(3):
            veh.conn.port.send(_packet(_px4_heartbeat("land", armed=True), 7))  # same address, system 7
            veh.conn.port.send(_packet(_px4_heartbeat("land", armed=True), 1, 2))  # same system, component 2
        _pump(veh, 0.3)
        assert link.n_ignored - n0 >= 6
        assert link.peer[1:] == (1, 1) and link.vehicle_state().mode == "posctl"
    finally:
        link.close()
        veh.close()


def test_the_vehicle_hears_the_link_only(intruder):
    link, veh = connect_loopback(timeout_s=5.0)
    try:
        link.send(VelocityCommand(1000, 0.0))
        _pump(veh, 0.2)
        n0 = veh.n_setpoints
        link.close()  # the link's stream stops; only the intruder is left sending
        from evperiscope.control.mavlink_link import setpoint_message

        for k in range(20):
            intruder.sendto(_packet(setpoint_message(VelocityCommand(0, 1.0), 10_000 + k), 255, 191),
                            veh.conn.port.getsockname())
        _pump(veh, 0.3)
        assert veh.n_setpoints == n0
    finally:
        link.close()
        veh.close()


def test_nothing_is_sent_before_an_autopilot_heartbeat(intruder):
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", wait_heartbeat_s=0)
    try:
        for _ in range(5):
            intruder.sendto(_packet(_gcs_heartbeat(), 42), ("127.0.0.1", port))
            time.sleep(0.05)
        assert link.peer is None and link.n_setpoints_sent == 0 and _setpoints_in(intruder) == 0
    finally:
        link.close()


def test_sim_vehicle_binds_loopback_before_its_first_send():
    port = free_udp_port()
    with SimVehicle(f"udpout:127.0.0.1:{port}") as veh:
        assert veh.conn.port.getsockname()[0] == "127.0.0.1"
        assert veh.conn.port.getpeername() == ("127.0.0.1", port)
