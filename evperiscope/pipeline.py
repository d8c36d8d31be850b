"""Events to pose, one window at a time: the :class:`Pipeline` and its :class:`WindowResult`.

Stages (:mod:`evperiscope.stages`, each a function of its inputs, its config
section and its cross-window state, held here in one :class:`~evperiscope.stages.common.PipelineState`):

decay (sparse time-scaled image, rectified pixels) -> segment (mean + k std,
opening, dilation) -> cluster (warm-started k-means) -> tracker (stable / lost)
-> order (geometry when cold, EKF-predicted association when tracking) ->
estimate (IPPE first pose, then the EKF with gating; position-only for
symmetric frames; detection-only for 1 or 2 rotors).

``Pipeline.set_config`` swaps in a new frozen :class:`~evperiscope.config.Config`
between two windows; window length, tau, k, kernels and the rotor count take
effect at the next window without a restart.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .camera import CameraModel
from .config import Config
from .errors import CalibrationError, ConfigError
from .events import Window
from .perception.decay import DecaySnapshot, fused_lookup, undistort_lookup
from .perception.fastdecay import FastDecay
from .perception.segment import Segmentation
from .perception.tracker import TrackerState
from .stages.common import (ClusterState, EstimatorState, OrderState, PipelineState, configured_ekf, reseed,
                            stage_context)
from .stages.detect import LazySnapshot, cluster_stage, decay_stage, order_stage, predict_stage, segment_stage
from .stages.estimate import Measurements, estimate_stage, pose_outputs, track_state

TRACK_STATES = ("searching", "acquiring", "tracking", "coasting", "lost")


@dataclass
class WindowResult:
    """Everything the pipeline knows after one window (see the contract)."""

    index: int
    t0_us: int
    t1_us: int
    n_events: int
    raw_centroids: np.ndarray  # (k, 2) rectified px, rows of empty clusters nan
    ordered_centroids: np.ndarray  # (n_rotors, 2) in propeller order, nan where missing
    reprojected: np.ndarray | None  # (n_rotors, 2) model points projected with the pose
    T_cam_body: np.ndarray | None
    state: np.ndarray | None  # (12,) x y z roll pitch yaw vx vy vz wx wy wz
    cov: np.ndarray | None  # (12, 12)
    track_state: str
    pose_valid: bool
    stable: bool
    timings_ms: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    threshold: float = 0.0
    n_foreground: int = 0
    position_only: bool = False
    attitude_used: bool = False
    """An attitude-input sample (the UAV's own roll/pitch) was fused in this window."""
    _snapshot: "DecaySnapshot | LazySnapshot | None" = field(default=None, repr=False)
    _segmentation: Segmentation | None = field(default=None, repr=False)
    _decay: np.ndarray | None = field(default=None, repr=False)
    _mask: np.ndarray | None = field(default=None, repr=False)

    @property
    def decay(self) -> np.ndarray | None:
        """float32 (H, W) decay image in rectified pixels.

        Built on first access; unless the pipeline keeps images (``keep_images=True``) it must be
        read before the next window (observers are called in time).
        """
        if self._decay is None and self._snapshot is not None:
            self._decay = self._snapshot.image()
        return self._decay

    @property
    def mask(self) -> np.ndarray | None:
        """uint8 (H, W) cleaned mask, 0 / 255 (built on first access)."""
        if self._mask is None and self._segmentation is not None:
            self._mask = self._segmentation.mask()
        return self._mask

    @property
    def foreground(self) -> np.ndarray:
        """(N, 2) int32 foreground pixels (u, v) after morphology."""
        if self._segmentation is None:
            return np.zeros((0, 2), dtype=np.int32)
        return self._segmentation.points


def check_inputs(config: Config, camera: CameraModel) -> None:
    """Raise one clear error when the calibration or the geometry cannot be used."""
    if not isinstance(camera, CameraModel):
        raise CalibrationError(f"expected a CameraModel, got {type(camera).__name__}")
    K = camera.K_rect
    if not np.all(np.isfinite(K)) or K[0, 0] <= 1 or K[1, 1] <= 1:
        raise CalibrationError(f"rectified camera matrix is unusable (fx={K[0, 0]:.3g}, fy={K[1, 1]:.3g}); "
                               "check the calibration")
    if not (0 <= K[0, 2] <= camera.width and 0 <= K[1, 2] <= camera.height):
        raise CalibrationError(f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the "
                               f"{camera.width}x{camera.height} image; check the calibration")
    g = config.geometry
    B = g.rotor_positions_body
    if not np.all(np.isfinite(B)):
        raise ConfigError("rotor geometry is not finite")
    if g.n_rotors >= 2:
        d = np.linalg.norm(B[:, None, :2] - B[None, :, :2], axis=2)
        if np.min(d[np.triu_indices(g.n_rotors, 1)]) < 0.02:
            raise ConfigError("two rotors of the geometry are less than 2 cm apart; check the geometry")
    if g.prop_radius_m > 1.0:
        raise ConfigError(f"propeller radius {g.prop_radius_m} m is not plausible; check the geometry (metres)")


class Pipeline:
    """Consumes windows, returns one :class:`WindowResult` each."""

    def __init__(self, config: Config | None = None, camera: CameraModel | None = None,
                 detect_only: bool = False, compiled_ekf: bool = True, keep_images: bool = False) -> None:
        from .camera import default_camera

        self.camera = camera if camera is not None else default_camera()
        self.config = config if config is not None else Config()
        check_inputs(self.config, self.camera)
        self.detect_only = bool(detect_only)
        self.compiled_ekf = compiled_ekf
        self.keep_images = keep_images
        self.K = self.camera.K_rect
        self.undistort_table = undistort_lookup(self.camera) if self.camera.is_distorted else None
        """``(u_rect, v_rect, weight)`` per raw pixel of a distorted camera, else None."""
        self.lookup = fused_lookup(self.undistort_table) if self.undistort_table is not None else None
        decay = FastDecay(self.camera.width, self.camera.height)
        rng = np.random.default_rng(0)  # k-means++ seeds; not reset by reset()
        self.context = stage_context(self.config, self.camera, self.detect_only, self.lookup)
        ekf = configured_ekf(None, self.config, self.context, compiled_ekf)
        self.state = PipelineState(decay, ClusterState(TrackerState(), rng), OrderState(), EstimatorState(ekf))
        self.reset()

    @property
    def decay_state(self):
        """The incremental decay image (:class:`~evperiscope.perception.fastdecay.FastDecay`)."""
        return self.state.decay

    # ------------------------------------------------------------ config
    def _configure(self, cfg: Config) -> None:
        self.context = stage_context(cfg, self.camera, self.detect_only, self.lookup)
        est = self.state.estimator
        est.ekf = configured_ekf(est.ekf, cfg, self.context, self.compiled_ekf)

    def set_config(self, cfg: Config) -> dict[str, tuple]:
        """Use ``cfg`` from the next window on; returns the changed fields ``{"section.field": (old, new)}``."""
        old = self.config
        check_inputs(cfg, self.camera)
        changed: dict[str, tuple] = {}
        for sec, vals in cfg.to_dict().items():
            for k, v in vals.items():
                ov = old.to_dict()[sec][k]
                if ov != v:
                    changed[f"{sec}.{k}"] = (ov, v)
        self.config = cfg
        self._configure(cfg)
        if old.geometry != cfg.geometry:
            self.state.cluster.tracker.reset()
            self.state.estimator.ekf.reset()
            self.state.order.prev = None
        return changed

    def reset(self) -> None:
        """Forget every cross-window state (after a seek)."""
        st = self.state
        st.decay.reset()
        st.cluster.tracker = TrackerState(self.config.perception.stable_windows)
        st.estimator = EstimatorState(st.estimator.ekf)
        st.estimator.ekf.reset()
        st.order = OrderState()
        st.was_tracking = False

    # ------------------------------------------------------------ step
    def step(self, window: Window, attitude=None) -> WindowResult:
        """Process one window.

        ``attitude`` (optional): the UAV's own gravity-aligned attitude, an
        :class:`~evperiscope.estimation.attitude.AttitudeSample` or a table with
        ``nearest(t_us, max_age_us)`` (:class:`~evperiscope.estimation.attitude.AttitudeTable`).
        While tracking, the sample nearest to the window end (within
        ``estimation.attitude_max_age_s``) updates the EKF's roll/pitch once and replaces the
        level prior; ``estimation.attitude_sigma_deg`` = 0 ignores it.
        """
        cfg, ctx, st = self.config, self.context, self.state
        pc = cfg.perception
        tm: dict[str, float] = {}
        clock = time.perf_counter
        t_start = clock()
        th, st.decay = decay_stage(window, pc, ctx, st.decay, self.keep_images)
        t1 = clock()
        tm["decay"] = (t1 - t_start) * 1e3
        seg = segment_stage(th, pc, ctx)
        t2 = clock()
        tm["segment"] = (t2 - t1) * 1e3
        pred, st.estimator = predict_stage(window, ctx, st.estimator)
        cl, st.cluster = cluster_stage(seg, pred, pc, ctx, st.cluster)
        t3 = clock()
        tm["cluster"] = (t3 - t2) * 1e3
        order, st.order = order_stage(cl, pred, cfg.estimation, ctx, st.order)
        if order.reseed:
            reseed(st)
        t4 = clock()
        tm["order"] = (t4 - t3) * 1e3
        tracker = st.cluster.tracker
        meas = Measurements(seg, st.decay, cl.counts, cl.radius_px, order.ordered, order.use, order.perm,
                            order.valid, tracker.stable, tracker.misses, st.order.perm_windows)
        est, st.estimator = estimate_stage(window, attitude, meas, cfg, ctx, st.estimator)
        if est.reseed:
            reseed(st)
        if est.drop_warm_start:
            tracker.centroids = None
        if est.first_pose:
            st.order.count_ema = est.count_ema
        t5 = clock()
        tm["estimate"] = (t5 - t4) * 1e3
        ekf = st.estimator.ekf
        ts, st.was_tracking = track_state(ctx.mode, est.pose_valid, ekf.t_update_us == window.t1_us, order.valid,
                                          tracker, st.was_tracking)
        T, state, cov, reproj = pose_outputs(est.T, ekf, ctx)
        tm["total"] = (clock() - t_start) * 1e3
        return WindowResult(
            index=window.index, t0_us=window.t0_us, t1_us=window.t1_us, n_events=len(window),
            raw_centroids=cl.raw, ordered_centroids=order.ordered, reprojected=reproj, T_cam_body=T, state=state,
            cov=cov, track_state=ts, pose_valid=est.pose_valid, stable=tracker.stable, timings_ms=tm,
            notes=[*order.notes, *est.notes], threshold=seg.threshold, n_foreground=cl.n_foreground,
            position_only=ctx.mode == "position", attitude_used=est.attitude_used, _snapshot=th.snapshot,
            _segmentation=seg)


__all__ = ["Pipeline", "WindowResult", "TRACK_STATES", "check_inputs"]
