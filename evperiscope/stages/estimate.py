"""The estimate stage: first pose (IPPE, or the rotor spacing), then the EKF updates; the track state."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import Config, EstimationConfig
from ..estimation.attitude import pick_sample
from ..estimation.ekf import PoseEKF, state_from_T
from ..estimation.pnp import first_pose, position_from_spacing, rims_match_pose
from ..events import Window
from ..geometry import transform_points
from ..perception.fastdecay import FastDecay
from ..perception.rim import decay_view, rim_circles
from ..perception.segment import Segmentation
from ..perception.tracker import TrackerState
from .common import EstimatorState, StageContext
from .detect import RADIUS_DISCS


@dataclass(frozen=True)
class Measurements:
    """What the estimate reads of one window's detection (after any reseed of the order stage)."""

    seg: Segmentation = field(repr=False)
    decay: FastDecay = field(repr=False)  # read only: the rim walk's decay image
    counts: np.ndarray = field(repr=False)  # (n,) pixels per cluster
    radius_px: float  # the clusters' outlier radius
    ordered: np.ndarray = field(repr=False)  # (n, 2) px in propeller order
    use: np.ndarray = field(repr=False)  # (n,) bool
    perm: np.ndarray | None = field(repr=False)  # cluster of each propeller (layout order)
    valid: bool
    stable: bool  # the tracker's
    misses: int  # the tracker's windows without a valid detection
    order_windows: int  # windows of layout evidence behind ``perm``


@dataclass(frozen=True)
class Estimate:
    """The estimate stage's output (``reseed`` / ``drop_warm_start`` / ``count_ema``: for the other stages)."""

    T: np.ndarray | None = field(default=None, repr=False)  # T_cam_body when the pose is valid
    pose_valid: bool = False
    attitude_used: bool = False
    reseed: bool = False  # too many failed first poses: see :func:`~.common.reseed`
    drop_warm_start: bool = False  # track lost while the detection misses: k-means++ next window
    first_pose: bool = False  # the EKF was initialized from IPPE in this window
    count_ema: np.ndarray | None = field(default=None, repr=False)  # with it: each propeller's pixels
    notes: tuple[str, ...] = ()


ORDER_WINDOWS = 10
"""Windows of layout evidence summed before the first pose fixes which centroid is which propeller."""
BLOB_SIZE_RANGE = (0.3, 3.0)
"""First pose: the blobs' radius over the propellers' radius projected at the PnP range must lie here."""
COAST_VELOCITY_DECAY_S = 0.1
"""While coasting (no measurement), the EKF velocities decay with this time constant."""
ATTITUDE_FORCE_AFTER = 5
"""Attitude samples rejected by the gate in a row before the next one is fused ungated (the filter drifted)."""


def estimate_stage(window: Window, attitude, meas: Measurements, cfg: Config, ctx: StageContext,
                   state: EstimatorState) -> tuple[Estimate, EstimatorState]:
    """First pose once the detection is stable; then one EKF update per window, coasting and loss.

    Reads the perception section too (rim fit, stability) and the propeller radius of the geometry.
    """
    notes: list[str] = []
    if ctx.mode == "detect":
        return Estimate(), state
    if not state.ekf.initialized:
        if meas.stable and meas.valid and (ctx.mode != "full" or meas.order_windows >= ORDER_WINDOWS):
            if ctx.mode == "full":
                return _first_pose(window, meas, cfg, ctx, state, notes), state
            _first_position(window, meas, cfg.estimation, ctx, state.ekf, notes)
        return Estimate(notes=tuple(notes)), state
    attitude_used = _measure(window, attitude, meas, cfg, ctx, state, notes)
    T, drop = _check_track(window, meas, cfg, state, notes)
    return Estimate(T, T is not None, attitude_used, drop_warm_start=drop, notes=tuple(notes)), state


