"""PX4's ATTITUDE over loopback MAVLink into the pipeline's attitude input: frames, signs, time mapping."""

from __future__ import annotations

import math
import time
import types

import numpy as np
import pytest

from evperiscope.control.sim_vehicle import SimVehicle, connect_loopback, frd_ned_attitude
from evperiscope.geometry import rot_from_euler_zyx
from evperiscope.sim.simulator import T0_US

NOISE_DEG = 0.25
BIAS_DEG = (0.1, -0.1)


class SimClock:
    """The pipeline clock of a simulated loop (us); the link reads it at each arrival."""

    def __init__(self, t_us: int) -> None:
        self.t_us = int(t_us)

    def __call__(self) -> int:
        return self.t_us


@pytest.fixture
def loop():
    clock = SimClock(1_000_000)
    link, veh = connect_loopback(clock_us=clock, timeout_s=5.0,
                                 vehicle_kwargs=dict(seed=3, attitude_noise_deg=NOISE_DEG, attitude_bias_deg=BIAS_DEG))
    try:
        yield link, veh, clock
    finally:
        link.close()
        veh.close()


def send_state(link, veh, clock, R, t_us: int) -> object:
    """The vehicle reports the state at simulated ``t_us``; return the sample the link made of its ATTITUDE."""
    clock.t_us = int(t_us)
    veh.update_state(1.0, False, R_world_body=R, t_us=t_us)
    assert veh.attitude_boot_ms >= 0, "no ATTITUDE sent"
    assert link.wait_attitude(veh.attitude_boot_ms, 2.0), "ATTITUDE not received"
    return link.latest_attitude()


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


def test_roll_and_pitch_round_trip_with_their_signs(loop):
    link, veh, clock = loop
    tilt = math.radians(5.0)
    tol_deg = math.hypot(*BIAS_DEG) + 4 * NOISE_DEG  # a 5 deg tilt with the wrong sign is 10 deg off
    # roll +5 deg (FLU and FRD alike): the right side goes down, gravity gets a -y (right) component
    R_roll = rot_from_euler_zyx(tilt, 0.0, 0.7)
    s = send_state(link, veh, clock, R_roll, 1_000_000)
    truth = R_roll.T @ np.array([0.0, 0.0, -1.0])
    assert angle_deg(s.gravity_body, truth) < tol_deg
    assert s.gravity_body[1] < -0.5 * math.sin(tilt) and abs(s.gravity_body[0]) < 0.5 * math.sin(tilt)
    # nose up 5 deg: FLU pitch -5 deg (about +Y = left), FRD pitch +5 deg; gravity points backwards (-x)
    R_up = rot_from_euler_zyx(0.0, -tilt, -1.2)
    assert R_up[2, 0] > 0  # the nose (body x) points above the horizon
    assert frd_ned_attitude(R_up)[1] == pytest.approx(tilt)  # what goes on the wire: PX4's positive nose up
    s = send_state(link, veh, clock, R_up, 1_020_000)
    truth = R_up.T @ np.array([0.0, 0.0, -1.0])
    assert angle_deg(s.gravity_body, truth) < tol_deg
    assert s.gravity_body[0] < -0.5 * math.sin(tilt) and abs(s.gravity_body[1]) < 0.5 * math.sin(tilt)
    assert link.n_attitude == 2 and link.n_attitude_rejected == 0


def test_the_vehicle_never_sends_the_exact_truth(loop):
    link, veh, clock = loop
    R = rot_from_euler_zyx(0.02, -0.03, 0.0)
    truth = R.T @ np.array([0.0, 0.0, -1.0])
    errs = [angle_deg(send_state(link, veh, clock, R, 1_000_000 + 20_000 * k).gravity_body, truth)
            for k in range(40)]
    assert min(errs) > 1e-4  # bias + noise on every sample
    assert 0.1 < float(np.mean(errs)) < 1.0  # of the documented size (0.14 deg bias, 0.25 deg noise)


