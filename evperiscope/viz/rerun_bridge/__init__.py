"""The Rerun bridge, the only place that imports rerun: window results -> Rerun entities.

``observer``: :class:`RerunObserver`, the run loop's observer (per-window series, transforms, text).
``map_layer``: :class:`MapLayer`, the shared map and navigation entities of ``frame.extra``.
``images``: the worker that encodes and sends the images and 2D overlays.
``static``: what a recording logs once (frames, calibration, models, series styles).
``blueprint``: :func:`default_blueprint`, the layout every recording is saved with.
``columns``, ``shapes``, ``config_diff``: row buffers, viewer geometry, config changes.
"""

from .blueprint import APP_ID, default_blueprint, recording_application_ids, write_blueprint
from .map_layer import (DEPTH_CAM, DEPTH_IMAGE, MAP_TILE, NAV_ASTAR, NAV_GOAL, NAV_PLAN, TRAJ_UAV, TRAJ_UGV,
                        UAV_TRAJ_COLOR, UAV_WORLD, UGV_TRAJ_COLOR, MapLayer, height_colors)
from .observer import TIMING_KEYS, RerunObserver
from .shapes import covariance_ellipsoid, covariance_ellipsoids, quad_model_strips, yaw_arrow
from .static import STATE_NAMES

__all__ = [
    "APP_ID", "DEPTH_CAM", "DEPTH_IMAGE", "MAP_TILE", "NAV_ASTAR", "NAV_GOAL", "NAV_PLAN", "STATE_NAMES",
    "TIMING_KEYS", "TRAJ_UAV", "TRAJ_UGV", "UAV_TRAJ_COLOR", "UAV_WORLD", "UGV_TRAJ_COLOR", "MapLayer",
    "RerunObserver", "covariance_ellipsoid", "covariance_ellipsoids", "default_blueprint", "height_colors",
    "quad_model_strips", "recording_application_ids", "write_blueprint", "yaw_arrow",
]
