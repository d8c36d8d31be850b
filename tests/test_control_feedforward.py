"""Feed-forward of the ground robot's motion: rotation, the omega x p term, limits, failsafe, closed-loop lag."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evperiscope.config import ControlConfig
from evperiscope.control.controller import Target, VelocityController, feedforward_from_ugv, within_limits
from evperiscope.control.mission import Mission, VehicleState
from evperiscope.errors import InputError

from _util import mission_result

T0 = 1_700_000_000_000_000
W = 5000


res = mission_result


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -135.0, 180.0])
def test_feedforward_alone_is_the_camera_velocity_rotated_into_the_body_frame(yaw_deg):
    c = VelocityController(ControlConfig(max_vel_xy_mps=5.0))
    yaw = math.radians(yaw_deg)
    # at the target: the PIDs give nothing on a first update, only the feed-forward remains
    cmd = c.update_pose((0.0, 0.0, 1.5), yaw, T0, target=Target(0.0, 0.0, 1.5, yaw),
                        feedforward_cam=((0.3, -0.1, 0.05), 0.0))
    v_body = np.array([cmd.vx_mps, cmd.vy_mps, cmd.vz_mps])
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(Rz @ v_body, [0.3, -0.1, 0.05], atol=1e-12)  # back in camera axes
    assert cmd.yaw_rate_radps == 0.0


def test_feedforward_turning_robot_adds_omega_cross_p_and_the_yaw_rate():
    c = VelocityController(ControlConfig(max_vel_xy_mps=5.0))
    p = (0.4, -0.2, 1.5)
    cmd = c.update_pose(p, 0.0, T0, target=Target(*p, 0.0), feedforward_cam=feedforward_from_ugv(0.0, 0.5))
    # a point fixed in a frame spinning at 0.5 rad/s about Z moves with omega z x p = (0.1, 0.2, 0)
    assert cmd.vx_mps == pytest.approx(0.1) and cmd.vy_mps == pytest.approx(0.2)
    assert cmd.yaw_rate_radps == pytest.approx(0.5)


def test_feedforward_plus_pid_is_limited_as_a_sum_and_bad_values_are_ignored():
    cfg = ControlConfig()
    c = VelocityController(cfg)
    cmd = c.update_pose((-0.3, 0.0, 1.5), 0.0, T0, feedforward_cam=((2.0, 0.0, 1.0), 9.0))
    assert within_limits(cmd, cfg)
    assert math.hypot(cmd.vx_mps, cmd.vy_mps) == pytest.approx(cfg.max_vel_xy_mps)
    assert cmd.vz_mps == pytest.approx(cfg.max_vel_z_mps) and cmd.yaw_rate_radps == pytest.approx(3.14)
    c2 = VelocityController(cfg)
    ref = VelocityController(cfg).update_pose((0.1, 0.0, 1.5), 0.0, T0)
    bad = c2.update_pose((0.1, 0.0, 1.5), 0.0, T0, feedforward_cam=((float("nan"), 0.0, 0.0), 0.0))
    assert (bad.vx_mps, bad.vy_mps, bad.vz_mps) == (ref.vx_mps, ref.vy_mps, ref.vz_mps)
    with pytest.raises(InputError):
        c2.update_pose((0.1, 0.0, 1.5), 0.0, T0 + W, feedforward_cam=((1.0, 0.0), 0.0))


def test_mission_applies_feedforward_while_tracking_and_hovers_with_zero_on_a_lost_pose():
    m = Mission(ControlConfig(max_vel_xy_mps=2.0), acquire_confirm_s=0.0)
    vs = VehicleState("hold", True, 1.5, False)
    t = T0
    ff = feedforward_from_ugv(0.4, 0.0)
    while m.state != "tracking":
        t += W
        m.step(res(t, (0.0, 0.0, 1.5)), t, vs, feedforward_cam=ff)
    t += W
    cmd = m.step(res(t, (0.0, 0.0, 1.5)), t, vs, feedforward_cam=ff)
    assert cmd.vx_mps == pytest.approx(0.4, abs=1e-6) and not cmd.hover
    t += W
    lost = m.step(res(t, (0.0, 0.0, 1.5), valid=False), t, vs, feedforward_cam=ff)
    assert lost.hover and (lost.vx_mps, lost.vy_mps, lost.vz_mps, lost.yaw_rate_radps) == (0.0, 0.0, 0.0, 0.0)


def _follow(ff_on: bool, seconds=20.0):
    """Kinematic loop: the UAV's velocity follows the command with PX4's first-order lag (0.55 s).

    The robot drives stop-and-go (0 .. 0.4 m/s) and weaves (yaw rate +-0.3 rad/s), like a tracker
    following a planned path.
    """
    cfg = ControlConfig(max_vel_xy_mps=1.0)
    c = VelocityController(cfg)
    dt, tau = W * 1e-6, 0.55
    ugv = np.zeros(3)  # x, y, heading
    uav = np.array([0.0, 0.0, 1.5])
    uav_yaw = 0.0
    v_uav = np.zeros(2)
    errs = []
    for k in range(int(seconds / dt)):
        t = k * dt
        v_ugv = 0.2 * (1.0 - math.cos(0.8 * t))
        omega = 0.3 * math.sin(0.5 * t)
        cy, sy = math.cos(ugv[2]), math.sin(ugv[2])
        d = uav[:2] - ugv[:2]
        p_cam = np.array([cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1], uav[2]])
        yaw_rel = uav_yaw - ugv[2]
        cmd = c.update_pose(p_cam, yaw_rel, T0 + k * W,
                            feedforward_cam=feedforward_from_ugv(v_ugv, omega) if ff_on else None)
        assert within_limits(cmd, cfg)
        cu, su = math.cos(uav_yaw), math.sin(uav_yaw)
        v_cmd_world = np.array([cu * cmd.vx_mps - su * cmd.vy_mps, su * cmd.vx_mps + cu * cmd.vy_mps])
        v_uav += (v_cmd_world - v_uav) * dt / tau
        uav[:2] += v_uav * dt
        uav_yaw += cmd.yaw_rate_radps * dt
        ugv += np.array([v_ugv * cy, v_ugv * sy, omega]) * dt
        if t > 2.0:
            errs.append(math.hypot(*p_cam[:2]))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_feedforward_more_than_halves_the_lag_behind_a_driving_turning_robot():
    lag_pid = _follow(False)
    lag_ff = _follow(True)
    assert lag_pid > 0.05  # the PID alone trails the robot
    assert lag_ff < 0.5 * lag_pid  # what remains is PX4's own velocity lag (0.55 s)