def test_sample_stamps_follow_the_simulated_clock_faster_than_real_time(loop):
    link, veh, clock = loop
    R = rot_from_euler_zyx(0.01, 0.02, 0.3)
    t0 = T0_US + 1_000_000  # the simulator's epoch: 1.7e15 us (float seconds would lose the 20 ms period)
    sent = []  # (window time, stamp of the sample received for it)
    wall0 = time.perf_counter()
    n_windows = 400  # 2 s of simulated time, 5 ms windows
    for k in range(n_windows):
        t = t0 + 5000 * k
        n_before = veh.n_attitude_sent
        clock.t_us = t
        veh.update_state(1.0, False, R_world_body=R, t_us=t)
        if veh.n_attitude_sent > n_before:
            assert link.wait_attitude(veh.attitude_boot_ms, 2.0)
            sent.append((t, link.latest_attitude().t_us))
    wall_s = time.perf_counter() - wall0
    assert wall_s < 0.5 * n_windows * 5e-3, "the loop must run faster than real time for this test"
    assert len(sent) == pytest.approx(n_windows * 5e-3 * 50, abs=1)  # 50 Hz of simulated time
    d_ms = np.array([(stamp - t) * 1e-3 for t, stamp in sent])
    assert np.all(np.abs(d_ms) < 2.0), d_ms  # a wall-clock mapping would drift by > 1 s here
    assert link.attitude_offset_us() == veh.boot_t_us == t0


def test_learned_offset_takes_the_least_delayed_arrival_and_restarts_on_reboot(loop):
    link, veh, clock = loop
    rng = np.random.default_rng(5)
    R = np.eye(3)
    t0 = 1_000_000
    errs = []
    for k in range(100):
        t = t0 + 20_000 * k
        clock.t_us = t + int(rng.uniform(0, 4000))  # transport delay 0-4 ms, seen in the pipeline clock
        veh.update_state(1.0, False, R_world_body=R, t_us=t)
        assert link.wait_attitude(veh.attitude_boot_ms, 2.0)
        errs.append(link.latest_attitude().t_us - t)
    assert 0 <= link.attitude_offset_us() - t0 < 300  # the minimum delay of 100 arrivals
    assert np.max(np.abs(errs[50:])) < 300  # every stamp, not only the least delayed one
    # an explicit offset replaces the learned one
    link.set_attitude_offset_us(t0 + 123_000)
    clock.t_us = t = t0 + 20_000 * 100
    veh.update_state(1.0, False, R_world_body=R, t_us=t)
    assert link.wait_attitude(veh.attitude_boot_ms, 2.0)
    assert link.latest_attitude().t_us == t + 123_000
    link.set_attitude_offset_us(None)
    # PX4 reboots: time_boot_ms restarts at 0 while the pipeline clock goes on
    veh.boot_t_us = t0 + 5_000_000
    clock.t_us = t = t0 + 5_000_000 + 20_000
    n = link.n_attitude
    veh.update_state(1.0, False, R_world_body=R, t_us=t)
    t_wait = time.monotonic() + 2.0
    while link.n_attitude == n and time.monotonic() < t_wait:
        time.sleep(0.005)
    assert link.attitude_boot_ms() == 20
    assert link.latest_attitude().t_us == t
    assert link.attitude_offset_us() == t0 + 5_000_000


