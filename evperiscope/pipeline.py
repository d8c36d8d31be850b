"""Events to pose, one window at a time: the :class:`Pipeline` and its :class:`WindowResult`.

Stages (each a function in ``perception`` / ``estimation`` over arrays and the
frozen config; the cross-window state lives in explicit objects held here):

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

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import CameraModel
from .config import Config
from .errors import CalibrationError, ConfigError
from .estimation.attitude import camera_gravity, pick_sample
from .estimation.ekf import PoseEKF, state_from_T
from .estimation.ordering import associate, layout_residuals, order_by_angle, order_by_geometry, permutations
from .estimation.pnp import first_pose, position_from_spacing, rims_match_pose
from .events import Window
from .geometry import transform_points
from .perception.cluster import kmeans
from .perception.decay import DecaySnapshot, fused_lookup, undistort_lookup
from .perception.fastdecay import FastDecay
from .perception.rim import decay_view, rim_circles
from .perception.segment import PEAK_FRACTION, Segmentation, clean_roi, roi_margin
from .perception.tracker import TrackerState, update_tracker

TRACK_STATES = ("searching", "acquiring", "tracking", "coasting", "lost")
COVER_FRACTION = 0.8
"""Before tracking, the clusters must hold this share of the foreground pixels (else k-means++ again)."""
BLOB_SIZE_RANGE = (0.3, 3.0)
"""First pose: the blobs' radius over the propellers' radius projected at the PnP range must lie here."""
ORDER_WINDOWS = 10
"""Windows of layout evidence summed before the first pose fixes which centroid is which propeller."""
PARTIAL_FRACTION = 0.5
"""While tracking, a propeller whose cluster has fewer than this share of its usual pixels is not used."""
COUNT_EMA_RATE = 0.05
"""Rate of the running mean of each propeller's pixel count."""
COAST_VELOCITY_DECAY_S = 0.1
"""While coasting (no measurement), the EKF velocities decay with this time constant."""
RADIUS_DISCS = 1.5
"""While tracking, the outlier radius shrinks to this many predicted disc radii (+3 px) when that is smaller."""
MAX_SHAPE_RESIDUAL = 0.08
"""Before tracking, the centroids must fit the frame layout this well (normalized similarity misfit)."""
ATTITUDE_FORCE_AFTER = 5
"""Attitude samples rejected by the gate in a row before the next one is fused ungated (the filter drifted)."""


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
    _snapshot: "DecaySnapshot | _LazySnapshot | None" = field(default=None, repr=False)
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


