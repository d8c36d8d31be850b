"""The Rerun layout every recording is saved with, and the ``.rbl`` / ``.rrd`` file helpers around it."""

from __future__ import annotations

from pathlib import Path

import rerun.blueprint as rrb

from .. import paths as P

APP_ID = "evperiscope"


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
