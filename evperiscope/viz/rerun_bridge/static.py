"""What a recording logs once, ``static=True``: frames, calibration, models and the styles of every series.

The per-window rows then carry values only (positions, labels, scalars).
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from ...geometry import QuadGeometry
from ...observe import RunInfo
from .. import paths as P
from .shapes import quad_model_strips

STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "wx", "wy", "wz")


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def log_static(rec: rr.RecordingStream, info: RunInfo, geometry: QuadGeometry) -> None:
    """The world frame, the UGV and its camera (pinhole of ``info.camera``), the UAV models and the styles."""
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
    arms, discs = quad_model_strips(geometry)
    for path, color in ((P.UAV_MODEL, P.ESTIMATE), (P.UAV_TRUTH_MODEL, P.TRUTH)):
        rec.log(path + "/arms", rr.LineStrips3D(arms, colors=[color], radii=0.006), static=True)
        labels = list(P.ROTOR_LABELS4) if geometry.n_rotors == 4 else None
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
