"""The shared map and the navigation entities of a recording (the ``frame.extra`` keys of the bridge)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import rerun as rr

from ...geometry import quat_xyzw_from_rot
from .. import paths as P

MAP_TILE = P.VOXELS + "/tile_{}_{}"    # Boxes3D, one entity per changed map tile
UAV_WORLD = "world/uav"                # Transform3D T_world_uav
DEPTH_CAM = UAV_WORLD + "/depth_cam"   # Pinhole (half-size K), static; Transform3D T_uav_depthcam
DEPTH_IMAGE = DEPTH_CAM + "/depth"     # DepthImage, half size, every depth_every-th frame
TRAJ_UAV = "world/trajectories/uav"    # LineStrips3D
TRAJ_UGV = "world/trajectories/ugv"
NAV_ASTAR = "world/nav/astar"          # LineStrips3D, yellow: A* coarse path
NAV_PLAN = "world/nav/plan"            # LineStrips3D, green: motion-primitive trajectory
NAV_GOAL = "world/nav/goal"            # Points3D, red
UAV_TRAJ_COLOR = (255, 170, 30)
UGV_TRAJ_COLOR = (90, 160, 255)


def _height_u8(z: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    return (np.clip((np.asarray(z, dtype=np.float64) - z_min) / (z_max - z_min), 0.0, 1.0) * 255).astype(np.uint8)


_TURBO_RGB = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)[:, ::-1]
# the same colours packed as 0xRRGGBBAA: Rerun takes them without a per-call conversion
_TURBO_RGBA = ((_TURBO_RGB[:, 0].astype(np.uint32) << 24) | (_TURBO_RGB[:, 1].astype(np.uint32) << 16)
               | (_TURBO_RGB[:, 2].astype(np.uint32) << 8) | np.uint32(255))


def height_colors(z: np.ndarray, z_min: float = 0.0, z_max: float = 4.0) -> np.ndarray:
    """(N, 3) uint8 RGB turbo colours of heights on a fixed scale (colours stay put as the map grows)."""
    return _TURBO_RGB[_height_u8(z, z_min, z_max)]


def _xyz(path, z: float) -> np.ndarray:
    p = np.asarray(getattr(path, "xy", path), dtype=np.float32)
    if p.ndim != 2 or len(p) == 0:
        return np.zeros((0, 3), np.float32)
    return p[:, :3] if p.shape[1] >= 3 else np.c_[p[:, :2], np.full(len(p), z, np.float32)]


class MapLayer:
    """The shared map and the navigation entities of a :class:`RerunObserver` (``frame.extra`` keys).

    Called with the observer's lock held and its time set. Poses go through the
    observer's column buffers (cheap at 200 Hz); trajectories keep a point per
    ``traj_step_m`` moved and are re-logged at most every ``traj_period_us``.
    """

    def __init__(self, obs: Any, depth_every: int = 5, traj_step_m: float = 0.02,
                 traj_period_us: int = 500_000, z_range: tuple[float, float] = (0.0, 4.0)) -> None:
        self.obs = obs
        self.depth_every = max(1, int(depth_every))
        self.traj_step_m = float(traj_step_m)
        self.traj_period_us = int(traj_period_us)
        self.z_range = z_range
        self.traj = {TRAJ_UAV: [], TRAJ_UGV: []}
        self._traj_dirty = {TRAJ_UAV: False, TRAJ_UGV: False}
        self._traj_t = -(10 ** 18)
        self._n_depth = 0
        self._pinhole = False
        self._goal = None
        self.tiles_sent = 0
        self.tile_updates = 0

    def log(self, t_us: int, wi: int, extra: dict) -> None:
        if not extra:
            return
        rec = self.obs.rec
        T_wa = extra.get("T_world_uav")
        if T_wa is not None:
            T_wa = np.asarray(T_wa, dtype=float)
            self.obs._col(UAV_WORLD).add(t_us, wi, tr=T_wa[:3, 3], q=quat_xyzw_from_rot(T_wa[:3, :3]))
            self._traj_point(TRAJ_UAV, T_wa[:3, 3])
        T_wu = extra.get("T_world_ugv")
        if T_wu is not None:
            self._traj_point(TRAJ_UGV, np.asarray(T_wu, dtype=float)[:3, 3])
        tiles = extra.get("map_tiles")
        if tiles is not None:
            self.log_tiles(tiles)
        if extra.get("depth") is not None:
            self._log_depth(extra, T_wa)
        if extra.get("astar_path") is not None:
            rec.log(NAV_ASTAR, rr.LineStrips3D([_xyz(extra["astar_path"], 0.05)], radii=0.03, colors=[(255, 200, 0)]))
        if extra.get("planned_path") is not None:
            rec.log(NAV_PLAN, rr.LineStrips3D([_xyz(extra["planned_path"], 0.1)], radii=0.04, colors=[(0, 220, 0)]))
        goal = extra.get("goal")
        if goal is not None:
            g = tuple(float(v) for v in np.asarray(goal).reshape(-1)[:3])
            if g != self._goal:
                self._goal = g
                gp = list(g) if len(g) == 3 else [g[0], g[1], 0.05]
                rec.log(NAV_GOAL, rr.Points3D([gp], radii=0.15, colors=[(255, 0, 0)], labels=["goal"]))
        if t_us - self._traj_t >= self.traj_period_us:
            self._log_trajectories()
            self._traj_t = t_us

    def log_tiles(self, update: dict) -> int:
        """Log the changed tiles of a ``map_tiles`` entry; returns the number of tiles sent."""
        half = np.full((1, 3), 0.5 * float(update.get("voxel_m", 0.1)), np.float32)
        rec = self.obs.rec
        tiles = update.get("tiles") or {}
        for (ti, tj), centers in tiles.items():
            c = np.asarray(centers, dtype=np.float32).reshape(-1, 3)
            path = MAP_TILE.format(int(ti), int(tj))
            if len(c) == 0:
                rec.log(path, rr.Clear(recursive=False))
            else:
                rec.log(path, rr.Boxes3D(centers=c, half_sizes=half, fill_mode="solid",
                                         colors=_TURBO_RGBA[_height_u8(c[:, 2], *self.z_range)]))
        self.tiles_sent += len(tiles)
        self.tile_updates += 1
        return len(tiles)

    def _traj_point(self, key: str, p: np.ndarray) -> None:
        tr = self.traj[key]
        if not tr or float(np.linalg.norm(p - tr[-1])) >= self.traj_step_m:
            tr.append(np.asarray(p, dtype=np.float32).copy())
            self._traj_dirty[key] = True

    def _log_trajectories(self) -> None:
        for key, color in ((TRAJ_UAV, UAV_TRAJ_COLOR), (TRAJ_UGV, UGV_TRAJ_COLOR)):
            if self._traj_dirty[key] and len(self.traj[key]) > 1:
                self.obs.rec.log(key, rr.LineStrips3D([np.asarray(self.traj[key])], colors=[color], radii=0.02))
                self._traj_dirty[key] = False

    def _log_depth(self, extra: dict, T_wa: np.ndarray | None) -> None:
        d = extra["depth"]
        if hasattr(d, "image"):
            img, cam = d.image, d.cam
            T_ac = None
            if T_wa is not None and getattr(d, "T_world_cam", None) is not None:
                T_ac = np.linalg.inv(T_wa) @ np.asarray(d.T_world_cam, dtype=float)
        else:
            img, cam = d, extra.get("depth_camera")
            T_ac = extra.get("T_uav_depthcam")
        if cam is None:
            return
        k = self._n_depth
        self._n_depth += 1
        if k % self.depth_every:
            return
        rec = self.obs.rec
        if not self._pinhole:
            K = np.asarray(cam.K, dtype=float).copy()
            K[:2] *= 0.5
            rec.log(DEPTH_CAM, rr.Pinhole(image_from_camera=K, resolution=[cam.width // 2, cam.height // 2],
                                          camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0), static=True)
            self._pinhole = True
        if T_ac is not None:
            T_ac = np.asarray(T_ac, dtype=float)
            rec.log(DEPTH_CAM, rr.Transform3D(translation=T_ac[:3, 3], mat3x3=T_ac[:3, :3]))
        half = np.nan_to_num(np.asarray(img, dtype=np.float32)[::2, ::2], nan=0.0, posinf=0.0, neginf=0.0)
        mm = np.clip(np.rint(half * 1000.0), 0, 65535).astype(np.uint16)  # millimetres: half the bytes of float32
        rec.log(DEPTH_IMAGE, rr.DepthImage(mm, meter=1000.0))

    def finish(self) -> None:
        self._log_trajectories()

