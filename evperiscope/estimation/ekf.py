"""The 12-state constant-velocity EKF on the propeller centroids.

State ``x = [px py pz roll pitch yaw vx vy vz wx wy wz]``: position of the body
in the camera frame (m), ZYX Euler angles of ``R_cam_body`` (rad), their rates
(constant velocity: ``p += v dt``, ``Theta += omega dt``). Measurement: the
rectified pixel ``(u, v)`` of each visible propeller centre,
``z_i = (fx X_i / Z_i + cx, fy Y_i / Z_i + cy)`` with ``q_i = R(Theta) b_i + p``.

Built on :class:`filterpy.kalman.ExtendedKalmanFilter`, which holds ``x`` and
``P`` and whose update is already the Joseph form
``P = (I - KH) P (I - KH)^T + K R K^T``. The Jacobian is analytic. The default
path runs the same predict / update equations in one compiled (numba) kernel
writing into the filterpy object's arrays (measured about 10x faster than
filterpy's Python update); ``compiled=False`` calls filterpy's own
``predict`` / ``update``.

Process noise follows the field values per 5 ms step and is scaled with the
measured dt.

Optional second measurement (:meth:`PoseEKF.update_gravity`): the UAV's own
gravity-aligned attitude (autopilot / VIO), as the gravity direction in the
body frame predicted by ``R_cam_body^T g_cam`` (:func:`gravity_hx_jac`; see
:mod:`evperiscope.estimation.attitude`).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numba import njit

from ..geometry import euler_zyx_from_rot, wrap_angle

DT_NOMINAL_S = 0.005


@njit(cache=True, nogil=True)
def _rot_and_derivs(roll, pitch, yaw):
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    # (nested-list np.array literals cost ~1.5 us each in numba: fill zero arrays instead)
    Rx = np.zeros((3, 3))
    Rx[0, 0], Rx[1, 1], Rx[1, 2], Rx[2, 1], Rx[2, 2] = 1.0, cr, -sr, sr, cr
    Ry = np.zeros((3, 3))
    Ry[0, 0], Ry[0, 2], Ry[1, 1], Ry[2, 0], Ry[2, 2] = cp, sp, 1.0, -sp, cp
    Rz = np.zeros((3, 3))
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1], Rz[2, 2] = cy, -sy, sy, cy, 1.0
    dRx = np.zeros((3, 3))
    dRx[1, 1], dRx[1, 2], dRx[2, 1], dRx[2, 2] = -sr, -cr, cr, -sr
    dRy = np.zeros((3, 3))
    dRy[0, 0], dRy[0, 2], dRy[2, 0], dRy[2, 2] = -sp, cp, -cp, -sp
    dRz = np.zeros((3, 3))
    dRz[0, 0], dRz[0, 1], dRz[1, 0], dRz[1, 1] = -sy, -cy, cy, -sy
    RzRy = _mm3(Rz, Ry)
    R = _mm3(RzRy, Rx)
    d_roll = _mm3(RzRy, dRx)
    d_pitch = _mm3(_mm3(Rz, dRy), Rx)
    d_yaw = _mm3(_mm3(dRz, Ry), Rx)
    return R, d_roll, d_pitch, d_yaw


@njit(cache=True, nogil=True)
def _mm3(A, B):
    """3x3 product in plain loops (numba's ``@`` calls BLAS: ~1 us of overhead per 3x3 product)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@njit(cache=True, nogil=True)
def _inv3(M):
    """(det, inverse) of a 3x3 matrix by cofactors (inverse undefined when det == 0)."""
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    Mi = np.empty((3, 3))
    if det == 0.0:
        return det, Mi
    idet = 1.0 / det
    Mi[0, 0] = c00 * idet
    Mi[1, 0] = c01 * idet
    Mi[2, 0] = c02 * idet
    Mi[0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) * idet
    Mi[1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) * idet
    Mi[2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) * idet
    Mi[0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) * idet
    Mi[1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) * idet
    Mi[2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) * idet
    return det, Mi


@njit(cache=True, nogil=True)
def _hx_jac(x, B, sel, fx, fy, cx, cy):
    """Predicted pixels (2m,) and analytic Jacobian (2m, 12) of the selected rotors."""
    m = sel.shape[0]
    h = np.zeros(2 * m)
    H = np.zeros((2 * m, 12))
    R, dr, dp, dy = _rot_and_derivs(x[3], x[4], x[5])
    for q in range(m):
        b = B[sel[q]]
        X = R[0, 0] * b[0] + R[0, 1] * b[1] + R[0, 2] * b[2] + x[0]
        Y = R[1, 0] * b[0] + R[1, 1] * b[1] + R[1, 2] * b[2] + x[1]
        Z = R[2, 0] * b[0] + R[2, 1] * b[1] + R[2, 2] * b[2] + x[2]
        if Z < 1e-6:
            Z = 1e-6
        iz = 1.0 / Z
        h[2 * q] = fx * X * iz + cx
        h[2 * q + 1] = fy * Y * iz + cy
        # d(u, v)/d(X, Y, Z)
        a00 = fx * iz
        a02 = -fx * X * iz * iz
        a11 = fy * iz
        a12 = -fy * Y * iz * iz
        H[2 * q, 0] = a00
        H[2 * q, 2] = a02
        H[2 * q + 1, 1] = a11
        H[2 * q + 1, 2] = a12
        for j in range(3):
            if j == 0:
                D = dr
            elif j == 1:
                D = dp
            else:
                D = dy
            gX = D[0, 0] * b[0] + D[0, 1] * b[1] + D[0, 2] * b[2]
            gY = D[1, 0] * b[0] + D[1, 1] * b[1] + D[1, 2] * b[2]
            gZ = D[2, 0] * b[0] + D[2, 1] * b[1] + D[2, 2] * b[2]
            H[2 * q, 3 + j] = a00 * gX + a02 * gZ
            H[2 * q + 1, 3 + j] = a11 * gY + a12 * gZ
    return h, H


@njit(cache=True, nogil=True)
def _ellipse_offsets(x, B, sel, radius, fx, fy, cx, cy):
    """Image centre of each selected disc's rim minus the projection of its hub (m, 2) px.

    A circle of radius ``radius`` in the body's xy plane around hub ``b`` projects to an ellipse
    (conic ``M^-T diag(1, 1, -r^2) M^-1`` with ``M = [e_x e_y c]``, normalized coordinates); its
    centre is not the hub's image when the disc is tilted (about ``f r^2 sin(tilt) / Z^2``: 0.7 px
    at 0.5 m for 3.5 deg), which is what a fit to the rim measures.
    """
    m = sel.shape[0]
    out = np.zeros((m, 2))
    R, _dr, _dp, _dy = _rot_and_derivs(x[3], x[4], x[5])
    r2 = radius * radius
    for q in range(m):
        b = B[sel[q]]
        C0 = R[0, 0] * b[0] + R[0, 1] * b[1] + R[0, 2] * b[2] + x[0]
        C1 = R[1, 0] * b[0] + R[1, 1] * b[1] + R[1, 2] * b[2] + x[1]
        C2 = R[2, 0] * b[0] + R[2, 1] * b[1] + R[2, 2] * b[2] + x[2]
        if C2 < 1e-6:
            continue
        M = np.empty((3, 3))
        M[0, 0], M[1, 0], M[2, 0] = R[0, 0], R[1, 0], R[2, 0]
        M[0, 1], M[1, 1], M[2, 1] = R[0, 1], R[1, 1], R[2, 1]
        M[0, 2], M[1, 2], M[2, 2] = C0, C1, C2
        det, Mi = _inv3(M)
        if not (abs(det) > 1e-12):
            continue
        # Q' = Mi^T diag(1, 1, -r^2) Mi
        Qp = np.zeros((3, 3))
        for i in range(3):
            for j in range(3):
                Qp[i, j] = Mi[0, i] * Mi[0, j] + Mi[1, i] * Mi[1, j] - r2 * Mi[2, i] * Mi[2, j]
        a, bb, d = Qp[0, 0], Qp[0, 1], Qp[1, 1]
        dd = a * d - bb * bb
        if not (abs(dd) > 1e-18):
            continue
        ex = -(d * Qp[0, 2] - bb * Qp[1, 2]) / dd
        ey = -(-bb * Qp[0, 2] + a * Qp[1, 2]) / dd
        out[q, 0] = fx * (ex - C0 / C2)
        out[q, 1] = fy * (ey - C1 / C2)
    return out


@njit(cache=True, nogil=True)
def _disc_hx_jac(x, B, sel, fx, fy, cx, cy, radius):
    """:func:`_hx_jac` of the rim centres (radius > 0): hub model plus the ellipse offset.

    The offset is small and smooth; its Jacobian (pose block) is a central difference on top of the
    analytic hub Jacobian.
    """
    h, H = _hx_jac(x, B, sel, fx, fy, cx, cy)
    if radius <= 0:
        return h, H
    m = sel.shape[0]
    off = _ellipse_offsets(x, B, sel, radius, fx, fy, cx, cy)
    for q in range(m):
        h[2 * q] += off[q, 0]
        h[2 * q + 1] += off[q, 1]
    xp = x.copy()
    for j in range(6):
        e = 1e-5 if j < 3 else 1e-5
        xp[j] = x[j] + e
        op = _ellipse_offsets(xp, B, sel, radius, fx, fy, cx, cy)
        xp[j] = x[j] - e
        om = _ellipse_offsets(xp, B, sel, radius, fx, fy, cx, cy)
        xp[j] = x[j]
        for q in range(m):
            H[2 * q, j] += (op[q, 0] - om[q, 0]) / (2 * e)
            H[2 * q + 1, j] += (op[q, 1] - om[q, 1]) / (2 * e)
    return h, H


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
    # Gating and association only need the predicted pixels and a close covariance: the rim
    # offset moves h but its Jacobian is a small correction, so the hub Jacobian is used here
    # (one offset evaluation instead of thirteen); the update keeps the full Jacobian.
    h, H = _hx_jac(x, B, sel, fx, fy, cx, cy)
    if radius > 0:
        off = _ellipse_offsets(x, B, sel, radius, fx, fy, cx, cy)
        for q in range(sel.shape[0]):
            h[2 * q] += off[q, 0]
            h[2 * q + 1] += off[q, 1]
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

    ``radius`` > 0: the measurements are rim centres (:func:`_disc_hx_jac`), else hub centroids.
    """
    h, H = _hx_jac(x, B, sel, fx, fy, cx, cy)
    if radius > 0:
        off = _ellipse_offsets(x, B, sel, radius, fx, fy, cx, cy)
        for q in range(sel.shape[0]):
            h[2 * q] += off[q, 0]
            h[2 * q + 1] += off[q, 1]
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


def hx(x: np.ndarray, B: np.ndarray, sel: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Predicted rectified pixels (2m,) of rotors ``sel``."""
    return _hx_jac(np.asarray(x, dtype=np.float64).ravel(), B, sel, K[0, 0], K[1, 1], K[0, 2], K[1, 2])[0]


def jacobian(x: np.ndarray, B: np.ndarray, sel: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Analytic d hx / d x (2m, 12)."""
    return _hx_jac(np.asarray(x, dtype=np.float64).ravel(), B, sel, K[0, 0], K[1, 1], K[0, 2], K[1, 2])[1]


def disc_hx(x: np.ndarray, B: np.ndarray, sel: np.ndarray, K: np.ndarray, radius_m: float) -> np.ndarray:
    """Predicted rim centres (2m,): the image centre of each disc's projected rim (ellipse), rectified px."""
    return _disc_hx_jac(np.asarray(x, dtype=np.float64).ravel(), B, sel, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                        float(radius_m))[0]


def disc_jacobian(x: np.ndarray, B: np.ndarray, sel: np.ndarray, K: np.ndarray, radius_m: float) -> np.ndarray:
    """d disc_hx / d x (2m, 12)."""
    return _disc_hx_jac(np.asarray(x, dtype=np.float64).ravel(), B, sel, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                        float(radius_m))[1]


def numeric_jacobian(x: np.ndarray, B: np.ndarray, sel: np.ndarray, K: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian (for tests and the baseline)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    h0 = hx(x, B, sel, K)
    J = np.zeros((h0.shape[0], 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = eps
        J[:, j] = (hx(x + d, B, sel, K) - hx(x - d, B, sel, K)) / (2 * eps)
    return J


def gravity_hx_jac(x: np.ndarray, g_cam: np.ndarray, age_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Attitude-input measurement: predicted gravity in the body frame (2,) and its Jacobian (2, 12).

    ``h(x) = (R_cam_body(Theta')^T g_cam)[:2]``, the horizontal (body x, y) components of the unit
    gravity direction in the body frame (near level each is about one tilt angle in rad: x ~ pitch,
    y ~ -roll; the third component carries no extra information). ``g_cam`` is gravity in the camera
    frame, ``(0, 0, -1)`` for a camera looking straight up, and then ``h`` does not depend on yaw.
    ``age_s`` > 0: the sample is that much older than the state; it is compared with the attitude
    of that time, ``Theta' = Theta - age_s * omega`` (latency compensation through the EKF's rates).
    """
    return _gravity_h_jac(np.ascontiguousarray(x, dtype=np.float64).ravel(),
                          np.ascontiguousarray(g_cam, dtype=np.float64).ravel(), float(age_s))


@njit(cache=True, nogil=True)
def _gravity_h_jac(x, g, a):
    R, dr, dp, dy = _rot_and_derivs(x[3] - a * x[9], x[4] - a * x[10], x[5] - a * x[11])
    h = np.zeros(2)
    H = np.zeros((2, 12))
    for i in range(2):
        h[i] = R[0, i] * g[0] + R[1, i] * g[1] + R[2, i] * g[2]
        for j in range(3):
            D = dr if j == 0 else (dp if j == 1 else dy)
            d = D[0, i] * g[0] + D[1, i] * g[1] + D[2, i] * g[2]
            H[i, 3 + j] = d
            H[i, 9 + j] = -a * d
    return h, H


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
        """> 0: measurements are rim centres of discs of this radius (:func:`disc_hx`), else hub centroids."""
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
        if self.compiled and not self.numeric:
            h, H = _hx_jac(self.kf.x, self.B, sel, self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2])
            _update(self.kf.x, self.kf.P, zf - h, H, r)
        else:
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
        state (see :func:`gravity_hx_jac`). ``gate_chi2`` > 0 rejects an innovation beyond that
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


__all__ = ["PoseEKF", "gravity_hx_jac", "hx", "jacobian", "disc_hx", "disc_jacobian", "numeric_jacobian", "state_from_T", "T_from_state", "DT_NOMINAL_S"]
