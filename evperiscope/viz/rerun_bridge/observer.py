"""The Rerun observer: window results -> Rerun entities.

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

Everything logged per window is buffered and sent with ``rr.send_columns``: the
series, transforms, ellipsoid and trails every ``flush_every`` windows on the
run loop's thread; the images (decimated by ``image_every``) and their 2D
overlays by the :class:`~.images.ImageWorker`. Styles (colours, radii, draw
order) are logged once, static. ``evperiscope bench viz`` measures the cost.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr

from ...geometry import QuadGeometry, euler_zyx_from_rot, quat_xyzw_from_rot
from ...observe import Frame, Observer, RunInfo
from .. import paths as P
from ..imaging import decay_source, mask_source
from .blueprint import APP_ID, default_blueprint
from .columns import Columns, TimedLog, series_columns
from .config_diff import config_diff, fmt, normalize_changed
from .images import ImageWorker
from .map_layer import MapLayer
from .static import log_static

TIMING_KEYS = ("decay", "segment", "cluster", "order", "estimate", "total")
_DEG = 180.0 / np.pi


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
        (False: the inferno image's brightness in one channel, cheaper to encode and smaller).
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
        self._cols: dict[str, Columns] = {}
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
        self.decay_colormap = self.image_every > 1 if decay_colormap is None else bool(decay_colormap)
        self.images = ImageWorker(self, self.jpeg_quality, self.decay_colormap, thread=image_thread)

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

    def _col(self, path: str) -> Columns:
        c = self._cols.get(path)
        if c is None:
            c = self._cols[path] = Columns()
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
            log_static(self.rec, info, self.geometry)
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
        rec = TimedLog(self, t_us, wi)
        images = self._n % self.image_every == 0
        self._n += 1
        self._log_transitions(rec, frame)
        self._log_counters(rec, t_us, wi, frame)
        pos, att = self._log_estimate(t_us, wi, r)
        self._log_covariance(rec, t_us, wi, getattr(r, "cov", None), pos)
        self._log_truth(t_us, wi, frame.truth_T_cam_body, pos, att)
        self._log_frame_extra(rec, t_us, wi, frame.extra or {})
        if images:
            # the pipeline builds its images lazily and may recycle them after this call:
            # materialise them here, encode and log them on the worker
            self.images.submit(t_us, wi, r, decay_source(r, scaled=True), mask_source(r))
        self._add_trails(t_us, wi)

    def _log_transitions(self, rec: TimedLog, frame: Frame) -> None:
        """Text lines: the run start, track and mission state changes, new pipeline notes."""
        r = frame.result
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

    def _log_counters(self, rec: TimedLog, t_us: int, wi: int, frame: Frame) -> None:
        """Series of the events per window, the stage timings and the command (with its action as text)."""
        r = frame.result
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

    def _log_estimate(self, t_us: int, wi: int, r: Any) -> tuple[Any, Any]:
        """The UAV transform and trail point, and the estimated position / attitude series.

        Returns (position, attitude rad) from the filter state, else from the pose, else (None, None).
        """
        T = getattr(r, "T_cam_body", None)
        state = getattr(r, "state", None)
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
        return pos, att

    def _log_covariance(self, rec: TimedLog, t_us: int, wi: int, cov: Any, pos: Any) -> None:
        """The sigma series and the position ellipsoid (cleared when the covariance goes away)."""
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

    def _log_truth(self, t_us: int, wi: int, truth: Any, pos: Any, att: Any) -> None:
        """The ground-truth transform, trail point and series, and the errors of the estimate."""
        if truth is None:
            return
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

    def _log_frame_extra(self, rec: TimedLog, t_us: int, wi: int, extra: dict) -> None:
        """``frame.extra``: the control set point, voxel batches, the UGV pose and the map layer's keys."""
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

    def _add_trails(self, t_us: int, wi: int) -> None:
        """The estimate and truth trails: buffered rows, one strip each, style static."""
        if self._n % max(self.image_every, 10) == 1:
            if len(self._traj) > 1:
                self._col(P.TRAJECTORY).add(t_us, wi, strip=np.asarray(self._traj, dtype=np.float32))
            if len(self._traj_truth) > 1:
                self._col(P.TRAJECTORY_TRUTH).add(t_us, wi, strip=np.asarray(self._traj_truth, dtype=np.float32))

    # ------------------------------------------------------------ batching
    def _flush_one(self, path: str) -> None:
        c = self._cols.get(path)
        if c is None or not len(c):
            return
        self.rec.send_columns(path, indexes=c.indexes(bool(self._as_timestamp)), columns=series_columns(c.rows))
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
        diff = config_diff(self.config, config) if self.config is not None else {}
        if not diff:
            diff = normalize_changed(changed)
        with self._lock:
            self._set_time(int(t_us), self._last_window)  # the window before the change (0 at the start)
            if diff:
                text = "config: " + ", ".join(f"{k} {fmt(o)} -> {fmt(n)}" for k, (o, n) in diff.items())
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
        self.images.flush()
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
        self.images.stop()
        self.images.send()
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
