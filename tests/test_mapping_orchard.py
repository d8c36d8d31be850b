"""The orchard mapping evaluation's world extent and point-cloud protocol: the orchard block and its field reach
past the LiDAR's range, each method's returns are voxelized without carving or clipping (``VoxelSet``), the
culled signed distance answers like ``World.sdf``, and the ``foliage`` scene (navigation) is untouched."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from evperiscope.errors import InputError
from evperiscope.eval.mapping import VoxelSet, lidar_label, run_orchard, solid_sdf
from evperiscope.geometry import make_T
from evperiscope.mapping.occupancy import MapConfig, VoxelMap, depth_points
from evperiscope.rig import forward_camera_pose
from evperiscope.sim.world import GrassPatch, Tree, World, orchard_world, render_depth
from evperiscope.sim.world_sensors import pinhole

# ---------------------------------------------------------------- foliage must stay byte-identical

# sha256 of the foliage World's arrays (trees, grass, bounds, start, waypoint, loop, ground/top) and of one
# coarse depth render, taken from the code before the orchard's extent changed (navigation runs on foliage)
FOLIAGE_SHA = {0: "8483ceabc318d31eb111e61952b9fc0055922cb30fc119c45c1243a0b136021e",
               1: "425ec92bff9083df6c6e739a75530f12d25939eabe86e19c55ace1de3de105c6",
               7: "bb0d9cc680c641cb1fe337085eff29beaf6304314525fa08a669252c8516bf31"}
FOLIAGE_RENDER_SHA = "8a35e86b9d53e1bc4d6a5293c9d42ba2a9ff70dba0f4c63c6d072746507720d5"


def _world_sha(w: World) -> str:
    h = hashlib.sha256()
    for a in (w.tree_array, w.grass_array, np.array(w.bounds), np.array(w.ugv_start), np.array(w.waypoint),
              np.array(w.drive_path), np.array([w.ground_z_m, w.max_height_m])):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("seed", sorted(FOLIAGE_SHA))
def test_foliage_scene_is_byte_identical_to_before_the_orchard_change(seed):
    assert _world_sha(World.scene("foliage", seed)) == FOLIAGE_SHA[seed]


def test_foliage_render_is_byte_identical():
    cam = pinhole(64, 36, 90.0, "t")
    d = render_depth(World.scene("foliage", 0), forward_camera_pose(0.0, (0.0, 0.0, 1.9)), cam, 20.0, seed=3)
    assert hashlib.sha256(np.nan_to_num(d, nan=-1).astype(np.float32).tobytes()).hexdigest() == FOLIAGE_RENDER_SHA


# ---------------------------------------------------------------- orchard extent

def test_orchard_block_reaches_past_the_os0_range_and_keeps_the_mapped_rows():
    w = World.scene("orchard")
    ys = np.unique(w.tree_array[:, 1])
    assert np.allclose(np.diff(ys), 6.0) and ys.min() <= -40.0 and ys.max() >= 40.0  # beyond the OS0's 40 m
    assert len(w.trees) == 8 * len(ys)
    g = w.grass_array[0]
    assert g[0] <= w.bounds[0] - 40 and g[1] >= w.bounds[1] + 40 and g[2] <= -52 and g[3] >= 52
    old = orchard_world(0, outer_rows=0, field_margin_m=0.0)
    assert len(old.trees) == 32 and np.allclose(old.grass_array[0, :4], w.bounds) and old.bounds == w.bounds
    for seed in (0, 3):  # the four mapped rows (drawn first) do not depend on how far the block goes on
        a, b = orchard_world(seed, 0, 0.0), orchard_world(seed, 6, 45.0)
        assert np.array_equal(a.tree_array, b.tree_array[:32])
    # the x offset keeps alternating row by row (rows at y = -9 and -15 are staggered by 1 m)
    x_of = {float(y): w.tree_array[w.tree_array[:, 1] == y, 0].min() for y in ys}
    assert x_of[-9.0] == 2.0 and x_of[-15.0] == 3.0 and x_of[-3.0] == 3.0 and x_of[15.0] == 2.0
    with pytest.raises(InputError):
        orchard_world(0, outer_rows=-1)


# ---------------------------------------------------------------- voxelized point clouds

def test_voxel_set_counts_each_voxel_once_and_keeps_points_beyond_any_dense_map():
    vs = VoxelSet((-1.0, -1.0, -0.3), 0.1)
    rng = np.random.default_rng(4)
    box = rng.uniform([0.0, 0.0, 0.0], [1.0, 0.5, 0.2], size=(200_000, 3))  # a 1 x 0.5 x 0.2 m box, dense
    vs.add(box)
    vs.add(box[:1000])  # the same voxels again
    assert len(vs) == 10 * 5 * 2  # the known box: 0.1 m^3 = 100 voxels of 0.1 m
    far = np.array([[-60.0, 80.0, 0.05], [120.0, -45.0, 4.0]])  # outside any map of the area of interest
    vs.add(far)
    idx = vs.indices()
    c = vs.centers()
    assert np.any(np.all(np.abs(c - far[0]) <= 0.05 + 1e-9, axis=1))
    assert np.any(np.all(np.abs(c - far[1]) <= 0.05 + 1e-9, axis=1))
    assert idx.min() < 0 and len(np.unique(idx, axis=0)) == len(idx)


def test_culled_signed_distance_answers_like_world_sdf_on_the_orchard():
    w = World.scene("orchard")
    rng = np.random.default_rng(1)
    t = w.tree_array[rng.integers(0, len(w.trees), 4000)]
    p = np.column_stack([t[:, 0], t[:, 1], np.zeros(len(t))]) + rng.uniform([-2.5, -2.5, -0.2], [2.5, 2.5, 4.5],
                                                                          size=(4000, 3))
    half = 0.5 * np.sqrt(3) * 0.1
    for kw in ({}, {"grass": False, "ground": False}):
        a, b = solid_sdf(w, p, **kw) <= half, w.sdf(p, **kw) <= half
        assert np.array_equal(a, b) and 0.05 < a.mean() < 0.95
        a, b = np.abs(solid_sdf(w, p, **kw)) <= half, np.abs(w.sdf(p, **kw)) <= half
        assert np.array_equal(a, b)


def test_depth_points_are_the_returns_integrate_depth_maps():
    cam = pinhole(64, 36, 90.0, "t")
    T = make_T(np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]), (0.0, 0.0, 2.0))  # nadir, 2 m up
    d = render_depth(World(), T, cam, 10.0)
    p = depth_points(d, cam, T, stride=2)
    assert len(p) == 32 * 18 and np.allclose(p[:, 2], 0.0, atol=1e-5)
    m = VoxelMap((-5.0, -5.0, -0.5), (10.0, 10.0, 3.0), MapConfig())
    m.integrate_depth(d, cam, T, stride=2)
    vs = VoxelSet(m.origin, 0.1)
    vs.add(p)
    occ = {tuple(i) for i in m.occupied_indices()}
    assert occ == {tuple(i) for i in vs.indices()}  # one frame, flat ground: every return voxel occupied


def test_orchard_run_carved_map_is_inside_its_voxelized_returns_and_far_returns_count_beyond_the_area():
    world = World(trees=(Tree(3.0, 2.0), Tree(3.0, 12.0)),
                  grass=(GrassPatch(-10.0, 16.0, -14.0, 18.0, height_m=0.3, density_per_m=4.0),),
                  bounds=(-1.0, 6.0, -4.0, 4.0), ugv_start=(0.0, 0.0, 0.0), drive_path=((0.0, 0.0), (5.0, 0.0)))
    res = run_orchard(world=world, max_steps=30, rate_hz=5.0, lidars=("vlp16",))
    n = lidar_label("vlp16")
    m, cloud = res["maps"][n], res["clouds"][n]
    occ = {tuple(i) for i in m.occupied_indices()}
    pts = {tuple(i) for i in cloud.indices()}
    assert occ and occ <= pts  # a voxel is occupied only after a return fell in it; carving only removes
    r = res[n]
    assert r["points_m3"] == pytest.approx(len(pts) * 1e-3)
    assert r["points_aoi_m3"] >= r["volume_m3"] - 1e-9
    assert r["points_beyond_m3"] > 0 and r["points_reach_m"] > 4.0  # the LiDAR maps past the area of interest
    assert r["points_tree_m3"] > r["tree_m3"]  # it also sees the tree at y = 12 m, outside the area
    assert r["points_tree_recall"] >= r["tree_recall"] > 0  # carving only removes voxels from the returns
    assert r["points_surface_recall"] >= r["surface_recall"] > 0
    grid = cloud.occupied_in(m)
    assert grid.sum() * 1e-3 == pytest.approx(r["points_aoi_m3"]) and not (m.occupied() & ~grid).any()
    for name in (n, "UGV Camera", "EVPeriscope (truth)"):
        q = res[name]
        assert 0.0 < q["points_precision"] <= 1.0
        assert q["points_tree_m3"] + q["points_floor_m3"] == pytest.approx(q["points_precision"] * q["points_m3"])


def test_eval_mapping_report_has_the_carved_and_the_voxelized_tables(monkeypatch):
    import argparse

    import evperiscope.eval.mapping as em
    from evperiscope.cli import eval_mapping

    small = World(trees=(Tree(3.0, 2.0), Tree(3.0, 12.0)),
                  grass=(GrassPatch(-10.0, 16.0, -14.0, 18.0, height_m=0.3, density_per_m=4.0),),
                  bounds=(-1.0, 6.0, -4.0, 4.0), ugv_start=(0.0, 0.0, 0.0), drive_path=((0.0, 0.0), (4.0, 0.0)))
    asked = []
    monkeypatch.setattr(em, "orchard_world", lambda seed, rows, margin: asked.append((rows, margin)) or small)
    p = argparse.ArgumentParser()
    eval_mapping.add_arguments(p)
    args = p.parse_args(["--lidar", "vlp16", "--speed", "2.0", "--outer-rows", "2", "--field-margin", "10"])
    rep = eval_mapping.run(args)
    assert asked == [(2, 10.0)]
    carved, points = rep.tables[0], rep.tables[1]
    assert "floor_voxels_per_column" in carved.columns and "beyond_area_m3" in points.columns
    row = dict(zip(points.columns, points.rows[0]))
    assert row["method"] == lidar_label("vlp16") and row["beyond_area_m3"] > 0 and 0 < row["precision"] <= 1
    assert row["floor_depth_m"] >= 0.0 and row["volume_m3"] >= row["in_area_m3"]
    assert rep.data["methods"][lidar_label("vlp16")]["points_m3"] == pytest.approx(row["volume_m3"])


def test_floor_depth_is_measured_from_the_grass_top_even_under_a_crown():
    from evperiscope.eval.mapping import _floor_depth

    w = World(trees=(Tree(0.0, 0.0),), grass=(GrassPatch(-5.0, 5.0, -5.0, 5.0, height_m=0.5),))
    c = np.array([[0.5, 0.0, 0.45], [3.0, 3.0, 0.25], [8.0, 0.0, 0.05]])  # under the crown, open grass, outside
    assert _floor_depth(w, c) == pytest.approx(np.mean([0.05, 0.25]))
