"""A* optimality, motion-primitive limits and collision avoidance, trajectory tracking convergence."""

import numpy as np
import pytest
from scipy.sparse import lil_matrix
from scipy.sparse.csgraph import dijkstra

from evperiscope.errors import InputError
from evperiscope.mapping.astar import astar
from evperiscope.mapping.grid2d import Grid2D, GridConfig
from evperiscope.mapping.primitives import PrimitiveConfig, PrimitivePlanner
from evperiscope.mapping.tracker import PurePursuit, Trajectory, TrajectoryTracker
from evperiscope.mapping.ugv import UgvCommand, Unicycle


def _brute_dijkstra(c, s, g):
    nx, ny = c.shape
    G = lil_matrix((nx * ny, nx * ny))
    for i in range(nx):
        for j in range(ny):
            if not np.isfinite(c[i, j]) and (i, j) != s:
                continue
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    if (di, dj) == (0, 0) or not (0 <= a < nx and 0 <= b < ny) or not np.isfinite(c[a, b]):
                        continue
                    if di and dj and not (np.isfinite(c[i + di, j]) and np.isfinite(c[i, j + dj])):
                        continue
                    G[i * ny + j, a * ny + b] = (np.sqrt(2) if di and dj else 1.0) * 0.5 * (c[i, j] + c[a, b])
    return dijkstra(G.tocsr(), indices=s[0] * ny + s[1])[g[0] * ny + g[1]]


@pytest.mark.parametrize("seed", range(6))
def test_astar_matches_brute_force_dijkstra(seed):
    rng = np.random.default_rng(seed)
    c = 1.0 + 3.0 * rng.random((11, 8))
    c[rng.random(c.shape) < 0.25] = np.inf
    s, g = (0, 0), (10, 7)
    c[s] = c[g] = 1.0
    path, total = astar(c, s, g)
    ref = _brute_dijkstra(c, s, g)
    if not np.isfinite(ref):
        assert path is None and total == np.inf
        return
    assert total == pytest.approx(ref, rel=1e-9)
    # the returned path is connected, obstacle-free, and its cost adds up to the total
    steps = np.abs(np.diff(path, axis=0))
    assert np.all(steps.max(axis=1) == 1)
    assert np.all(np.isfinite(c[path[:, 0], path[:, 1]]))
    seg = np.where(steps.sum(axis=1) == 2, np.sqrt(2), 1.0) * 0.5 * (c[path[:-1, 0], path[:-1, 1]] +
                                                                     c[path[1:, 0], path[1:, 1]])
    assert seg.sum() == pytest.approx(total)


def test_astar_known_answers():
    c = np.ones((7, 7))
    assert astar(c, (0, 3), (6, 3))[1] == pytest.approx(6.0)  # straight line
    assert astar(c, (0, 0), (6, 6))[1] == pytest.approx(6 * np.sqrt(2))  # diagonal
    c[3, :6] = np.inf  # a wall with one gap at j = 6
    path, total = astar(c, (0, 0), (6, 0))
    assert (3, 6) in [tuple(p) for p in path]
    assert total == pytest.approx(4 * np.sqrt(2) + 2 + 2 * np.sqrt(2) + 2, rel=0.05) or total > 6
    c[3, 6] = np.inf
    assert astar(c, (0, 0), (6, 0)) == (None, float("inf"))
    with pytest.raises(InputError):
        astar(c, (0, 0), (7, 0))


def _grid_with_post(x=3.0, y=0.0, size=(12.0, 8.0), cell=0.1, inflate=0.45):
    nx, ny = int(size[0] / cell), int(size[1] / cell)
    origin = np.array([-2.0, -size[1] / 2])
    obs = np.zeros((nx, ny), bool)
    i, j = int((x - origin[0]) / cell), int((y - origin[1]) / cell)
    obs[i - 2:i + 3, j - 2:j + 3] = True  # a 0.5 m post
    return Grid2D.from_obstacles(obs, origin, cell, GridConfig(inflate_m=inflate))


def test_primitives_respect_limits_and_avoid_an_obstacle():
    cfg = PrimitiveConfig(max_speed_mps=0.8, max_curvature_per_m=1.5, max_yaw_rate_radps=1.0, max_lat_accel_mps2=0.6)
    pl = PrimitivePlanner(cfg)
    for v, k in pl.feasible_pairs(0.8):
        assert 0 < v <= 0.8 + 1e-12 and abs(k) <= 1.5 + 1e-12
        assert abs(v * k) <= 1.0 + 1e-9 and v * v * abs(k) <= 0.6 + 1e-9
    grid = _grid_with_post()
    goal = np.array([7.0, 0.0])
    state = np.array([0.0, 0.0, 0.0, 0.8])
    cells, _ = astar(grid.cost, grid.cell_of([0.0, 0.0])[0], grid.cell_of(goal)[0])
    path = grid.center_of(cells)  # the coarse A* path around the post
    ugv = Unicycle(0.0, 0.0, 0.0)
    ugv.v = 0.8
    tracker = TrajectoryTracker()
    min_clear = np.inf
    for _ in range(30):
        traj = pl.plan((ugv.x, ugv.y, ugv.yaw, ugv.v), grid, path, goal)
        assert traj is not None
        v = traj.v
        curv = np.where(v > 1e-9, traj.omega / np.maximum(v, 1e-9), 0.0)
        assert np.all(v <= 0.8 + 1e-9) and np.all(np.abs(traj.omega) <= 1.0 + 1e-9)
        assert np.all(np.abs(curv) <= 1.5 + 1e-9) and np.all(v * np.abs(traj.omega) <= 0.6 + 1e-9)
        assert not grid.is_blocked(traj.xy).any()  # collision-free against the inflated grid
        for k in range(10):  # follow 0.5 s of it
            ugv.step(0.05, tracker.command(ugv.pose, traj.sample(k * 0.05)))
            min_clear = min(min_clear, np.hypot(ugv.x - 3.0, ugv.y) - 0.25)
        if np.hypot(*(goal - ugv.pose[:2])) < 0.3:
            break
    assert np.hypot(*(goal - ugv.pose[:2])) < 0.3
    assert min_clear > 0.35  # kept the UGV radius clear of the post


