"""UGV localization for navigation: the VIO map frame, the wheel-odometry model, the odometry + periscope
pose filter, the closest-approach goal test and the driver's yaw-rate slew limit."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from evperiscope.errors import InputError
from evperiscope.eval.navigation import ClosedLoopDriver
from evperiscope.geometry import make_T, rot_z
from evperiscope.mapping.localization import UgvPoseFilter
from evperiscope.mapping.navigator import Navigator
from evperiscope.mapping.periscope import VioMapFrame
from evperiscope.mapping.ugv import WheelOdometry
from evperiscope.sim.world import Tree, World


def test_vio_map_frame_anchors_at_the_first_vio_pose():
    mf = VioMapFrame()
    T_wu0 = make_T(rot_z(0.3), (1.0, 2.0, 1.85))
    assert mf.update({"vio": None, "T_world_uav": T_wu0}) is None
    T_ob0 = make_T(rot_z(0.1), (0.2, -0.1, 0.0))  # the VIO's own odom frame differs from the world
    assert np.allclose(mf.update({"vio": {"T_odom_body": T_ob0}, "T_world_uav": T_wu0}), T_wu0)
    T_ob1 = T_ob0 @ make_T(rot_z(0.2), (1.0, 0.0, 0.0))  # 1 m forward and 0.2 rad left in the body
    T1 = mf.update({"vio": {"T_odom_body": T_ob1}, "T_world_uav": np.eye(4)})  # later truth is not used
    assert np.allclose(T1, T_wu0 @ make_T(rot_z(0.2), (1.0, 0.0, 0.0)))
    assert mf.update({"T_world_uav": np.eye(4)}) is T1  # no new sample: the last pose is held


def _circle(n=400, r=3.0, dt=0.05, v=0.35):
    w = v / r
    t = np.arange(n) * dt
    return t, np.stack([r * np.sin(w * t), r * (1 - np.cos(w * t)), w * t], axis=1)


def test_wheel_odometry_without_errors_returns_the_true_increments_and_scale_scales_the_distance():
    t, poses = _circle()
    exact = WheelOdometry(scale_sigma=0, slip_m_per_sqrt_m=0, skid_m_per_sqrt_m=0, gyro_bias_dps=0,
                          gyro_arw_deg_per_sqrt_s=0)
    scaled = WheelOdometry(slip_m_per_sqrt_m=0, skid_m_per_sqrt_m=0, gyro_bias_dps=0, gyro_arw_deg_per_sqrt_s=0,
                           seed=3)
    assert scaled.scale != 1.0
    x = np.array(poses[0], dtype=float)
    fwd = fwd_s = 0.0
    for k in range(len(t)):
        d = exact.update(poses[k], 0.05)
        ds = scaled.update(poses[k], 0.05)
        c, s = math.cos(x[2]), math.sin(x[2])
        x += (c * d[0] - s * d[1], s * d[0] + c * d[1], d[2])
        fwd += d[0]
        fwd_s += ds[0]
        assert ds[1:] == d[1:]  # the scale error is on the distance only
    assert np.allclose(x, poses[-1], atol=1e-9)  # dead reckoning of exact increments = the truth
    assert fwd_s == pytest.approx(fwd * scaled.scale, rel=1e-12)
    a = WheelOdometry(seed=5)
    b = WheelOdometry(seed=5)
    assert all(a.update(p, 0.05) == b.update(p, 0.05) for p in poses[:50])  # seeded


def _run_filter(seed, drift_mps=(0.0, 0.012), noise_m=0.05, n=700):
    """UGV on a circle; periscope pose = truth + a drift growing with time + white noise; odometry model."""
    rng = np.random.default_rng(seed)
    t, poses = _circle(n=n)
    odo = WheelOdometry(seed=seed)
    f = UgvPoseFilter()
    raw_err, fused_err = [], []
    for k in range(n):
        d = odo.update(poses[k], 0.05)
        f.predict(d, 0.05 if k else 0.0)
        z = poses[k].copy()
        z[:2] += np.asarray(drift_mps) * t[k] + noise_m * rng.standard_normal(2)
        z[2] += np.radians(1.0) * rng.standard_normal()
        f.update(z)
        raw_err.append(np.hypot(*(z[:2] - poses[k, :2])))
        fused_err.append(np.hypot(*(f.pose[:2] - poses[k, :2])))
    return np.array(raw_err), np.array(fused_err), f


def test_pose_filter_removes_the_periscope_noise_and_much_of_its_drift():
    ends_raw, ends_fused = [], []
    for seed in range(4):
        raw, fused, f = _run_filter(seed)
        assert raw[-1] > 0.3  # the periscope has drifted 0.4 m
        ends_raw.append(raw[-1])
        ends_fused.append(fused[-1])
        assert f.bias[1] > 0.1  # part of the drift is recognised as the periscope's
        # the fast noise is gone: the step-to-step jitter of the fused pose is far below the raw one's
        assert np.std(np.diff(fused)) < 0.3 * np.std(np.diff(raw))
        # the map-consistent pose is the pose plus the drift
        assert np.allclose(f.map_pose[:2], f.pose[:2] + f.bias[:2])
    assert np.mean(ends_fused) < 0.7 * np.mean(ends_raw)  # the odometry holds the pose against the drift


def test_pose_filter_gate_rejects_a_jump_and_nonfinite_input():
    f = UgvPoseFilter()
    assert f.pose is None and f.update((1.0, 2.0, 0.1))
    for _ in range(20):
        f.predict((0.0175, 0.0, 0.0), 0.05)
        assert f.update(f.pose + (0.01, 0.0, 0.0))
    assert not f.update(f.pose + (2.0, 0.0, 0.0)) and f.n_rejected == 1
    assert not f.update((np.nan, 0.0, 0.0))
    assert np.all(np.isfinite(f.pose))


def test_goal_test_counts_the_closest_approach_beside_the_goal():
    nav = Navigator((-2.0, 4.0, -2.0, 2.0), (2.0, 0.0), goal_tolerance_m=0.05, pass_tolerance_m=0.15)
    assert nav.reached((1.98, 0.0, 0.0))  # within the tolerance
    assert not nav.reached((1.9, 0.1, 0.0))  # 0.14 m off, goal still ahead: keep driving
    assert nav.reached((2.0, 0.1, 0.0))  # abeam, 0.1 m beside it: closest approach
    assert not nav.reached((2.0, 0.2, 0.0))  # abeam but too far
    plain = Navigator((-2.0, 4.0, -2.0, 2.0), (2.0, 0.0))  # default: distance only
    assert not plain.reached((2.0, 0.1, 0.0)) and plain.reached((1.95, 0.0, 0.0))


def _frame(t_us, T_ugv, state="tracking"):
    T_uav = T_ugv @ make_T(np.eye(3), (0.0, 0.0, 1.85))
    target = SimpleNamespace(x_m=0.0, y_m=0.0, z_m=1.5, yaw_rad=0.0)
    return SimpleNamespace(window=SimpleNamespace(t1_us=t_us), mission_state=state,
                           result=SimpleNamespace(T_cam_body=None), truth_T_cam_body=make_T(np.eye(3), (0, 0, 1.5)),
                           extra={"T_world_ugv": T_ugv, "T_world_uav": T_uav, "vio": {"T_odom_body": T_uav},
                                  "depth": None, "target": target})


def test_driver_slew_limits_the_yaw_rate_it_sends():
    world = World(trees=(Tree(5.0, 3.0),), bounds=(-2.0, 8.0, -3.0, 3.0), waypoint=(6.0, -1.5))
    drv = ClosedLoopDriver(world, relpose="fixed", max_yaw_accel_radps2=0.5)
    outs = [drv(_frame(1_000_000 + 5000 * k, np.eye(4))) for k in range(200)]
    w = np.array([o[1] for o in outs])
    assert np.max(np.abs(np.diff(w))) <= 0.5 * 0.005 + 1e-12
    assert np.max(np.abs(drv._cmd[1])) > 0 or np.any(w != 0)  # the tracker asks for a turn (goal to the right)
    with pytest.raises(InputError):
        ClosedLoopDriver(world, localization="gps")


def test_driver_feeds_forward_each_command_before_the_ugv_executes_it():
    world = World(trees=(Tree(5.0, 3.0),), bounds=(-2.0, 8.0, -3.0, 3.0), waypoint=(6.0, -1.5))
    drv = ClosedLoopDriver(world, relpose="fixed", feedforward_lead_s=0.05)  # 10 windows
    assert drv(_frame(995_000, np.eye(4), state="acquiring")) is None and drv.feedforward_command is None
    sent, ff = [], []
    for k in range(120):
        sent.append(drv(_frame(1_000_000 + 5000 * k, np.eye(4))))
        ff.append(drv.feedforward_command)
    assert any(w != 0.0 for _, w in ff)
    assert sent[:10] == [(0.0, 0.0)] * 10  # the UGV starts 10 windows after the feed-forward
    assert sent[10:] == ff[:-10]
    none = ClosedLoopDriver(world, relpose="fixed", feedforward_lead_s=0.0)
    assert none(_frame(1_000_000, np.eye(4))) is not None and none.feedforward_command is None
