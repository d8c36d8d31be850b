"""ATE with Umeyama alignment, relative-pose registration and fusion, UGV odometry sensor models."""

import numpy as np
import pytest

from evperiscope.geometry import T_from_pose, ate_rmse, euler_zyx_from_rot, make_T, rot_z, umeyama
from evperiscope.mapping.periscope import (EstimateNoise, RelPoseFuser, TrackingMotion, VioDrift,
                                           registration_pose, ugv_from_uav)
from evperiscope.mapping.ugv import UgvCommand, Unicycle
from evperiscope.rig import T_UGV_EVCAM
from evperiscope.sim.world import World
from evperiscope.sim.world_sensors import UgvGps


def test_umeyama_recovers_a_rigid_transform_and_ate_is_zero():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(200, 3)) * 3
    R = T_from_pose(0, 0, 0, 0.2, -0.1, 1.1)[:3, :3]
    t = np.array([1.0, -2.0, 0.5])
    Q = P @ R.T + t
    R_e, t_e, s = umeyama(P, Q)
    assert np.allclose(R_e, R, atol=1e-9) and np.allclose(t_e, t, atol=1e-9) and s == 1.0
    assert ate_rmse(P, Q)[0] == pytest.approx(0.0, abs=1e-9)
    noise = rng.normal(size=P.shape) * 0.1
    rmse, _ = ate_rmse(P + noise, Q)
    assert 0.8 * 0.1 * np.sqrt(3) < rmse < 0.1 * np.sqrt(3)  # alignment absorbs a little of the noise
    assert ate_rmse(P, Q, align=False)[0] > 1.0


def test_registration_and_ugv_from_uav_round_trip():
    T_w_ugv = make_T(rot_z(0.7), (3.0, -1.0, 0.0))
    T_cb = T_from_pose(0.1, -0.05, 1.45, 0.03, -0.02, 0.05)
    T_w_uav = T_w_ugv @ T_UGV_EVCAM @ T_cb
    assert np.allclose(ugv_from_uav(T_w_uav, T_cb), T_w_ugv, atol=1e-12)
    fixed = registration_pose("fixed", T_cb, T_cb, np.array([0.03, -0.02]))
    assert np.allclose(fixed[:3, 3], [0, 0, 1.5])
    assert np.allclose(euler_zyx_from_rot(fixed[:3, :3]), [0.03, -0.02, 0.0], atol=1e-12)
    with pytest.raises(ValueError):
        registration_pose("psychic", T_cb, T_cb, np.zeros(2))


def test_fuser_averages_estimate_noise():
    ugv = Unicycle(0.0, 0.0, 0.0)
    motion, est, vio, fuser = TrackingMotion(seed=1), EstimateNoise(seed=2), VioDrift(seed=3), RelPoseFuser(2.0)
    err_raw, err_fused = [], []
    for k in range(1200):
        ugv.step(0.05, None if k < 5 else UgvCommand(0, 0.6, 0.1))
        T = ugv.T_world_ugv
        T_cb = motion.step(0.05, T)
        T_est = est.step(0.05, T_cb)
        T_f = fuser.step(0.05, T, T_est, vio.step(0.05, T @ T_UGV_EVCAM @ T_cb))
        if k > 200:
            err_raw.append(np.linalg.norm(T_est[:3, 3] - T_cb[:3, 3]))
            err_fused.append(np.linalg.norm(T_f[:3, 3] - T_cb[:3, 3]))
    assert np.sqrt(np.mean(np.square(err_fused))) < 0.6 * np.sqrt(np.mean(np.square(err_raw)))


def test_gps_below_grass_is_metre_level_and_seeded():
    T = make_T(np.eye(3), (5.0, 2.0, 0.0))
    a = np.array([UgvGps(seed=4).sample(T, 0.2) for _ in range(3)])
    b = np.array([UgvGps(seed=4).sample(T, 0.2) for _ in range(3)])
    assert np.array_equal(a, b)
    g = UgvGps(seed=5)
    fixes = np.array([g.sample(T, 0.2) for _ in range(2000)])
    err = np.linalg.norm(fixes - [5.0, 2.0], axis=1)
    assert 0.8 < np.sqrt(np.mean(err ** 2)) < 4.0


def test_foliage_loop_stays_clear_of_trees():
    w = World.scene("foliage")
    loop = np.array(w.drive_path)
    assert not w.ugv_collides(loop, 0.6).any()
    assert w.in_grass(loop).all()
