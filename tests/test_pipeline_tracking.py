"""The whole pipeline on synthetic and simulated propellers; config changes; input errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evperiscope.sim.synthetic import PropellerEvents, hover_windows
from evperiscope.camera import CameraModel, default_camera
from evperiscope.config import Config
from evperiscope.errors import CalibrationError, ConfigError
from evperiscope.events import Window, empty_events
from evperiscope.geometry import QuadGeometry, T_from_pose, pose_from_T, wrap_angle
from evperiscope.pipeline import TRACK_STATES, Pipeline


def _errors(results, truths, skip=40):
    e = []
    for r, T in zip(results[skip:], truths[skip:]):
        if r.pose_valid:
            d = pose_from_T(r.T_cam_body) - pose_from_T(T)
            d[3:] = np.degrees(wrap_angle(d[3:]))
            e.append(d)
    return np.array(e)


def _check_result(r, n):
    assert r.track_state in TRACK_STATES
    assert r.ordered_centroids.shape == (n, 2)
    for k in ("decay", "segment", "cluster", "order", "estimate", "total"):
        assert r.timings_ms[k] >= 0
    if r.pose_valid:
        assert np.all(np.isfinite(r.T_cam_body)) and np.all(np.isfinite(r.state)) and np.all(np.isfinite(r.cov))
        assert r.reprojected.shape == (n, 2)


def test_synthetic_hover_is_tracked_with_all_window_fields():
    pl = Pipeline()
    res, truth = [], []
    for w, T in hover_windows(240, z_m=1.5, yaw=2.5, rate_ev_s=None, seed=3):
        r = pl.step(w)
        _check_result(r, 4)
        res.append(r)
        truth.append(T)
    first = next(i for i, r in enumerate(res) if r.pose_valid)
    assert first < 20
    assert all(r.pose_valid for r in res[first:])
    assert res[-1].track_state == "tracking" and res[-1].stable
    e = _errors(res, truth)
    rmse = np.sqrt((e ** 2).mean(axis=0))
    assert np.all(rmse[:2] < 0.01) and rmse[2] < 0.03
    assert np.all(rmse[3:5] < 3.0) and rmse[5] < 1.0  # yaw 2.5 rad: no 180 degree flip
    r = res[-1]
    assert r.decay.shape == (480, 640) and r.decay.dtype == np.float32
    assert r.mask.dtype == np.uint8 and set(np.unique(r.mask)) <= {0, 255}
    assert (r.mask > 0).sum() == r.n_foreground


def test_empty_windows_coast_then_lose_then_reacquire_without_nan():
    pl = Pipeline()
    gen = PropellerEvents(rate_ev_s=1.5e6, seed=4)
    T = T_from_pose(0.0, 0.05, 1.5, 0.0, 0.0, 0.3)
    t0 = 1_700_000_000_000_000
    states = []
    for k in range(400):
        a, b = t0 + k * 5000, t0 + (k + 1) * 5000
        dark = 100 <= k < 300  # 1 s without any event
        ev = empty_events(0) if dark else gen.events(a, b, T)
        r = pl.step(Window(k, a, b, ev))
        _check_result(r, 4)
        states.append(r.track_state)
        if dark:
            assert r.decay.max() <= 1e6 and np.all(np.isfinite(r.decay))
    assert states[99] == "tracking"
    assert "coasting" in states[100:200]
    assert states[299] == "lost"
    back = next(i for i in range(300, 400) if states[i] == "tracking")
    assert back - 300 <= 100  # within 0.5 s


def test_set_config_takes_effect_next_window_without_restart():
    pl = Pipeline()
    wins = list(hover_windows(80, z_m=2.0, rate_ev_s=None, seed=5))
    for w, _ in wins[:40]:
        r = pl.step(w)
    assert r.pose_valid
    changed = pl.set_config(Config().replace(perception={"tau_ms": 10.0, "threshold_k": 0.5}))
    assert set(changed) == {"perception.tau_ms", "perception.threshold_k"}
    for w, _ in wins[40:60]:
        r = pl.step(w)
    assert r.pose_valid
    # two rotors: detection only, no pose, two clusters
    pl.set_config(Config().replace(geometry={"n_rotors": 2}))
    r = pl.step(wins[60][0])
    assert r.raw_centroids.shape == (2, 2) and r.T_cam_body is None and not r.pose_valid


def test_position_only_mode_for_a_symmetric_frame():
    geo = QuadGeometry(front_half_span_m=0.12, rear_half_span_m=0.12, longitudinal_offset_m=0.12)
    cfg = Config().replace(geometry={"front_half_span_m": 0.12, "rear_half_span_m": 0.12,
                                     "longitudinal_offset_m": 0.12})
    pl = Pipeline(cfg)
    res, truth = [], []
    for w, T in hover_windows(160, z_m=2.0, rate_ev_s=None, seed=6, geometry=geo):
        res.append(pl.step(w))
        truth.append(T)
    assert res[-1].position_only and res[-1].pose_valid
    e = np.array([r.T_cam_body[:3, 3] - T[:3, 3] for r, T in zip(res[60:], truth[60:]) if r.pose_valid])
    assert np.sqrt((e ** 2).mean(axis=0)).max() < 0.08


def test_wrong_calibration_or_geometry_gives_a_clear_error():
    bad = CameraModel(640, 480, np.array([[300.0, 0, 2000.0], [0, 300.0, 240.0], [0, 0, 1]]), np.zeros(5),
                      "pinhole")
    with pytest.raises(CalibrationError, match="principal point"):
        Pipeline(Config(), bad)
    with pytest.raises(ConfigError, match="less than 2 cm"):
        Pipeline(Config().replace(geometry={"front_half_span_m": 0.001, "longitudinal_offset_m": 0.001,
                                            "rear_half_span_m": 0.001}))
    pl = Pipeline()
    with pytest.raises(ConfigError):
        pl.set_config(Config().replace(geometry={"prop_radius_m": 30.0}))


def test_simulated_hover_is_tracked_within_tolerance():
    sim_mod = pytest.importorskip("evperiscope.sim.simulator")
    sim = sim_mod.Simulator.from_scenario("hover-2m", seed=1, duration_s=1.5)
    pl = Pipeline(Config(), sim.camera)
    res, truth = [], []
    k = 0
    while True:
        out = sim.step()
        res.append(pl.step(Window(k, out.t0_us, out.t1_us, out.events)))
        truth.append(out.T_cam_body)
        k += 1
        if out.done:
            break
    assert k >= 290
    assert sum(r.pose_valid for r in res[20:]) == len(res) - 20
    e = _errors(res, truth)
    rmse = np.sqrt((e ** 2).mean(axis=0))
    assert np.all(rmse[:2] < 0.02) and rmse[2] < 0.1
    assert np.all(rmse[3:5] < 6.0) and rmse[5] < 2.0


def test_default_camera_pipeline_rejects_a_non_camera():
    with pytest.raises(CalibrationError):
        Pipeline(Config(), "not a camera")  # type: ignore[arg-type]
    assert Pipeline(Config(), default_camera()).camera.width == 640


REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.mark.parametrize("rel", ["ros2_event_camera/test_events_1/test_events_1.db3",
                                 "dvxplorer_aedat4/dvxplorer_320x240_person.aedat4"])
def test_real_recordings_of_a_person_give_no_pose(rel):
    """A moving person (and a flickering background) makes blobs, never a quadrotor pose."""
    from evperiscope.events import iter_windows
    from evperiscope.io.base import open_source

    path = REAL / rel
    if not path.exists():
        pytest.skip(f"real recording {path} is absent (the shared test data folder is not mounted)")
    pl = Pipeline(Config(), default_camera())
    n = valid = blobs = 0
    with open_source(path) as src:
        for w in iter_windows(src.chunks()):
            r = pl.step(w)
            n += 1
            valid += int(r.pose_valid)
            blobs += int(np.isfinite(r.raw_centroids).all())
    assert n > 100
    assert blobs > 0.2 * n  # the detector does see four clusters in it ...
    assert valid == 0  # ... and the plausibility checks reject every pose