def wait_count(get, n: int, timeout_s: float = 2.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while get() < n and time.monotonic() < t_end:
        time.sleep(0.005)
    return get() >= n


def test_malformed_and_nan_attitude_is_ignored(loop):
    link, veh, clock = loop
    from pymavlink.dialects.v20 import common as mav

    R = rot_from_euler_zyx(math.radians(3.0), 0.0, 0.0)
    send_state(link, veh, clock, R, 1_000_000)
    # a truncated ATTITUDE, one with a broken checksum, then plain garbage
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    buf = bytearray(mav.MAVLink_attitude_message(40, 0.2, 0.2, 0.0, 0.0, 0.0, 0.0).pack(enc))
    veh.conn.write(bytes(buf[:-6]))
    buf[-1] ^= 0xFF
    veh.conn.write(bytes(buf))
    veh.conn.write(bytes(np.random.default_rng(1).integers(0, 256, 300, dtype=np.uint8)))
    # the receiver thread survives and resynchronises: good samples arrive again (the parser may drop a few)
    n = link.n_attitude
    for k in range(1, 21):
        send_state_nowait(veh, clock, R, 1_000_000 + 20_000 * k)
        if wait_count(lambda: link.n_attitude, n + 1, 0.2):
            break
    assert link.n_attitude > n, "no ATTITUDE accepted after the garbage: the receiver is dead or stuck"
    assert link._thread.is_alive()
    good = link.latest_attitude()
    assert np.all(np.isfinite(good.gravity_body))
    # non-finite angles over the wire, and fields a sloppy autopilot might send, straight to the handler
    n, r = link.n_attitude, link.n_attitude_rejected
    nan = float("nan")
    veh.conn.mav.attitude_send(veh.attitude_boot_ms + 5, nan, 0.0, 0.0, 0.0, 0.0, 0.0)
    veh.conn.mav.attitude_send(veh.attitude_boot_ms + 6, 0.01, float("inf"), 0.0, 0.0, 0.0, 0.0)
    assert wait_count(lambda: link.n_attitude_rejected, r + 2)
    with link._lock:
        for bad in (dict(time_boot_ms=None, roll=0.1, pitch=0.1), dict(time_boot_ms=600, roll="x", pitch=0.0),
                    dict(time_boot_ms=610, roll=0.1)):
            link._on_message(types.SimpleNamespace(get_type=lambda: "ATTITUDE", **bad))
    assert link.n_attitude_rejected == r + 5
    assert link.latest_attitude() is good and link.n_attitude == n  # nothing bad was kept
    s = send_state(link, veh, clock, R, 2_000_000)
    assert s is not good and np.all(np.isfinite(s.gravity_body)) and link.n_attitude == n + 1


def send_state_nowait(veh, clock, R, t_us: int) -> None:
    clock.t_us = int(t_us)
    veh.update_state(1.0, False, R_world_body=R, t_us=t_us)


@pytest.mark.timeout(120)
def test_short_closed_loop_flight_fuses_the_mavlink_attitude():
    from evperiscope.camera import default_camera
    from evperiscope.config import Config
    from evperiscope.runtime.closed_loop import fly

    cfg = Config().replace(control=dict(target_z_m=1.0, takeoff_altitude_m=1.0))
    s = fly("hover-1m", seed=1, duration_s=5.0, config=cfg, mavlink=True, attitude=True,
            sim_kwargs=dict(camera=default_camera().with_size(320, 240), wind_mps=0.0))
    assert s["n_nan_commands"] == 0
    assert s["attitude"] == "mavlink" and s["mavlink_attitude_rejected"] == 0
    assert s["mavlink_attitude_received"] >= 0.9 * s["windows"] / 4  # 50 Hz of simulated time
    assert s["attitude_samples"] > 0
    assert s["mavlink_attitude_wait_timeouts"] == 0


@pytest.mark.timeout(120)
def test_short_closed_loop_flight_fuses_the_vio_attitude_without_mavlink():
    from evperiscope.camera import default_camera
    from evperiscope.config import Config
    from evperiscope.runtime.closed_loop import fly

    cfg = Config().replace(control=dict(target_z_m=1.0, takeoff_altitude_m=1.0))
    s = fly("hover-1m", seed=1, duration_s=4.0, config=cfg, attitude=True,
            sim_kwargs=dict(camera=default_camera().with_size(320, 240), wind_mps=0.0))
    assert s["attitude"] == "vio" and "mavlink_attitude_received" not in s
    assert s["attitude_samples"] > 0 and s["n_nan_commands"] == 0
