"""Motion-primitive planner: dynamically feasible, collision-free UGV trajectories.

From the current state, a tree of constant-speed, constant-curvature arcs
(two segments of ``segment_s`` each) is expanded; every arc respects the speed
limit, the curvature limit, the yaw-rate limit (|v kappa| <= omega_max) and the
lateral-acceleration limit (v^2 |kappa| <= a_lat_max); speed changes between
segments respect the acceleration limit. Arcs are sampled every ``dt_s`` and
rejected when a sample enters a blocked cell of the inflated 2.5D grid. The
survivors are scored against a "carrot" on the coarse A* path (distance of the
end point to the carrot, heading misalignment with the path, curvature, grid
cost along the way) and the best becomes the reference for the tracker.
Speed is capped by sqrt(2 a d_goal) so the robot slows into the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grid2d import Grid2D
from .tracker import Trajectory


@dataclass(frozen=True)
class PrimitiveConfig:
    """The motion-primitive planner's limits and costs (separate from :class:`~evperiscope.config.Config`
    like :class:`~evperiscope.mapping.occupancy.MapConfig`: the navigation experiments plan, ``run`` does not)."""

    max_speed_mps: float = 0.8
    max_curvature_per_m: float = 1.5
    max_yaw_rate_radps: float = 1.2
    max_lat_accel_mps2: float = 1.0
    max_accel_mps2: float = 0.8
    segment_s: float = 1.0
    dt_s: float = 0.1
    n_curvatures: int = 13
    speed_fractions: tuple[float, ...] = (1.0, 0.6, 0.3)
    lookahead_m: float = 2.0
    w_heading: float = 0.5
    w_curvature: float = 0.05
    w_cost: float = 0.3


def _arc(x, y, yaw, v, k, T, dt):
    """Exact samples (t, x, y, yaw) of an arc of speed v and curvature k (k may be 0; v may be 0 with w set)."""
    t = np.arange(1, int(round(T / dt)) + 1) * dt
    w = v * k
    yaw_t = yaw + w * t
    if abs(w) > 1e-9:
        xs = x + v / w * (np.sin(yaw_t) - np.sin(yaw))
        ys = y - v / w * (np.cos(yaw_t) - np.cos(yaw))
    else:
        xs = x + v * np.cos(yaw) * t
        ys = y + v * np.sin(yaw) * t
    return t, xs, ys, yaw_t


class PrimitivePlanner:
    def __init__(self, config: PrimitiveConfig | None = None):
        self.config = config or PrimitiveConfig()
        c = self.config
        self._k = np.linspace(-c.max_curvature_per_m, c.max_curvature_per_m, c.n_curvatures)

    def feasible_pairs(self, v_cap: float) -> list[tuple[float, float]]:
        """(v, kappa) pairs that satisfy all limits at speed cap ``v_cap``."""
        c = self.config
        out = []
        for f in c.speed_fractions:
            v = min(c.max_speed_mps, v_cap) * f
            if v < 0.05:
                continue
            for k in self._k:
                if abs(v * k) <= c.max_yaw_rate_radps + 1e-9 and v * v * abs(k) <= c.max_lat_accel_mps2 + 1e-9:
                    out.append((v, float(k)))
        return out

    def plan(self, state, grid: Grid2D, path_xy: np.ndarray, goal_xy) -> Trajectory | None:
        """Best two-segment trajectory from ``state`` (x, y, yaw, v) or None if every primitive collides."""
        c = self.config
        x, y, yaw, v0 = [float(s) for s in state]
        goal = np.asarray(goal_xy, dtype=np.float64)
        d_goal = float(np.hypot(*(goal - (x, y))))
        v_cap = min(c.max_speed_mps, np.sqrt(2 * c.max_accel_mps2 * max(d_goal - 0.05, 0.0)) + 0.05)
        path_xy = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
        carrot, tangent = _carrot(path_xy, (x, y), c.lookahead_m, goal)
        best = None
        best_score = np.inf
        pairs = self.feasible_pairs(v_cap)
        # speed reachable within the first segment from v0 under the acceleration limit
        for v1, k1 in pairs:
            if abs(v1 - v0) > c.max_accel_mps2 * c.segment_s + 1e-9:
                continue
            t1, x1, y1, a1 = _arc(x, y, yaw, v1, k1, c.segment_s, c.dt_s)
            pts1 = np.stack([x1, y1], axis=1)
            if grid.is_blocked(pts1).any():
                continue
            cost1 = grid.cost_at(pts1).mean()
            for v2, k2 in pairs:
                if abs(v2 - v1) > c.max_accel_mps2 * c.segment_s + 1e-9:
                    continue
                t2, x2, y2, a2 = _arc(x1[-1], y1[-1], a1[-1], v2, k2, c.segment_s, c.dt_s)
                end = np.array([x2[-1], y2[-1]])
                # cheap score first, collision check only if it could win
                d_end = float(np.hypot(*(end - carrot)))
                head = abs(float(np.angle(np.exp(1j * (a2[-1] - tangent)))))
                if d_goal < c.lookahead_m:
                    # near the goal: the closest approach along the trajectory counts
                    allp = np.concatenate([pts1, np.stack([x2, y2], axis=1)])
                    d_end = float(np.min(np.hypot(allp[:, 0] - goal[0], allp[:, 1] - goal[1])))
                    head = 0.0
                score = d_end + c.w_heading * head + c.w_curvature * (abs(k1) + abs(k2))
                if score + c.w_cost * (cost1 - 1.0) >= best_score:
                    continue
                pts2 = np.stack([x2, y2], axis=1)
                if grid.is_blocked(pts2).any():
                    continue
                score += c.w_cost * (0.5 * (cost1 + grid.cost_at(pts2).mean()) - 1.0)
                if score < best_score:
                    best_score = score
                    best = (v1, k1, v2, k2)
        if best is None:
            return self._turn_in_place(state, grid, carrot)
        return self.trajectory(state, *best)

    def _turn_in_place(self, state, grid: Grid2D, carrot) -> Trajectory | None:
        """Fallback when every arc collides: rotate toward the carrot for one segment (needs a free cell)."""
        c = self.config
        x, y, yaw = float(state[0]), float(state[1]), float(state[2])
        want = float(np.arctan2(carrot[1] - y, carrot[0] - x))
        turn = float(np.angle(np.exp(1j * (want - yaw))))
        if abs(turn) < 0.05:
            return None
        w = float(np.sign(turn) * min(c.max_yaw_rate_radps * 0.5, abs(turn) / c.segment_s))
        t = np.arange(0, int(round(c.segment_s / c.dt_s)) + 1) * c.dt_s
        n = len(t)
        return Trajectory(t, np.full(n, x), np.full(n, y), yaw + w * t, np.zeros(n), np.full(n, w))

    def trajectory(self, state, v1, k1, v2, k2) -> Trajectory:
        """The timed reference of a two-segment primitive from ``state``."""
        c = self.config
        x, y, yaw = float(state[0]), float(state[1]), float(state[2])
        t1, x1, y1, a1 = _arc(x, y, yaw, v1, k1, c.segment_s, c.dt_s)
        t2, x2, y2, a2 = _arc(x1[-1], y1[-1], a1[-1], v2, k2, c.segment_s, c.dt_s)
        n1, n2 = len(t1), len(t2)
        t = np.concatenate([[0.0], t1, t1[-1] + t2])
        xs = np.concatenate([[x], x1, x2])
        ys = np.concatenate([[y], y1, y2])
        yaws = np.concatenate([[yaw], a1, a2])
        v = np.concatenate([[v1], np.full(n1, v1), np.full(n2, v2)])
        w = np.concatenate([[v1 * k1], np.full(n1, v1 * k1), np.full(n2, v2 * k2)])
        return Trajectory(t, xs, ys, yaws, v, w)


def _carrot(path_xy: np.ndarray, xy, lookahead_m: float, goal: np.ndarray) -> tuple[np.ndarray, float]:
    """Point ``lookahead_m`` ahead of the closest path point, and the path tangent there."""
    if len(path_xy) < 2:
        d = goal - np.asarray(xy)
        return goal, float(np.arctan2(d[1], d[0]))
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    i = int(np.argmin(np.hypot(path_xy[:, 0] - xy[0], path_xy[:, 1] - xy[1])))
    target_s = min(s[i] + lookahead_m, s[-1])
    j = int(np.searchsorted(s, target_s))
    j = min(max(j, 1), len(s) - 1)
    carrot = np.array([np.interp(target_s, s, path_xy[:, 0]), np.interp(target_s, s, path_xy[:, 1])])
    d = path_xy[j] - path_xy[j - 1]
    return carrot, float(np.arctan2(d[1], d[0]))
