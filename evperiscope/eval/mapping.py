"""``evperiscope eval mapping``: the orchard row mapped by the UGV camera, the UGV LiDAR and the periscope.

The UGV drives 35 m between two rows of trees at 0.8 m/s. Scene ``orchard``
(:func:`~evperiscope.sim.world.orchard_world`): a block of 16 rows 6 m apart (+-45 m, past the LiDAR's
range) in a field of 0.5 m grass reaching 45 m beyond the area of interest (the four middle rows).
Each sensor's returns build two maps: its voxelized returns (:class:`VoxelSet`: every 0.1 m voxel a
return fell in, no carving, no clipping: the paper's protocol, ``points_*`` metrics) and a 0.1 m
log-odds voxel map with free-space carving over the area of interest:

* UGV LiDARs, each in its own map (``--lidar``; :data:`~evperiscope.sim.world_sensors.LIDAR_MODELS`),
  0.7 m above the ground, 10 Hz sweeps: ``vlp16`` (a typical ground-robot LiDAR, 16 channels over +-15 deg,
  1800 per turn, 100 m) and ``os0-128`` (the paper's, 128 channels over +-45 deg, 1024 per turn, 40 m);
* UGV camera (forward depth/stereo, 0.45 m above the ground, 8 m, 5 Hz);
* periscope: the UAV's forward depth camera (640 x 360, 8 m, 5 Hz), registered
  into the UGV frame through the relative pose, for each registration of
  :data:`~evperiscope.mapping.periscope.REGISTRATIONS` (``fixed`` = the paper's
  tracking-setpoint approximation; ``estimated`` / ``fused`` = EVPeriscope's
  online estimate, raw or fused with the UAV's VIO; ``estimated-6dof``; ``truth``).

Depth images are integrated every 2nd pixel in u and v (at 8 m a pixel spans
2.5 cm, so the 0.1 m voxels are still covered). All maps use the UGV's true pose
so that the comparison isolates what each sensor sees (and, for the periscope,
the relative-pose error). The UAV's true motion about its setpoint in 12.5 mph
wind comes from :class:`~evperiscope.mapping.periscope.TrackingMotion`; the
estimate from :class:`~evperiscope.mapping.periscope.EstimateNoise` (Table I
error levels), not from the event pipeline (see the README).

``tree_m3`` / ``floor_m3`` split each volume into voxels touching a trunk or crown and voxels touching
only the grass top / ground (the rest are false positives): the floor dominates every map.

``--rrd FILE`` records one periscope map (``--rrd-map``) through the Rerun bridge (viz's ``MapFeed``):
height-coloured voxel tiles re-sent only where they changed, the depth frustum and image, the UAV and UGV
poses and trajectories, on the ``t`` timeline of the drive.

Precision: share of occupied voxels that touch a solid of the true world
(signed distance at the voxel centre <= half the voxel diagonal; grass counts
as solid). Recall: share of the true surface voxels (|signed distance| <= half
diagonal) of the trees that the map has occupied ("tree recall"), and of all
surfaces.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import InputError
from ..mapping.occupancy import MapConfig, VoxelMap, depth_points
from ..mapping.periscope import (REGISTRATIONS, EstimateNoise, ImuAttitude, RelPoseFuser, TrackingMotion, VioDrift,
                                 WindSpec, depthcam_in_world, registration_pose)
from ..mapping.tracker import PurePursuit
from ..mapping.ugv import Unicycle
from ..report import Report
from ..rig import T_UGV_EVCAM
from ..sim.world import (HIT_GRASS, ORCHARD_FIELD_MARGIN_M, ORCHARD_OUTER_ROWS, World, _sdf_box,
                         _sdf_ellipsoid, _sdf_trunk, orchard_world)
from ..sim.world_sensors import LIDAR_MODELS, LidarOdometry, UgvLidar, ugv_camera_sensor, uav_depth_sensor

PAPER_M3 = {"UGV LiDAR": 421.82, "UGV Camera": 146.13, "EVPeriscope": 314.25}


def lidar_label(name: str) -> str:
    return f"UGV LiDAR ({name})"


_OFF = 1 << 20  # voxel-index offset of VoxelSet keys (21 bits per axis: +-100 km at 0.1 m)


class VoxelSet:
    """The voxelized point-cloud map of one method: every voxel (aligned with ``origin``) a return fell in.

    The paper's protocol ("the map constructed by each method is voxelized to 0.1 m"): returns are
    accumulated, not carved, and nothing is clipped to an area of interest. Sparse (sorted int64 keys),
    so a 40-100 m LiDAR map costs memory for what it saw only.
    """

    def __init__(self, origin, voxel_m: float):
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.voxel_m = float(voxel_m)
        self._keys = np.zeros(0, dtype=np.int64)
        self._pending: list[np.ndarray] = []
        self._n_pending = 0

    def add(self, pts: np.ndarray) -> None:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        if not len(p):
            return
        i = np.floor((p - self.origin) / self.voxel_m).astype(np.int64) + _OFF
        self._pending.append(np.unique((i[:, 0] << 42) | (i[:, 1] << 21) | i[:, 2]))
        self._n_pending += len(self._pending[-1])
        if self._n_pending > 4_000_000:
            self._merge()

    def _merge(self) -> None:
        if self._pending:
            self._keys = np.unique(np.concatenate([self._keys] + self._pending))
            self._pending, self._n_pending = [], 0

    def indices(self) -> np.ndarray:
        """Voxel indices (N, 3) relative to ``origin`` (may be negative / beyond any dense map)."""
        self._merge()
        k = self._keys
        return np.stack([(k >> 42) - _OFF, ((k >> 21) & ((1 << 21) - 1)) - _OFF, (k & ((1 << 21) - 1)) - _OFF],
                        axis=1)

    def __len__(self) -> int:
        self._merge()
        return len(self._keys)

    def centers(self) -> np.ndarray:
        return self.origin + (self.indices() + 0.5) * self.voxel_m

    def occupied_in(self, m: VoxelMap) -> np.ndarray:
        """Boolean grid of ``m``'s shape: the voxels of this set inside ``m`` (same origin and voxel size)."""
        out = np.zeros(m.shape, dtype=bool)
        idx = self.indices()
        idx = idx[np.all((idx >= 0) & (idx < np.array(m.shape)), axis=1)]
        out[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        return out


def solid_sdf(world: World, pts: np.ndarray, grass: bool = True, ground: bool = True,
              trees: bool = True) -> np.ndarray:
    """``world.sdf`` for the tests "touches a solid" (<= a voxel's half diagonal): each tree is evaluated only
    within 0.5 m of its bounding cylinder (elsewhere its distance is > 0.5 m and left at inf), so a
    128-tree orchard costs what a few trees do. The same "<= half diagonal" answers as ``world.sdf``."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    d = p[:, 2] - world.ground_z_m if ground else np.full(p.shape[0], np.inf)
    if trees:
        for t in world.tree_array:
            r = max(t[2], t[5]) + 0.5
            m = (np.abs(p[:, 0] - t[0]) < r) & (np.abs(p[:, 1] - t[1]) < r)
            if m.any():
                q = p[m]
                d[m] = np.minimum(d[m], np.minimum(_sdf_trunk(q, t), _sdf_ellipsoid(q, t)))
    if grass:
        for g in world.grass_array:
            d = np.minimum(d, _sdf_box(p, g))
    return d


def run_orchard(seed: int = 0, rate_hz: float = 5.0, voxel_m: float = 0.1, speed_mps: float = 0.8,
                world: World | None = None, max_steps: int | None = None, lidar_rate_hz: float | None = None,
                alt_m: float = 1.5, depth_range_m: float = 8.0, occupied_logodds: float = 0.0,
                stride: int = 2, lidars=("vlp16", "os0-128"), observer=None, observe_map: str = "fixed",
                ugv_pose: str = "truth", outer_rows: int = ORCHARD_OUTER_ROWS,
                field_margin_m: float = ORCHARD_FIELD_MARGIN_M) -> dict:
    """Drive the orchard row and build the maps. Returns dict name -> metrics (+ the maps under 'maps').

    ``lidars``: :data:`~evperiscope.sim.world_sensors.LIDAR_MODELS` names, each mapped at its own rate
    (or ``lidar_rate_hz``). ``observer(step_dict)`` (e.g. ``viz.map_logger.MapFeed.observer``) is called at
    every depth frame with the periscope map of registration ``observe_map``.
    ``ugv_pose``: the UGV pose every map is registered with: ``truth``, or ``lio`` = the UGV's LiDAR odometry
    (:class:`~evperiscope.sim.world_sensors.LidarOdometry`, 10 Hz, its noise set by the share of the first
    LiDAR's returns that reach structure beyond the grass; the sensors still see from the true pose).
    ``outer_rows`` / ``field_margin_m``: extent of the default world (:func:`~evperiscope.sim.world.orchard_world`).

    Each method also builds a :class:`VoxelSet` (its returns voxelized, no carving, no clipping: the
    paper's protocol): ``points_*`` metrics.
    """
    if ugv_pose not in ("truth", "lio"):
        raise InputError(f"ugv_pose must be 'truth' or 'lio', got {ugv_pose!r}")
    world = world or orchard_world(0, outer_rows, field_margin_m)
    cfg = MapConfig(voxel_m=voxel_m, max_range_m=depth_range_m, occupied_logodds=occupied_logodds)
    lidar_names = [lidar_label(n) for n in lidars]
    names = lidar_names + ["UGV Camera"] + [f"EVPeriscope ({k})" for k in REGISTRATIONS]
    maps = {n: VoxelMap.around(world.bounds, (-0.3, 5.5), cfg) for n in names}
    clouds = {n: VoxelSet(maps[n].origin, voxel_m) for n in names}
    sensors = {lidar_label(n): UgvLidar.model(n, seed=seed) for n in lidars}
    ugvcam = ugv_camera_sensor(seed=seed + 1)
    uavcam = uav_depth_sensor(seed=seed + 2)
    uav = _UavRelPose(seed, alt_m)
    x0, y0, yaw0 = world.ugv_start
    ugv = Unicycle(x0, y0, yaw0)
    driver = PurePursuit(world.drive_path, speed_mps=speed_mps, lookahead_m=1.0)
    dt = 0.02
    every = max(1, int(round(1.0 / (rate_hz * dt))))
    every_lidar = {n: max(1, int(round(1.0 / ((lidar_rate_hz or L.rate_hz) * dt)))) for n, L in sensors.items()}
    timings = {n: 0.0 for n in ("lidar", "camera", "periscope")}
    k = 0
    n_frames = 0
    n_lidar = {n: 0 for n in sensors}
    reg = _Registration(ugv_pose, seed, dt)
    while not driver.done(ugv.pose) and k < 200_000 and (max_steps is None or k < max_steps):
        ugv.step(dt, driver.command(ugv.pose))
        T_w_ugv = ugv.T_world_ugv
        T_cbs, imu_rp = uav.step(dt, T_w_ugv)
        t0 = time.perf_counter()
        scans = {n: L.scan(world, T_w_ugv) for n, L in sensors.items() if k % every_lidar[n] == 0}
        C = reg.correction(k, scans, T_w_ugv)
        for n, scan in scans.items():
            _integrate_scan(scan, C, maps[n], clouds[n], sensors[n].max_range_m)
            n_lidar[n] += 1
        T_w_reg = C @ T_w_ugv
        t1 = time.perf_counter()
        if k % every == 0:
            n_frames += 1
            d, T_cam = ugvcam.render(world, T_w_ugv)
            _integrate_frame(d, ugvcam.cam, C @ T_cam, maps["UGV Camera"], clouds["UGV Camera"], stride,
                             depth_range_m)
            t2 = time.perf_counter()
            _periscope_frame(world, uavcam, maps, clouds, T_w_ugv, T_w_reg, T_cbs, imu_rp, alt_m, stride,
                             depth_range_m, observer, observe_map, k * dt)
            t3 = time.perf_counter()
            timings["camera"] += t2 - t1
            timings["periscope"] += t3 - t2
        timings["lidar"] += t1 - t0
        k += 1
    out, n_surface, n_tree = _score(world, maps, clouds, voxel_m)
    out["_meta"] = {"frames": n_frames, "lidar_scans": n_lidar, "drive_s": k * dt, "timings_s": timings,
                    "ugv_pose": ugv_pose, "n_trees": len(world.trees), "area_of_interest": tuple(world.bounds),
                    "lio_rmse_m": float(np.sqrt(np.mean(np.square(reg.err)))) if reg.err else None,
                    "truth_surface_voxels": n_surface, "tree_surface_voxels": n_tree,
                    "lidars": {lidar_label(n): _lidar_meta(n, L, lidar_rate_hz) for n, L in zip(lidars, sensors.values())}}
    out["maps"] = maps
    out["clouds"] = clouds
    return out


def _lidar_meta(model: str, L: UgvLidar, rate_hz: float | None) -> dict:
    return {"model": model, "beams": L.n_beams, "columns": L.n_columns, "vfov_half_deg": L.vfov_half_deg,
            "max_range_m": L.max_range_m, "rate_hz": rate_hz or L.rate_hz, "height_m": float(L.T_ugv_lidar[2, 3])}


class _UavRelPose:
    """The UAV's true motion about its setpoint in wind, EVPeriscope's estimate, IMU attitude, VIO and fusion."""

    def __init__(self, seed: int, alt_m: float):
        self.motion = TrackingMotion(WindSpec(), seed=seed + 3, alt_m=alt_m)
        self.est = EstimateNoise(seed=seed + 4)
        self.imu = ImuAttitude(seed=seed + 5)
        self.vio = VioDrift(seed=seed + 6)
        self.fuser = RelPoseFuser()

    def step(self, dt: float, T_w_ugv: np.ndarray):
        """((true, estimated, fused) ``T_cam_body``, IMU roll/pitch) after ``dt``."""
        T_cb_true = self.motion.step(dt, T_w_ugv)
        T_cb_est = self.est.step(dt, T_cb_true)
        imu_rp = self.imu.step(dt, T_cb_true)
        T_o_uav = self.vio.step(dt, T_w_ugv @ T_UGV_EVCAM @ T_cb_true)
        T_cb_fused = self.fuser.step(dt, T_w_ugv, T_cb_est, T_o_uav)
        return (T_cb_true, T_cb_est, T_cb_fused), imu_rp


def _integrate_scan(scan, C: np.ndarray, m: VoxelMap, cloud: VoxelSet, max_range_m: float) -> None:
    """A LiDAR sweep, moved by the registration correction ``C``, into its map and its cloud."""
    o, e, h, _ = scan
    e_reg = e @ C[:3, :3].T + C[:3, 3]
    m.integrate_rays(C[:3, :3] @ o + C[:3, 3], e_reg, h, max_range_m=max_range_m)
    cloud.add(e_reg[h])  # every return is within the LiDAR's range (no-return rays are not hits)


def _integrate_frame(d, cam, T_cam: np.ndarray, m: VoxelMap, cloud: VoxelSet, stride: int, depth_range_m: float):
    """A depth frame into its map and its cloud."""
    st = m.integrate_depth(d, cam, T_cam, stride=stride)
    cloud.add(_within(depth_points(d, cam, T_cam, stride), T_cam, depth_range_m))
    return st


class _Registration:
    """The UGV pose the maps are registered with: the truth, or (``lio``) the UGV's LiDAR odometry model."""

    def __init__(self, ugv_pose: str, seed: int, dt: float):
        self.lio = LidarOdometry(rate_hz=10.0, seed=seed + 7) if ugv_pose == "lio" else None
        self.every = max(1, int(round(1.0 / (10.0 * dt))))
        self.T_reg = None
        self.err: list[float] = []
        self.frac = 1.0

    def correction(self, k: int, scans: dict, T_w_ugv: np.ndarray) -> np.ndarray:
        """The correction from the true UGV pose to the registered one at step ``k`` (identity for truth)."""
        if self.lio is None:
            return np.eye(4)
        if scans:
            _, _, h, cls = next(iter(scans.values()))
            self.frac = float(np.mean(h & (cls != HIT_GRASS)))
        if k % self.every == 0 or self.T_reg is None:
            self.T_reg = self.lio.update(T_w_ugv, self.frac)
        self.err.append(float(np.hypot(*(self.T_reg[:2, 3] - T_w_ugv[:2, 3]))))
        return self.T_reg @ np.linalg.inv(T_w_ugv)


def _periscope_frame(world, uavcam, maps, clouds, T_w_ugv, T_w_reg, T_cbs, imu_rp, alt_m, stride, depth_range_m,
                     observer, observe_map, t_s) -> None:
    """One UAV depth frame integrated into the periscope map of every registration.

    ``T_cbs``: the true, estimated and fused ``T_cam_body``; ``observer`` sees the map of ``observe_map``.
    """
    T_cb_true, T_cb_est, T_cb_fused = T_cbs
    T_true_depth = depthcam_in_world(T_w_ugv, T_cb_true)
    d, _ = uavcam.render(world, T_true_depth @ np.linalg.inv(uavcam.T_mount_cam))
    for kind in REGISTRATIONS:
        T_cb = registration_pose(kind, T_cb_true, T_cb_fused if kind == "fused" else T_cb_est, imu_rp, alt_m)
        T_dc = depthcam_in_world(T_w_reg, T_cb)
        st = _integrate_frame(d, uavcam.cam, T_dc, maps[f"EVPeriscope ({kind})"], clouds[f"EVPeriscope ({kind})"],
                              stride, depth_range_m)
        if observer is not None and kind == observe_map:
            observer({"t_s": t_s, "T_world_uav": T_w_ugv @ T_UGV_EVCAM @ T_cb_true,
                      "T_world_ugv": T_w_ugv, "depth": d, "camera": uavcam.cam,
                      "T_uav_depthcam": uavcam.T_mount_cam, "map": maps[f"EVPeriscope ({kind})"],
                      "stats": st, "T_cam_body": T_cb_true, "T_cam_body_est": T_cb})


def _score(world: World, maps: dict, clouds: dict, voxel_m: float) -> tuple[dict, int, int]:
    """Metrics of every map and cloud against the true world; also the true surface and tree voxel counts."""
    ref = next(iter(maps.values()))
    half = 0.5 * np.sqrt(3) * voxel_m
    truth_occ = _surface(world, ref, half, signed=True)
    tree_surface = _surface(world, ref, half, ground=False, grass=False)
    all_surface = _surface(world, ref, half)
    out = {}
    for n, m in maps.items():
        occ = m.occupied()
        n_occ = int(occ.sum())
        tp = int(np.count_nonzero(occ & truth_occ))
        c = m.occupied_centers()
        on_tree = solid_sdf(world, c, grass=False, ground=False) <= half
        out[n] = {"volume_m3": n_occ * voxel_m ** 3, "occupied_voxels": n_occ,
                  "precision": tp / n_occ if n_occ else float("nan"),
                  "tree_m3": int(on_tree.sum()) * voxel_m ** 3,
                  "floor_m3": (tp - int(on_tree.sum())) * voxel_m ** 3,  # grass top / ground, not a tree
                  "floor_area_m2": _floor_area(m, world, on_tree, half),
                  "crown_top_m3": int(np.count_nonzero(on_tree & (c[:, 2] > _crown_mid(world)))) * voxel_m ** 3,
                  "tree_recall": float(np.count_nonzero(occ & tree_surface) / max(1, tree_surface.sum())),
                  "surface_recall": float(np.count_nonzero(occ & all_surface) / max(1, all_surface.sum()))}
        out[n].update(_cloud_metrics(world, clouds[n], m, half))
        in_area = clouds[n].occupied_in(m)
        out[n]["points_tree_recall"] = float(np.count_nonzero(in_area & tree_surface) / max(1, tree_surface.sum()))
        out[n]["points_surface_recall"] = float(np.count_nonzero(in_area & all_surface) / max(1, all_surface.sum()))
    return out, int(all_surface.sum()), int(tree_surface.sum())


def _within(pts: np.ndarray, T_world_cam: np.ndarray, max_range_m: float) -> np.ndarray:
    """The points within ``max_range_m`` of the camera (what the carved map takes as returns)."""
    return pts[np.linalg.norm(pts - np.asarray(T_world_cam)[:3, 3], axis=1) <= max_range_m]


def _cloud_metrics(world: World, cloud: VoxelSet, m: VoxelMap, half: float) -> dict:
    """Volume / split / precision of a voxelized point-cloud map, whole and inside the area of interest."""
    vol = m.voxel_m ** 3
    idx = cloud.indices()
    if not len(idx):
        return {"points_m3": 0.0, "points_tree_m3": 0.0, "points_floor_m3": 0.0, "points_precision": float("nan"),
                "points_aoi_m3": 0.0, "points_aoi_precision": float("nan"), "points_beyond_m3": 0.0,
                "points_floor_area_m2": 0.0, "points_reach_m": 0.0, "points_crown_top_m3": 0.0,
                "points_floor_depth_m": float("nan")}
    c = m.origin + (idx + 0.5) * m.voxel_m
    solid = solid_sdf(world, c) <= half
    tree = solid_sdf(world, c, grass=False, ground=False) <= half
    floor = solid & ~tree
    aoi = np.all((idx >= 0) & (idx < np.array(m.shape)), axis=1)
    cols = np.unique(idx[floor][:, :2], axis=0) if floor.any() else np.zeros((0, 2))
    d_line = np.abs(c[:, 1] - float(np.mean([q[1] for q in world.drive_path]))) if world.drive_path else c[:, 1]
    return {"points_m3": len(idx) * vol, "points_tree_m3": int(tree.sum()) * vol,
            "points_floor_m3": int(floor.sum()) * vol, "points_precision": float(solid.mean()),
            "points_aoi_m3": int(aoi.sum()) * vol,
            "points_aoi_precision": float(solid[aoi].mean()) if aoi.any() else float("nan"),
            "points_beyond_m3": int((~aoi).sum()) * vol, "points_floor_area_m2": float(len(cols) * m.voxel_m ** 2),
            "points_reach_m": float(np.percentile(d_line, 99)),
            "points_crown_top_m3": int(np.count_nonzero(tree & (c[:, 2] > _crown_mid(world)))) * vol,
            "points_floor_depth_m": _floor_depth(world, c[floor])}


def _floor_depth(world: World, c: np.ndarray) -> float:
    """Mean depth (m) below the grass top of the floor voxels' centres that lie in the grass field."""
    if not len(c) or not len(world.grass):
        return float("nan")
    top = np.full(len(c), -np.inf)
    for g in world.grass_array:  # the grass top only (height_at would give the crown top under a tree)
        inside = (c[:, 0] >= g[0]) & (c[:, 0] <= g[1]) & (c[:, 1] >= g[2]) & (c[:, 1] <= g[3])
        top = np.where(inside, np.maximum(top, g[4]), top)
    g = np.isfinite(top)
    return float(np.mean(top[g] - c[g, 2])) if g.any() else float("nan")


def _per_column(floor_m3: float, area_m2: float, voxel_m: float) -> float:
    """Mean floor-layer thickness in voxels per occupied ground-plan column."""
    return floor_m3 / (area_m2 * voxel_m) if area_m2 > 0 else float("nan")


def _floor_area(m: VoxelMap, world: World, on_tree: np.ndarray, half: float) -> float:
    """Ground-plan area (m^2) of the voxel columns holding an occupied floor (grass top / ground) voxel."""
    idx = m.occupied_indices()
    c = m.centers(idx)
    floor = ~on_tree & (solid_sdf(world, c) <= half)
    cols = np.unique(idx[floor][:, :2], axis=0) if floor.any() else np.zeros((0, 2))
    return float(len(cols) * m.voxel_m ** 2)


def _crown_mid(world: World) -> float:
    """Mean crown-centre height: 'crown top' voxels lie above it (what only a view from above reaches)."""
    return float(np.mean(world.tree_array[:, 4])) if len(world.trees) else np.inf


def _surface(world: World, m: VoxelMap, half: float, ground: bool = True, grass: bool = True,
             signed: bool = False) -> np.ndarray:
    """Voxels of ``m`` whose centre is within ``half`` of a surface (``signed``: or inside a solid, i.e.
    ``World.occupancy_truth``)."""
    nx, ny, nz = m.shape
    vs = m.voxel_m
    ys = m.origin[1] + (np.arange(ny) + 0.5) * vs
    zs = m.origin[2] + (np.arange(nz) + 0.5) * vs
    Y, Z = np.meshgrid(ys, zs, indexing="ij")
    out = np.zeros(m.shape, dtype=bool)
    for i in range(nx):
        x = m.origin[0] + (i + 0.5) * vs
        pts = np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], axis=1)
        d = solid_sdf(world, pts, grass=grass, ground=ground)
        out[i] = ((d if signed else np.abs(d)) <= half).reshape(ny, nz)
    return out


ORDER = ("UGV Camera", "EVPeriscope (fixed)", "EVPeriscope (estimated)", "EVPeriscope (fused)",
         "EVPeriscope (estimated-6dof)", "EVPeriscope (truth)")


def report(seed: int = 0, rate_hz: float = 5.0, stride: int = 2, lidar: str = "vlp16,os0-128",
           lidar_rate_hz: float | None = None, voxel_m: float = 0.1, speed_mps: float = 0.8, ugv_pose: str = "truth",
           rrd: str | None = None, rrd_map: str = "fixed", outer_rows: int = ORCHARD_OUTER_ROWS,
           field_margin_m: float = ORCHARD_FIELD_MARGIN_M) -> Report:
    """Map the orchard row with every sensor (:func:`run_orchard`) and tabulate volume and accuracy.

    ``lidar``: comma-separated :data:`~evperiscope.sim.world_sensors.LIDAR_MODELS`; ``rrd``: record the
    periscope map of registration ``rrd_map`` through the Rerun bridge.
    """
    lidars = tuple(n.strip() for n in str(lidar).split(",") if n.strip())
    bad = [n for n in lidars if n not in LIDAR_MODELS]
    if bad:
        raise InputError(f"unknown LiDAR model {bad[0]!r}; choose from: {', '.join(LIDAR_MODELS)}")
    feed = None
    if rrd:
        from ..viz.map_logger import MapFeed  # viz only when asked
        from ..viz.rerun_bridge import RerunObserver

        feed = MapFeed(RerunObserver(rrd, image_every=10),
                       name=f"mapping orchard (periscope, {rrd_map} registration)")
    try:
        res = run_orchard(seed=seed, rate_hz=rate_hz, voxel_m=voxel_m, speed_mps=speed_mps,
                          lidar_rate_hz=lidar_rate_hz, stride=stride, lidars=lidars,
                          observer=feed.observer if feed else None, observe_map=rrd_map,
                          ugv_pose=ugv_pose, outer_rows=outer_rows, field_margin_m=field_margin_m)
    finally:
        if feed is not None:
            feed.close()
    res.pop("maps")
    res.pop("clouds")
    meta = res.pop("_meta")
    rep = Report(f"evperiscope eval mapping: orchard row, {voxel_m:g} m voxels")
    _volume_tables(rep, res, lidars, voxel_m)
    cam = res["UGV Camera"]["volume_m3"]
    ratios = {k: res[f"EVPeriscope ({k})"]["volume_m3"] / cam if cam else float("nan")
              for k in ("fixed", "estimated", "fused")}
    rep.notes.append("periscope / UGV-camera volume: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items())
                     + " (target >= 2); periscope precision: "
                     + ", ".join(f"{k} {res[f'EVPeriscope ({k})']['precision']:.3f}" for k in ratios)
                     + " (target >= 0.9)")
    for n, L in meta["lidars"].items():
        rep.notes.append(f"{n}: {L['beams']} channels over +-{L['vfov_half_deg']:g} deg, {L['columns']} per turn, "
                         f"{L['max_range_m']:g} m, {L['rate_hz']:g} Hz, {L['height_m']:.2f} m above the ground "
                         f"({meta['lidar_scans'][n]} sweeps)")
    rep.notes.append(f"world: orchard block of {meta['n_trees']} trees ({outer_rows} rows beyond the mapped four on "
                     f"each side), grass field {field_margin_m:g} m beyond the area of interest "
                     f"{meta['area_of_interest']} (the carved maps cover that area only)")
    rep.notes.append("voxelized returns: in_area = inside the carved maps' box, beyond_area = outside it; "
                     "tree/surface recall as for the carved map, from the voxels in the area; "
                     "reach_99pct_m = 99th percentile of the voxels' distance from the drive line; floor_depth_m = "
                     "mean depth of the floor voxels below the grass top; precision = share touching a true solid")
    rep.notes.append("tree_m3 = occupied voxels touching a trunk or crown (crown_top_m3: those above the crown "
                     "centres); floor_m3 = touching only the grass top / ground, over floor_area_m2 of ground plan; "
                     "volume - tree - floor = false positives")
    pose_txt = ("the UGV's true pose" if meta["ugv_pose"] == "truth" else
                f"the UGV's LiDAR odometry (model; position RMSE {meta['lio_rmse_m']:.3f} m)")
    rep.notes.append(f"{meta['frames']} depth frames per camera at {rate_hz:g} Hz (pixel stride {stride}) over a "
                     f"{meta['drive_s']:.1f} s drive; all maps use {pose_txt}; the relative-pose estimate is a "
                     "Table-I-sized noise model (not the event pipeline); the UAV tilts into 12.5 mph wind")
    if rrd:
        rep.notes.append(f"periscope map ({rrd_map}) recorded to {rrd}")
    rep.data = {"methods": res, "meta": meta, "ratio_periscope_over_camera": ratios,
                "targets": {"ratio_min": 2.0, "precision_min": 0.9}}
    return rep


def _volume_tables(rep: Report, res: dict, lidars, voxel_m: float) -> None:
    """The carved maps' and the voxelized returns' tables, one row per method."""
    t = rep.table("Volume mapped (the paper's table) and accuracy against the true world",
                  ["method", "volume_m3", "paper_m3", "tree_m3", "crown_top_m3", "floor_m3", "floor_area_m2",
                   "floor_voxels_per_column", "precision", "tree_recall", "surface_recall"])
    for n in [lidar_label(x) for x in lidars] + list(ORDER):
        r = res[n]
        paper = PAPER_M3.get("EVPeriscope" if n == "EVPeriscope (fixed)" else
                             ("UGV LiDAR" if n == lidar_label("os0-128") else n), float("nan"))
        t.add(n, r["volume_m3"], paper, r["tree_m3"], r["crown_top_m3"], r["floor_m3"], r["floor_area_m2"],
              _per_column(r["floor_m3"], r["floor_area_m2"], voxel_m), r["precision"], r["tree_recall"],
              r["surface_recall"])
    t2 = rep.table("Voxelized returns (the paper's protocol: each method's registered returns voxelized at 0.1 m, "
                   "no carving, no area clipping)",
                   ["method", "volume_m3", "paper_m3", "tree_m3", "crown_top_m3", "floor_m3", "floor_area_m2",
                    "floor_voxels_per_column", "floor_depth_m", "precision", "in_area_m3", "in_area_precision",
                    "tree_recall", "surface_recall", "beyond_area_m3", "reach_99pct_m"])
    for n in [lidar_label(x) for x in lidars] + list(ORDER):
        r = res[n]
        paper = PAPER_M3.get("EVPeriscope" if n == "EVPeriscope (fixed)" else
                             ("UGV LiDAR" if n == lidar_label("os0-128") else n), float("nan"))
        t2.add(n, r["points_m3"], paper, r["points_tree_m3"], r["points_crown_top_m3"], r["points_floor_m3"],
               r["points_floor_area_m2"], _per_column(r["points_floor_m3"], r["points_floor_area_m2"], voxel_m),
               r["points_floor_depth_m"], r["points_precision"], r["points_aoi_m3"], r["points_aoi_precision"],
               r["points_tree_recall"], r["points_surface_recall"], r["points_beyond_m3"], r["points_reach_m"])