def _first_pose(window: Window, meas: Measurements, cfg: Config, ctx: StageContext, state: EstimatorState,
                notes: list[str]) -> Estimate:
    """IPPE on the ordered centroids (rim centres when fitted), checked against the rims and blob sizes."""
    pc, ec = cfg.perception, cfg.estimation
    ordered, seg = meas.ordered, meas.seg
    pts0 = ordered
    rc = None
    if pc.rim_fit and np.all(np.isfinite(ordered)):
        # close by, the body hides much of each disc: the rim centres are far nearer the hubs
        d = np.linalg.norm(ordered[:, None] - ordered[None], axis=2)
        gate = 0.75 * float(np.min(d[np.triu_indices(ctx.n, 1)]))
        rc = rim_circles(seg.points, seg.roi, seg.x0, seg.y0, ordered, gate, pc.rim_tolerance_px,
                         pc.rim_tolerance_frac, aspect=ctx.K[0, 0] / ctx.K[1, 1],
                         decay=decay_view(meas.decay, seg.threshold))
        pts0 = np.where(np.isfinite(rc.centers), rc.centers, ordered)
    T0, why = first_pose(pts0, ctx.B, ctx.K, ec.max_tilt_deg, ec.min_altitude_m, ec.max_altitude_m)
    notes.append(why)
    if T0 is not None and rc is not None:
        rims_ok, why_r = rims_match_pose(T0, rc.radii, ctx.B, ctx.K, cfg.geometry.prop_radius_m,
                                         image_size=(ctx.width, ctx.height))
        if not rims_ok:
            notes.append(why_r)
            T0 = None
    if T0 is not None and meas.perm is not None:
        # the blobs must be as large as propellers at that range (a person, a tree or a
        # flickering lamp makes four blobs too, rarely of the right size)
        r_exp = ctx.K[0, 0] * cfg.geometry.prop_radius_m / max(float(T0[2, 3]), 1e-3)
        r_got = float(np.sqrt(np.median(meas.counts[meas.perm]) / np.pi))
        ratio = r_got / max(r_exp, 1e-6)
        if not (BLOB_SIZE_RANGE[0] <= ratio <= BLOB_SIZE_RANGE[1]):
            notes.append(f"blobs are {ratio:.1f}x the size of propellers at {T0[2, 3]:.2f} m: not a quadrotor")
            T0 = None
    if T0 is not None:
        state.ekf.initialize(state_from_T(T0), window.t1_us)
        ema = np.array([float(meas.counts[j]) for j in meas.perm], dtype=np.float64) \
            if meas.perm is not None else None
        return Estimate(first_pose=True, count_ema=ema, notes=tuple(notes))
    state.pnp_fail += 1
    return Estimate(reseed=state.pnp_fail >= 3, notes=tuple(notes))


def _first_position(window: Window, meas: Measurements, ec: EstimationConfig, ctx: StageContext, ekf: PoseEKF,
                    notes: list[str]) -> None:
    """Symmetric frames: the first position from the rotor spacing."""
    p = position_from_spacing(meas.ordered, ctx.B, ctx.K)
    if p is not None and ec.min_altitude_m <= p[2] <= ec.max_altitude_m:
        x0 = np.zeros(12)
        x0[:3] = p
        ekf.initialize(x0, window.t1_us)
        notes.append("first position from rotor spacing")


def _measure(window: Window, attitude, meas: Measurements, cfg: Config, ctx: StageContext,
             state: EstimatorState, notes: list[str]) -> bool:
    """This window's EKF updates (pixels or position, then attitude); returns whether attitude was fused."""
    pc, ec = cfg.perception, cfg.estimation
    ekf = state.ekf
    k = ctx.n
    if ctx.mode != "full":
        if meas.valid:
            p = position_from_spacing(meas.ordered, ctx.B, ctx.K)
            if p is not None:
                f = 0.5 * (ctx.K[0, 0] + ctx.K[1, 1])
                sxy = p[2] * math.sqrt(ec.r_px2 / k) / f
                var = np.array([sxy ** 2, sxy ** 2, (sxy * 4.0) ** 2])
                ekf.update_position(p, var)
        return False
    att = None
    if attitude is not None and ec.attitude_sigma_deg > 0:
        att = pick_sample(attitude, window.t1_us, int(round(ec.attitude_max_age_s * 1e6)))
    m = int(meas.use.sum())
    if m >= ec.min_propellers:
        sel = np.flatnonzero(meas.use)
        # the prior's information is spread over a second, not given in full every window
        prior = math.radians(ec.tilt_prior_deg) * math.sqrt(1e6 / max(window.duration_us, 1))
        if ec.tilt_prior_range_m > 0:
            prior *= min(1.0, (ec.tilt_prior_range_m / max(float(ekf.x[2]), 0.05)) ** 2)
        if att is not None:
            prior = 0.0  # the UAV's own attitude replaces the level prior
        z = meas.ordered
        if pc.rim_fit:
            z, sel = rim_measurements(meas, sel, pc, ctx, float(ekf.x[2]))
            if sel.size < ec.min_propellers:  # rim fits failed: fall back to the centroids
                z, sel = meas.ordered, np.flatnonzero(meas.use)
                ekf.disc_radius_m = 0.0
        ekf.update(z[sel], sel, prior)
        ekf.disc_radius_m = float(cfg.geometry.prop_radius_m) if pc.rim_fit else 0.0
        state.bad_updates = 0
        if m < k:
            notes.append(f"update from {m} propellers")
    elif meas.valid and meas.stable:
        state.bad_updates += 1
    if att is not None and att.t_us != state.att_t_us:
        return _attitude_update(att, ec, ctx, state, notes)
    return False


