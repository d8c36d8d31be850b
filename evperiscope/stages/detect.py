"""Detection stages: decay image, segmentation, EKF prediction, clustering, propeller order."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import EstimationConfig, PerceptionConfig
from ..estimation.ordering import associate, layout_residuals, order_by_angle, order_by_geometry, permutations
from ..events import Window
from ..perception.cluster import kmeans
from ..perception.decay import DecaySnapshot
from ..perception.fastdecay import FastDecay
from ..perception.segment import PEAK_FRACTION, Segmentation, clean_roi, roi_margin
from ..perception.tracker import update_tracker
from .common import ClusterState, EstimatorState, OrderState, StageContext


# ---------------------------------------------------------------- 1, 2: decay image, segmentation

class LazySnapshot:
    """The decay image of the current window, built only if someone asks before the next window."""

    def __init__(self, state: FastDecay) -> None:
        self.state = state
        self.k = state.k

    def image(self) -> np.ndarray:
        if self.state.k != self.k:
            raise RuntimeError("this window's decay image is gone (the pipeline moved on); read result.decay "
                               "before the next step, or build the Pipeline with keep_images=True")
        return self.state.snapshot().image()


@dataclass(frozen=True)
class Thresholded:
    """The decay image after one window: its statistics and the thresholded box (``roi`` at ``x0, y0``)."""

    mean: float
    std: float
    vmax: float
    threshold: float
    n_above: int
    x0: int
    y0: int
    roi: np.ndarray = field(repr=False)
    snapshot: DecaySnapshot | LazySnapshot = field(repr=False)


def decay_stage(window: Window, pc: PerceptionConfig, ctx: StageContext, decay: FastDecay,
                keep_images: bool) -> tuple[Thresholded, FastDecay]:
    """Add the window's events to the decay image (rectified pixels) and threshold it."""
    mean, std, vmax, thr, n_above, x0, y0, roi = decay.window(
        window.events, window.t0_us, window.t1_us, pc.tau_ms, ctx.lookup if pc.undistort else None,
        pc.nonzero_floor, pc.threshold_k, PEAK_FRACTION, roi_margin(pc.open_kernel_px, pc.dilate_kernel_px))
    snap = decay.snapshot() if keep_images else LazySnapshot(decay)
    return Thresholded(mean, std, vmax, thr, n_above, x0, y0, roi, snap), decay


def segment_stage(th: Thresholded, pc: PerceptionConfig, ctx: StageContext) -> Segmentation:
    """Opening and dilation of the thresholded box, and its foreground pixels."""
    return clean_roi(th.roi, th.x0, th.y0, th.threshold, th.n_above, ctx.width, ctx.height,
                     pc.open_kernel_px, pc.dilate_kernel_px)


# ---------------------------------------------------------------- 3: prediction, clustering

@dataclass(frozen=True)
class Prediction:
    """The EKF's prediction at the window's end (``tracking``: the EKF holds a pose)."""

    tracking: bool
    centroids: np.ndarray | None = field(default=None, repr=False)  # (n, 2) px, full pose only
    S: np.ndarray | None = field(default=None, repr=False)  # (n, 2, 2) innovation covariances
    range_m: float = 0.0  # predicted z of the body (tracking)


def predict_stage(window: Window, ctx: StageContext, state: EstimatorState) -> tuple[Prediction, EstimatorState]:
    """Predict the EKF to the window's end; the propellers' pixels when the full pose is tracked."""
    ekf = state.ekf
    if not (ctx.mode != "detect" and ekf.initialized):
        return Prediction(False), state
    ekf.predict(window.t1_us)
    pred = S = None
    if ctx.mode == "full":
        pred, S = ekf.predicted()
    return Prediction(True, pred, S, float(ekf.x[2])), state


@dataclass(frozen=True)
class Clustering:
    """One window's clusters (``raw``: the centroids with rows of empty clusters nan)."""

    raw: np.ndarray = field(repr=False)  # (n, 2) px
    counts: np.ndarray = field(repr=False)  # (n,) pixels per cluster
    n_foreground: int
    radius_px: float  # outlier radius used
    valid: bool  # the tracker's verdict on this window's detection
    new_identities: bool  # not warm-started: the clusters' order means nothing yet