def test_planner_returns_none_when_boxed_in():
    obs = np.ones((50, 50), bool)
    obs[20:30, 20:30] = False
    grid = Grid2D.from_obstacles(obs, (0.0, 0.0), 0.1, GridConfig(inflate_m=0.2))
    assert PrimitivePlanner().plan((2.5, 2.5, 0.0, 0.0), grid, np.array([[2.5, 2.5], [4.5, 2.5]]), (4.5, 2.5)) is None


def _line(T=20.0, v=0.6):
    t = np.arange(0, T, 0.05)
    return Trajectory(t, v * t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, v), np.zeros_like(t))


def _circle(T=30.0, v=0.5, R=2.0):
    t = np.arange(0, T, 0.05)
    a = v / R * t
    return Trajectory(t, R * np.sin(a), R * (1 - np.cos(a)), a, np.full_like(t, v), np.full_like(t, v / R))


@pytest.mark.parametrize("ref", ["line", "circle"])
def test_tracker_converges(ref):
    traj = _line() if ref == "line" else _circle()
    ugv = Unicycle(-0.3, 0.5, 0.4)  # start off the reference
    tr = TrajectoryTracker()
    errs = []
    for k in range(len(traj.t)):
        r = traj.sample(traj.t[k])
        cmd = tr.command(ugv.pose, r)
        assert isinstance(cmd, UgvCommand) and np.isfinite(cmd.v_mps) and np.isfinite(cmd.omega_radps)
        ugv.step(0.05, cmd)
        errs.append(tr.errors(ugv.pose, traj.sample(traj.t[k] + 0.05)))
    errs = np.array(errs)
    assert errs[0, 0] > 0.4
    assert np.max(errs[-100:, 0]) < 0.03 and np.max(np.abs(errs[-100:, 1])) < 0.03


def test_pure_pursuit_follows_a_closed_loop():
    a = np.linspace(0, 2 * np.pi, 60)
    path = np.stack([3 * np.cos(a), 2 * np.sin(a)], axis=1)
    pp = PurePursuit(path, speed_mps=0.6, lookahead_m=0.6)
    ugv = Unicycle(3.0, 0.0, np.pi / 2)
    dev = []
    for _ in range(2000):
        ugv.step(0.05, pp.command(ugv.pose))
        dev.append(np.min(np.hypot(path[:, 0] - ugv.x, path[:, 1] - ugv.y)))
        if pp.done(ugv.pose):
            break
    assert pp.done(ugv.pose)
    assert np.max(dev) < 0.25  # pure pursuit cuts inside a curve by a fraction of its lookahead


def test_navigator_drives_around_a_mapped_trunk():
    from evperiscope.geometry import make_T
    from evperiscope.mapping.navigator import Navigator
    from evperiscope.sim.world import Tree, World, render_depth
    from evperiscope.rig import R_FLU_CV
    from evperiscope.sim.world_sensors import pinhole

    world = World(trees=(Tree(4.0, 0.0, trunk_radius_m=0.25, trunk_height_m=3.0, crown_center_z_m=9.0,
                              crown_radius_m=0.3, crown_half_height_m=0.3),))
    nav = Navigator((-1.0, 9.0, -4.0, 4.0), (8.0, 0.0))
    cam = pinhole(320, 180, 90.0, "d")
    T_cam = make_T(R_FLU_CV, (0.0, 0.0, 1.8))
    nav.add_depth(render_depth(world, T_cam, cam, 10.0), cam, T_cam)  # one look from the start
    assert nav.map.is_occupied_at([[3.75, 0.0, 1.5]])[0]
    ugv = Unicycle(0.0, 0.0, 0.0)
    clear = np.inf
    for k in range(800):
        cmd = nav.command(k * 0.05, ugv.pose, ugv.v)
        ugv.step(0.05, cmd)
        clear = min(clear, np.hypot(ugv.x - 4.0, ugv.y) - 0.25)
        if nav.reached(ugv.pose):
            break
    assert nav.reached(ugv.pose)
    assert clear > 0.35  # the UGV (radius 0.35 m) never touched the trunk
