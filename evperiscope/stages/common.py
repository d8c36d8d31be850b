"""What every stage shares: the camera and frame context, the cross-window states, the reseed."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import CameraModel
from ..config import Config
from ..estimation.attitude import camera_gravity
from ..estimation.ekf import PoseEKF
from ..perception.fastdecay import FastDecay
from ..perception.tracker import TrackerState


@dataclass(frozen=True)
class StageContext:
    """The camera and the frame as the stages use them (rebuilt by ``Pipeline.set_config``)."""

    camera: CameraModel
    K: np.ndarray = field(repr=False)  # (3, 3) rectified camera matrix
    fx: float  # K[0, 0] as a Python float (per-window glue, the same value)
    aspect: float  # fx / fy
    lookup: tuple | None = field(repr=False)  # fused undistortion lookup of a distorted camera
    B: np.ndarray = field(repr=False)  # (n, 3) rotor positions in the body frame, m
    n: int  # rotors = clusters
    prop_radius_m: float
    mode: str  # "full" pose, "position" only (symmetric frames), "detect" only (1 or 2 rotors)
    g_cam: np.ndarray = field(repr=False)  # gravity in the camera frame (attitude input)

    @property
    def layout(self) -> np.ndarray:
        """(n, 2) rotor positions in the body's xy plane, m."""
        return self.B[:, :2]

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height


def stage_context(cfg: Config, camera: CameraModel, detect_only: bool, lookup: tuple | None) -> StageContext:
    """The context of ``cfg``: which estimate the frame allows, and the camera's constants."""
    g, e = cfg.geometry, cfg.estimation
    n = int(g.n_rotors)
    mode = "full"
    if detect_only or n <= 2:
        mode = "detect"
    elif e.position_only or n != 4 or not g.asymmetric:
        mode = "position"
    K = camera.K_rect
    return StageContext(camera=camera, K=K, fx=float(K[0, 0]), aspect=float(K[0, 0] / K[1, 1]), lookup=lookup,
                        B=g.rotor_positions_body, n=n, prop_radius_m=float(g.prop_radius_m), mode=mode,
                        g_cam=camera_gravity(e.camera_roll_deg, e.camera_pitch_deg))


def configured_ekf(ekf: PoseEKF | None, cfg: Config, ctx: StageContext, compiled: bool) -> PoseEKF:
    """``ekf`` with the noise of ``cfg`` (a new, uninitialized one when the rotor geometry changed)."""
    e = cfg.estimation
    if ekf is None or ekf.B.shape != ctx.B.shape or not np.allclose(ekf.B, ctx.B):
        ekf = PoseEKF(ctx.B, ctx.K, e.q_pose, e.q_vel, e.r_px2, e.p0_pose, e.p0_vel, compiled=compiled)
    else:
        ekf.set_noise(e.q_pose, e.q_vel, e.r_px2)
        ekf.p0_pose, ekf.p0_vel = e.p0_pose, e.p0_vel
    ekf.disc_radius_m = float(cfg.geometry.prop_radius_m) if cfg.perception.rim_fit else 0.0
    return ekf


@dataclass
class ClusterState:
    """Across windows: the tracker (warm start, stability) and the k-means++ random stream."""

    tracker: TrackerState
    rng: np.random.Generator


@dataclass
class OrderState:
    """Across windows: what fixes which cluster is which propeller."""

    prev: np.ndarray | None = None  # symmetric frames: last window's ordered centroids
    count_ema: np.ndarray | None = None  # running mean of each propeller's pixel count (while tracking)
    perm_score: np.ndarray | None = None  # layout misfit of every assignment, summed over windows
    perm_windows: int = 0  # windows summed in perm_score


@dataclass
class EstimatorState:
    """Across windows: the EKF and the counters of failed first poses, gated updates, attitude samples."""

    ekf: PoseEKF
    bad_updates: int = 0
    pnp_fail: int = 0
    att_t_us: int | None = None  # time of the last attitude sample fused
    att_rejected: int = 0  # attitude samples rejected in a row


@dataclass
class PipelineState:
    """Every state that lives across windows."""

    decay: FastDecay
    cluster: ClusterState
    order: OrderState
    estimator: EstimatorState
    was_tracking: bool = False


def reseed(state: PipelineState) -> None:
    """Drop the warm start: k-means++ on the next window, the layout evidence and the first-pose count anew."""
    state.order.perm_score = None
    state.order.perm_windows = 0
    tracker = state.cluster.tracker
    tracker.centroids = None
    tracker.history.clear()
    tracker.stable = False
    state.estimator.pnp_fail = 0


__all__ = ["StageContext", "PipelineState", "ClusterState", "OrderState", "EstimatorState", "stage_context",
           "configured_ekf", "reseed"]