COVER_FRACTION = 0.8
"""Before tracking, the clusters must hold this share of the foreground pixels (else k-means++ again)."""
RADIUS_DISCS = 1.5
"""While tracking, the outlier radius shrinks to this many predicted disc radii (+3 px) when that is smaller."""
MAX_SHAPE_RESIDUAL = 0.08
"""Before tracking, the centroids must fit the frame layout this well (normalized similarity misfit)."""


def outlier_radius(pc: PerceptionConfig, ctx: StageContext, pred: Prediction) -> float:
    """``outlier_radius_px``, or fewer predicted disc radii far away.

    Far away the discs are a few pixels wide: a 50 px radius lets background pixels in, and their
    Voronoi cells open outward, pulling every centroid away from the others.
    """
    radius = pc.outlier_radius_px
    if pred.tracking and pred.range_m > 0.05:
        r_disc = ctx.fx * ctx.prop_radius_m / pred.range_m
        radius = min(radius, RADIUS_DISCS * r_disc + 3.0)
    return radius


def cluster_stage(seg: Segmentation, pred: Prediction, pc: PerceptionConfig, ctx: StageContext,
                  state: ClusterState) -> tuple[Clustering, ClusterState]:
    """k-means, warm-started from the prediction when tracking, else from the tracker or the largest blobs."""
    k = ctx.n
    tracker = state.tracker
    init = tracker.centroids
    if init is not None and init.shape[0] != k:
        init = None
    if pred.centroids is not None and np.isfinite(pred.centroids).all():
        init = pred.centroids  # cluster i ~ propeller i
    n_fg = int(seg.points.shape[0])
    radius = outlier_radius(pc, ctx, pred)
    new_identities = init is None
    seeded = init is None and n_fg >= pc.min_mask_pixels
    if seeded:
        init = seed_from_blobs(seg, k, pc.min_mask_pixels, ctx)
    if n_fg >= pc.min_mask_pixels:
        cl = kmeans(seg.points, k, init, radius, pc.kmeans_max_iter, state.rng)
        cent, counts = cl.centroids, cl.counts
    else:
        cent = np.full((k, 2), np.nan) if init is None else init.copy()
        counts = np.zeros(k, dtype=np.int64)
    # not tracking yet: the clusters must explain the foreground, else a warm start stuck in a wrong
    # minimum (pixels beyond the outlier radius) would look stable
    cold_bad = seeded and init is None and int(counts.sum()) < COVER_FRACTION * n_fg
    if cold_bad:
        counts = np.zeros(k, dtype=np.int64)
    valid = update_tracker(tracker, cent, counts, n_fg, pc.stable_windows, pc.stable_tolerance,
                           pc.lost_windows, pc.min_mask_pixels)
    if cold_bad:
        tracker.centroids = None  # k-means++ again next window
    raw = cent.copy()
    raw[counts == 0] = np.nan
    return Clustering(raw, counts, n_fg, radius, valid, new_identities), state


