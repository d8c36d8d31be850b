"""Mapping outputs -> ``frame.extra`` entries of the Rerun bridge (no rerun import here).

The bridge (:mod:`evperiscope.viz.rerun_bridge`, its :class:`MapLayer`) is the
one module that logs to Rerun; this adapter only turns what the mapping stack
produces into the ``frame.extra`` keys the bridge documents:

* :func:`tile_update` -> ``extra["map_tiles"]``: the occupied voxel centres of
  the square tiles (``tile_m``, default 2 m) whose occupancy changed in one
  integration (from :class:`~evperiscope.mapping.occupancy.IntegrationStats`),
  so a depth frame re-sends a few tiles, not the whole map;
* :func:`navigation_extra` -> poses, depth image + camera, A* path, planned
  trajectory and goal of one navigation step;
* :class:`MapFeed`: the ``observer`` of
  :func:`evperiscope.eval.navigation.run_once` (a run without the event
  pipeline): each step becomes a window of the bridge on its ``t`` timeline
  (the simulated clock, a duration from 0) and ``window`` (the 5 ms window
  index of that clock, as in ``fly``), with the true and estimated relative
  pose as truth / estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..observe import Frame, Observer, RunInfo

WINDOW_US = 5000


def tile_update(vmap, stats=None, tile_m: float = 2.0) -> dict[str, Any] | None:
    """``{"voxel_m", "tiles": {(i, j): centers (N, 3) float32}}`` of the tiles ``stats`` changed.

    ``stats`` None or overflowed: every tile holding an occupied voxel. None when nothing changed.
    An emptied tile maps to an empty (0, 3) array (the bridge clears it).
    """
    per = max(1, int(round(tile_m / vmap.voxel_m)))
    if stats is None or getattr(stats, "overflow", False):
        occ = vmap.occupied_indices()
        tiles = np.unique(occ[:, :2] // per, axis=0) if len(occ) else np.zeros((0, 2), np.int64)
    else:
        changed = np.concatenate([np.asarray(stats.became_occupied, np.int64),
                                  np.asarray(stats.became_free, np.int64)])
        if changed.size == 0:
            return None
        # tile of each changed voxel from its linear index (x-major: i = x * ny * nz + y * nz + z), one 1D unique
        nx, ny, nz = vmap.shape
        x, rest = np.divmod(changed, ny * nz)
        nty = -(-ny // per)
        keys = np.unique((x // per) * nty + (rest // nz) // per)
        tiles = np.stack(np.divmod(keys, nty), axis=1)
    thr = vmap.config.occupied_logodds
    out: dict[tuple[int, int], np.ndarray] = {}
    for ti, tj in tiles:
        idx = np.argwhere(vmap.logodds[ti * per:(ti + 1) * per, tj * per:(tj + 1) * per] > thr)  # this tile only
        idx[:, 0] += ti * per
        idx[:, 1] += tj * per
        out[(int(ti), int(tj))] = vmap.centers(idx).astype(np.float32)
    return {"voxel_m": float(vmap.voxel_m), "tiles": out}


def navigation_extra(step: dict, tile_m: float = 2.0) -> dict[str, Any]:
    """The bridge's ``frame.extra`` of one navigation step dict (see ``run_once``)."""
    ex: dict[str, Any] = {}
    for key in ("T_world_uav", "T_world_ugv", "goal"):
        if step.get(key) is not None:
            ex[key] = step[key]
    if step.get("depth") is not None:
        ex["depth"] = step["depth"]
        ex["depth_camera"] = step.get("camera")
        ex["T_uav_depthcam"] = step.get("T_uav_depthcam")
    if step.get("path") is not None:
        ex["astar_path"] = step["path"]
    if step.get("trajectory") is not None:
        ex["planned_path"] = step["trajectory"]
    if step.get("map") is not None:
        upd = tile_update(step["map"], step.get("stats"), tile_m)
        if upd is not None:
            ex["map_tiles"] = upd
    return ex


@dataclass
class _StepResult:
    """The few ``WindowResult`` fields the bridge reads, for a run without the event pipeline."""

    index: int
    t0_us: int
    t1_us: int
    T_cam_body: Any = None
    n_events: int = 0
    track_state: str | None = None
    timings_ms: dict = field(default_factory=dict)


class MapFeed:
    """Feed a navigation run (``run_once(..., observer=feed.observer)``) to a bridge observer.

    ``bridge``: any :class:`~evperiscope.observe.Observer` (the ``RerunObserver``); it is started on the
    first step and closed by :meth:`close`.
    """

    def __init__(self, bridge: Observer, tile_m: float = 2.0, name: str = "navigation",
                 camera: Any = None, config: Any = None) -> None:
        self.bridge = bridge
        self.tile_m = float(tile_m)
        self.name = name
        self.camera = camera
        self.config = config
        self.steps = 0
        self._started = False
        self._seen: dict[str, Any] = {}  # the last path objects sent (held, so identity is safe)

    def observer(self, step: dict) -> None:
        if not self._started:
            self._started = True
            self.bridge.on_start(RunInfo(self.name, self.camera, self.config,
                                         has_ground_truth=step.get("T_cam_body") is not None, closed_loop=True))
        t_us = int(round(float(step["t_s"]) * 1e6))
        wi = t_us // WINDOW_US
        extra = navigation_extra(step, self.tile_m)
        for key in ("astar_path", "planned_path"):  # re-plans are slower than depth frames: send changes only
            if key in extra:
                if self._seen.get(key) is extra[key]:
                    del extra[key]
                else:
                    self._seen[key] = extra[key]
        est = step.get("T_cam_body_est")
        res = _StepResult(wi, t_us - WINDOW_US, t_us, T_cam_body=est,
                          track_state=None if est is None else "tracking")
        self.bridge.on_window(Frame(window=None, result=res, truth_T_cam_body=step.get("T_cam_body"),
                                    extra=extra))
        self.steps += 1

    def close(self) -> None:
        self.bridge.close()


class ClosedLoopMapFeed:
    """Adds the map / plan entries of a :class:`~evperiscope.eval.navigation.ClosedLoopDriver` to ``fly``'s frames.

    Call :meth:`update` from the driver (before the observers see the frame) with the navigator and the
    stats of the depth frame it integrated (or None).
    """

    def __init__(self, tile_m: float = 2.0) -> None:
        self.tile_m = float(tile_m)
        self._path = None
        self._traj = None

    def update(self, frame: Frame, nav, stats=None) -> None:
        ex = frame.extra if frame.extra is not None else {}
        if stats is not None:
            upd = tile_update(nav.map, stats, self.tile_m)
            if upd is not None:
                ex["map_tiles"] = upd
        if nav.path is not None and nav.path is not self._path:
            self._path = nav.path
            ex["astar_path"] = nav.path
        if nav.trajectory is not None and nav.trajectory is not self._traj:
            self._traj = nav.trajectory
            ex["planned_path"] = nav.trajectory
        ex.setdefault("goal", nav.goal)
        frame.extra = ex