def rim_measurements(meas: Measurements, sel: np.ndarray, pc, ctx: StageContext, range_m: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Rim-circle centres (n, 2) of the propellers, and those of ``sel`` whose fit succeeded."""
    seg, radius = meas.seg, meas.radius_px
    r_gate = radius
    if range_m > 0.05:
        r_gate = max(radius, RADIUS_DISCS * ctx.fx * ctx.prop_radius_m / range_m + 3.0)
    rc = rim_circles(seg.points, seg.roi, seg.x0, seg.y0, meas.ordered, r_gate, pc.rim_tolerance_px,
                     pc.rim_tolerance_frac, aspect=ctx.aspect, decay=decay_view(meas.decay, seg.threshold))
    ok = np.isfinite(rc.centers[sel, 0])
    return rc.centers, sel[ok]


def _attitude_update(att, ec: EstimationConfig, ctx: StageContext, state: EstimatorState, notes: list[str]) -> bool:
    """Fuse one attitude sample (once); gated like the pixels, forced after a run of rejections."""
    ekf = state.ekf
    state.att_t_us = att.t_us
    g_cam = att.gravity_cam if att.gravity_cam is not None else ctx.g_cam
    age_s = (int(ekf.t_us) - int(att.t_us)) * 1e-6
    gate = ec.gate_chi2 if state.att_rejected < ATTITUDE_FORCE_AFTER else 0.0
    ok = ekf.update_gravity(att.gravity_body, g_cam, math.radians(ec.attitude_sigma_deg), age_s, gate)
    if ok:
        state.att_rejected = 0
    else:
        state.att_rejected += 1
        notes.append("attitude input rejected by the gate")
    return ok


def _check_track(window: Window, meas: Measurements, cfg: Config, state: EstimatorState,
                 notes: list[str]) -> tuple[np.ndarray | None, bool]:
    """Coast, then keep or drop the track: ``(T_cam_body or None, drop the warm start)``."""
    ec = cfg.estimation
    ekf = state.ekf
    x = ekf.x
    age_s = (window.t1_us - ekf.t_update_us) * 1e-6
    if age_s > 0:
        # coasting: let the velocities fade instead of extrapolating them for max_predict_s
        x[6:] *= math.exp(-window.duration_us * 1e-6 / COAST_VELOCITY_DECAY_S)
    x2, x3, x4 = x[2:5].tolist()
    sane = bool(np.isfinite(x).all() and 0.02 < x2 < 100.0 and abs(x3) < 1.3 and abs(x4) < 1.3)
    if not sane or age_s > ec.max_predict_s or state.bad_updates > 2 * cfg.perception.stable_windows:
        why = "EKF state implausible" if not sane else (
            "no measurement for %.2f s" % age_s if age_s > ec.max_predict_s else "measurements keep failing the gate")
        notes.append(f"track lost: {why}")
        ekf.reset()
        state.bad_updates = 0
        return None, meas.misses > 0
    return ekf.T_cam_body(), False


def track_state(mode: str, pose_valid: bool, updated: bool, valid: bool, tracker: TrackerState,
                was_tracking: bool) -> tuple[str, bool]:
    """The window's track state (``TRACK_STATES``) and whether a track is held (for "lost" vs "searching")."""
    if mode == "detect":
        if tracker.stable:
            ts = "tracking"
        elif valid:
            ts = "acquiring"
        else:
            ts = "lost" if tracker.lost else "searching"
    elif pose_valid:
        ts = "tracking" if updated else "coasting"
    elif valid:
        ts = "acquiring"
    else:
        ts = "lost" if (was_tracking or tracker.lost) else "searching"
    if ts in ("tracking", "coasting"):
        was_tracking = True
    elif ts in ("acquiring",):
        was_tracking = False
    return ts, was_tracking


def pose_outputs(T: np.ndarray | None, ekf: PoseEKF, ctx: StageContext):
    """``(T_cam_body, state, cov, reprojected)`` of the result; position-only frames report no attitude."""
    if T is None:
        return None, None, None, None
    state = ekf.x.copy()
    cov = ekf.P.copy()
    if ctx.mode == "position":
        T = T.copy()
        T[:3, :3] = np.eye(3)
        state[3:6] = 0.0
        state[9:] = 0.0
    reproj = ekf.projections()
    if ctx.mode == "position":
        reproj = ctx.camera.project_rectified(transform_points(T, ctx.B))
    return T, state, cov, reproj


__all__ = ["Measurements", "Estimate", "estimate_stage", "rim_measurements", "track_state", "pose_outputs"]
