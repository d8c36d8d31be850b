"""The one module that imports rerun: window results -> Rerun entities.

:class:`RerunObserver` is an ``observe.Observer``. Per window it logs, on the
event-time timeline ``t`` (plus the ``window`` sequence): the decay image
(colormapped JPEG), the binary mask (1-bit PNG), the detected centroids
(blue), the reprojected model propellers (green), the yaw arrow (red), the
UAV transform with a quadrotor model, the EKF position covariance as an
ellipsoid, sigma / pose / command / timing series, ground truth and errors,
and text logs of state transitions and tuning changes. Calibration and
static geometry are logged once (``static=True``).

Map and navigation (the shared map of the periscope, :class:`MapLayer`) come in
``frame.extra`` (or :meth:`RerunObserver.log_extra` for runs without a
pipeline) and are logged on the same ``t`` / ``window`` timelines. The keys:

``map_tiles``: ``{"voxel_m": float, "tiles": {(i, j): centers (N, 3)}}`` the
    occupied voxel centres (world) of each *changed* square map tile; an empty
    array clears the tile. Each tile is the entity ``world/map/voxels/tile_i_j``
    (solid boxes coloured by height, fixed 0-4 m turbo scale), so an update
    re-sends only the tiles it names. Built by
    :func:`evperiscope.viz.map_logger.tile_update` from a ``VoxelMap`` and its
    ``IntegrationStats``.
``voxels``: ``(centers, colors)`` or ``{"centers", "colors", "voxel_size_m",
    "replace"}``: a free batch of boxes (:meth:`RerunObserver.log_voxels`).
``T_world_ugv`` / ``T_world_uav``: 4x4 poses in the world -> the transforms
    ``world/ugv`` and ``world/uav`` and the trajectories
    ``world/trajectories/ugv`` / ``world/trajectories/uav``.
``depth``: the UAV depth image, either an object with ``image`` (HxW metres),
    ``cam`` (``K``, ``width``, ``height``) and ``T_world_cam`` (the simulator's
    ``DepthSample``) or an HxW array with ``depth_camera`` and
    ``T_uav_depthcam``. Its frustum is the pinhole ``world/uav/depth_cam``; the
    image is logged at half size (uint16 millimetres) every ``depth_every``-th depth frame.
``astar_path`` / ``planned_path``: (N, 2|3) world points (or an object with
    ``xy``): ``world/nav/astar`` (yellow) and ``world/nav/plan`` (green).
``goal``: (2|3,) the navigation goal, ``world/nav/goal`` (logged when it changes).

Costs: every ``rr.log`` call costs tens to hundreds of microseconds in Python, so
everything logged per window is buffered and sent with ``rr.send_columns``: the
series, transforms, ellipsoid and trails every ``flush_every`` windows on the
run loop's thread; the images (decimated by ``image_every``) and their 2D
overlays by the image worker, every ``flush_every`` images (within 0.1 s when
streaming, at once when idle). Styles (colours, radii, draw order) are logged
once, static. ``evperiscope bench viz`` measures it.

:func:`default_blueprint` is the layout every recording is saved with.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..geometry import QuadGeometry, euler_zyx_from_rot, quat_xyzw_from_rot
from ..observe import Frame, Observer, RunInfo
from . import paths as P
from .imaging import (DecayJpeg, colormap_decay, decay_source, decay_u8, decay_u8_from,  # noqa: F401
                      encode_decay, encode_decay_u8, encode_mask, mask_source)

APP_ID = "evperiscope"
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz")
TIMING_KEYS = ("decay", "segment", "cluster", "order", "estimate", "total")
# numeric fields the tuning panel changes; logged as scalar series when they change
_DEG = 180.0 / np.pi


# ---------------------------------------------------------------- blueprint

def default_blueprint() -> rrb.Blueprint:
    """The layout an engineer debugs with.

    Left: the two camera views (decay image; mask with the blue centroids,
    green reprojections and red yaw arrow) over the 3D scene (a second tab,
    "map": the shared voxel map, UAV / UGV trajectories, depth frustum and
    plans; empty for runs without a map). Right: tabs of
    time series (pose, sigma, error, commands, timing, events, tuning) over the
    text log.
    """
    cams = rrb.Horizontal(
        rrb.Spatial2DView(name="decay image", origin=P.IMAGE,
                          contents=["+ $origin/decay"]),
        rrb.Spatial2DView(name="mask + overlays", origin=P.IMAGE,
                          contents=["+ $origin/mask", "+ $origin/centroids", "+ $origin/reprojected",
                                    "+ $origin/yaw"]),
    )
    scene = rrb.Spatial3DView(
        name="3D scene", origin=P.WORLD,
        eye_controls=rrb.EyeControls3D(position=(-1.1, -1.5, 1.55), look_target=(0.0, 0.0, 0.95), eye_up=(0, 0, 1)),
        contents=["+ $origin/**", f"- /{P.DECAY}", f"- /{P.MASK}", f"- /{P.CENTROIDS}",
                  f"- /{P.REPROJECTED}", f"- /{P.YAW_ARROW}"],
    )
    map_view = rrb.Spatial3DView(
        name="map", origin=P.WORLD,
        eye_controls=rrb.EyeControls3D(position=(-6.0, -8.0, 9.0), look_target=(3.0, 0.0, 0.0), eye_up=(0, 0, 1)),
        contents=["+ $origin/map/**", "+ $origin/nav/**", "+ $origin/trajectories/**", "+ $origin/uav/**",
                  "+ $origin/ugv", "+ $origin/ugv/model/**", f"+ /{P.UAV_TRUTH}/**", f"+ /{P.UAV}/**"],
    )
    pose = rrb.Vertical(
        rrb.TimeSeriesView(name="position (m)", origin=P.POSITION),
        rrb.TimeSeriesView(name="attitude (deg)", origin=P.ATTITUDE),
        name="pose",
    )
    sigma = rrb.Vertical(
        rrb.TimeSeriesView(name="sigma position (m)", origin=f"{P.SIGMA}/position"),
        rrb.TimeSeriesView(name="sigma attitude (deg)", origin=f"{P.SIGMA}/attitude"),
        rrb.TimeSeriesView(name="sigma velocity (m/s), rate (deg/s)", origin=P.SIGMA,
                           contents=["+ $origin/velocity", "+ $origin/rate"]),
        name="sigma",
    )
    error = rrb.Vertical(
        rrb.TimeSeriesView(name="position error (m)", origin=f"{P.ERROR}/position"),
        rrb.TimeSeriesView(name="attitude error (deg)", origin=f"{P.ERROR}/attitude"),
        name="error vs truth",
    )
    commands = rrb.TimeSeriesView(name="commands (m/s, rad/s)", origin=P.COMMAND)
    timing = rrb.Vertical(
        rrb.TimeSeriesView(name="stage timings (ms)", origin=P.TIMING),
        rrb.TimeSeriesView(name="events per window", origin=P.EVENTS),
        name="timing",
    )
    tuning = rrb.TimeSeriesView(name="tuned values", origin=P.TUNING)
    series = rrb.Tabs(pose, sigma, error, commands, timing, tuning, active_tab=0)
    log = rrb.TextLogView(name="log", origin=P.LOG)
    layout = rrb.Horizontal(
        rrb.Vertical(cams, rrb.Tabs(scene, map_view, active_tab=0), row_shares=[1, 1.2]),
        rrb.Vertical(series, log, row_shares=[2.2, 1]),
        column_shares=[1.35, 1],
    )
    return rrb.Blueprint(layout, rrb.TimePanel(timeline="t", expanded=False), collapse_panels=True)


def write_blueprint(path: str | Path, application_id: str = APP_ID) -> Path:
    """Write the default blueprint as an ``.rbl`` file for ``application_id``."""
    path = Path(path)
    default_blueprint().save(application_id, str(path))
    return path


def recording_application_ids(path: str | Path) -> list[str]:
    """Application ids of the recordings stored in an ``.rrd`` file."""
    from rerun.chunk import RrdReader

    return [e.application_id for e in RrdReader(str(path)).recordings()]


# ---------------------------------------------------------------- helpers

def _time_index(t_us: np.ndarray, as_timestamp: bool) -> rr.TimeColumn:
    if as_timestamp:
        return rr.TimeColumn("t", timestamp=np.asarray(t_us, dtype="datetime64[us]"))
    return rr.TimeColumn("t", duration=np.asarray(t_us, dtype="timedelta64[us]"))


def quad_model_strips(geometry: QuadGeometry, n_seg: int = 24) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(arms, propeller discs) of a quadrotor as 3D line strips in its body frame."""
    rotors = geometry.rotor_positions_body
    arms = [np.array([[0.0, 0.0, 0.0], p]) for p in rotors]
    ang = np.linspace(0, 2 * np.pi, n_seg + 1)
    circle = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1) * geometry.prop_radius_m
    discs = [circle + p for p in rotors]
    return arms, discs