class _LazySnapshot:
    """The decay image of the current window, built only if someone asks before the next window."""

    def __init__(self, state: FastDecay) -> None:
        self.state = state
        self.k = state.k

    def image(self) -> np.ndarray:
        if self.state.k != self.k:
            raise RuntimeError("this window's decay image is gone (the pipeline moved on); read result.decay "
                               "before the next step, or build the Pipeline with keep_images=True")
        return self.state.snapshot().image()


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
        self._fx = float(self.K[0, 0])  # per-window glue: Python floats, the same values
        self._aspect = float(self.K[0, 0] / self.K[1, 1])
        self._table = undistort_lookup(self.camera) if self.camera.is_distorted else None
        self._lookup = fused_lookup(self._table) if self._table is not None else None
        self.decay_state = FastDecay(self.camera.width, self.camera.height)
        self._rng = np.random.default_rng(0)
        self._configure(self.config)
        self.reset()

    # ------------------------------------------------------------ config
    def _configure(self, cfg: Config) -> None:
        g = cfg.geometry
        self.n = int(g.n_rotors)
        self.B = g.rotor_positions_body
        self.layout = self.B[:, :2]
        self.mode = "full"
        if self.detect_only or self.n <= 2:
            self.mode = "detect"
        elif cfg.estimation.position_only or self.n != 4 or not g.asymmetric:
            self.mode = "position"
        e = cfg.estimation
        self.ekf = getattr(self, "ekf", None)
        if self.ekf is None or self.ekf.B.shape != self.B.shape or not np.allclose(self.ekf.B, self.B):
            self.ekf = PoseEKF(self.B, self.K, e.q_pose, e.q_vel, e.r_px2, e.p0_pose, e.p0_vel,
                               compiled=self.compiled_ekf)
        else:
            self.ekf.set_noise(e.q_pose, e.q_vel, e.r_px2)
            self.ekf.p0_pose, self.ekf.p0_vel = e.p0_pose, e.p0_vel
        self.ekf.disc_radius_m = float(g.prop_radius_m) if cfg.perception.rim_fit else 0.0
        self._g_cam = camera_gravity(e.camera_roll_deg, e.camera_pitch_deg)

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
        if old.geometry != cfg.geometry:
            self._configure(cfg)
            self.tracker.reset()
            self.ekf.reset()
            self._order_prev = None
        else:
            self._configure(cfg)
        return changed

    def reset(self) -> None:
        """Forget every cross-window state (after a seek)."""
        self.decay_state.reset()
        self.tracker = TrackerState(self.config.perception.stable_windows)
        self.ekf.reset()
        self._order_prev: np.ndarray | None = None
        self._index = 0
        self._was_tracking = False
        self._bad_updates = 0
        self._pnp_fail = 0
        self._count_ema: np.ndarray | None = None
        self._perm_score: np.ndarray | None = None
        self._perm_windows = 0
        self._att_t_us: int | None = None
        self._att_rejected = 0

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
        cfg = self.config
        pc, ec = cfg.perception, cfg.estimation
        notes: list[str] = []
        tm: dict[str, float] = {}
        clock = time.perf_counter
        t_start = clock()

        # 1. decay image (rectified pixels)
        ev = window.events
        mean, std, vmax, thr, n_above, x0, y0, roi = self.decay_state.window(
            ev, window.t0_us, window.t1_us, pc.tau_ms, self._lookup if pc.undistort else None,
            pc.nonzero_floor, pc.threshold_k, PEAK_FRACTION, roi_margin(pc.open_kernel_px, pc.dilate_kernel_px))
        snap = self.decay_state.snapshot() if self.keep_images else _LazySnapshot(self.decay_state)
        t1 = clock()
        tm["decay"] = (t1 - t_start) * 1e3

        # 2. segment (threshold done above, inside the same compiled pass)
        seg = clean_roi(roi, x0, y0, thr, n_above, self.camera.width, self.camera.height,
                        pc.open_kernel_px, pc.dilate_kernel_px)
        t2 = clock()
        tm["segment"] = (t2 - t1) * 1e3

        # 3. cluster, warm-started (from the EKF prediction when tracking)
        k = self.n
        ekf = self.ekf
        tracking = self.mode != "detect" and ekf.initialized
        pred = S_pred = None
        if tracking:
            ekf.predict(window.t1_us)
            if self.mode == "full":
                pred, S_pred = ekf.predicted()
        init = self.tracker.centroids
        if init is not None and init.shape[0] != k:
            init = None
        if pred is not None and np.isfinite(pred).all():
            init = pred  # tracking: warm start from the predicted propellers (cluster i ~ propeller i)
        n_fg = int(seg.points.shape[0])
        radius = pc.outlier_radius_px
        if tracking and ekf.x[2] > 0.05:
            # far away the discs are a few pixels wide: a 50 px radius lets background pixels in,
            # and their Voronoi cells open outward, pulling every centroid away from the others
            r_disc = self._fx * cfg.geometry.prop_radius_m / float(ekf.x[2])
            radius = min(radius, RADIUS_DISCS * r_disc + 3.0)
        seeded = init is None and n_fg >= pc.min_mask_pixels
        if init is None:
            self._perm_score = None  # new cluster identities: start the layout evidence again
            self._perm_windows = 0
        if seeded:
            init = self._seed_from_blobs(seg, k, pc.min_mask_pixels)
        if n_fg >= pc.min_mask_pixels:
            cl = kmeans(seg.points, k, init, radius, pc.kmeans_max_iter, self._rng)
            cent, counts = cl.centroids, cl.counts
        else:
            cent = np.full((k, 2), np.nan) if init is None else init.copy()
            counts = np.zeros(k, dtype=np.int64)
        cold_bad = False
        if seeded and init is None and int(counts.sum()) < COVER_FRACTION * n_fg:
            # not tracking yet: the clusters must explain the foreground, else a warm start
            # stuck in a wrong minimum (pixels beyond the outlier radius) would look stable
            cold_bad = True
            counts = np.zeros(k, dtype=np.int64)
        valid = update_tracker(self.tracker, cent, counts, n_fg, pc.stable_windows, pc.stable_tolerance,
                               pc.lost_windows, pc.min_mask_pixels)
        if cold_bad:
            self.tracker.centroids = None  # k-means++ again next window
        raw = cent.copy()
        raw[counts == 0] = np.nan
        t3 = clock()
        tm["cluster"] = (t3 - t2) * 1e3

        # 4. order
        perm_first = None
        ordered = np.full((k, 2), np.nan)
        use = np.zeros(k, dtype=bool)
        if valid or np.any(counts > 0):
            if pred is not None:
                idx, _chi = associate(raw, pred, S_pred, ec.gate_chi2)
                ema = self._count_ema
                # (Python lists: a handful of elements, numpy scalar indexing would cost more than the work)
                idx_l = idx.tolist()
                cnt_l = counts.tolist()
                ema_l = ema.tolist() if ema is not None else None
                n_used = 0
                for i in range(k):
                    j = idx_l[i]
                    if j >= 0:
                        ordered[i] = raw[j]
                        c = float(cnt_l[j])
                        if ema_l is not None and c < PARTIAL_FRACTION * ema_l[i]:
                            # far fewer pixels than this propeller usually has: partly hidden, its
                            # centroid is pulled toward the visible part; do not use it
                            continue
                        use[i] = True
                        n_used += 1
                        if ema_l is not None:
                            ema[i] = ema_l[i] + COUNT_EMA_RATE * (c - ema_l[i])
                if n_used < k:
                    notes.append("propeller(s) %s not used" % ",".join(str(i) for i in range(k) if not use[i]))
            elif valid and self.mode == "full":
                allres = layout_residuals(raw, self.layout)
                # the warm-started clusters keep their identity from window to window: add up the
                # evidence of every assignment (far away front and rear differ by a pixel or so)
                if self._perm_score is None or self._perm_score.shape != allres.shape:
                    self._perm_score = np.zeros_like(allres)
                    self._perm_windows = 0
                self._perm_score += allres
                self._perm_windows += 1
                perms = permutations(k)
                best = int(np.argmin(self._perm_score))
                perm = perms[best]
                res = float(allres[best])
                ordered = raw[perm]
                perm_first = perm
                use[:] = True
                if res > MAX_SHAPE_RESIDUAL:
                    notes.append(f"centroids do not fit the frame layout (misfit {res:.2f})")
                    use[:] = False
                    valid = False
                    self._reseed()
            elif valid:
                ordered = self._order_symmetric(raw)
                use[:] = True
        t4 = clock()
        tm["order"] = (t4 - t3) * 1e3

        # 5. estimate
        T = None
        pose_valid = False
        attitude_used = False
        if self.mode == "detect":
            pass
        elif not ekf.initialized:
            if self.tracker.stable and valid and (self.mode != "full" or self._perm_windows >= ORDER_WINDOWS):
                if self.mode == "full":
                    pts0 = ordered
                    rc = None
                    if pc.rim_fit and np.all(np.isfinite(ordered)):
                        # close by, the body hides much of each disc: the rim centres are far nearer the hubs
                        d = np.linalg.norm(ordered[:, None] - ordered[None], axis=2)
                        gate = 0.75 * float(np.min(d[np.triu_indices(k, 1)]))
                        rc = rim_circles(seg.points, seg.roi, seg.x0, seg.y0, ordered, gate, pc.rim_tolerance_px,
                                         pc.rim_tolerance_frac, aspect=self.K[0, 0] / self.K[1, 1],
                                         decay=decay_view(self.decay_state, seg.threshold))
                        pts0 = np.where(np.isfinite(rc.centers), rc.centers, ordered)
                    T0, why = first_pose(pts0, self.B, self.K, ec.max_tilt_deg, ec.min_altitude_m,
                                         ec.max_altitude_m)
                    notes.append(why)
                    if T0 is not None and rc is not None:
                        rims_ok, why_r = rims_match_pose(T0, rc.radii, self.B, self.K, cfg.geometry.prop_radius_m,
                                                         image_size=(self.camera.width, self.camera.height))
                        if not rims_ok:
                            notes.append(why_r)
                            T0 = None
                    if T0 is not None and perm_first is not None:
                        # the blobs must be as large as propellers at that range (a person, a tree or a
                        # flickering lamp makes four blobs too, rarely of the right size)
                        r_exp = self.K[0, 0] * cfg.geometry.prop_radius_m / max(float(T0[2, 3]), 1e-3)
                        r_got = float(np.sqrt(np.median(counts[perm_first]) / np.pi))
                        ratio = r_got / max(r_exp, 1e-6)
                        if not (BLOB_SIZE_RANGE[0] <= ratio <= BLOB_SIZE_RANGE[1]):
                            notes.append(f"blobs are {ratio:.1f}x the size of propellers at {T0[2, 3]:.2f} m: "
                                         "not a quadrotor")
                            T0 = None
                    if T0 is not None:
                        ekf.initialize(state_from_T(T0), window.t1_us)
                        self._count_ema = np.array([float(counts[j]) for j in perm_first], dtype=np.float64) \
                            if perm_first is not None else None
                    else:
                        self._pnp_fail += 1
                        if self._pnp_fail >= 3:
                            self._reseed()
                else:
                    p = position_from_spacing(ordered, self.B, self.K)
                    if p is not None and ec.min_altitude_m <= p[2] <= ec.max_altitude_m:
                        x0 = np.zeros(12)
                        x0[:3] = p
                        ekf.initialize(x0, window.t1_us)
                        notes.append("first position from rotor spacing")
        else:
            if self.mode == "full":
                att = None
                if attitude is not None and ec.attitude_sigma_deg > 0:
                    att = pick_sample(attitude, window.t1_us, int(round(ec.attitude_max_age_s * 1e6)))
                m = int(use.sum())
                if m >= ec.min_propellers:
                    sel = np.flatnonzero(use)
                    # the prior's information is spread over a second, not given in full every window
                    prior = math.radians(ec.tilt_prior_deg) * math.sqrt(1e6 / max(window.duration_us, 1))
                    if ec.tilt_prior_range_m > 0:
                        prior *= min(1.0, (ec.tilt_prior_range_m / max(float(ekf.x[2]), 0.05)) ** 2)
                    if att is not None:
                        prior = 0.0  # the UAV's own attitude replaces the level prior
                    meas = ordered
                    if pc.rim_fit:
                        meas, sel = self._rim_measurements(seg, ordered, sel, radius)
                        if sel.size < ec.min_propellers:  # rim fits failed: fall back to the centroids
                            meas, sel = ordered, np.flatnonzero(use)
                            ekf.disc_radius_m = 0.0
                    ekf.update(meas[sel], sel, prior)
                    ekf.disc_radius_m = float(cfg.geometry.prop_radius_m) if pc.rim_fit else 0.0
                    self._bad_updates = 0
                    if m < k:
                        notes.append(f"update from {m} propellers")
                elif valid and self.tracker.stable:
                    self._bad_updates += 1
                if att is not None and att.t_us != self._att_t_us:
                    attitude_used = self._attitude_update(att, notes)
            elif valid:
                p = position_from_spacing(ordered, self.B, self.K)
                if p is not None:
                    f = 0.5 * (self.K[0, 0] + self.K[1, 1])
                    sxy = p[2] * math.sqrt(ec.r_px2 / k) / f
                    var = np.array([sxy ** 2, sxy ** 2, (sxy * 4.0) ** 2])
                    ekf.update_position(p, var)
            x = ekf.x
            age_s = (window.t1_us - ekf.t_update_us) * 1e-6
            if age_s > 0:
                # coasting: let the velocities fade instead of extrapolating them for max_predict_s
                x[6:] *= math.exp(-window.duration_us * 1e-6 / COAST_VELOCITY_DECAY_S)
            x2, x3, x4 = x[2:5].tolist()
            sane = bool(np.isfinite(x).all() and 0.02 < x2 < 100.0 and abs(x3) < 1.3 and abs(x4) < 1.3)
            if not sane or age_s > ec.max_predict_s or self._bad_updates > 2 * pc.stable_windows:
                why = "EKF state implausible" if not sane else (
                    "no measurement for %.2f s" % age_s if age_s > ec.max_predict_s else "measurements keep failing the gate")
                notes.append(f"track lost: {why}")
                ekf.reset()
                self._bad_updates = 0
                if self.tracker.misses > 0:
                    self.tracker.centroids = None
            else:
                pose_valid = True
                T = ekf.T_cam_body()
        t5 = clock()
        tm["estimate"] = (t5 - t4) * 1e3

        # track state
        if self.mode == "detect":
            if self.tracker.stable:
                ts = "tracking"
            elif valid:
                ts = "acquiring"
            else:
                ts = "lost" if self.tracker.lost else "searching"
        elif pose_valid:
            updated = ekf.t_update_us == window.t1_us
            ts = "tracking" if updated else "coasting"
        elif valid:
            ts = "acquiring"
        else:
            ts = "lost" if (self._was_tracking or self.tracker.lost) else "searching"
        if ts in ("tracking", "coasting"):
            self._was_tracking = True
        elif ts in ("acquiring",):
            self._was_tracking = False

        reproj = None
        state = cov = None
        if T is not None:
            state = ekf.x.copy()
            cov = ekf.P.copy()
            if self.mode == "position":
                T = T.copy()
                T[:3, :3] = np.eye(3)
                state[3:6] = 0.0
                state[9:] = 0.0
            reproj = ekf.projections()
            if self.mode == "position":
                reproj = self.camera.project_rectified(transform_points(T, self.B))
        tm["total"] = (clock() - t_start) * 1e3
        res = WindowResult(
            index=window.index, t0_us=window.t0_us, t1_us=window.t1_us, n_events=len(window),
            raw_centroids=raw, ordered_centroids=ordered, reprojected=reproj, T_cam_body=T, state=state,
            cov=cov, track_state=ts, pose_valid=pose_valid, stable=self.tracker.stable, timings_ms=tm,
            notes=notes, threshold=seg.threshold, n_foreground=n_fg, position_only=self.mode == "position",
            attitude_used=attitude_used, _snapshot=snap, _segmentation=seg)
        self._index += 1
        return res

    def _attitude_update(self, att, notes: list[str]) -> bool:
        """Fuse one attitude sample (once); gated like the pixels, forced after 5 rejections in a row."""
        ec = self.config.estimation
        self._att_t_us = att.t_us
        g_cam = att.gravity_cam if att.gravity_cam is not None else self._g_cam
        age_s = (int(self.ekf.t_us) - int(att.t_us)) * 1e-6
        gate = ec.gate_chi2 if self._att_rejected < ATTITUDE_FORCE_AFTER else 0.0
        ok = self.ekf.update_gravity(att.gravity_body, g_cam, math.radians(ec.attitude_sigma_deg), age_s, gate)
        if ok:
            self._att_rejected = 0
        else:
            self._att_rejected += 1
            notes.append("attitude input rejected by the gate")
        return ok

    def _seed_from_blobs(self, seg: Segmentation, k: int, min_px: int) -> np.ndarray | None:
        """Cold start: the k largest connected blobs when they look like the frame (else None: k-means++).

        With another UAV in view (smaller, farther discs) or reflections, k-means++ over all the
        foreground merges blobs; the largest blobs are the nearest propellers.
        """
        import cv2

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
        if self.mode == "full":
            _perm, res = order_by_geometry(c, self.layout)
            if res > MAX_SHAPE_RESIDUAL:
                return None
        return np.ascontiguousarray(c, dtype=np.float64)

    def _rim_measurements(self, seg: Segmentation, ordered: np.ndarray, sel: np.ndarray, radius: float
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Rim-circle centres of the propellers ``sel`` (those whose fit failed are dropped)."""
        pc = self.config.perception
        r_gate = radius
        z = float(self.ekf.x[2])
        if z > 0.05:
            r_gate = max(radius, RADIUS_DISCS * self._fx * self.config.geometry.prop_radius_m / z + 3.0)
        rc = rim_circles(seg.points, seg.roi, seg.x0, seg.y0, ordered, r_gate, pc.rim_tolerance_px,
                         pc.rim_tolerance_frac, aspect=self._aspect,
                         decay=decay_view(self.decay_state, seg.threshold))
        ok = np.isfinite(rc.centers[sel, 0])
        return rc.centers, sel[ok]

    def _reseed(self) -> None:
        """Drop the warm start: k-means++ on the next window."""
        self._perm_score = None
        self._perm_windows = 0
        self.tracker.centroids = None
        self.tracker.history.clear()
        self.tracker.stable = False
        self._pnp_fail = 0

    def _order_symmetric(self, raw: np.ndarray) -> np.ndarray:
        """Symmetric frames: keep each rotor's index by continuity with the previous window."""
        k = raw.shape[0]
        if self._order_prev is not None and self._order_prev.shape == raw.shape:
            S = np.repeat(np.eye(2)[None] * 25.0, k, axis=0)
            idx, _ = associate(raw, self._order_prev, S, 1e9)
            if np.all(idx >= 0):
                out = raw[idx]
                self._order_prev = out
                return out
        out = raw[order_by_angle(raw)]
        self._order_prev = out
        return out


__all__ = ["Pipeline", "WindowResult", "TRACK_STATES", "check_inputs"]
