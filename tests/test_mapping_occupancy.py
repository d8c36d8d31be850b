"""Voxel map: carving on a synthetic wall, hits win within a scan, volume of a known box, depth integration."""

import numpy as np
import pytest

from evperiscope.errors import ConfigError, InputError
from evperiscope.geometry import make_T
from evperiscope.mapping.grid2d import Grid2D, GridConfig
from evperiscope.mapping.occupancy import MapConfig, VoxelMap
from evperiscope.rig import R_FLU_CV
from evperiscope.sim.world import Tree, World, render_depth
from evperiscope.sim.world_sensors import pinhole


def _wall_points(x_m: float, step: float = 0.02, half_m: float = 0.5):
    g = np.arange(-half_m, half_m, step) + step / 2
    ys, zs = np.meshgrid(g, g)
    return np.stack([np.full(ys.size, x_m), ys.ravel(), zs.ravel()], axis=1)


def test_wall_is_occupied_and_the_space_before_it_is_carved():
    m = VoxelMap((-1.0, -2.0, -2.0), (5.0, 4.0, 4.0), MapConfig(voxel_m=0.1, carve_margin_m=0.1))
    origin = np.array([0.0, 0.0, 0.0])
    wall = _wall_points(2.05)  # the middle of voxel column x in [2.0, 2.1)
    st = m.integrate_rays(origin, wall)
    ix_wall = m.index_of([[2.05, 0.0, 0.0]])[0][0]
    # the whole 1 m x 1 m patch (10 x 10 voxels) is occupied, and nothing else
    occ = m.occupied_indices()
    assert len(occ) == 100 and np.all(occ[:, 0] == ix_wall)
    assert set(st.became_occupied.tolist()) == set(np.ravel_multi_index(occ.T, m.shape).tolist())
    # free along the central ray from the sensor up to the margin before the wall; unknown behind it
    for x in np.arange(0.05, 1.9, 0.1):
        i = m.index_of([[x, 0.01, 0.01]])[0]
        assert m.logodds[tuple(i)] < 0, f"voxel at x={x:.2f} should be carved"
    behind = m.index_of([[2.35, 0.0, 0.0]])[0]
    assert m.logodds[tuple(behind)] == 0.0
    # each voxel is updated once per scan: a carved voxel holds exactly one miss
    assert m.logodds[tuple(m.index_of([[1.0, 0.0, 0.0]])[0])] == pytest.approx(m.config.logodds_miss)


def test_moving_the_wall_carves_the_old_one():
    cfg = MapConfig(voxel_m=0.1)
    m = VoxelMap((-1.0, -2.0, -2.0), (6.0, 4.0, 4.0), cfg)
    o = np.zeros(3)
    m.integrate_rays(o, _wall_points(2.05))
    freed = set()
    for _ in range(4):
        st = m.integrate_rays(o, _wall_points(4.05, half_m=1.2))  # its rays cross the whole old wall
        freed |= set(st.became_free.tolist())
    occ = m.occupied_indices()
    assert np.all(occ[:, 0] == m.index_of([[4.05, 0, 0]])[0][0])
    old = m.index_of(_wall_points(2.05))
    assert freed >= set(np.ravel_multi_index(old.T, m.shape).tolist()) - {-1}


def test_no_return_rays_only_carve():
    m = VoxelMap((-1.0, -1.0, -1.0), (4.0, 2.0, 2.0))
    m.integrate_rays(np.zeros(3), [[2.55, 0.0, 0.0]], hit=[False])
    assert m.occupied_count() == 0
    assert m.logodds[tuple(m.index_of([[2.55, 0, 0]])[0])] < 0  # carved through the end point too