def covariance_ellipsoid(cov3: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """(half_sizes (3,), quaternion xyzw (4,)) of the n-sigma ellipsoid of a 3x3 covariance."""
    c = 0.5 * (np.asarray(cov3, dtype=float) + np.asarray(cov3, dtype=float).T)
    w, V = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return n_sigma * np.sqrt(w), quat_xyzw_from_rot(V)


def covariance_ellipsoids(cov3: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`covariance_ellipsoid` of a stack of 3x3 covariances (N, 3, 3): half sizes (N, 3), quaternions (N, 4)."""
    from scipy.spatial.transform import Rotation

    c = np.asarray(cov3, dtype=float).reshape(-1, 3, 3)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    w, V = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    flip = np.linalg.det(V) < 0
    V[flip, :, 0] = -V[flip, :, 0]
    if not len(c):
        return np.zeros((0, 3)), np.zeros((0, 4))
    q = Rotation.from_matrix(V).as_quat()  # x y z w
    q[q[:, 3] < 0] *= -1.0
    return n_sigma * np.sqrt(w), q


def _project_rectified2(camera, pts: np.ndarray) -> np.ndarray:
    """``camera.project_rectified`` of points in front of the camera (z > 0), the same arithmetic in
    Python floats (no np.errstate / stack: a few us instead of ~30 us for the yaw arrow's two points)."""
    K = getattr(camera, "K_rect", None)
    if K is None:
        return camera.project_rectified(pts)
    fx, cx, fy, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    return np.array([[fx * x / z + cx, fy * y / z + cy] for x, y, z in pts.tolist()])


def yaw_arrow(result: Any, camera, geometry: QuadGeometry, length_m: float | None = None):
    """(origin (2,), vector (2,)) in rectified pixels, or None.

    From the pose when there is one (body origin -> body +X), else from the
    ordered centroids (rotor centroid -> front-pair midpoint).
    """
    T = getattr(result, "T_cam_body", None)
    L = length_m or 2.0 * max(geometry.longitudinal_offset_m, geometry.prop_radius_m, 0.05)
    if T is not None:
        T = np.asarray(T, dtype=float)
        pts = (T[:3, :3] @ np.array([[0.0, 0, 0], [L, 0, 0]]).T).T + T[:3, 3]
        if np.all(pts[:, 2] > 1e-3):
            uv = _project_rectified2(camera, pts)
            if np.all(np.isfinite(uv)):
                oc = getattr(result, "ordered_centroids", None)
                origin = uv[0]
                if oc is not None and np.all(np.isfinite(oc)) and len(oc):
                    origin = np.asarray(oc, float).mean(axis=0)
                return origin, uv[1] - uv[0]
    oc = getattr(result, "ordered_centroids", None)
    if oc is None or geometry.n_rotors != 4:
        return None
    oc = np.asarray(oc, dtype=float)
    if oc.shape != (4, 2) or not np.all(np.isfinite(oc)):
        return None
    c = oc.mean(axis=0)
    front = 0.5 * (oc[0] + oc[1])
    return c, 2.0 * (front - c)


class _TimedLog:
    """``rec.log`` for one window: the recording's time for this thread is set on the first call only
    (setting both timelines costs ~20 us in the SDK, and most windows log nothing with ``rr.log``)."""

    __slots__ = ("obs", "t_us", "window", "done")

    def __init__(self, obs: "RerunObserver", t_us: int, window: int) -> None:
        self.obs, self.t_us, self.window, self.done = obs, t_us, window, False

    def touch(self) -> None:
        if not self.done:
            self.obs._set_time(self.t_us, self.window)
            self.done = True

    def log(self, *args, **kwargs) -> None:
        if not self.done:
            self.touch()
        self.obs.rec.log(*args, **kwargs)


class _Columns:
    """Per-entity buffers of rows, sent with ``send_columns`` in one batch."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.w: list[int] = []
        self.rows: dict[str, list] = {}

    def add(self, t_us: int, window: int, **fields) -> None:
        self.t.append(int(t_us))
        self.w.append(int(window))
        for k, v in fields.items():
            self.rows.setdefault(k, []).append(v)

    def __len__(self) -> int:
        return len(self.t)

    def clear(self) -> None:
        self.t.clear()
        self.w.clear()
        self.rows.clear()


# ---------------------------------------------------------------- map layer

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

    def __init__(self, obs: "RerunObserver", depth_every: int = 5, traj_step_m: float = 0.02,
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


# ---------------------------------------------------------------- observer

class RerunObserver(Observer):
    """Log every window of a run to a Rerun recording (.rrd and / or a live viewer).

    Parameters
    ----------
    rrd_path: save the recording there (with :func:`default_blueprint`).
    grpc_url: also stream to a running Rerun server (``rerun+http://127.0.0.1:PORT/proxy``).
    image_every: log images and 2D overlays every N-th window (1 = all).
    flush_every: send buffered series every N windows (default 20 when streaming, else 400).
    memory: keep the recording in memory (tests; :meth:`memory_bytes`).
    image_thread: build, encode and log images and 2D overlays on a worker thread
        (OpenCV and the Rerun SDK release the GIL, so this overlaps the pipeline);
        a bounded queue makes the run loop wait rather than drop images.
    owned: objects with a ``stop()`` method stopped on :meth:`close` (a served viewer).
    depth_every: log every N-th UAV depth image of ``frame.extra["depth"]`` (half size).
    decay_colormap: the decay image's JPEG in the square-root inferno colormap (True) or in grey
        (False: the inferno image's brightness, one channel, ~40 % cheaper to encode and ~10 % smaller).
        None (default): inferno when images are decimated (``image_every`` > 1), grey at full rate,
        where the colour JPEG is the largest logging cost.
    """

    def __init__(self, rrd_path: str | Path | None = None, *, grpc_url: str | None = None,
                 image_every: int = 1, flush_every: int | None = None, name: str | None = None,
                 application_id: str = APP_ID, recording_id: str | None = None,
                 jpeg_quality: int = 75, trajectory_len: int = 400, memory: bool = False,
                 owned: list | None = None, image_thread: bool = True, depth_every: int = 5,
                 decay_colormap: bool | None = None) -> None:
        if image_every < 1:
            raise ValueError("image_every must be >= 1")
        self.image_every = int(image_every)
        self.flush_every = int(flush_every or (20 if grpc_url else 400))
        self.jpeg_quality = int(jpeg_quality)
        self.name = name
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self.grpc_url = grpc_url
        self._owned = list(owned or [])
        self._lock = threading.RLock()
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        bp = default_blueprint()
        sinks = []
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.rrd_path)))
        if grpc_url is not None:
            sinks.append(rr.GrpcSink(grpc_url))
        self._memory = None
        if memory or not sinks:
            self._memory = self.rec.memory_recording()
            if sinks:
                raise ValueError("memory=True cannot be combined with a file or gRPC sink")
        else:
            self.rec.set_sinks(*sinks, default_blueprint=bp)
        if name:
            self.rec.send_recording_name(name)
        self.camera = None
        self.config = None
        self.geometry = QuadGeometry()
        self._as_timestamp: bool | None = None
        self._n = 0
        self._cols: dict[str, _Columns] = {}
        self._track: str | None = None
        self._mission: str | None = None
        self._notes: tuple[str, ...] = ()
        self._target: tuple[float, float, float] | None = None
        self._start_text: str | None = None
        self._had_cov = False
        self._traj: deque = deque(maxlen=int(trajectory_len))
        self._traj_truth: deque = deque(maxlen=int(trajectory_len))
        self._voxel_batches = 0
        self.map = MapLayer(self, depth_every=depth_every)
        self._last_t_us = 0
        self._last_window = 0
        self._timing_names: tuple[str, ...] | None = None
        self.viz_ms_total = 0.0
        self._closed = False
        self._img_queue: queue.Queue | None = None
        self._img_thread: threading.Thread | None = None
        # images and 2D overlays are encoded into rows and sent in batches (send_columns), like the series
        self.decay_colormap = self.image_every > 1 if decay_colormap is None else bool(decay_colormap)
        self._jpeg = DecayJpeg(self.jpeg_quality, colormap=self.decay_colormap)
        self._img_cols = {p: _Columns() for p in (P.DECAY, P.MASK, P.CENTROIDS, P.REPROJECTED, P.YAW_ARROW)}
        self._img_pending = 0
        self._img_sent_wall = time.monotonic()
        self._img_send_lock = threading.Lock()
        if image_thread:
            self._img_queue = queue.Queue(maxsize=4)
            self._img_thread = threading.Thread(target=self._image_worker, daemon=True, name="rerun-images")
            self._img_thread.start()

    # ------------------------------------------------------------ time
    def _set_time(self, t_us: int, window: int | None = None) -> None:
        if self._as_timestamp is None:
            # epoch-like clocks (bags, the simulator) as timestamps, small ones as durations
            self._as_timestamp = int(t_us) > 10**14
        if self._as_timestamp:
            self.rec.set_time("t", timestamp=np.datetime64(int(t_us), "us"))
        else:
            self.rec.set_time("t", duration=np.timedelta64(int(t_us), "us"))
        if window is not None:
            self.rec.set_time("window", sequence=int(window))

    def _col(self, path: str) -> _Columns:
        c = self._cols.get(path)
        if c is None:
            c = self._cols[path] = _Columns()
        return c

    # ------------------------------------------------------------ static
    def on_start(self, info: RunInfo) -> None:
        with self._lock:
            self.camera = info.camera
            self.config = info.config
            if info.config is not None and getattr(info.config, "geometry", None) is not None:
                self.geometry = info.config.geometry
            if self.name is None and info.name:
                self.rec.send_recording_name(info.name)
            src = getattr(info, "source", None)
            if self._n == 0 and getattr(src, "t_start_us", None) is not None:
                # lines logged before the first window (a change made while paused at the start)
                # go to the recording's start, not to t = 0
                self._last_t_us = int(src.t_start_us)
            self._log_static(info)

    def _log_static(self, info: RunInfo) -> None:
        rec = self.rec
        rec.log(P.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        T_ugv_cam = np.asarray(info.extra.get("T_ugv_cam", _translation(0.0, 0.0, 0.35)), dtype=float)
        rec.log(P.CAM, rr.Transform3D(translation=T_ugv_cam[:3, 3], mat3x3=T_ugv_cam[:3, :3]), static=True)
        rec.log(P.UGV_MODEL, rr.Boxes3D(centers=[[0, 0, 0.15]], half_sizes=[[0.35, 0.25, 0.15]],
                                        colors=[(120, 120, 140)]), static=True)
        cam = info.camera
        if cam is not None:
            rec.log(P.IMAGE, rr.Pinhole(image_from_camera=np.asarray(cam.K_rect, dtype=float),
                                        resolution=[cam.width, cam.height], camera_xyz=rr.ViewCoordinates.RDF,
                                        image_plane_distance=0.4), static=True)
        arms, discs = quad_model_strips(self.geometry)
        for path, color in ((P.UAV_MODEL, P.ESTIMATE), (P.UAV_TRUTH_MODEL, P.TRUTH)):
            rec.log(path + "/arms", rr.LineStrips3D(arms, colors=[color], radii=0.006), static=True)
            labels = list(P.ROTOR_LABELS4) if self.geometry.n_rotors == 4 else None
            rec.log(path + "/props", rr.LineStrips3D(discs, colors=[color], radii=0.003, labels=labels),
                    static=True)
            rec.log(path + "/forward", rr.Arrows3D(vectors=[[0.15, 0, 0]], colors=[P.RED], radii=0.005),
                    static=True)
        rec.log(P.COVARIANCE, rr.Ellipsoids3D.from_fields(colors=[(255, 170, 30)], line_radii=0.002,
                                                          fill_mode="MajorWireframe"), static=True)
        rec.log(P.TRAJECTORY, rr.LineStrips3D.from_fields(colors=[P.ESTIMATE], radii=0.003), static=True)
        rec.log(P.TRAJECTORY_TRUTH, rr.LineStrips3D.from_fields(colors=[P.TRUTH], radii=0.002), static=True)
        # overlay styles once; the per-window rows carry positions (and labels) only
        rec.log(P.CENTROIDS, rr.Points2D.from_fields(colors=[P.BLUE], radii=5.0, draw_order=20), static=True)
        rec.log(P.REPROJECTED, rr.Points2D.from_fields(colors=[P.GREEN], radii=3.0, draw_order=30), static=True)
        rec.log(P.YAW_ARROW, rr.Arrows2D.from_fields(colors=[P.RED], radii=2.0, draw_order=40), static=True)
        # series styles (names and colours), static
        xyz = [(230, 60, 60), (60, 190, 60), (60, 110, 240), (160, 160, 160)]
        rec.log(f"{P.POSITION}/est", rr.SeriesLines(names=["x", "y", "z"], colors=xyz[:3]), static=True)
        rec.log(f"{P.POSITION}/truth", rr.SeriesLines(names=["x truth", "y truth", "z truth"],
                                                      colors=[(240, 150, 150), (150, 230, 150), (150, 180, 250)],
                                                      widths=[1.0] * 3), static=True)
        rec.log(f"{P.POSITION}/target", rr.SeriesLines(names=["x target", "y target", "z target"],
                                                       colors=[(255, 60, 200)] * 3, widths=[1.0] * 3), static=True)
        rec.log(f"{P.ATTITUDE}/est", rr.SeriesLines(names=["roll", "pitch", "yaw"], colors=xyz[:3]), static=True)
        rec.log(f"{P.ATTITUDE}/truth", rr.SeriesLines(names=["roll truth", "pitch truth", "yaw truth"],
                                                      colors=[(240, 150, 150), (150, 230, 150), (150, 180, 250)],
                                                      widths=[1.0] * 3), static=True)
        rec.log(f"{P.ERROR}/position", rr.SeriesLines(names=["ex", "ey", "ez", "|e|"], colors=xyz), static=True)
        rec.log(f"{P.ERROR}/attitude", rr.SeriesLines(names=["e roll", "e pitch", "e yaw"], colors=xyz[:3]),
                static=True)
        for grp, names in (("position", STATE_NAMES[0:3]), ("attitude", STATE_NAMES[3:6]),
                           ("velocity", STATE_NAMES[6:9]), ("rate", STATE_NAMES[9:12])):
            rec.log(f"{P.SIGMA}/{grp}", rr.SeriesLines(names=[f"sigma {n}" for n in names], colors=xyz[:3]),
                    static=True)
        rec.log(P.COMMAND, rr.SeriesLines(names=["vx", "vy", "vz", "yaw rate"], colors=xyz), static=True)
        rec.log(f"{P.EVENTS}", rr.SeriesLines(names=["events"], colors=[(200, 160, 60)]), static=True)
        rec.log(f"{P.TIMING}/viz", rr.SeriesLines(names=["viz (logging)"], colors=[(200, 120, 220)]), static=True)
        self._start_text = (f"run started: {info.name}" + (" (ground truth)" if info.has_ground_truth else "")
                            + (" (closed loop)" if info.closed_loop else ""))

    # ------------------------------------------------------------ per window
    def on_window(self, frame: Frame) -> None:
        t_start = time.perf_counter()
        with self._lock:
            self._on_window(frame)
            if self._n % self.flush_every == 0:
                self._flush_columns()
        dt_ms = (time.perf_counter() - t_start) * 1e3
        self.viz_ms_total += dt_ms
        r = frame.result
        self._col(f"{P.TIMING}/viz").add(int(r.t1_us), int(r.index), s=dt_ms)

    def _on_window(self, frame: Frame) -> None:
        r = frame.result
        t_us, wi = int(r.t1_us), int(r.index)
        self._last_t_us, self._last_window = t_us, wi
        # the thread's time is set on the first rr.log of this window (most windows log rows only)
        rec = _TimedLog(self, t_us, wi)
        images = self._n % self.image_every == 0
        self._n += 1

        # text: transitions and notes
        if self._start_text:
            rec.log(P.LOG_RUN, rr.TextLog(self._start_text, level="INFO"))
            self._start_text = None
        track = getattr(r, "track_state", None)
        if track != self._track:
            lvl = "WARN" if track in ("lost", "coasting") else "INFO"
            rec.log(P.LOG_TRACK, rr.TextLog(f"track: {self._track or '-'} -> {track}", level=lvl))
            self._track = track
        if frame.mission_state is not None and frame.mission_state != self._mission:
            rec.log(P.LOG_TRACK, rr.TextLog(f"mission: {self._mission or '-'} -> {frame.mission_state}",
                                            level="INFO"))
            self._mission = frame.mission_state
        notes = tuple(str(n) for n in (getattr(r, "notes", None) or ()))
        if notes != self._notes:  # per-window notes repeat: log them when they change
            for note in notes:
                if note not in self._notes:
                    rec.log(P.LOG_TRACK, rr.TextLog(note, level="DEBUG"))
            self._notes = notes

        # numeric series (buffered)
        self._col(P.EVENTS).add(t_us, wi, s=float(r.n_events))
        tm = getattr(r, "timings_ms", None) or {}
        if tm:
            names = tuple(k for k in TIMING_KEYS if k in tm) + tuple(sorted(k for k in tm if k not in TIMING_KEYS))
            if names != self._timing_names:
                self._flush_one(f"{P.TIMING}/stages")
                rec.log(f"{P.TIMING}/stages", rr.SeriesLines(names=list(names)), static=True)
                self._timing_names = names
            self._col(f"{P.TIMING}/stages").add(t_us, wi, s=[float(tm[k]) for k in names])
        cmd = frame.command
        if cmd is not None:
            self._col(P.COMMAND).add(t_us, wi, s=[cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps])
            act = getattr(cmd, "action", None)
            if act is not None and getattr(act, "value", act) not in ("none", None):
                rec.log(P.LOG_TRACK, rr.TextLog(f"command action: {getattr(act, 'value', act)}", level="INFO"))

        T = getattr(r, "T_cam_body", None)
        state = getattr(r, "state", None)
        cov = getattr(r, "cov", None)
        if T is not None:
            T = np.asarray(T, dtype=float)
            self._col(P.UAV).add(t_us, wi, tr=T[:3, 3], q=quat_xyzw_from_rot(T[:3, :3]))
            self._traj.append(T[:3, 3].copy())
        if state is not None:
            s = np.asarray(state, dtype=float)
            pos, att = s[0:3], s[3:6]
        elif T is not None:
            pos, att = T[:3, 3], euler_zyx_from_rot(T[:3, :3])
        else:
            pos = att = None
        if pos is not None:
            self._col(f"{P.POSITION}/est").add(t_us, wi, s=np.asarray(pos, float).tolist())
            self._col(f"{P.ATTITUDE}/est").add(t_us, wi, s=(np.asarray(att) * _DEG).tolist())
        if cov is not None:
            C = np.asarray(cov, dtype=float)
            sig = np.sqrt(np.clip(C.diagonal(), 0.0, None))
            sig_deg = (sig * _DEG).tolist()
            sig_l = sig.tolist()
            self._col(f"{P.SIGMA}/position").add(t_us, wi, s=sig_l[0:3])
            self._col(f"{P.SIGMA}/attitude").add(t_us, wi, s=sig_deg[3:6])
            if sig.size >= 12:
                self._col(f"{P.SIGMA}/velocity").add(t_us, wi, s=sig_l[6:9])
                self._col(f"{P.SIGMA}/rate").add(t_us, wi, s=sig_deg[9:12])
            if pos is not None:  # the ellipsoid's axes are computed for the whole batch when it is sent
                self._col(P.COVARIANCE).add(t_us, wi, c=np.asarray(pos, float), cov=C[0:3, 0:3].copy())
                self._had_cov = True
        elif self._had_cov:
            self._flush_one(P.COVARIANCE)
            rec.log(P.COVARIANCE, rr.Clear(recursive=False))
            self._had_cov = False

        truth = frame.truth_T_cam_body
        if truth is not None:
            Tt = np.asarray(truth, dtype=float)
            self._col(P.UAV_TRUTH).add(t_us, wi, tr=Tt[:3, 3], q=quat_xyzw_from_rot(Tt[:3, :3]))
            self._traj_truth.append(Tt[:3, 3].copy())
            att_t = euler_zyx_from_rot(Tt[:3, :3])
            self._col(f"{P.POSITION}/truth").add(t_us, wi, s=Tt[:3, 3].tolist())
            self._col(f"{P.ATTITUDE}/truth").add(t_us, wi, s=(att_t * _DEG).tolist())
            if pos is not None:
                e = np.asarray(pos, float) - Tt[:3, 3]
                self._col(f"{P.ERROR}/position").add(t_us, wi, s=[*e, float(np.linalg.norm(e))])
                ea = np.arctan2(np.sin(np.asarray(att, float) - att_t), np.cos(np.asarray(att, float) - att_t))
                self._col(f"{P.ERROR}/attitude").add(t_us, wi, s=(ea * _DEG).tolist())

        extra = frame.extra or {}
        if extra:
            rec.touch()  # the map layer and log_voxels log with the thread's time
        # the control set point (closed loop): a series beside the position and a 3D marker
        tgt = extra.get("target")
        if tgt is not None and hasattr(tgt, "z_m"):
            tp = (float(tgt.x_m), float(tgt.y_m), float(tgt.z_m))
            self._col(f"{P.POSITION}/target").add(t_us, wi, s=list(tp))
            if tp != self._target:
                rec.log(P.TARGET, rr.Points3D([tp], colors=[(255, 60, 200)], radii=0.02, labels=["target"]))
                self._target = tp
        # map updates handed over by a mapping observer / the closed loop: (centers, colors) or a dict
        vox = extra.get("voxels")
        if vox is not None:
            if isinstance(vox, dict):
                self.log_voxels(t_us, vox["centers"], vox.get("colors"), vox.get("voxel_size_m", 0.1),
                                bool(vox.get("replace", False)))
            else:
                self.log_voxels(t_us, *vox)
        # the UGV pose, when the run knows it (simulator / closed loop)
        T_wu = extra.get("T_world_ugv")
        if T_wu is not None:
            T_wu = np.asarray(T_wu, dtype=float)
            self._col(P.UGV).add(t_us, wi, tr=T_wu[:3, 3], q=quat_xyzw_from_rot(T_wu[:3, :3]))
        # the shared map, UAV pose / trajectory, depth frustum, plans
        self.map.log(t_us, wi, extra)

        if images:
            # the pipeline builds its images lazily and may recycle them after this call:
            # materialise them here, encode and log them on the worker
            src, mask = decay_source(r, scaled=True), mask_source(r)
            if self._img_queue is not None:
                self._img_queue.put((t_us, wi, r, src, mask))  # waits while the worker is 4 windows behind
            else:
                self._log_images(r, src, mask)
        if self._n % max(self.image_every, 10) == 1:  # the trails: buffered rows, one strip each, style static
            if len(self._traj) > 1:
                self._col(P.TRAJECTORY).add(t_us, wi, strip=np.asarray(self._traj, dtype=np.float32))
            if len(self._traj_truth) > 1:
                self._col(P.TRAJECTORY_TRUTH).add(t_us, wi, strip=np.asarray(self._traj_truth, dtype=np.float32))

    def _image_worker(self) -> None:
        q = self._img_queue
        while True:
            try:
                item = q.get(timeout=0.1)
            except queue.Empty:  # idle (paused, stepping, a slow source): show what is pending
                if self._img_pending:
                    self._send_images()
                continue
            try:
                if item is None:
                    self._send_images()
                    return
                if item == "send":
                    self._send_images()
                    continue
                t_us, wi, r, src, mask = item
                self._add_images(t_us, wi, r, src, mask)
                if self._img_pending >= self.flush_every or (
                        self.grpc_url is not None and time.monotonic() - self._img_sent_wall > 0.1):
                    self._send_images()
            except Exception as exc:  # noqa: BLE001 - never kill the run loop from the viewer side
                import warnings

                warnings.warn(f"rerun image logging failed: {exc}", RuntimeWarning, stacklevel=1)
            finally:
                q.task_done()

    def _stop_image_worker(self) -> None:
        if self._img_thread is not None:
            self._img_queue.put(None)
            self._img_thread.join()
            self._img_thread = None

    def _add_images(self, t_us: int, wi: int, r: Any, src: Any, mask: np.ndarray | None) -> None:
        """Encode one window's images and 2D overlays into the pending rows (sent by :meth:`_send_images`)."""
        cols = self._img_cols
        blob = self._jpeg.encode(src)
        if blob is not None:
            cols[P.DECAY].add(t_us, wi, b=blob, m="image/jpeg")
        if mask is not None:
            cols[P.MASK].add(t_us, wi, b=encode_mask(mask), m="image/png")
        raw = getattr(r, "raw_centroids", None)
        raw = np.zeros((0, 2)) if raw is None else np.asarray(raw, dtype=float).reshape(-1, 2)
        cols[P.CENTROIDS].add(t_us, wi, p=raw[np.all(np.isfinite(raw), axis=1)])
        rp = getattr(r, "reprojected", None)
        if rp is not None:
            rp = np.asarray(rp, dtype=float).reshape(-1, 2)
            ok = np.all(np.isfinite(rp), axis=1)
            labels = [P.ROTOR_LABELS4[i] if len(rp) == 4 else str(i) for i in np.flatnonzero(ok)]
            cols[P.REPROJECTED].add(t_us, wi, p=rp[ok], lab=labels)
        else:
            cols[P.REPROJECTED].add(t_us, wi, p=np.zeros((0, 2)), lab=[])
        arrow = yaw_arrow(r, self.camera, self.geometry) if self.camera is not None else None
        if arrow is not None:
            cols[P.YAW_ARROW].add(t_us, wi, o=np.asarray(arrow[0], float).reshape(1, 2),
                                  v=np.asarray(arrow[1], float).reshape(1, 2))
        else:
            cols[P.YAW_ARROW].add(t_us, wi, o=np.zeros((0, 2)), v=np.zeros((0, 2)))
        self._img_pending += 1

    def _send_images(self) -> None:
        """Send the pending images and overlays, one ``send_columns`` per entity (any thread, one at a time)."""
        with self._img_send_lock:
            for path, c in self._img_cols.items():
                if not len(c):
                    continue
                idx = [_time_index(np.asarray(c.t, dtype=np.int64), bool(self._as_timestamp)),
                       rr.TimeColumn("window", sequence=np.asarray(c.w, dtype=np.int64))]
                rows = c.rows
                if "b" in rows:
                    cols = rr.EncodedImage.columns(blob=rows["b"], media_type=rows["m"])
                elif "v" in rows:
                    lens = [len(o) for o in rows["o"]]
                    cols = rr.Arrows2D.columns(origins=np.concatenate(rows["o"]),
                                               vectors=np.concatenate(rows["v"])).partition(lens)
                else:
                    lens = [len(p) for p in rows["p"]]
                    kw = {"labels": [lab for row in rows["lab"] for lab in row]} if "lab" in rows else {}
                    cols = rr.Points2D.columns(positions=np.concatenate(rows["p"]), **kw).partition(lens)
                self.rec.send_columns(path, indexes=idx, columns=cols)
                c.clear()
            self._img_pending = 0
            self._img_sent_wall = time.monotonic()

    def _log_images(self, r: Any, src: Any, mask: np.ndarray | None) -> None:
        """Without the worker thread: encode and send at once."""
        self._add_images(self._last_t_us, self._last_window, r, src, mask)
        if self._img_pending >= self.flush_every or self.grpc_url is not None:
            self._send_images()

    # ------------------------------------------------------------ batching
    def _flush_one(self, path: str) -> None:
        c = self._cols.get(path)
        if c is None or not len(c):
            return
        idx = [_time_index(np.asarray(c.t, dtype=np.int64), bool(self._as_timestamp)),
               rr.TimeColumn("window", sequence=np.asarray(c.w, dtype=np.int64))]
        rows = c.rows
        if "s" in rows:
            cols = rr.Scalars.columns(scalars=np.asarray(rows["s"], dtype=np.float64))
        elif "strip" in rows:
            cols = rr.LineStrips3D.columns(strips=rows["strip"]).partition([1] * len(rows["strip"]))
        elif "cov" in rows:
            half, q = covariance_ellipsoids(np.asarray(rows["cov"]))
            cols = rr.Ellipsoids3D.columns(centers=np.asarray(rows["c"]), half_sizes=half, quaternions=q)
        else:
            cols = rr.Transform3D.columns(translation=np.asarray(rows["tr"]), quaternion=np.asarray(rows["q"]))
        self.rec.send_columns(path, indexes=idx, columns=cols)
        c.clear()

    def _flush_columns(self) -> None:
        for path in list(self._cols):
            self._flush_one(path)

    # ------------------------------------------------------------ other hooks
    def on_log(self, t_us: int, level: str, text: str) -> None:
        # track transitions and config changes are logged from the results / on_config already
        if text.startswith(("track ", "config:")):
            return
        self.log_text(t_us, text, level, P.LOG_RUN)

    def log_text(self, t_us: int | None, text: str, level: str = "info", entity: str = P.LOG_RUN) -> None:
        """A text log line at ``t_us`` (None: the last window's time). Safe from any thread."""
        lvl = {"info": "INFO", "warn": "WARN", "warning": "WARN", "error": "ERROR", "debug": "DEBUG"}.get(
            str(level).lower(), str(level).upper())
        with self._lock:
            # both timelines, set here: the time of a thread (a GUI callback's) is its own
            self._set_time(self._last_t_us if t_us is None else int(t_us), self._last_window)
            self.rec.log(entity, rr.TextLog(str(text), level=lvl))

    def on_config(self, t_us: int, config: Any, changed: dict[str, Any]) -> None:
        """Log a config change: one text line and one scalar per changed numeric field."""
        diff = _config_diff(self.config, config) if self.config is not None else {}
        if not diff:
            diff = _normalize_changed(changed)
        with self._lock:
            self._set_time(int(t_us), self._last_window)  # the window before the change (0 at the start)
            if diff:
                text = "config: " + ", ".join(f"{k} {_fmt(o)} -> {_fmt(n)}" for k, (o, n) in diff.items())
            else:
                text = "config re-submitted (no field changed)"
            self.rec.log(P.LOG_TUNING, rr.TextLog(text, level="INFO"))
            for key, (old, new) in diff.items():
                if isinstance(new, bool) or not isinstance(new, (int, float)):
                    continue
                path = f"{P.TUNING}/{key.replace('.', '/')}"
                if self.config is not None and old is not None and isinstance(old, (int, float)):
                    # one point just before the change so the series shows a step
                    self._set_time(max(int(t_us) - 1, 0), self._last_window)
                    self.rec.log(path, rr.Scalars(float(old)))
                    self._set_time(int(t_us), self._last_window)
                self.rec.log(path, rr.Scalars(float(new)))
            if config is not None:
                self.config = config
                if getattr(config, "geometry", None) is not None:
                    self.geometry = config.geometry

    def log_extra(self, t_us: int, extra: dict, window: int | None = None) -> None:
        """Log the map / navigation keys of ``extra`` (see the module doc) at ``t_us`` without a window result."""
        with self._lock:
            t_us = int(t_us)
            wi = self._last_window if window is None else int(window)
            self._last_t_us, self._last_window = t_us, wi
            self._set_time(t_us, wi)
            T_wu = extra.get("T_world_ugv")
            if T_wu is not None:
                T_wu = np.asarray(T_wu, dtype=float)
                self._col(P.UGV).add(t_us, wi, tr=T_wu[:3, 3], q=quat_xyzw_from_rot(T_wu[:3, :3]))
            self.map.log(t_us, wi, extra)

    def log_voxels(self, t_us: int, centers: np.ndarray, colors: np.ndarray | None = None,
                   voxel_size_m: float = 0.1, replace: bool = False) -> None:
        """Occupied voxels (world frame) for the map view.

        Incremental by default: each call adds a batch (``world/map/voxels/<n>``)
        and earlier batches stay visible. ``replace=True`` clears every batch
        and logs ``centers`` as the whole map.
        """
        centers = np.asarray(centers, dtype=np.float32).reshape(-1, 3)
        half = np.full((1, 3), 0.5 * float(voxel_size_m), np.float32)
        if colors is None:
            z = centers[:, 2] if len(centers) else np.zeros(0)
            zn = np.clip((z - z.min()) / max(float(np.ptp(z)) if len(z) else 1.0, 1e-6), 0, 1) if len(z) else z
            colors = cv2.applyColorMap((zn * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)
            colors = colors.reshape(-1, 3)[:, ::-1] if len(z) else np.zeros((0, 3), np.uint8)
        with self._lock:
            self._set_time(int(t_us))
            if replace:
                self.rec.log(P.VOXELS, rr.Clear(recursive=True))
                self._voxel_batches = 0
            path = f"{P.VOXELS}/{self._voxel_batches}"
            self._voxel_batches += 1
            self.rec.log(path, rr.Boxes3D(centers=centers, half_sizes=half, colors=colors, fill_mode="solid"))

    def flush(self) -> None:
        if self._img_thread is not None:
            self._img_queue.put("send")
            self._img_queue.join()  # every queued image encoded and sent
        else:
            self._send_images()
        with self._lock:
            self._flush_columns()
            self.rec.flush()

    def memory_bytes(self) -> bytes:
        """The in-memory recording as .rrd bytes (``memory=True`` only)."""
        if self._memory is None:
            raise RuntimeError("this observer does not record to memory")
        self.flush()
        return self._memory.drain_as_bytes()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop_image_worker()
        self._send_images()
        with self._lock:
            self._set_time(self._last_t_us, self._last_window)
            self.map.finish()
            self._flush_columns()
            if self._n:
                self._set_time(self._last_t_us, self._last_window)
                self.rec.log(P.LOG_RUN, rr.TextLog(f"run finished: {self._n} windows, viz {self.viz_ms_total:.0f} ms",
                                                   level="INFO"))
            self.rec.flush()
            if self._memory is None:
                self.rec.disconnect()
        for o in self._owned:
            o.stop()


# ---------------------------------------------------------------- config diffs

def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _config_diff(old: Any, new: Any) -> dict[str, tuple[Any, Any]]:
    """``{"section.field": (old, new)}`` for every field that differs."""
    if old is None or new is None or not hasattr(new, "to_dict"):
        return {}
    a, b = old.to_dict(), new.to_dict()
    out = {}
    for sec, fields in b.items():
        for k, v in fields.items():
            o = a.get(sec, {}).get(k)
            if o != v:
                out[f"{sec}.{k}"] = (o, v)
    return out


def _normalize_changed(changed: dict[str, Any] | None) -> dict[str, tuple[Any, Any]]:
    """Accept ``{"sec.name": new}``, ``{"sec.name": (old, new)}`` or ``{"sec": {"name": new}}``."""
    out: dict[str, tuple[Any, Any]] = {}
    for k, v in (changed or {}).items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = tuple(v2) if isinstance(v2, (tuple, list)) and len(v2) == 2 else (None, v2)
        else:
            out[str(k)] = tuple(v) if isinstance(v, (tuple, list)) and len(v) == 2 else (None, v)
    return out


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T
