"""The EKF's measurement models: rotor hubs and rim centres in rectified pixels, gravity in the body.

Pixels: ``z_i = (fx X_i / Z_i + cx, fy Y_i / Z_i + cy)`` with ``q_i = R(Theta) b_i + p`` for the state
``x = [px py pz roll pitch yaw vx vy vz wx wy wz]`` of :mod:`evperiscope.estimation.ekf`; the Jacobians
are analytic. Rim centres add the offset of each tilted disc's projected rim (:func:`_ellipse_offsets`).
Gravity: the direction ``R_cam_body^T g_cam`` in the body frame (:func:`gravity_hx_jac`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

@njit(cache=True, nogil=True)
def _rot_and_derivs(roll, pitch, yaw):
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    # zero arrays filled in place: cheaper in numba than nested-list np.array literals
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
    """3x3 product in plain loops (numba's ``@`` calls BLAS, whose call overhead outweighs a 3x3 product)."""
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
    centre is not the hub's image when the disc is tilted (about ``f r^2 sin(tilt) / Z^2``), which is
    what a fit to the rim measures.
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
def _rim_hx_jac(x, B, sel, fx, fy, cx, cy, radius):
    """Predicted pixels (2m,) of the rim centres (radius > 0, else the hubs) and the hub Jacobian (2m, 12).

    The rim offset is small and smooth: gating, association and the compiled update use the hub
    Jacobian with it (:func:`_disc_hx_jac` adds the offset's own derivative).
    """
    h, H = _hx_jac(x, B, sel, fx, fy, cx, cy)
    if radius > 0:
        off = _ellipse_offsets(x, B, sel, radius, fx, fy, cx, cy)
        for q in range(sel.shape[0]):
            h[2 * q] += off[q, 0]
            h[2 * q + 1] += off[q, 1]
    return h, H


@njit(cache=True, nogil=True)
def _disc_hx_jac(x, B, sel, fx, fy, cx, cy, radius):
    """:func:`_rim_hx_jac` with the full Jacobian: the offset's pose block by central differences on
    top of the analytic hub Jacobian."""
    h, H = _rim_hx_jac(x, B, sel, fx, fy, cx, cy, radius)
    if radius <= 0:
        return h, H
    m = sel.shape[0]
    xp = x.copy()
    for j in range(6):
        e = 1e-5
        xp[j] = x[j] + e
        op = _ellipse_offsets(xp, B, sel, radius, fx, fy, cx, cy)
        xp[j] = x[j] - e
        om = _ellipse_offsets(xp, B, sel, radius, fx, fy, cx, cy)
        xp[j] = x[j]
        for q in range(m):
            H[2 * q, j] += (op[q, 0] - om[q, 0]) / (2 * e)
            H[2 * q + 1, j] += (op[q, 1] - om[q, 1]) / (2 * e)
    return h, H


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


__all__ = ["hx", "jacobian", "disc_hx", "disc_jacobian", "numeric_jacobian", "gravity_hx_jac"]