def test_volume_of_a_known_box():
    vs = 0.1
    m = VoxelMap((-2.0, -2.0, -1.0), (6.0, 6.0, 3.0), MapConfig(voxel_m=vs))
    # a 1.2 x 0.8 x 0.5 m box aligned with the grid, one point per voxel centre, seen from above
    xs, ys, zs = np.meshgrid(np.arange(0.05, 1.2, vs), np.arange(0.05, 0.8, vs), np.arange(0.05, 0.5, vs),
                             indexing="ij")
    pts = np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1)
    m.integrate_rays([0.6, 0.4, 1.8], pts)  # rays to lower points pass through upper ones: hits must win
    assert m.occupied_volume_m3() == pytest.approx(1.2 * 0.8 * 0.5, rel=1e-9)
    assert m.occupied_count() == 12 * 8 * 5


def test_depth_image_of_a_trunk_maps_the_trunk_surface():
    world = World(trees=(Tree(3.0, 0.0, trunk_radius_m=0.3, trunk_height_m=2.0, crown_center_z_m=30.0,
                              crown_radius_m=0.1, crown_half_height_m=0.1),))
    cam = pinhole(320, 180, 90.0, "t")
    T = make_T(R_FLU_CV, (0.0, 0.0, 1.0))
    d = render_depth(world, T, cam, 10.0)
    m = VoxelMap((-1.0, -3.0, -0.3), (6.0, 6.0, 3.0))
    m.integrate_depth(d, cam, T)
    c = m.occupied_centers()
    above_ground = c[c[:, 2] > 0.2]
    assert len(above_ground) > 50
    r = np.hypot(above_ground[:, 0] - 3.0, above_ground[:, 1])
    assert np.all(np.abs(r - 0.3) < 0.1)  # every occupied voxel off the ground touches the trunk surface
    truth = world.occupancy_truth(m.origin, m.shape, m.voxel_m)
    occ = m.occupied()
    assert np.count_nonzero(occ & truth) / np.count_nonzero(occ) > 0.97


def test_grid2d_marks_only_the_obstacle_band_and_inflates():
    m = VoxelMap((0.0, 0.0, -0.3), (4.0, 4.0, 3.0))
    L = m.logodds
    zi = lambda z: int((z - m.origin[2]) / m.voxel_m)  # noqa: E731
    L[10, 10, zi(0.05):zi(1.05)] = 2.0  # grass column up to 1 m: traversable
    L[30, 30, zi(1.35):zi(1.75)] = 2.0  # a trunk in the obstacle band
    g = Grid2D.from_voxels(m, GridConfig(inflate_m=0.3))
    assert not g.obstacle[10, 10] and g.obstacle[30, 30] and g.obstacle.sum() == 1
    assert g.is_blocked([[3.05 + 0.25, 3.05]])[0] and not g.is_blocked([[3.05 + 0.45, 3.05]])[0]
    assert g.is_blocked([[-1.0, 0.0]])[0]  # outside the grid


def test_config_and_input_errors():
    with pytest.raises(ConfigError):
        MapConfig(voxel_m=0.0)
    with pytest.raises(ConfigError):
        MapConfig(logodds_hit=-1.0)
    with pytest.raises(InputError):
        VoxelMap((0, 0, 0), (1.0, -1.0, 1.0))
    m = VoxelMap((0, 0, 0), (1.0, 1.0, 1.0))
    with pytest.raises(InputError):
        m.integrate_depth(np.zeros((10, 10), np.float32), pinhole(20, 10, 90.0, "x"), np.eye(4))


def test_bundled_carving_agrees_with_exact_on_a_wall():
    maps = {}
    for bundled in (False, True):
        m = VoxelMap((-1.0, -2.0, -2.0), (5.0, 4.0, 4.0), MapConfig(bundled_carving=bundled))
        m.integrate_rays(np.zeros(3), _wall_points(2.05))
        maps[bundled] = m
    assert np.array_equal(maps[True].occupied(), maps[False].occupied())
    free_exact = maps[False].logodds < 0
    free_bundled = maps[True].logodds < 0
    assert not np.any(free_bundled & ~free_exact)  # never carves what the exact traversal would not
    assert free_bundled.sum() > 0.75 * free_exact.sum()  # 100 converging rays: ~80 % (95 % on real frames)
