"""Depth rendering of the simulated world against analytic ranges."""

import numpy as np
import pytest

from evperiscope.errors import InputError
from evperiscope.geometry import make_T
from evperiscope.rig import R_FLU_CV
from evperiscope.sim.world import HIT_CROWN, HIT_GRASS, HIT_TRUNK, GrassPatch, Tree, World, render_depth
from evperiscope.sim.world_sensors import UgvLidar, forward_view_blockage, pinhole


def _cam():
    return pinhole(160, 90, 90.0, "test")


def test_plane_depth_matches_analytic():
    cam = _cam()
    h = 1.7
    T = make_T(R_FLU_CV, (0.0, 0.0, h))  # forward camera, level, at height h
    d = render_depth(World(), T, cam, max_range_m=1000.0)
    v = np.arange(cam.height, dtype=float)
    below = v > cam.cy + 0.5
    # a level forward camera sees the ground at z-depth h * f / (v - cy)
    expected = h * cam.fy / (v[below] - cam.cy)
    assert np.allclose(d[below, :], expected[:, None], rtol=1e-5)
    assert np.all(np.isnan(d[v < cam.cy, :]))  # sky: no return


def test_nadir_camera_sees_flat_ground_at_its_height():
    cam = _cam()
    R_world_cam = np.diag([1.0, -1.0, -1.0])  # optical axis straight down
    d = render_depth(World(), make_T(R_world_cam, (3.0, -2.0, 2.5)), cam, 50.0)
    assert np.allclose(d, 2.5, atol=1e-5)


def test_trunk_cylinder_range():
    r, D = 0.25, 4.0
    world = World(trees=(Tree(D, 0.0, trunk_radius_m=r, trunk_height_m=3.0, crown_center_z_m=20.0,
                              crown_radius_m=0.5, crown_half_height_m=0.5),))
    cam = pinhole(161, 91, 60.0, "odd")  # centre pixel exactly on the axis
    T = make_T(R_FLU_CV, (0.0, 0.0, 1.0))
    d, cls = render_depth(world, T, cam, 20.0, return_class=True)
    assert cls[45, 80] == HIT_TRUNK
    assert d[45, 80] == pytest.approx(D - r, abs=1e-5)
    # a pixel off the axis: solve the ray/cylinder intersection analytically
    u = 83
    a = (u - cam.cx) / cam.fx  # lateral slope: world y = -a * z
    # ray (z, -a z) hits (x - D)^2 + y^2 = r^2 with x = z
    A = 1 + a * a
    B = -2 * D
    C = D * D - r * r
    z = (-B - np.sqrt(B * B - 4 * A * C)) / (2 * A)
    assert d[45, u] == pytest.approx(z, abs=1e-5)


def test_crown_from_below_and_grass_blocks_low_camera():
    world = World(trees=(Tree(0.0, 0.0, trunk_radius_m=0.1, trunk_height_m=1.0, crown_center_z_m=3.0,
                              crown_radius_m=1.0, crown_half_height_m=0.5),),
                  grass=(GrassPatch(-5, 5, -5, 5, height_m=1.0, density_per_m=6.0),))
    up = np.diag([1.0, 1.0, 1.0])  # optical axis up (the event camera's frame)
    cam = pinhole(21, 21, 20.0, "up")
    d, cls = render_depth(world, make_T(up, (0.5, 0.0, 1.2)), cam, 20.0, return_class=True)
    # ellipsoid bottom above (0.5, 0): z = 3 - 0.5 * sqrt(1 - 0.25)
    assert cls[10, 10] == HIT_CROWN
    assert d[10, 10] == pytest.approx(3.0 - 0.5 * np.sqrt(0.75) - 1.2, abs=1e-4)
    # a forward camera at 0.45 m inside 1 m grass: nearly every pixel hits grass within a few metres
    T = make_T(R_FLU_CV, (-3.0, 0.0, 0.45))
    d, cls = render_depth(world, T, _cam(), 20.0, seed=3, return_class=True)
    assert np.mean(cls == HIT_GRASS) > 0.95
    assert np.nanmedian(d) < 0.5
    d2 = render_depth(world, T, _cam(), 20.0, seed=3)
    assert np.array_equal(d, d2, equal_nan=True)  # same seed, same blades
    assert forward_view_blockage(world, make_T(np.eye(3), (-3.0, 0.0, 0.0))) > 0.9


def test_lidar_ranges_on_ground():
    lidar = UgvLidar(n_beams=16, n_columns=32, range_noise_m=0.0)
    o, e, hit, cls = lidar.scan(World(), make_T(np.eye(3), (1.0, 2.0, 0.0)))
    down = lidar.dirs_lidar[:, 2] < -0.05
    assert np.all(hit[down]) and not np.any(hit[lidar.dirs_lidar[:, 2] > 0])
    assert np.allclose(e[down, 2], 0.0, atol=1e-9)  # returns lie on the ground plane


def test_scenes_and_errors():
    for name in World.scene_names():
        w = World.scene(name)
        assert len(w.trees) > 0 and w.name == name
    f = World.scene("foliage")
    assert f.waypoint is not None and f.in_grass(np.array([f.waypoint]))[0]
    with pytest.raises(InputError):
        World.scene("moon")
    with pytest.raises(InputError):
        render_depth(World(), np.eye(3), _cam())
