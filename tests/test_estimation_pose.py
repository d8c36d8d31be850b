"""Ordering, PnP and the EKF against simulated projections."""

from __future__ import annotations

import numpy as np
import pytest

from evperiscope.camera import default_camera
from evperiscope.estimation.ekf import PoseEKF, T_from_state, state_from_T
from evperiscope.estimation.measurement import hx, jacobian, numeric_jacobian
from evperiscope.estimation.ordering import associate, order_by_geometry
from evperiscope.estimation.pnp import first_pose, ippe_candidates, position_from_spacing
from evperiscope.geometry import QuadGeometry, T_from_pose, pose_from_T, transform_points, wrap_angle

CAM = default_camera()
K = CAM.K_rect
GEO = QuadGeometry()
B = GEO.rotor_positions_body


def _project(T):
    return CAM.project_rectified(transform_points(T, B))


def test_analytic_jacobian_matches_numeric():
    rng = np.random.default_rng(0)
    sel_all = np.arange(4)
    for _ in range(25):
        x = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(0.5, 6), rng.uniform(-0.4, 0.4, 2),
                  rng.uniform(-np.pi, np.pi), rng.normal(0, 1, 6)]
        for sel in (sel_all, np.array([0, 2, 3])):
            Ja = jacobian(x, B, sel, K)
            Jn = numeric_jacobian(x, B, sel, K, eps=1e-6)
            np.testing.assert_allclose(Ja, Jn, rtol=1e-5, atol=1e-4 * np.abs(Jn).max())
            assert np.all(Ja[:, 6:] == 0)  # pixels do not depend on the velocities


def test_hx_is_the_camera_projection():
    T = T_from_pose(0.2, -0.1, 2.0, 0.05, -0.03, 1.0)
    np.testing.assert_allclose(hx(state_from_T(T), B, np.arange(4), K).reshape(4, 2), _project(T), atol=1e-9)


@pytest.mark.parametrize("pose", [(0.1, -0.2, 1.5, 0.05, -0.08, 0.7), (-0.3, 0.2, 3.0, -0.1, 0.12, -2.5),
                                  (0.0, 0.0, 0.6, 0.0, 0.0, 3.0)])
def test_pnp_recovers_a_simulated_pose(pose):
    rng = np.random.default_rng(1)
    T = T_from_pose(*pose)
    uv = _project(T) + rng.normal(0, 0.05, (4, 2))
    cands = ippe_candidates(uv, B, K)
    assert len(cands) == 2  # the planar two-fold ambiguity is exposed
    T_est, why = first_pose(uv, B, K, 20.0, 0.0, 5.0)
    assert T_est is not None, why
    e = pose_from_T(T_est) - pose_from_T(T)
    e[3:] = wrap_angle(e[3:])
    assert np.all(np.abs(e[:3]) < 0.02 * pose[2] + 0.005)
    assert np.all(np.abs(np.degrees(e[3:])) < 3.0)


def test_pnp_rejects_implausible_first_poses():
    T = T_from_pose(0.0, 0.0, 1.5, np.radians(35), 0.0, 0.0)
    T_est, why = first_pose(_project(T), B, K, 20.0, 0.0, 5.0)
    assert T_est is None and "rejected" in why
    T = T_from_pose(0.0, 0.0, 5.5, 0.0, 0.0, 0.0)
    assert first_pose(_project(T), B, K, 20.0, 0.0, 5.0)[0] is None


def test_first_pose_turns_a_front_rear_exchanged_ordering_around():
    rng = np.random.default_rng(5)
    swap = np.array([2, 3, 0, 1])
    turned = kept = 0
    for z in (0.5, 1.0, 1.5, 2.5):
        for _ in range(15):
            yaw = rng.uniform(-np.pi, np.pi)
            T = T_from_pose(rng.normal(0, 0.05) * z, rng.normal(0, 0.05) * z, z, rng.normal(0, 0.04),
                            rng.normal(0, 0.04), yaw)
            uv = _project(T) + rng.normal(0, 0.3, (4, 2))
            for order in (np.arange(4), swap):
                T_est, why = first_pose(uv[order], B, K, 20.0, 0.0, 5.0)
                assert T_est is not None, why
                e_yaw = abs(np.degrees(wrap_angle(pose_from_T(T_est)[5] - yaw)))
                assert e_yaw < 5.0, (z, order, why)
                turned += "exchanged" in why
                kept += "exchanged" not in why
    assert turned == 60 and kept == 60  # every exchanged input turned, no right one touched
    # without the check the exchanged ordering gives the pose 180 degrees off
    T = T_from_pose(0.0, 0.0, 1.5, 0.0, 0.0, 0.4)
    T_bad, _ = first_pose(_project(T)[swap], B, K, 20.0, 0.0, 5.0, check_swap=False)
    assert T_bad is None or abs(np.degrees(wrap_angle(pose_from_T(T_bad)[5] - 0.4))) > 90


def test_ordering_is_correct_under_every_yaw():
    rng = np.random.default_rng(2)
    for yaw_deg in range(0, 360, 3):
        for z in (0.5, 2.0, 6.0):
            T = T_from_pose(rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z,
                            rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), np.radians(yaw_deg))
            uv = _project(T)
            noise = 0.15 if z > 4 else 0.5
            uv = uv + rng.normal(0, noise, uv.shape)
            shuffle = rng.permutation(4)
            perm, res = order_by_geometry(uv[shuffle], B[:, :2])
            np.testing.assert_array_equal(shuffle[perm], np.arange(4), err_msg=f"yaw {yaw_deg} z {z}")
            assert res < 0.05


