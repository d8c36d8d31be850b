"""The quadrotor's substep kernel (numba) and the flat-array layout it shares with the Python layer.

:func:`_step_kernel` advances the rigid body, motors and the PX4-like control cascade of
:class:`~evperiscope.sim.dynamics.Quadrotor` by ``n_sub`` substeps over flat float64 arrays: state ``x``,
controller memory ``c``, parameters ``prm`` and setpoint ``sp``, indexed by the constants below.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# state x
_P, _V, _Q, _W, _ROT, _ANG, _LANDED = 0, 3, 6, 10, 13, 17, 21
_NX = 22
# controller memory c
_IV, _YAWSP, _VM, _WPREV, _SAT = 0, 3, 4, 7, 10
_NC = 11
# parameters prm
(_M, _G, _JX, _JY, _JZ, _KVXY, _KVZ, _KIXY, _KIZ, _KATT, _KATTY, _KRATE, _KRATEY, _AMOT, _TANTILT,
 _DLX, _DLY, _DLZ, _DQX, _DQY, _DQZ, _KM, _TMAX, _WMAX, _CX, _CY, _CZ, _KPXY, _KPZ, _VXYMAX,
 _RATERP, _RATEY, _ROTD, _GEAR, _IMAX, _KDRATE, _KDRATEY, _TAUXY, _TAUZ) = range(39)
_NPRM = 39
# setpoint sp
(_SMODE, _SVX, _SVY, _SVZ, _SYAWR, _SPOSXY, _SPOSZ, _SPX, _SPY, _SPZ, _SVUP, _SVDN, _SGROUND,
 _SPADVX, _SPADVY, _SPADYAWR, _SWIDLE) = range(17)
_NSP = 17
_OFF, _IDLE, _FLY = 0.0, 1.0, 2.0


@njit(cache=True)
def _quat_mul(a0, a1, a2, a3, b0, b1, b2, b3):
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


@njit(cache=True)
def _rot_of(q0, q1, q2, q3, R):
    R[0, 0] = 1 - 2 * (q2 * q2 + q3 * q3)
    R[0, 1] = 2 * (q1 * q2 - q3 * q0)
    R[0, 2] = 2 * (q1 * q3 + q2 * q0)
    R[1, 0] = 2 * (q1 * q2 + q3 * q0)
    R[1, 1] = 1 - 2 * (q1 * q1 + q3 * q3)
    R[1, 2] = 2 * (q2 * q3 - q1 * q0)
    R[2, 0] = 2 * (q1 * q3 - q2 * q0)
    R[2, 1] = 2 * (q2 * q3 + q1 * q0)
    R[2, 2] = 1 - 2 * (q1 * q1 + q2 * q2)


@njit(cache=True)
def _quat_of_rot(R):
    # geometry.quat_xyzw_from_rot for the compiled attitude loop: scalars, w first, sign left to the caller
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


@njit(cache=True)
def _allocate(tc, tx, ty, tz, ainv, tmax, out, base, yaw):
    """Per-rotor thrusts for (collective, roll, pitch, yaw); yaw gives way first, then the collective."""
    n = out.shape[0]
    for i in range(n):
        base[i] = ainv[i, 0] * tc + ainv[i, 1] * tx + ainv[i, 2] * ty
        yaw[i] = ainv[i, 3] * tz
    k = 1.0
    for _ in range(8):  # bisection on the yaw share that fits
        ok = True
        for i in range(n):
            v = base[i] + k * yaw[i]
            if v < 0.0 or v > tmax:
                ok = False
                break
        if ok:
            break
        k *= 0.5
    lo, hi = 1e30, -1e30
    for i in range(n):
        out[i] = base[i] + k * yaw[i]
        lo = min(lo, out[i])
        hi = max(hi, out[i])
    shift = 0.0  # keep roll/pitch, give up collective
    if hi > tmax:
        shift = tmax - hi
    elif lo < 0.0:
        shift = -lo
    for i in range(n):
        v = out[i] + shift
        out[i] = min(max(v, 0.0), tmax)


@njit(cache=True)
def _step_kernel(x, c, prm, sp, wind, rotpos, spin, kt, ainv, n_sub, h, thrust_out):
    m = prm[_M]
    g = prm[_G]
    jx, jy, jz = prm[_JX], prm[_JY], prm[_JZ]
    R = np.empty((3, 3))
    n = rotpos.shape[0]
    tcmd = np.zeros(n)
    wcmd = np.zeros(n)
    wk1 = np.empty(n)
    wk2 = np.empty(n)
    Rd = np.empty((3, 3))
    amot = prm[_AMOT]
    tmax = kt.min() * prm[_WMAX] * prm[_WMAX]
    cx, cy = prm[_CX], prm[_CY]
    mode = sp[_SMODE]
    for _ in range(n_sub):
        q0, q1, q2, q3 = x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3]
        _rot_of(q0, q1, q2, q3, R)
        landed = x[_LANDED] > 0.5
        vx, vy, vz = x[_V], x[_V + 1], x[_V + 2]
        yaw = math.atan2(R[1, 0], R[0, 0])
        # ---------------------------------------------------------- controller
        if mode == _FLY:
            # velocity setpoint (position hold where requested)
            vsx, vsy, vsz = sp[_SVX], sp[_SVY], sp[_SVZ]
            if sp[_SPOSXY] > 0.5:
                vsx = prm[_KPXY] * (sp[_SPX] - x[_P])
                vsy = prm[_KPXY] * (sp[_SPY] - x[_P + 1])
            hn = math.sqrt(vsx * vsx + vsy * vsy)
            if hn > prm[_VXYMAX]:
                vsx *= prm[_VXYMAX] / hn
                vsy *= prm[_VXYMAX] / hn
            if sp[_SPOSZ] > 0.5:
                vsz = prm[_KPZ] * (sp[_SPZ] - x[_P + 2])
            vsz = min(max(vsz, -sp[_SVDN]), sp[_SVUP])
            if landed:
                vsx, vsy = sp[_SPADVX], sp[_SPADVY]
                c[_IV], c[_IV + 1], c[_IV + 2] = 0.0, 0.0, 0.0
                c[_VM], c[_VM + 1], c[_VM + 2] = vx, vy, vz
                c[_YAWSP] = yaw
            ex, ey, ez = vsx - vx, vsy - vy, vsz - vz
            # integral of the error against the first-order reference model: zero in a nominal step,
            # it only removes persistent disturbances (wind drag the feedforward does not know)
            bxy, bz = h / prm[_TAUXY], h / prm[_TAUZ]
            imax = prm[_IMAX]
            if c[_SAT] > 0.5:
                # tilt-saturated: the reference follows the vehicle, the integrator holds (anti-windup)
                c[_VM], c[_VM + 1] = vx, vy
            else:
                c[_VM] += (vsx - c[_VM]) * bxy
                c[_VM + 1] += (vsy - c[_VM + 1]) * bxy
                # the integrators hold accelerations (Ki already applied), clamped to +- IMAX m/s^2
                c[_IV] = min(max(c[_IV] + prm[_KIXY] * (c[_VM] - vx) * h, -imax), imax)
                c[_IV + 1] = min(max(c[_IV + 1] + prm[_KIXY] * (c[_VM + 1] - vy) * h, -imax), imax)
            c[_VM + 2] += (vsz - c[_VM + 2]) * bz
            c[_IV + 2] = min(max(c[_IV + 2] + prm[_KIZ] * (c[_VM + 2] - vz) * h, -imax), imax)
            ax = prm[_KVXY] * ex + c[_IV]
            ay = prm[_KVXY] * ey + c[_IV + 1]
            az = prm[_KVZ] * ez + c[_IV + 2]
            # nominal drag feedforward at the ground velocity (the controller does not know the wind)
            fx, fy, fz = m * ax, m * ay, m * (az + g)
            bvx = R[0, 0] * vx + R[1, 0] * vy + R[2, 0] * vz
            bvy = R[0, 1] * vx + R[1, 1] * vy + R[2, 1] * vz
            bvz = R[0, 2] * vx + R[1, 2] * vy + R[2, 2] * vz
            dbx = m * prm[_DLX] * bvx + prm[_DQX] * abs(bvx) * bvx
            dby = m * prm[_DLY] * bvy + prm[_DQY] * abs(bvy) * bvy
            dbz = m * prm[_DLZ] * bvz + prm[_DQZ] * abs(bvz) * bvz
            fx += R[0, 0] * dbx + R[0, 1] * dby + R[0, 2] * dbz
            fy += R[1, 0] * dbx + R[1, 1] * dby + R[1, 2] * dbz
            fz += R[2, 0] * dbx + R[2, 1] * dby + R[2, 2] * dbz
            # tilt limit (vertical first), total thrust limit
            ttot = n * tmax * 0.98
            fz = min(max(fz, 0.1 * m * g), ttot)
            fh = math.sqrt(fx * fx + fy * fy)
            fhmax = min(fz * prm[_TANTILT], math.sqrt(max(ttot * ttot - fz * fz, 0.0)))
            c[_SAT] = 0.0
            if fh > fhmax:
                fx *= fhmax / fh
                fy *= fhmax / fh
                c[_SAT] = 1.0
            fn = math.sqrt(fx * fx + fy * fy + fz * fz)
            zx, zy, zz = fx / fn, fy / fn, fz / fn
            # desired attitude from thrust direction + yaw setpoint
            c[_YAWSP] += sp[_SYAWR] * h
            if c[_YAWSP] > math.pi:
                c[_YAWSP] -= 2 * math.pi
            elif c[_YAWSP] < -math.pi:
                c[_YAWSP] += 2 * math.pi
            cps, sps = math.cos(c[_YAWSP]), math.sin(c[_YAWSP])
            # y_b = z x x_c
            yx, yy, yz = zy * 0.0 - zz * sps, zz * cps - zx * 0.0, zx * sps - zy * cps
            yn = math.sqrt(yx * yx + yy * yy + yz * yz)
            yx, yy, yz = yx / yn, yy / yn, yz / yn
            xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
            Rd[0, 0], Rd[1, 0], Rd[2, 0] = xx, xy, xz
            Rd[0, 1], Rd[1, 1], Rd[2, 1] = yx, yy, yz
            Rd[0, 2], Rd[1, 2], Rd[2, 2] = zx, zy, zz
            d0, d1, d2, d3 = _quat_of_rot(Rd)
            e0, e1, e2, e3 = _quat_mul(q0, -q1, -q2, -q3, d0, d1, d2, d3)
            if e0 < 0:
                e0, e1, e2, e3 = -e0, -e1, -e2, -e3
            sn = math.sqrt(e1 * e1 + e2 * e2 + e3 * e3)
            if sn > 1e-9:
                ang = 2.0 * math.atan2(sn, e0)
                rx, ry, rz = e1 / sn * ang, e2 / sn * ang, e3 / sn * ang
            else:
                rx, ry, rz = 2 * e1, 2 * e2, 2 * e3
            # collective thrust: desired force projected on the current body z
            tc = max(fx * R[0, 2] + fy * R[1, 2] + fz * R[2, 2], 0.0)
            # attitude P -> body-rate setpoint (+ yaw-rate feedforward in the body frame)
            wsx = prm[_KATT] * rx + R[2, 0] * sp[_SYAWR]
            wsy = prm[_KATT] * ry + R[2, 1] * sp[_SYAWR]
            wsz = prm[_KATTY] * rz + R[2, 2] * sp[_SYAWR]
            rrp, ry_ = prm[_RATERP], prm[_RATEY]
            wsx = min(max(wsx, -rrp), rrp)
            wsy = min(max(wsy, -rrp), rrp)
            wsz = min(max(wsz, -ry_), ry_)
            # rate P + D (on the measured angular acceleration) + gyroscopic compensation -> torque
            wx, wy, wz = x[_W], x[_W + 1], x[_W + 2]
            awx, awy, awz = (wx - c[_WPREV]) / h, (wy - c[_WPREV + 1]) / h, (wz - c[_WPREV + 2]) / h
            c[_WPREV], c[_WPREV + 1], c[_WPREV + 2] = wx, wy, wz
            tx = jx * (prm[_KRATE] * (wsx - wx) - prm[_KDRATE] * awx) + (jz - jy) * wy * wz
            ty = jy * (prm[_KRATE] * (wsy - wy) - prm[_KDRATE] * awy) + (jx - jz) * wz * wx
            tz = jz * (prm[_KRATEY] * (wsz - wz) - prm[_KDRATEY] * awz) + (jy - jx) * wx * wy
            _allocate(tc, tx, ty, tz, ainv, tmax, tcmd, wk1, wk2)
            for i in range(n):
                wcmd[i] = max(math.sqrt(tcmd[i] / kt[i]), sp[_SWIDLE])
        elif mode == _IDLE:
            for i in range(n):
                wcmd[i] = sp[_SWIDLE]
            c[_YAWSP] = yaw
            c[_WPREV], c[_WPREV + 1], c[_WPREV + 2] = 0.0, 0.0, 0.0
        else:
            for i in range(n):
                wcmd[i] = 0.0
            c[_YAWSP] = yaw
            c[_WPREV], c[_WPREV + 1], c[_WPREV + 2] = 0.0, 0.0, 0.0
        # ---------------------------------------------------------- motors
        fb = 0.0
        mx, my, mz = 0.0, 0.0, 0.0
        for i in range(n):
            w = x[_ROT + i] + (wcmd[i] - x[_ROT + i]) * amot
            x[_ROT + i] = w
            t = kt[i] * w * w
            thrust_out[i] = t
            fb += t
            mx += (rotpos[i, 1] - cy) * t
            my -= (rotpos[i, 0] - cx) * t
            mz -= spin[i] * prm[_KM] * t
            a = x[_ANG + i] + spin[i] * w * h
            x[_ANG + i] = a % (2.0 * math.pi)
        # ---------------------------------------------------------- rigid body
        if landed:
            # on the pad: level, moving with the pad, until the thrust lifts the weight
            x[_V], x[_V + 1], x[_V + 2] = sp[_SPADVX], sp[_SPADVY], 0.0
            x[_P] += sp[_SPADVX] * h
            x[_P + 1] += sp[_SPADVY] * h
            x[_P + 2] = sp[_SGROUND] + prm[_GEAR]
            x[_W], x[_W + 1], x[_W + 2] = 0.0, 0.0, 0.0
            yaw += sp[_SPADYAWR] * h
            x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
            if fb > m * g * 1.001:
                x[_LANDED] = 0.0
            continue
        # air-relative velocity in the body frame -> drag
        rvx, rvy, rvz = vx - wind[0], vy - wind[1], vz - wind[2]
        bvx = R[0, 0] * rvx + R[1, 0] * rvy + R[2, 0] * rvz
        bvy = R[0, 1] * rvx + R[1, 1] * rvy + R[2, 1] * rvz
        bvz = R[0, 2] * rvx + R[1, 2] * rvy + R[2, 2] * rvz
        dbx = -(m * prm[_DLX] * bvx + prm[_DQX] * abs(bvx) * bvx)
        dby = -(m * prm[_DLY] * bvy + prm[_DQY] * abs(bvy) * bvy)
        dbz = -(m * prm[_DLZ] * bvz + prm[_DQZ] * abs(bvz) * bvz) + fb
        ax = (R[0, 0] * dbx + R[0, 1] * dby + R[0, 2] * dbz) / m
        ay = (R[1, 0] * dbx + R[1, 1] * dby + R[1, 2] * dbz) / m
        az = (R[2, 0] * dbx + R[2, 1] * dby + R[2, 2] * dbz) / m - g
        # semi-implicit Euler
        x[_V] += ax * h
        x[_V + 1] += ay * h
        x[_V + 2] += az * h
        x[_P] += x[_V] * h
        x[_P + 1] += x[_V + 1] * h
        x[_P + 2] += x[_V + 2] * h
        wx, wy, wz = x[_W], x[_W + 1], x[_W + 2]
        rd = prm[_ROTD]
        x[_W] += (mx - rd * wx - (jz - jy) * wy * wz) / jx * h
        x[_W + 1] += (my - rd * wy - (jx - jz) * wz * wx) / jy * h
        x[_W + 2] += (mz - rd * wz - (jy - jx) * wx * wy) / jz * h
        wx, wy, wz = x[_W], x[_W + 1], x[_W + 2]
        th = math.sqrt(wx * wx + wy * wy + wz * wz) * h
        if th > 1e-12:
            s = math.sin(th / 2) / (th / h)
            dq0, dq1, dq2, dq3 = math.cos(th / 2), wx * s, wy * s, wz * s
        else:
            dq0, dq1, dq2, dq3 = 1.0, wx * h / 2, wy * h / 2, wz * h / 2
        q0, q1, q2, q3 = _quat_mul(q0, q1, q2, q3, dq0, dq1, dq2, dq3)
        qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3] = q0 / qn, q1 / qn, q2 / qn, q3 / qn
        # ground contact: touch down, level out, stop
        zg = sp[_SGROUND] + prm[_GEAR]
        if x[_P + 2] <= zg and x[_V + 2] <= 0.0:
            x[_P + 2] = zg
            x[_V], x[_V + 1], x[_V + 2] = sp[_SPADVX], sp[_SPADVY], 0.0
            x[_W], x[_W + 1], x[_W + 2] = 0.0, 0.0, 0.0
            _rot_of(x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3], R)
            yaw = math.atan2(R[1, 0], R[0, 0])
            x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3] = math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)
            x[_LANDED] = 1.0
