"""Evaluation plumbing of the mapping area: LiDAR presets, the closed-loop navigation driver's scoring and
stop rule, per-run JSONL resume, and the orchard mapping run's observer / volume split."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from evperiscope.errors import InputError
from evperiscope.eval.mapping import lidar_label, run_orchard
from evperiscope.eval.navigation import ClosedLoopDriver
from evperiscope.eval.navigation_batch import _load_jsonl, run_many
from evperiscope.geometry import make_T, rot_z
from evperiscope.runtime import RunControl
from evperiscope.sim.world import GrassPatch, Tree, World
from evperiscope.sim.world_sensors import LIDAR_MODELS, UgvLidar


# ---------------------------------------------------------------- LiDAR presets

def test_vlp16_preset_has_16_channels_2_deg_apart_and_sees_flat_ground_at_h_over_sin():
    lidar = UgvLidar.model("vlp16", height_m=0.7)
    assert lidar.n_beams == 16 and lidar.dirs_lidar.shape == (16 * 1800, 3)
    assert np.allclose(np.diff(lidar.elevations_deg), 2.0) and lidar.elevations_deg[0] == -15.0
    lidar.range_noise_m = 0.0
    o, e, hit, _ = lidar.scan(World(), np.eye(4))
    el = np.radians(np.repeat(lidar.elevations_deg, 1800))
    down = el < 0
    assert hit[down].all() and not hit[~down].any()  # no return from the sky
    r = np.linalg.norm(e - o, axis=1)
    assert np.allclose(r[down], 0.7 / np.sin(-el[down]), rtol=1e-6)
    assert np.allclose(r[~down], lidar.max_range_m)


def test_unknown_lidar_model_is_a_clear_input_error():
    with pytest.raises(InputError, match="vlp16"):
        UgvLidar.model("hdl-64")
    assert set(LIDAR_MODELS) >= {"vlp16", "os0-128"}


# ---------------------------------------------------------------- closed-loop driver scoring

def _frame(t_us, T_world_ugv, T_world_uav, T_cam_body_truth, state="tracking", est=None):
    target = SimpleNamespace(x_m=0.0, y_m=0.0, z_m=1.5, yaw_rad=0.0)
    vio = {"T_odom_body": T_world_uav}
    return SimpleNamespace(window=SimpleNamespace(t1_us=t_us), mission_state=state,
                           result=SimpleNamespace(T_cam_body=est), truth_T_cam_body=T_cam_body_truth,
                           extra={"T_world_ugv": T_world_ugv, "T_world_uav": T_world_uav, "vio": vio,
                                  "depth": None, "target": target})


def _world():
    return World(trees=(Tree(5.0, 0.0),), bounds=(-2.0, 8.0, -3.0, 3.0), waypoint=(7.0, 0.0))


def test_driver_scores_tracking_after_settle_and_stops_at_a_ugv_collision():
    world = _world()
    ctl = RunControl()
    drv = ClosedLoopDriver(world, relpose="fixed", control=ctl, settle_s=1.0)
    T_cb = make_T(rot_z(np.radians(2.0)), (0.1, 0.0, 1.5))  # 0.1 m and 2 deg off the target
    T_ugv = np.eye(4)
    T_uav = make_T(np.eye(3), (0.0, 0.0, 1.85))
    t = 1_000_000
    for k in range(60):  # 0.3 s of windows: before settle, counted nowhere
        drv(_frame(t + 5000 * k, T_ugv, T_uav, make_T(np.eye(3), (1.0, 0.0, 1.5))))
    for k in range(60, 400):
        drv(_frame(t + 5000 * k, T_ugv, T_uav, T_cb if k >= 200 else make_T(np.eye(3), (1.0, 0.0, 1.5))))
    m = drv.metrics()
    assert m["tracking_samples"] == 200  # windows 200..399 (from 1.0 s after the first command)
    assert m["uav_tracking_rmse_m"] == pytest.approx(0.1, abs=1e-9)
    assert m["uav_yaw_rmse_deg"] == pytest.approx(2.0, abs=1e-6)
    assert not m["collided"] and not ctl.stopped
    # the UGV drives into the trunk: the run is stopped and the collision recorded
    drv(_frame(t + 5000 * 400, make_T(np.eye(3), (5.0, 0.0, 0.0)), T_uav, T_cb))
    assert ctl.stopped and drv.metrics()["collision"] == "ugv"


def test_driver_waits_for_tracking_before_commanding_the_ugv():
    drv = ClosedLoopDriver(_world(), relpose="fixed")
    T_uav = make_T(np.eye(3), (0.0, 0.0, 1.85))
    assert drv(_frame(5000, np.eye(4), T_uav, None, state="acquiring")) is None
    v, w = drv(_frame(10000, np.eye(4), T_uav, None))
    assert np.isfinite(v) and np.isfinite(w) and drv.t0_us == 10000


# ---------------------------------------------------------------- per-run JSONL resume

def test_run_many_reads_finished_runs_back_and_appends_new_ones(tmp_path):
    path = tmp_path / "runs.jsonl"
    old = {"seed": 0, "mode": "uav-model", "relpose": "fixed", "duration_s": 1.0, "feedforward": True,
           "success": True, "marker": "from the file"}
    path.write_text(json.dumps(old) + "\n" + '{"seed": 1, "mode": "uav-mo')  # + a line cut by an interruption
    runs = run_many([0, 1], "uav-model", "fixed", duration_s=1.0, jsonl=str(path))
    assert runs[0]["marker"] == "from the file" and runs[0]["resumed"]
    assert runs[1]["seed"] == 1 and "marker" not in runs[1] and runs[1]["time_s"] <= 1.0 + 1e-9
    again = _load_jsonl(path)
    assert {k[2] for k in again} == {0, 1}  # the new run was appended as one readable line
    # a different setting (duration) is not mistaken for a finished run
    assert ("uav-model", "fixed", 0, 2.0, True) not in again


def test_run_many_rejects_an_unknown_mode():
    with pytest.raises(InputError):
        run_many([0], "teleport")


# ---------------------------------------------------------------- orchard mapping run (small world)

def test_orchard_run_splits_volume_into_tree_and_floor_and_feeds_the_observer():
    world = World(trees=(Tree(3.0, 2.0), Tree(3.0, -2.0)),
                  grass=(GrassPatch(-1.0, 6.0, -4.0, 4.0, height_m=0.3, density_per_m=4.0),),
                  bounds=(-1.0, 6.0, -4.0, 4.0), ugv_start=(0.0, 0.0, 0.0), drive_path=((0.0, 0.0), (5.0, 0.0)))
    steps = []
    res = run_orchard(world=world, max_steps=30, rate_hz=5.0, lidars=("vlp16",), observer=steps.append)
    lid = res[lidar_label("vlp16")]
    assert lid["tree_m3"] > 0 and lid["floor_m3"] > 0
    for name in (lidar_label("vlp16"), "UGV Camera", "EVPeriscope (truth)"):
        r = res[name]
        assert r["tree_m3"] + r["floor_m3"] <= r["volume_m3"] + 1e-9
        assert r["precision"] * r["volume_m3"] == pytest.approx(r["tree_m3"] + r["floor_m3"], abs=1e-6)
    assert len(steps) == res["_meta"]["frames"] == 3  # 0.6 s at 5 Hz
    s = steps[-1]
    assert s["map"] is res["maps"]["EVPeriscope (fixed)"] and s["depth"].shape == (360, 640)
    assert {"T_world_uav", "T_world_ugv", "camera", "T_uav_depthcam", "stats"} <= set(s)


def test_orchard_run_with_lidar_odometry_registers_maps_off_the_true_pose():
    world = World(trees=(Tree(3.0, 2.0),), bounds=(-1.0, 6.0, -4.0, 4.0), ugv_start=(0.0, 0.0, 0.0),
                  drive_path=((0.0, 0.0), (5.0, 0.0)))
    kw = dict(world=world, max_steps=40, lidars=("vlp16",))
    truth = run_orchard(**kw)
    lio = run_orchard(ugv_pose="lio", **kw)
    assert truth["_meta"]["lio_rmse_m"] is None and lio["_meta"]["lio_rmse_m"] > 0.0
    a, b = truth["maps"]["UGV Camera"].occupied(), lio["maps"]["UGV Camera"].occupied()
    assert np.count_nonzero(a != b) > 0  # same sensor data, registered with a different pose
    with pytest.raises(InputError):
        run_orchard(ugv_pose="gps", **kw)