def seed_from_blobs(seg: Segmentation, k: int, min_px: int, ctx: StageContext) -> np.ndarray | None:
    """Cold start: the k largest connected blobs when they look like the frame (else None: k-means++).

    With another UAV in view (smaller, farther discs) or reflections, k-means++ over all the
    foreground merges blobs; the largest blobs are the nearest propellers.
    """
    if seg.roi is None or seg.roi.size == 0:
        return None
    n, _lab, stats, cents = cv2.connectedComponentsWithStats(seg.roi, connectivity=8)
    if n - 1 < k:
        return None
    area = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-area)[:k]
    if area[order[-1]] < max(min_px // 2, 1):
        return None
    c = cents[1:][order] + np.array([seg.x0, seg.y0], dtype=np.float64)
    if ctx.mode == "full":
        _perm, res = order_by_geometry(c, ctx.layout)
        if res > MAX_SHAPE_RESIDUAL:
            return None
    return np.ascontiguousarray(c, dtype=np.float64)


# ---------------------------------------------------------------- 4: order

@dataclass(frozen=True)
class Ordering:
    """The centroids in propeller order and which of them the estimate may use."""

    ordered: np.ndarray = field(repr=False)  # (n, 2) px, nan where missing
    use: np.ndarray = field(repr=False)  # (n,) bool
    perm: np.ndarray | None = field(repr=False)  # cluster of each propeller, when the layout fixed the order
    valid: bool  # the detection, unless its centroids do not fit the layout
    reseed: bool  # drop the warm start (see :func:`reseed`)
    notes: tuple[str, ...] = ()


PARTIAL_FRACTION = 0.5
"""While tracking, a propeller whose cluster has fewer than this share of its usual pixels is not used."""
COUNT_EMA_RATE = 0.05
"""Rate of the running mean of each propeller's pixel count."""


def order_stage(cl: Clustering, pred: Prediction, ec: EstimationConfig, ctx: StageContext,
                state: OrderState) -> tuple[Ordering, OrderState]:
    """Tracking: gated association with the prediction; before: the layout's summed evidence (full pose)
    or continuity / angle (symmetric frames)."""
    if cl.new_identities:
        state.perm_score = None  # new cluster identities: start the layout evidence again
        state.perm_windows = 0
    k = ctx.n
    raw = cl.raw
    notes: list[str] = []
    perm = None
    ordered = np.full((k, 2), np.nan)
    use = np.zeros(k, dtype=bool)
    valid, reseed_now = cl.valid, False
    if valid or np.any(cl.counts > 0):
        if pred.centroids is not None:
            if associate_tracked(cl, pred, ec, state, ordered, use) < k:
                notes.append("propeller(s) %s not used" % ",".join(str(i) for i in range(k) if not use[i]))
        elif valid and ctx.mode == "full":
            perm, res = layout_evidence(raw, ctx, state)
            ordered = raw[perm]
            use[:] = True
            if res > MAX_SHAPE_RESIDUAL:
                notes.append(f"centroids do not fit the frame layout (misfit {res:.2f})")
                use[:] = False
                valid = False
                reseed_now = True
        elif valid:
            ordered = order_symmetric(raw, state)
            use[:] = True
    return Ordering(ordered, use, perm, valid, reseed_now, tuple(notes)), state


def associate_tracked(cl: Clustering, pred: Prediction, ec: EstimationConfig, state: OrderState,
                      ordered: np.ndarray, use: np.ndarray) -> int:
    """Fill ``ordered`` / ``use`` from the gated association with the prediction; returns the propellers used."""
    idx, _chi = associate(cl.raw, pred.centroids, pred.S, ec.gate_chi2)
    ema = state.count_ema
    # (Python lists: a handful of elements, numpy scalar indexing would cost more than the work)
    idx_l = idx.tolist()
    cnt_l = cl.counts.tolist()
    ema_l = ema.tolist() if ema is not None else None
    n_used = 0
    for i in range(ordered.shape[0]):
        j = idx_l[i]
        if j >= 0:
            ordered[i] = cl.raw[j]
            c = float(cnt_l[j])
            if ema_l is not None and c < PARTIAL_FRACTION * ema_l[i]:
                # far fewer pixels than this propeller usually has: partly hidden, its
                # centroid is pulled toward the visible part; do not use it
                continue
            use[i] = True
            n_used += 1
            if ema_l is not None:
                ema[i] = ema_l[i] + COUNT_EMA_RATE * (c - ema_l[i])
    return n_used


def layout_evidence(raw: np.ndarray, ctx: StageContext, state: OrderState) -> tuple[np.ndarray, float]:
    """The assignment of clusters to propellers with the least summed layout misfit, and this window's misfit.

    The warm-started clusters keep their identity from window to window: the evidence of every
    assignment adds up (far away front and rear differ by a pixel or so).
    """
    allres = layout_residuals(raw, ctx.layout)
    if state.perm_score is None or state.perm_score.shape != allres.shape:
        state.perm_score = np.zeros_like(allres)
        state.perm_windows = 0
    state.perm_score += allres
    state.perm_windows += 1
    best = int(np.argmin(state.perm_score))
    return permutations(ctx.n)[best], float(allres[best])


def order_symmetric(raw: np.ndarray, state: OrderState) -> np.ndarray:
    """Symmetric frames: keep each rotor's index by continuity with the previous window."""
    k = raw.shape[0]
    if state.prev is not None and state.prev.shape == raw.shape:
        S = np.repeat(np.eye(2)[None] * 25.0, k, axis=0)
        idx, _ = associate(raw, state.prev, S, 1e9)
        if np.all(idx >= 0):
            out = raw[idx]
            state.prev = out
            return out
    out = raw[order_by_angle(raw)]
    state.prev = out
    return out


__all__ = ["Thresholded", "Prediction", "Clustering", "Ordering", "LazySnapshot", "decay_stage", "segment_stage",
           "predict_stage", "cluster_stage", "order_stage", "MAX_SHAPE_RESIDUAL", "RADIUS_DISCS"]