def test_association_through_predictions_survives_a_swap_and_gates_an_outlier():
    T = T_from_pose(0.0, 0.0, 2.0, 0.0, 0.0, 0.4)
    pred = _project(T)
    S = np.repeat(np.eye(2)[None] * 4.0, 4, axis=0)
    meas = pred[[2, 0, 3, 1]] + 0.5
    idx, chi = associate(meas, pred, S, 16.0)
    np.testing.assert_array_equal(idx, [1, 3, 0, 2])
    meas[0] += 40.0  # propeller 2's centroid jumps away: gated out, the others stay
    idx, chi = associate(meas, pred, S, 16.0)
    assert idx[2] == -1 and np.isinf(chi[2])
    np.testing.assert_array_equal(idx[[0, 1, 3]], [1, 3, 2])


def test_position_from_spacing_for_symmetric_frames():
    T = T_from_pose(0.3, -0.2, 2.5, 0.0, 0.0, 0.8)
    p = position_from_spacing(_project(T), B, K)
    np.testing.assert_allclose(p, T[:3, 3], atol=0.06)


def test_ekf_covariance_stays_symmetric_positive_definite_and_paths_agree():
    rng = np.random.default_rng(3)
    T = T_from_pose(0.1, 0.05, 1.5, 0.02, -0.02, 0.5)
    fast = PoseEKF(B, K, compiled=True)
    ref = PoseEKF(B, K, compiled=False)
    x0 = state_from_T(T) + np.r_[rng.normal(0, 0.02, 6), np.zeros(6)]
    fast.initialize(x0, 0)
    ref.initialize(x0, 0)
    t = 0
    for k in range(400):
        t += int(rng.integers(3000, 7000))  # measured, irregular dt
        Tk = T_from_pose(0.1 + 0.1 * np.sin(k / 50), 0.05, 1.5 + 0.05 * np.cos(k / 40), 0.02, -0.02,
                         0.5 + 0.01 * k)
        sel = np.arange(4) if k % 3 else np.sort(rng.choice(4, 3, replace=False))
        z = _project(Tk)[sel] + rng.normal(0, 1.0, (sel.size, 2))
        for f in (fast, ref):
            f.predict(t)
            f.update(z, sel)
        for f in (fast, ref):
            P = f.P
            assert np.all(np.isfinite(P))
            np.testing.assert_allclose(P, P.T, atol=1e-12 * max(1.0, np.abs(P).max()))
            assert np.linalg.eigvalsh(P).min() > 0
    np.testing.assert_allclose(fast.x, ref.x, atol=1e-6)
    np.testing.assert_allclose(fast.P, ref.P, rtol=1e-6, atol=1e-12)
    e = pose_from_T(T_from_state(fast.x)) - pose_from_T(Tk)
    assert np.all(np.abs(e[:3]) < 0.05)


def test_filterpy_update_is_joseph_form():
    import inspect

    from filterpy.kalman import ExtendedKalmanFilter

    src = inspect.getsource(ExtendedKalmanFilter.update)
    assert "I_KH" in src and "dot(self.K, R).dot(self.K.T)" in src


def test_first_pose_plausibility_of_the_discs_and_the_reprojection():
    from evperiscope.estimation.pnp import rims_match_pose

    T = T_from_pose(0.05, -0.02, 1.2, 0.02, -0.03, 0.5)
    uv = _project(T)
    T_est, why = first_pose(uv, B, K, 20.0, 0.0, 5.0)
    assert T_est is not None, why
    size = (CAM.width, CAM.height)
    r_true = K[0, 0] * GEO.prop_radius_m / transform_points(T, B)[:, 2]
    assert rims_match_pose(T_est, r_true * 1.1, B, K, GEO.prop_radius_m, image_size=size)[0]
    # one disc split by k-means into four blobs: a small, far frame whose discs would be a fraction of the rims
    ok, why = rims_match_pose(T_est, r_true * 3.0, B, K, GEO.prop_radius_m, image_size=size)
    assert not ok and "not a quadrotor" in why
    # one rim far smaller than its disc in that pose (a disc cut by the image's edge, fitted inward)
    r = r_true * 1.05
    r[1] *= 0.6
    ok, why = rims_match_pose(T_est, r, B, K, GEO.prop_radius_m, image_size=size)
    assert not ok and "0.6" in why, why
    # a failed rim fit (nan) on one propeller leaves the verdict to the other three
    r = r_true * 1.05
    r[2] = np.nan
    assert rims_match_pose(T_est, r, B, K, GEO.prop_radius_m)[0]
    # the same frame at the image's edge: a propeller mostly outside, no first pose yet
    T_edge = T_from_pose(1.35, 0.0, 1.2, 0.0, 0.0, 0.5)
    ok, why = rims_match_pose(T_edge, r_true, B, K, GEO.prop_radius_m, image_size=size)
    assert not ok and "outside" in why
    # four points that no view of the frame explains (one far off) reproject badly: rejected
    bad = uv.copy()
    bad[3] += [25.0, -18.0]
    T_bad, why = first_pose(bad, B, K, 20.0, 0.0, 5.0)
    assert T_bad is None and ("reprojection" in why or "rejected" in why), why
