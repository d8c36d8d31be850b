"""The attitude input: the UAV's own gravity-aligned roll/pitch as an EKF measurement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evperiscope.camera import default_camera
from evperiscope.config import Config
from evperiscope.errors import InputError
from evperiscope.estimation.attitude import AttitudeLoader, AttitudeSample, AttitudeTable, camera_gravity, gravity_in
from evperiscope.estimation.ekf import PoseEKF, state_from_T
from evperiscope.estimation.measurement import gravity_hx_jac, hx
from evperiscope.geometry import QuadGeometry, T_from_pose, pose_from_T, rot_from_euler_zyx, rot_from_rotvec, rot_z
from evperiscope.io.attitude import attitude_pose_stream, attitude_poses

from _util import real_path

CAM = default_camera()
K = CAM.K_rect
B = QuadGeometry().rotor_positions_body


def _numeric(x, g_cam, age, eps=1e-6):
    J = np.zeros((2, 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = eps
        J[:, j] = (gravity_hx_jac(x + d, g_cam, age)[0] - gravity_hx_jac(x - d, g_cam, age)[0]) / (2 * eps)
    return J


def test_gravity_jacobian_matches_numeric():
    rng = np.random.default_rng(4)
    for _ in range(40):
        x = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(0.5, 6), rng.uniform(-0.5, 0.5, 2),
                  rng.uniform(-np.pi, np.pi), rng.normal(0, 1, 6)]
        g_cam = camera_gravity(*rng.uniform(-15, 15, 2))
        age = float(rng.uniform(0.0, 0.1))
        Ja = gravity_hx_jac(x, g_cam, age)[1]
        Jn = _numeric(x, g_cam, age)
        np.testing.assert_allclose(Ja, Jn, rtol=1e-6, atol=1e-8)
        assert np.all(Ja[:, :3] == 0) and np.all(Ja[:, 6:9] == 0)  # no position, no linear velocity
    # a level camera: the measurement does not see the yaw (and the age enters through the rates only)
    x = np.r_[0.1, 0.2, 5.0, 0.07, -0.05, 1.2, np.zeros(6)]
    J = gravity_hx_jac(x, camera_gravity(), 0.05)[1]
    assert np.allclose(J[:, 5], 0) and np.allclose(J[:, 11], 0)
    assert abs(np.linalg.det(J[:, 3:5])) > 0.9  # both tilts observable: x ~ pitch, y ~ -roll


def test_measurement_is_the_body_tilt_seen_from_a_tilted_camera():
    rng = np.random.default_rng(5)
    for _ in range(20):
        R_world_cam = rot_from_euler_zyx(*np.radians(rng.uniform(-10, 10, 2)), rng.uniform(-np.pi, np.pi))
        R_world_body = rot_from_euler_zyx(*np.radians(rng.uniform(-25, 25, 2)), rng.uniform(-np.pi, np.pi))
        R_cam_body = R_world_cam.T @ R_world_body
        x = np.zeros(12)
        x[3:6] = pose_from_T(np.block([[R_cam_body, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))[3:]
        # the autopilot's gravity (any yaw of its frame) against the prediction from the camera's gravity
        z = AttitudeSample.from_rotation(0, rot_z(rng.uniform(-3, 3)) @ R_world_body).gravity_body
        h = gravity_hx_jac(x, gravity_in(R_world_cam), 0.0)[0]
        np.testing.assert_allclose(h, z[:2], atol=1e-12)
    # camera_gravity's angles are the camera's roll (about X) and pitch (about Y)
    np.testing.assert_allclose(camera_gravity(0, 0), [0, 0, -1])
    np.testing.assert_allclose(camera_gravity(0, 10), gravity_in(rot_from_euler_zyx(0, math.radians(10), 0)))


def test_mavlink_quaternion_and_table_conventions():
    # PX4 ATTITUDE (FRD in NED): nose up = positive pitch, right wing down = positive roll
    g = AttitudeSample.from_mavlink(0, 0.0, math.radians(5)).gravity_body
    assert g[0] < -0.08 and abs(g[1]) < 1e-12  # gravity points to the tail
    g = AttitudeSample.from_mavlink(0, math.radians(5), 0.0).gravity_body
    assert g[1] < -0.08 and abs(g[0]) < 1e-12  # gravity points right (-Y in FLU)
    r, p = 0.1, -0.07
    np.testing.assert_allclose(AttitudeSample.from_mavlink(0, r, p).gravity_body,
                               AttitudeSample.from_rotation(0, rot_from_euler_zyx(r, -p, 2.0)).gravity_body, atol=1e-12)
    R = rot_from_euler_zyx(0.05, 0.08, -1.0)
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()  # x y z w
    np.testing.assert_allclose(AttitudeSample.from_quaternion(7, q).gravity_body, gravity_in(R), atol=1e-12)
    # the table: nearest in time either side, nothing beyond the max age, sorted on the way in
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    T[1, :3, :3] = R
    tab = AttitudeTable.from_poses([2000, 1000, 3000], T)
    assert list(tab.t_us) == [1000, 2000, 3000]
    assert tab.nearest(1900, 500).t_us == 2000 and tab.nearest(2600, 500).t_us == 3000
    np.testing.assert_allclose(tab.nearest(1001, 10).gravity_body, gravity_in(R), atol=1e-12)
    assert tab.nearest(5000, 1000) is None and tab.nearest(0, 999) is None


def test_attitude_update_compiled_and_filterpy_agree_and_gate():
    rng = np.random.default_rng(6)
    x0 = np.r_[0.1, -0.2, 3.0, 0.03, -0.02, 0.4, rng.normal(0, 0.1, 6)]
    g_cam = camera_gravity(2.0, -1.0)
    z = AttitudeSample.from_rotation(0, rot_from_euler_zyx(0.05, 0.01, 0.0)).gravity_body
    out = []
    for compiled in (True, False):
        ekf = PoseEKF(B, K, compiled=compiled)
        ekf.initialize(x0, 0)
        assert ekf.update_gravity(z, g_cam, math.radians(1.0), 0.03, 16.0)
        out.append((ekf.x.copy(), ekf.P.copy()))
        # 10 sigma off after the covariance has shrunk: gated out, the state untouched
        for _ in range(20):
            ekf.update_gravity(z, g_cam, math.radians(1.0), 0.03, 16.0)
        x_before = ekf.x.copy()
        far = AttitudeSample.from_rotation(0, rot_from_euler_zyx(0.05 + math.radians(10), 0.01, 0.0)).gravity_body
        assert not ekf.update_gravity(far, g_cam, math.radians(1.0), 0.03, 16.0)
        assert np.array_equal(ekf.x, x_before)
        assert ekf.update_gravity(far, g_cam, math.radians(1.0), 0.03, 0.0)  # gate 0: no gate
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-12)
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-12)
    # the tilt moved toward the measurement seen from the tilted camera (roll about 0.05 rad - 2 deg)
    R_world_cam = rot_from_euler_zyx(math.radians(2.0), math.radians(-1.0), 0.0)
    target = pose_from_T(np.block([[R_world_cam.T @ rot_from_euler_zyx(0.05, 0.01, 0.4), np.zeros((3, 1))],
                                   [np.zeros((1, 3)), np.ones((1, 1))]]))[3:5]
    assert np.all(np.abs(out[0][0][3:5] - target) < 0.5 * np.abs(x0[3:5] - target))


def _hover_pixels(ekf, T_true, rng, noise_px):
    return hx(state_from_T(T_true), B, np.arange(4), K).reshape(4, 2) + rng.normal(0, noise_px, (4, 2))


def test_far_tilted_uav_attitude_input_recovers_the_tilt_vision_alone_does_not():
    """6 m up, 4.5 deg tilt (a hover in the wind): the pixels cannot see it, the autopilot can."""
    rng = np.random.default_rng(11)
    T_true = T_from_pose(0.1, -0.05, 6.0, math.radians(-1.5), math.radians(4.5), 0.8)
    R_world_body = T_true[:3, :3]  # camera level: the world's gravity is the camera's
    e = Config().estimation
    results = {}
    for aided in (False, True):
        ekf = PoseEKF(B, K, e.q_pose, e.q_vel, e.r_px2, e.p0_pose, e.p0_vel)
        x0 = state_from_T(T_true)
        x0[3:5] = 0.0  # the first pose's tilt is noise at this range: start level
        ekf.initialize(x0, 0)
        # the level prior as the pipeline applies it (per 5 ms window, scaled beyond its range)
        prior = math.radians(e.tilt_prior_deg) * math.sqrt(200.0) * (e.tilt_prior_range_m / 6.0) ** 2
        used = 0
        for k in range(1, 401):
            t_us = 5000 * k
            ekf.predict(t_us)
            ekf.update(_hover_pixels(ekf, T_true, rng, 0.2), np.arange(4), 0.0 if aided else prior)
            if aided and k % 7 == 0:  # ~30 Hz VIO, 35 ms old, 0.1 deg noise
                R_meas = R_world_body @ rot_from_rotvec(rng.normal(0, math.radians(0.1), 3))
                s = AttitudeSample.from_rotation(t_us - 35_000, R_meas)
                used += ekf.update_gravity(s.gravity_body, camera_gravity(), math.radians(e.attitude_sigma_deg),
                                           0.035, e.gate_chi2)
        results[aided] = (np.degrees(ekf.x[3:5] - state_from_T(T_true)[3:5]), used)
    err_vis, _ = results[False]
    err_att, used = results[True]
    assert abs(err_vis[1]) > 3.0  # vision alone stays near level
    assert used == 57
    assert np.all(np.abs(err_att) < 0.3), err_att
    np.testing.assert_allclose(ekf.P, ekf.P.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)


def _recorded_hover(name, duration_s, seed=0):
    from evperiscope.events import Window
    from evperiscope.sim.simulator import Simulator

    sim = Simulator.from_scenario(name, seed=seed, duration_s=duration_s)
    out = []
    k = 0
    vio = None
    while True:
        o = sim.step()
        if o.vio is not None:
            vio = AttitudeSample.from_rotation(o.vio["t_us"], o.vio["T_odom_body"][:3, :3])
        out.append((Window(k, o.t0_us, o.t1_us, o.events), o.T_cam_body, vio))
        k += 1
        if o.done:
            return sim.camera, out


def _tilt_rmse(cfg, cam, rec, attitude):
    from evperiscope.pipeline import Pipeline

    pl = Pipeline(cfg, cam)
    errs, used = [], 0
    first = None
    for win, T_true, vio in rec:
        r = pl.step(win, attitude=attitude(win, vio))
        used += int(r.attitude_used)
        if r.pose_valid:
            first = win.t1_us if first is None else first
            if win.t1_us - first >= 200_000:
                errs.append(np.degrees(pose_from_T(r.T_cam_body)[3:5] - pose_from_T(T_true)[3:5]))
    e = np.array(errs)
    return np.sqrt(np.mean(e ** 2, axis=0)), used, len(e)


@pytest.fixture(scope="module")
def hover_6m():
    return _recorded_hover("hover-6m", 1.0)


def test_pipeline_at_6m_uses_the_vio_attitude_and_ignores_stale_samples(hover_6m):
    cam, rec = hover_6m
    cfg = Config().replace(estimation={"max_altitude_m": 8.3})
    vis, used_vis, n = _tilt_rmse(cfg, cam, rec, lambda w, vio: None)
    att, used, n_att = _tilt_rmse(cfg, cam, rec, lambda w, vio: vio)
    assert n > 100 and n_att == n and used_vis == 0
    assert vis[1] > 3.0  # the wind tilt (about 4.8 deg pitch) is invisible at 6 m
    assert np.all(att < 0.5), att
    assert 20 <= used <= 32  # one update per 30 Hz sample
    # samples older than attitude_max_age_s, or sigma 0: no update, the vision-only result exactly
    stale = AttitudeSample(rec[0][0].t0_us - 200_000, np.array([0.0, 0.0, -1.0]))
    vis2, used2, _ = _tilt_rmse(cfg, cam, rec, lambda w, vio: stale)
    assert used2 == 0 and np.array_equal(vis2, vis)
    off = cfg.replace(estimation={"attitude_sigma_deg": 0.0})
    vis3, used3, _ = _tilt_rmse(off, cam, rec, lambda w, vio: vio)
    assert used3 == 0 and np.array_equal(vis3, vis)


def test_honest_attitude_input_does_not_make_a_close_hover_worse():
    cam, rec = _recorded_hover("hover-1m", 0.8)
    cfg = Config()
    vis, _, n = _tilt_rmse(cfg, cam, rec, lambda w, vio: None)
    att, used, n_att = _tilt_rmse(cfg, cam, rec, lambda w, vio: vio)
    assert n > 80 and n_att == n and used > 10
    assert np.all(att <= vis + 0.05), (vis, att)


# ------------------------------------------------------------------ reading it from a bag


def test_missing_or_wrong_attitude_topic_is_one_clear_error(capsys):
    from evperiscope.cli.main import main

    bag = real_path("ros2_event_camera/test_events_2/test_events_2_0.mcap")
    with pytest.raises(InputError, match="no topic '/uav/vio/odom'; available topics"):
        attitude_poses(bag, "/uav/vio/odom")
    aedat = real_path("dvxplorer_aedat4/dvxplorer_320x240_person.aedat4")
    with pytest.raises(InputError, match="needs a ROS bag"):
        attitude_poses(aedat, "/uav/vio/odom")
    for src in (bag, aedat):
        rc = main(["run", str(src), "--attitude-topic", "/uav/vio/odom", "--no-progress"])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 1 and len(lines) == 1 and lines[0].startswith("evperiscope run: error: "), err
        assert "/uav/vio/odom" in lines[0] or "ROS bag" in lines[0]


def test_run_attitude_topic_on_a_simulated_bag(tmp_path, capsys):
    from evperiscope.cli.main import main
    from evperiscope.io.tum import read_tum
    from evperiscope.runtime import read_ground_truth, truth_lookup
    from evperiscope.sim.simulator import Simulator

    bag = tmp_path / "h6.mcap"
    Simulator.from_scenario("hover-6m", seed=3, duration_s=0.7).run_to_mcap(bag, progress=False)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[estimation]\nmax_altitude_m = 8.3\n")
    tab = AttitudeTable.from_poses(*attitude_poses(bag, "/uav/vio/odom"))
    assert 18 <= len(tab) <= 22  # 30 Hz VIO over 0.7 s
    errs = {}
    for name, extra in (("vis", []), ("att", ["--attitude-topic", "/uav/vio/odom"])):
        out = tmp_path / f"{name}.txt"
        rc = main(["run", str(bag), "--config", str(cfg), "--export-tum", str(out), "--no-progress", *extra])
        err = capsys.readouterr().err
        assert rc == 0, err
        assert ("attitude input /uav/vio/odom (" in err) == bool(extra)
        t, T = read_tum(out)
        gt = read_ground_truth(bag)
        e = [np.degrees(pose_from_T(Ti)[3:5] - pose_from_T(truth_lookup(gt, int(ti), 3000))[3:5])
             for ti, Ti in zip(t, T) if ti - t[0] >= 200_000]
        assert len(e) > 50
        errs[name] = np.sqrt(np.mean(np.square(e), axis=0))
    assert errs["vis"].max() > 3.0 and errs["att"].max() < 0.6, errs


def test_background_loader_answers_like_the_table_and_reports_errors(tmp_path):
    """AttitudeLoader(*attitude_pose_stream(...)): the topic is checked at once (one clear error), the samples
    come from a thread while the run goes; every query (forward, then back after a seek) gives the
    finished table's answer; an error of the reader surfaces in nearest()."""
    from evperiscope.sim.simulator import Simulator

    bag = tmp_path / "h2.mcap"
    Simulator.from_scenario("hover-2m", seed=5, duration_s=0.5).run_to_mcap(bag, progress=False)
    tab = AttitudeTable.from_poses(*attitude_poses(bag, "/uav/vio/odom"))
    with pytest.raises(InputError, match="no topic '/nope'"):
        attitude_pose_stream(bag, "/nope")
    with pytest.raises(InputError, match="has type 'dv_ros2_msgs/msg/EventArray'"):
        attitude_pose_stream(bag, "/dvs/events")
    loader = AttitudeLoader(*attitude_pose_stream(bag, "/uav/vio/odom"))
    assert isinstance(loader, AttitudeLoader) and loader.expected == len(tab)
    t0, t1 = int(tab.t_us[0]), int(tab.t_us[-1])
    queries = list(range(t0 - 50_000, t1 + 50_000, 5000)) + [t0 + 20_000, t0]  # then a seek back
    for q in queries:
        a, b = tab.nearest(q, 100_000), loader.nearest(q, 100_000)
        assert (a is None) == (b is None), q
        if a is not None:
            assert a.t_us == b.t_us and np.allclose(a.gravity_body, b.gravity_body, rtol=0, atol=1e-15)
    assert len(loader.wait()) == len(tab)

    def broken():
        yield 1_000, np.eye(4)
        raise InputError("cannot deserialise a nav_msgs/msg/Odometry message (cut)")

    bad = AttitudeLoader(broken)
    with pytest.raises(InputError, match="cannot deserialise"):  # the reader failed before passing t
        bad.nearest(10_000_000, 1000)
    with pytest.raises(InputError, match="cannot deserialise"):
        bad.wait()
