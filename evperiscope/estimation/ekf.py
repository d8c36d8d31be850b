"""The 12-state constant-velocity EKF on the propeller centroids.

State ``x = [px py pz roll pitch yaw vx vy vz wx wy wz]``: position of the body
in the camera frame (m), ZYX Euler angles of ``R_cam_body`` (rad), their rates
(constant velocity: ``p += v dt``, ``Theta += omega dt``). Measurement: the
rectified pixel ``(u, v)`` of each visible propeller centre,
``z_i = (fx X_i / Z_i + cx, fy Y_i / Z_i + cy)`` with ``q_i = R(Theta) b_i + p``
(the models and their analytic Jacobians: :mod:`evperiscope.estimation.measurement`).

Built on :class:`filterpy.kalman.ExtendedKalmanFilter`, which holds ``x`` and
``P`` and whose update is already the Joseph form
``P = (I - KH) P (I - KH)^T + K R K^T``. The default path runs the same
predict / update equations in one compiled (numba) kernel writing into the
filterpy object's arrays; ``compiled=False`` calls filterpy's own
``predict`` / ``update``.

Process noise follows the field values per 5 ms step and is scaled with the
measured dt.

Optional second measurement (:meth:`PoseEKF.update_gravity`): the UAV's own
gravity-aligned attitude (autopilot / VIO), as the gravity direction in the
body frame predicted by ``R_cam_body^T g_cam``
(:func:`~evperiscope.estimation.measurement.gravity_hx_jac`; see :mod:`evperiscope.estimation.attitude`).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numba import njit

from ..geometry import euler_zyx_from_rot, wrap_angle
from .measurement import (_gravity_h_jac, _hx_jac, _rim_hx_jac, _rot_and_derivs, disc_hx, disc_jacobian,
                          gravity_hx_jac, hx, jacobian, numeric_jacobian)

DT_NOMINAL_S = 0.005


@njit(cache=True, nogil=True)
def _predict(x, P, dt, q_pose, q_vel):
    """In place: x <- F x, P <- F P F^T + Q (constant velocity), angles wrapped."""
    for i in range(6):
        x[i] += dt * x[i + 6]
    # F = [[I, dt I], [0, I]]
    # P' = F P F^T : top-left += dt (P12 + P21) + dt^2 P22 ; off-diagonal += dt P22
    n = 12
    Pn = P.copy()
    for i in range(6):
        for j in range(n):
            Pn[i, j] = P[i, j] + dt * P[i + 6, j]
    Pm = Pn.copy()
    for i in range(n):
        for j in range(6):
            Pm[i, j] = Pn[i, j] + dt * Pn[i, j + 6]
    for i in range(n):
        for j in range(n):
            P[i, j] = Pm[i, j]
    for i in range(6):
        P[i, i] += q_pose
        P[i + 6, i + 6] += q_vel
    for i in range(3, 6):  # wrap_angle, in place
        x[i] = (x[i] + np.pi) % (2 * np.pi) - np.pi


@njit(cache=True, nogil=True)
def _update(x, P, y, H, r):
    """In place Joseph-form update with innovation y, Jacobian H and diagonal noise r."""
    m = y.shape[0]
    PHT = P @ H.T
    S = H @ PHT
    for i in range(m):
        S[i, i] += r[i]
    K = PHT @ np.linalg.inv(S)
    dx = K @ y
    for i in range(12):
        x[i] += dx[i]
    IKH = np.eye(12) - K @ H
    KRK = np.zeros((12, 12))
    for i in range(12):
        for j in range(12):
            s = 0.0
            for q in range(m):
                s += K[i, q] * r[q] * K[j, q]
            KRK[i, j] = s
    Pn = IKH @ P @ IKH.T + KRK
    for i in range(12):
        for j in range(12):
            P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])


@njit(cache=True, nogil=True)
def _predicted(x, P, B, sel, fx, fy, cx, cy, r, radius):
    """Predicted pixels (m, 2) and innovation covariances (m, 2, 2): gating and association need only
    a close covariance, so the hub Jacobian serves (one rim-offset evaluation instead of thirteen)."""
    h, H = _rim_hx_jac(x, B, sel, fx, fy, cx, cy, radius)
    m = sel.shape[0]
    HP = H @ P
    blocks = np.empty((m, 2, 2))
    for q in range(m):
        for a in range(2):
            for b in range(2):
                s = 0.0
                for j in range(12):
                    s += HP[2 * q + a, j] * H[2 * q + b, j]
                blocks[q, a, b] = s + (r if a == b else 0.0)
    return h.reshape(m, 2), blocks


@njit(cache=True, nogil=True)
def _full_update(x, P, B, sel, zf, fx, fy, cx, cy, r_px2, prior_var, radius):
    """Pixel update of rotors ``sel`` plus (prior_var > 0) the level prior rows, one Joseph update.

    ``radius`` > 0: the measurements are rim centres (:func:`_rim_hx_jac`), else hub centroids.
    """
    h, H = _rim_hx_jac(x, B, sel, fx, fy, cx, cy, radius)
    m = h.shape[0]
    extra = 2 if prior_var > 0 else 0
    Hf = np.zeros((m + extra, 12))
    y = np.zeros(m + extra)
    r = np.zeros(m + extra)
    for i in range(m):
        y[i] = zf[i] - h[i]
        r[i] = r_px2
        for j in range(12):
            Hf[i, j] = H[i, j]
    if extra:
        Hf[m, 3] = 1.0
        Hf[m + 1, 4] = 1.0
        y[m] = -x[3]
        y[m + 1] = -x[4]
        r[m] = prior_var
        r[m + 1] = prior_var
    _update(x, P, y, Hf, r)
    for i in range(3, 6):
        a = (x[i] + np.pi) % (2 * np.pi) - np.pi
        x[i] = a


@njit(cache=True, nogil=True)
def _gravity_update(x, P, z, g, var, a, gate):
    """In place: the attitude-input update (see :func:`gravity_hx_jac`); False when gated out."""
    h, H = _gravity_h_jac(x, g, a)
    y = np.empty(2)
    y[0] = z[0] - h[0]
    y[1] = z[1] - h[1]
    HP = H @ P
    s00 = var
    s01 = 0.0
    s11 = var
    for j in range(12):
        s00 += HP[0, j] * H[0, j]
        s01 += HP[0, j] * H[1, j]
        s11 += HP[1, j] * H[1, j]
    det = s00 * s11 - s01 * s01
    if not (det > 0.0):
        return False
    d2 = (s11 * y[0] * y[0] - 2.0 * s01 * y[0] * y[1] + s00 * y[1] * y[1]) / det
    if not np.isfinite(d2) or (gate > 0.0 and d2 > gate):
        return False
    r = np.full(2, var)
    _update(x, P, y, H, r)
    for i in range(3, 6):
        x[i] = (x[i] + np.pi) % (2 * np.pi) - np.pi
    return True


def state_from_T(T: np.ndarray) -> np.ndarray:
    x = np.zeros(12)
    x[:3] = T[:3, 3]
    x[3:6] = euler_zyx_from_rot(T[:3, :3])
    return x


@njit(cache=True, nogil=True)
def _T_from_x(x):
    R = _rot_and_derivs(x[3], x[4], x[5])[0]
    T = np.eye(4)
    for i in range(3):
        for j in range(3):
            T[i, j] = R[i, j]
        T[i, 3] = x[i]
    return T


def T_from_state(x: np.ndarray) -> np.ndarray:
    """``T_cam_body`` of a state (compiled; equals ``make_T(rot_from_euler_zyx(roll, pitch, yaw), p)``)."""
    return _T_from_x(np.ascontiguousarray(x, dtype=np.float64).ravel())


class PoseEKF:
    """The EKF around a filterpy ExtendedKalmanFilter (which holds x and P)."""

    def __init__(self, rotor_body: np.ndarray, K: np.ndarray, q_pose: float = 1e-3, q_vel: float = 1e-2,
                 r_px2: float = 5.0, p0_pose: float = 0.1, p0_vel: float = 1.0, compiled: bool = True,
                 numeric: bool = False) -> None:
        self.B = np.ascontiguousarray(rotor_body, dtype=np.float64)
        self.K = K
        self.q_pose, self.q_vel, self.r_px2 = float(q_pose), float(q_vel), float(r_px2)
        self.p0_pose, self.p0_vel = float(p0_pose), float(p0_vel)
        self.compiled = compiled
        self.disc_radius_m = 0.0
        """> 0: measurements are rim centres of discs of this radius (``measurement.disc_hx``), else hub centroids."""
        self.numeric = numeric  # baseline: numeric Jacobian through filterpy
        n = self.B.shape[0]
        self.kf = ExtendedKalmanFilter(dim_x=12, dim_z=2 * n)
        self._all = np.arange(n, dtype=np.intp)
        self.initialized = False
        self.t_us: int | None = None  # time of the state
        self.t_update_us: int | None = None  # time of the last measurement update

    # ------------------------------------------------------------ state
    @property
    def K(self) -> np.ndarray:
        """The rectified camera matrix (3, 3)."""
        return self._K

    @K.setter
    def K(self, K: np.ndarray) -> None:
        self._K = np.asarray(K, dtype=np.float64)
        # Python floats for the compiled kernels (numba types them faster than numpy scalars; same values)
        self._f = (float(self._K[0, 0]), float(self._K[1, 1]), float(self._K[0, 2]), float(self._K[1, 2]))

    @property
    def x(self) -> np.ndarray:
        return self.kf.x

    @property
    def P(self) -> np.ndarray:
        return self.kf.P

    def initialize(self, x0: np.ndarray, t_us: int) -> None:
        self.kf.x = np.array(x0, dtype=np.float64).ravel()
        self.kf.P = np.diag([self.p0_pose] * 6 + [self.p0_vel] * 6).astype(np.float64)
        self.initialized = True
        self.t_us = int(t_us)
        self.t_update_us = int(t_us)

    def reset(self) -> None:
        self.initialized = False
        self.t_us = None
        self.t_update_us = None

    def set_noise(self, q_pose: float, q_vel: float, r_px2: float) -> None:
        self.q_pose, self.q_vel, self.r_px2 = float(q_pose), float(q_vel), float(r_px2)

    # ------------------------------------------------------------ steps
    def predict(self, t_us: int) -> None:
        dt = max(0.0, (int(t_us) - int(self.t_us)) * 1e-6) if self.t_us is not None else 0.0
        self.t_us = int(t_us)
        if dt <= 0:
            return
        s = dt / DT_NOMINAL_S
        if self.compiled:
            _predict(self.kf.x, self.kf.P, dt, self.q_pose * s, self.q_vel * s)
        else:
            F = np.eye(12)
            F[:6, 6:] = np.eye(6) * dt
            self.kf.F = F
            self.kf.Q = np.diag([self.q_pose * s] * 6 + [self.q_vel * s] * 6)
            self.kf.predict()
            self.kf.x[3:6] = wrap_angle(self.kf.x[3:6])

    def predicted(self, sel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pixels (m, 2) and innovation covariances (m, 2, 2) of rotors ``sel``."""
        sel = self._all if sel is None else np.asarray(sel, dtype=np.intp)
        fx, fy, cx, cy = self._f
        return _predicted(self.kf.x, self.kf.P, self.B, sel, fx, fy, cx, cy, self.r_px2, self.disc_radius_m)

    def projections(self) -> np.ndarray:
        """Rectified pixels (n, 2) of every rotor under the current state."""
        fx, fy, cx, cy = self._f
        return _hx_jac(self.kf.x, self.B, self._all, fx, fy, cx, cy)[0].reshape(-1, 2)

    def update(self, z: np.ndarray, sel: np.ndarray, tilt_prior_rad: float = 0.0) -> None:
        """Update with the pixels ``z`` (m, 2) of rotors ``sel`` (m,).

        ``tilt_prior_rad`` > 0 adds the level-hover pseudo-measurement (roll = pitch = 0) in the
        same update.
        """
        sel = np.ascontiguousarray(sel, dtype=np.intp)
        zf = np.ascontiguousarray(z, dtype=np.float64).reshape(-1)
        if self.compiled and not self.numeric:
            pv = float(tilt_prior_rad) ** 2 if tilt_prior_rad > 0 else 0.0
            fx, fy, cx, cy = self._f
            _full_update(self.kf.x, self.kf.P, self.B, sel, zf, fx, fy, cx, cy, self.r_px2, pv, self.disc_radius_m)
            self.t_update_us = self.t_us
            return
        r = np.full(zf.shape[0], self.r_px2)
        rad = self.disc_radius_m
        if rad > 0:
            jac = lambda x: disc_jacobian(x, self.B, sel, self.K, rad)  # noqa: E731
            hfun = lambda x: disc_hx(x, self.B, sel, self.K, rad)  # noqa: E731
        else:
            jac = (lambda x: numeric_jacobian(x, self.B, sel, self.K)) if self.numeric else \
                (lambda x: jacobian(x, self.B, sel, self.K))
            hfun = lambda x: hx(x, self.B, sel, self.K)  # noqa: E731
        self.kf.update(zf, jac, hfun, R=np.diag(r))
        self.kf.x = np.asarray(self.kf.x, dtype=np.float64).ravel()
        self.kf.x[3:6] = wrap_angle(self.kf.x[3:6])
        self.t_update_us = self.t_us
        if tilt_prior_rad > 0:
            self.update_level_prior(tilt_prior_rad)

    def update_level_prior(self, sigma_rad: float) -> None:
        """Pseudo-measurement roll = pitch = 0 with std ``sigma_rad`` (a hovering multirotor is near level)."""
        if sigma_rad <= 0:
            return
        H = np.zeros((2, 12))
        H[0, 3] = 1.0
        H[1, 4] = 1.0
        y = -self.kf.x[3:5].copy()
        _update(self.kf.x, self.kf.P, y, H, np.full(2, float(sigma_rad) ** 2))

    def update_gravity(self, g_body: np.ndarray, g_cam: np.ndarray, sigma_rad: float, age_s: float = 0.0,
                       gate_chi2: float = 0.0) -> bool:
        """Attitude input: gravity measured in the body frame (the UAV's own roll/pitch), yaw-free.

        ``g_body``: unit gravity direction in the UAV body frame (``R_world_body^T (0, 0, -1)``) from
        the autopilot or VIO; ``g_cam``: gravity in the camera frame (the UGV's tilt); ``sigma_rad``:
        std per component (about the tilt's std); ``age_s``: how much older the sample is than the
        state (see ``measurement.gravity_hx_jac``). ``gate_chi2`` > 0 rejects an innovation beyond that
        Mahalanobis distance (2 dof). Returns whether the update was applied. Does not count as a
        measurement for coasting (``t_update_us`` is the pixels').
        """
        g = np.asarray(g_body, dtype=np.float64).ravel()
        n = float(np.linalg.norm(g))
        if not (np.isfinite(n) and n > 0 and sigma_rad > 0):
            return False
        z = g[:2] / n
        if self.compiled:
            return bool(_gravity_update(self.kf.x, self.kf.P, z, np.asarray(g_cam, dtype=np.float64).ravel(),
                                        float(sigma_rad) ** 2, float(age_s), float(gate_chi2)))
        h, H = gravity_hx_jac(self.kf.x, g_cam, age_s)
        y = z - h
        r = np.full(2, float(sigma_rad) ** 2)
        S = H @ self.kf.P @ H.T + np.diag(r)
        d2 = float(y @ np.linalg.solve(S, y))
        if not np.isfinite(d2) or (gate_chi2 > 0 and d2 > gate_chi2):
            return False
        self.kf.update(z, lambda x: gravity_hx_jac(x, g_cam, age_s)[1],
                       lambda x: gravity_hx_jac(x, g_cam, age_s)[0], R=np.diag(r))
        self.kf.x = np.asarray(self.kf.x, dtype=np.float64).ravel()
        self.kf.x[3:6] = wrap_angle(self.kf.x[3:6])
        return True

    def update_position(self, p: np.ndarray, var_m2: np.ndarray) -> None:
        """Linear update of the position alone (position-only mode)."""
        H = np.zeros((3, 12))
        H[:, :3] = np.eye(3)
        y = np.asarray(p, dtype=np.float64) - self.kf.x[:3]
        _update(self.kf.x, self.kf.P, y, H, np.asarray(var_m2, dtype=np.float64))
        self.t_update_us = self.t_us

    def T_cam_body(self) -> np.ndarray:
        return T_from_state(self.kf.x)


__all__ = ["PoseEKF", "state_from_T", "T_from_state", "DT_NOMINAL_S"]
