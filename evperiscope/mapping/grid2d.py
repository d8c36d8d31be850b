"""2.5D traversability grid for the UGV, built from the shared voxel map.

A column (x, y) is an obstacle when at least ``min_voxels`` of its occupied
voxels lie in the height band [``obstacle_min_z_m``, ``obstacle_max_z_m``]
above the ground: above tall grass (which the UGV pushes through, so grass tops
are not obstacles) and below the periscope's flight height plus a margin (a
tree crown the UAV would fly into is an obstacle for the pair). Obstacles are
inflated by the UGV radius plus a margin (Euclidean distance transform) and a
soft cost band around them keeps paths away from obstacles when there is room.
Unknown cells are traversable (the map is refreshed as the UAV sees ahead).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .occupancy import VoxelMap


@dataclass(frozen=True)
class GridConfig:
    """The 2.5D cost grid's height bands and inflation (separate from :class:`~evperiscope.config.Config`
    like :class:`~evperiscope.mapping.occupancy.MapConfig`: the navigation experiments plan, ``run`` does not)."""

    ground_z_m: float = 0.0
    obstacle_min_z_m: float = 1.3
    """Lowest height of an obstacle voxel: above the tall grass (about 1.0-1.1 m)."""
    obstacle_max_z_m: float = 2.4
    """Highest: the UAV flies 1.85 m above the ground; crowns below 2.4 m would hit it."""
    min_voxels: int = 2
    inflate_m: float = 0.45
    """UGV radius (0.35 m) plus 0.1 m margin."""
    soft_band_m: float = 0.8
    soft_weight: float = 4.0


@dataclass
class Grid2D:
    origin_xy: np.ndarray
    cell_m: float
    obstacle: np.ndarray
    """(nx, ny) bool raw obstacles."""
    blocked: np.ndarray
    """(nx, ny) bool inflated obstacles (the UGV centre may not enter)."""
    cost: np.ndarray
    """(nx, ny) float64 per-cell traversal cost >= 1 (inf where blocked)."""
    clearance_m: np.ndarray
    """(nx, ny) distance to the nearest raw obstacle (m)."""

    @property
    def shape(self) -> tuple[int, int]:
        return self.obstacle.shape

    def cell_of(self, xy) -> np.ndarray:
        return np.floor((np.asarray(xy, dtype=np.float64).reshape(-1, 2) - self.origin_xy) / self.cell_m).astype(np.int64)

    def center_of(self, ij) -> np.ndarray:
        return self.origin_xy + (np.asarray(ij, dtype=np.float64).reshape(-1, 2) + 0.5) * self.cell_m

    def inside(self, ij) -> np.ndarray:
        ij = np.asarray(ij).reshape(-1, 2)
        return (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < self.shape[1])

    def is_blocked(self, xy) -> np.ndarray:
        """True where the UGV centre at (x, y) would collide (outside the grid counts as blocked)."""
        ij = self.cell_of(xy)
        ok = self.inside(ij)
        out = np.ones(ij.shape[0], dtype=bool)
        out[ok] = self.blocked[ij[ok, 0], ij[ok, 1]]
        return out

    def cost_at(self, xy) -> np.ndarray:
        ij = self.cell_of(xy)
        ok = self.inside(ij)
        out = np.full(ij.shape[0], np.inf)
        out[ok] = self.cost[ij[ok, 0], ij[ok, 1]]
        return out

    @classmethod
    def from_obstacles(cls, obstacle: np.ndarray, origin_xy, cell_m: float, config: GridConfig | None = None) -> "Grid2D":
        c = config or GridConfig()
        obstacle = np.asarray(obstacle, dtype=bool)
        if obstacle.any():
            dist = ndimage.distance_transform_edt(~obstacle) * cell_m
        else:
            dist = np.full(obstacle.shape, np.inf)
        blocked = dist <= c.inflate_m
        extra = np.clip((c.inflate_m + c.soft_band_m - dist) / c.soft_band_m, 0.0, 1.0)
        cost = 1.0 + c.soft_weight * extra
        cost[blocked] = np.inf
        return cls(np.asarray(origin_xy, dtype=np.float64), cell_m, obstacle, blocked, cost, dist)

    @classmethod
    def from_voxels(cls, vmap: VoxelMap, config: GridConfig | None = None) -> "Grid2D":
        c = config or GridConfig()
        vs = vmap.voxel_m
        z = vmap.origin[2] + (np.arange(vmap.shape[2]) + 0.5) * vs - c.ground_z_m
        band = (z >= c.obstacle_min_z_m) & (z <= c.obstacle_max_z_m)
        occ = vmap.logodds[:, :, band] > vmap.config.occupied_logodds
        obstacle = occ.sum(axis=2) >= c.min_voxels
        return cls.from_obstacles(obstacle, vmap.origin[:2], vs, c)
