"""The UGV's navigation stack as one object: shared map -> 2.5D grid + A* -> primitives -> tracker.

Feed it depth frames with their camera pose in the map frame (:meth:`Navigator.add_depth`)
and ask for a command at the control rate (:meth:`Navigator.command`) with the
UGV's pose in the map frame. Rates: grid + A* every ``grid_period_s`` (1 s),
primitive plan every ``plan_period_s`` (0.5 s) or when the current trajectory
runs out, tracking at every call. The UGV pose in the map comes from the UAV's
VIO through the relative pose: :func:`ugv_pose_in_map`.

This is what :func:`evperiscope.eval.navigation.run_once` drives, and what a
closed loop with the simulator would call once per control tick before
``Simulator.set_ugv_velocity(cmd.v_mps, cmd.omega_radps)``.
"""

from __future__ import annotations

import time

import numpy as np

from .astar import astar, simplify_path
from .grid2d import Grid2D, GridConfig
from .occupancy import IntegrationStats, MapConfig, VoxelMap
from .periscope import ugv_from_uav
from .primitives import PrimitiveConfig, PrimitivePlanner
from .tracker import TrajectoryTracker
from .ugv import UgvCommand, UgvParams


def ugv_pose_in_map(T_map_uav: np.ndarray, T_cam_body: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of the UGV base in the map frame from the UAV's pose and the relative pose."""
    T = ugv_from_uav(T_map_uav, T_cam_body)
    return np.array([T[0, 3], T[1, 3], float(np.arctan2(T[1, 0], T[0, 0]))])


class Navigator:
    def __init__(self, bounds_xy, goal_xy, z_range=(-0.3, 4.0), map_config: MapConfig | None = None,
                 grid_config: GridConfig | None = None, primitive_config: PrimitiveConfig | None = None,
                 params: UgvParams | None = None, grid_period_s: float = 1.0, plan_period_s: float = 0.5,
                 goal_tolerance_m: float = 0.1, pass_tolerance_m: float | None = None):
        self.map = VoxelMap.around(bounds_xy, z_range, map_config or MapConfig(max_range_m=10.0, pixel_stride=2))
        self.grid_config = grid_config or GridConfig()
        self.params = params or UgvParams()
        self.planner = PrimitivePlanner(primitive_config)
        self.tracker = TrajectoryTracker(params=self.params)
        self.goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        self.grid_period_s = grid_period_s
        self.plan_period_s = plan_period_s
        self.goal_tolerance_m = goal_tolerance_m
        self.pass_tolerance_m = pass_tolerance_m
        self.grid: Grid2D | None = None
        self.path: np.ndarray | None = None
        self.trajectory = None
        self._t_traj = 0.0
        self._t_grid = -np.inf
        self._t_plan = -np.inf
        self.tracking_errors: list[float] = []
        self.timings_s = {"integrate": 0.0, "grid_astar": 0.0, "primitives": 0.0}

    def add_depth(self, depth: np.ndarray, cam, T_map_depthcam: np.ndarray) -> IntegrationStats:
        t0 = time.perf_counter()
        st = self.map.integrate_depth(depth, cam, T_map_depthcam)
        self.timings_s["integrate"] += time.perf_counter() - t0
        return st

    def reached(self, pose) -> bool:
        """Within ``goal_tolerance_m`` of the goal; or, with ``pass_tolerance_m``, within that and the goal
        abeam or behind (a unicycle driving on only moves away from it: the closest approach)."""
        pose = np.asarray(pose, dtype=np.float64)
        d = self.goal - pose[:2]
        dist = float(np.hypot(*d))
        if dist < self.goal_tolerance_m:
            return True
        if self.pass_tolerance_m is None or dist >= self.pass_tolerance_m or pose.shape[0] < 3:
            return False
        return bool(np.cos(pose[2]) * d[0] + np.sin(pose[2]) * d[1] <= 0.0)

    def _replan_grid(self, pose) -> None:
        t0 = time.perf_counter()
        self.grid = g = Grid2D.from_voxels(self.map, self.grid_config)
        hi = np.array(g.shape) - 1
        cells, _ = astar(g.cost, np.clip(g.cell_of(pose[:2])[0], 0, hi), np.clip(g.cell_of(self.goal)[0], 0, hi))
        self.path = simplify_path(g.center_of(cells)) if cells is not None else np.array([pose[:2], self.goal])
        self.timings_s["grid_astar"] += time.perf_counter() - t0

    def command(self, t_s: float, pose, v_mps: float = 0.0) -> UgvCommand:
        """Velocity command for the UGV at time ``t_s`` given its pose (x, y, yaw) in the map frame."""
        pose = np.asarray(pose, dtype=np.float64)
        if self.reached(pose):
            self.trajectory = None
            return UgvCommand(0, 0.0, 0.0)
        if self.grid is None or t_s - self._t_grid >= self.grid_period_s - 1e-9:
            self._replan_grid(pose)
            self._t_grid = t_s
        expired = self.trajectory is not None and t_s - self._t_traj > self.trajectory.duration_s
        if self.trajectory is None or expired or t_s - self._t_plan >= self.plan_period_s - 1e-9:
            t0 = time.perf_counter()
            new = self.planner.plan((pose[0], pose[1], pose[2], v_mps), self.grid, self.path, self.goal)
            self.timings_s["primitives"] += time.perf_counter() - t0
            self._t_plan = t_s
            if new is not None:
                self.trajectory, self._t_traj = new, t_s
            elif expired:
                self.trajectory = None
        if self.trajectory is not None:
            ref = self.trajectory.sample(t_s - self._t_traj)
            self.tracking_errors.append(float(np.hypot(ref[0] - pose[0], ref[1] - pose[1])))
            return self.tracker.command(pose, ref)
        # nothing feasible: turn toward the goal in place and wait for the map to change
        d = self.goal - pose[:2]
        turn = float(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - pose[2]))))
        return UgvCommand(0, 0.0, float(np.clip(1.5 * turn, -0.6, 0.6)))
