"""The map reaches the Rerun recording through the bridge: tiles, trajectories, frustum, shared timelines."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")

from evperiscope.camera import default_camera  # noqa: E402
from evperiscope.config import Config  # noqa: E402
from evperiscope.mapping.occupancy import VoxelMap  # noqa: E402
from evperiscope.observe import RunInfo  # noqa: E402
from evperiscope.viz import paths as P  # noqa: E402
from evperiscope.viz.map_logger import MapFeed, tile_update  # noqa: E402
from evperiscope.viz.rerun_bridge import (DEPTH_CAM, DEPTH_IMAGE, NAV_ASTAR, NAV_GOAL, NAV_PLAN,  # noqa: E402
                                          TRAJ_UAV, TRAJ_UGV, UAV_WORLD, RerunObserver, height_colors)
from evperiscope.viz.synthetic import synthetic_frames  # noqa: E402

from test_viz_rerun import read_entities  # noqa: E402

TILE = P.VOXELS + "/tile_"


def _wall(x, y0, y1, step=0.02, z1=1.0):
    ys, zs = np.meshgrid(np.arange(y0, y1, step), np.arange(0.0, z1, step))
    return np.stack([np.full(ys.size, x), ys.ravel(), zs.ravel()], axis=1)


def _timelines(row: dict) -> set[str]:
    return {k for k in ("t", "window") if row.get(k) is not None}


def test_tile_update_names_only_changed_tiles():
    m = VoxelMap((0.0, 0.0, -0.2), (12.0, 12.0, 2.0))
    st = m.integrate_rays([0.5, 1.0, 0.5], _wall(5.05, 0.2, 1.8))  # x 4-6 m, y 0-2 m: tile (2, 0)
    up = tile_update(m, st)
    assert set(up["tiles"]) == {(2, 0)} and up["voxel_m"] == pytest.approx(0.1)
    c = up["tiles"][(2, 0)]
    assert len(c) == m.occupied_count() and np.all((c[:, 0] >= 4) & (c[:, 0] < 6))
    st = m.integrate_rays([0.5, 1.0, 0.5], _wall(5.05, 0.2, 1.8))
    assert tile_update(m, st) is None  # nothing flipped
    assert set(tile_update(m, None)["tiles"]) == {(2, 0)}  # no stats: every occupied tile


def test_height_colors_fixed_scale():
    c = height_colors(np.array([0.0, 2.0, 4.0, 9.0]))
    assert c.shape == (4, 3) and c.dtype == np.uint8
    assert np.array_equal(c[2], c[3])  # clipped at the top of the scale
    assert not np.array_equal(c[0], c[1])


def test_map_tiles_in_the_rrd_incremental_and_coloured_by_height(tmp_path):
    """A pipeline run with map updates in frame.extra: tiles re-sent only when they change, same timelines."""
    cam = default_camera()
    path = tmp_path / "map.rrd"
    obs = RerunObserver(path, image_every=2)
    obs.on_start(RunInfo("map + pipeline", cam, Config(), closed_loop=True))
    m = VoxelMap((0.0, 0.0, -0.2), (12.0, 12.0, 3.0))
    T_wu = np.eye(4)
    T_wa = np.eye(4)
    for i, f in enumerate(synthetic_frames(8, cam, seed=2)):
        T_wu[0, 3] = 0.1 * i
        T_wa[:3, 3] = [0.1 * i, 0.0, 1.85]
        f.extra = {"T_world_ugv": T_wu.copy(), "T_world_uav": T_wa.copy()}
        st = None
        if i == 1:  # a tall wall in tile (2, 0)
            st = m.integrate_rays([0.5, 1.0, 1.0], _wall(5.05, 0.2, 1.8, z1=2.5))
        elif i == 4:  # a new wall in tile (5, 4), the first unchanged
            st = m.integrate_rays([9.0, 9.0, 0.5], _wall(11.05, 8.2, 9.8))
        elif i == 6:  # the same wall again: nothing changes
            st = m.integrate_rays([9.0, 9.0, 0.5], _wall(11.05, 8.2, 9.8))
        if st is not None:
            up = tile_update(m, st)
            if up is not None:
                f.extra["map_tiles"] = up
        obs.on_window(f)
    obs.close()
    ents = read_entities(path)
    a, b = ents[TILE + "2_0"]["rows"], ents[TILE + "5_4"]["rows"]
    assert len(a) == 1 and len(b) == 1  # each tile sent once: the second update re-sent only its own tile
    assert a[0]["window"] == 1 and b[0]["window"] == 4
    assert obs.map.tiles_sent == 2 and obs.map.tile_updates == 2
    centers = np.array(a[0]["Boxes3D:centers"])
    assert len(centers) == len(tile_update(m, None)["tiles"][(2, 0)])
    assert np.allclose(a[0]["Boxes3D:half_sizes"], [[0.05, 0.05, 0.05]])
    # colours follow height: distinct colours, one per height level, monotone in the turbo scale
    cols = np.array(a[0]["Boxes3D:colors"], dtype=np.uint32)
    z = centers[:, 2]
    assert len(np.unique(cols)) >= 10
    for zz in np.unique(np.round(z, 3))[:5]:
        assert len(np.unique(cols[np.isclose(z, zz, atol=1e-3)])) == 1  # same height, same colour
    low, high = cols[np.argmin(z)], cols[np.argmax(z)]
    exp = height_colors(np.array([z.min(), z.max()]))
    rgba = [(int(r) << 24) | (int(g) << 16) | (int(bb) << 8) | 255 for r, g, bb in exp]
    assert [low, high] == rgba and low != high
    # map and pipeline entities share the timelines (names and values)
    assert _timelines(a[0]) == _timelines(ents[P.EVENTS]["rows"][0]) == {"t", "window"}
    ev = {r["window"]: r["t"] for r in ents[P.EVENTS]["rows"]}
    assert a[0]["t"] == ev[1] and b[0]["t"] == ev[4]
    # UAV / UGV poses and trajectories
    assert len(ents[UAV_WORLD]["rows"]) == 8 and len(ents[P.UGV]["rows"]) == 8
    traj = ents[TRAJ_UAV]["rows"][-1]["LineStrips3D:strips"][0]
    assert len(traj) == 8 and np.allclose(traj[-1], [0.7, 0.0, 1.85], atol=1e-5)
    assert len(ents[TRAJ_UGV]["rows"][-1]["LineStrips3D:strips"][0]) == 8
    assert _timelines(ents[TRAJ_UAV]["rows"][-1]) == {"t", "window"}


def test_navigation_feed_records_map_frustum_plans_and_pose(tmp_path):
    from evperiscope.geometry import make_T
    from evperiscope.mapping.tracker import Trajectory
    from evperiscope.rig import T_BODY_DEPTHCAM
    from evperiscope.sim.world_sensors import uav_depth_camera

    m = VoxelMap((0.0, 0.0, -0.2), (6.0, 6.0, 2.0))
    cam = uav_depth_camera()
    path = tmp_path / "nav.rrd"
    feed = MapFeed(RerunObserver(path, image_every=10), name="nav test")
    t = np.linspace(0, 1, 5)
    traj = Trajectory(t, t, 0 * t, 0 * t, 0 * t + 1, 0 * t)
    T_cb = make_T(np.eye(3), (0.0, 0.0, 1.5))
    for k in range(7):
        st = m.integrate_rays([0.5, 1.0, 0.5], _wall(3.05 if k < 5 else 4.05, 0.2, 1.8))
        feed.observer({"t_s": 0.2 * k, "T_world_uav": make_T(np.eye(3), (0.1 * k, 0, 1.85)),
                       "T_world_ugv": make_T(np.eye(3), (0.1 * k, 0, 0)),
                       "depth": np.full((cam.height, cam.width), 3.0, np.float32), "map": m, "stats": st,
                       "camera": cam, "T_uav_depthcam": T_BODY_DEPTHCAM, "trajectory": traj,
                       "path": np.array([[0.0, 0.0], [5.0, 0.0]]), "goal": np.array([5.0, 0.0]),
                       "T_cam_body": T_cb, "T_cam_body_est": T_cb})
    feed.close()
    ents = read_entities(path)
    tiles = {e: d for e, d in ents.items() if e.startswith(TILE)}
    # wall at x=3.05 (tile 1_0) sent once; the wall at x=4.05 (tile 2_0) appears at k=5
    assert len(tiles[TILE + "1_0"]["rows"]) == 1 and len(tiles[TILE + "2_0"]["rows"]) == 1
    pin = ents[DEPTH_CAM]["static"]
    assert pin["Pinhole:resolution"] == [[cam.width // 2, cam.height // 2]]
    assert not [r for r in ents[DEPTH_CAM]["rows"] if "Pinhole:resolution" in r]  # frustum logged once
    assert [r["window"] for r in ents[DEPTH_IMAGE]["rows"]] == [0, 200]  # every 5th depth frame (0.2 s steps)
    assert ents[DEPTH_IMAGE]["rows"][0]["DepthImage:meter"] == [1000.0]
    assert len(ents[UAV_WORLD]["rows"]) == 7
    # plans are sent when they change: a new A* path array every step, the same trajectory object
    assert len(ents[NAV_ASTAR]["rows"]) == 7 and len(ents[NAV_PLAN]["rows"]) == 1
    assert len(ents[NAV_GOAL]["rows"]) == 1
    assert len(ents[TRAJ_UGV]["rows"][-1]["LineStrips3D:strips"][0]) == 7
    # the relative pose is the bridge's usual UAV estimate / truth, on the same timelines as the map
    assert len(ents[P.UAV]["rows"]) == 7 and len(ents[P.UAV_TRUTH]["rows"]) == 7
    assert _timelines(tiles[TILE + "1_0"]["rows"][0]) == _timelines(ents[P.UAV]["rows"][0]) == {"t", "window"}
    assert ents[P.EVENTS]["rows"][1]["t"] == 200_000_000  # sim clock, ns, duration from 0


def _blueprint_views(path) -> dict[str, str]:
    """display name -> view class of the blueprint stored in a recording."""
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    views = {}
    for ch in r.store(store=r.blueprints()[0]).stream():
        rb = ch.to_record_batch()
        names = rb.schema.names
        if "ViewBlueprint:display_name" in names and "ViewBlueprint:class_identifier" in names:
            for n, c in zip(rb.column("ViewBlueprint:display_name").to_pylist(),
                            rb.column("ViewBlueprint:class_identifier").to_pylist()):
                if n and c:
                    views[n[0]] = c[0]
    return views


def test_default_blueprint_has_a_map_view_beside_the_pipeline_layout(tmp_path):
    path = tmp_path / "bp.rrd"
    obs = RerunObserver(path)
    obs.on_start(RunInfo("bp", default_camera(), Config()))
    obs.close()
    views = _blueprint_views(path)
    assert views.get("map") == "3D"
    for name, kind in (("3D scene", "3D"), ("decay image", "2D"), ("mask + overlays", "2D"), ("log", "TextLog")):
        assert views.get(name) == kind, (name, views)


def test_only_the_bridge_imports_rerun():
    root = Path(__file__).resolve().parents[1] / "evperiscope"
    out = subprocess.run(["grep", "-rln", "import rerun", str(root)], capture_output=True, text=True).stdout.split()
    files = sorted(Path(p).relative_to(root).as_posix() for p in out)
    assert files and all(f.startswith("viz/rerun_bridge/") or f == "bench/rerun_logging.py" for f in files), files
    code = "import evperiscope.viz.map_logger, sys; print('rerun' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=root.parent).stdout.strip() == "False"


def test_eval_mapping_records_the_periscope_map_incrementally_with_frustum_and_trajectories(tmp_path):
    from evperiscope.eval.mapping import run_orchard
    from evperiscope.sim.world import Tree, World

    world = World(trees=(Tree(3.0, 1.5), Tree(3.0, -1.5)), bounds=(-1.0, 7.0, -4.0, 4.0),
                  ugv_start=(0.0, 0.0, 0.0), drive_path=((0.0, 0.0), (6.0, 0.0)))
    path = tmp_path / "orchard.rrd"
    feed = MapFeed(RerunObserver(path, image_every=10), name="mapping test")
    try:
        res = run_orchard(world=world, max_steps=60, lidars=(), observer=feed.observer, observe_map="truth")
    finally:
        feed.close()
    frames = res["_meta"]["frames"]
    assert frames == 6
    ents = read_entities(path)
    tiles = {e: d for e, d in ents.items() if e.startswith(TILE)}
    assert tiles  # the trees / floor in the 2 m tiles of the recorded map
    sent = sum(len(d["rows"]) for d in tiles.values())
    # incremental: fewer tile messages than re-sending every tile at every frame
    assert sent < frames * len(tiles)
    # the last logged content of every tile is the final map's occupied voxels of that tile
    m = res["maps"]["EVPeriscope (truth)"]
    n_final = sum(len(r["Boxes3D:centers"]) for d in tiles.values() for r in d["rows"][-1:] if "Boxes3D:centers" in r)
    assert n_final == m.occupied_count()
    assert DEPTH_CAM in ents and len(ents[UAV_WORLD]["rows"]) == frames
    assert len(ents[TRAJ_UGV]["rows"][-1]["LineStrips3D:strips"][0]) >= 2
    assert len(ents[TRAJ_UAV]["rows"][-1]["LineStrips3D:strips"][0]) >= 2
