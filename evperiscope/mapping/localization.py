"""The UGV's planar pose filter the navigation loop localizes with.

:class:`UgvPoseFilter` fuses the UGV's own wheel odometry + gyro with the
periscope pose (the UAV's VIO re-expressed in the UGV frame through the relative
pose); the UAV VIO's drift is a bias state.
"""

from __future__ import annotations

import numpy as np


class UgvPoseFilter:
    """EKF of the UGV's planar pose in the map frame: its own odometry predicts, the periscope corrects.

    State ``[x, y, yaw, b_x, b_y, b_yaw]``: the UGV pose and the periscope's slowly varying error (the UAV
    VIO's drift, which moves the whole periscope estimate). :meth:`predict` integrates a wheel-odometry +
    gyro increment (:class:`~evperiscope.mapping.ugv.WheelOdometry`; noise growing with the distance
    driven, ``odo_*``); the bias states random-walk with the distance too (``vio_*``: the UAV flies the
    UGV's path, and its VIO drifts per metre). :meth:`update` takes the periscope's UGV pose (the UAV's VIO
    re-expressed through the relative pose), modelled as pose + bias + white noise (``meas_*``: the
    relative-pose error, short-correlated), behind a chi-square gate.

    Defaults follow the sensor models: the odometry's along-track noise covers
    :class:`~evperiscope.mapping.ugv.WheelOdometry`'s 2 % scale error over ~10 m (0.06 m/sqrt(m)), across
    the track it is the gyro's heading (0.015 m/sqrt(m)); the VIO drift (the simulator's ZED-Mini-like VIO,
    1.5 % of the distance the UAV flies, which in gusts is more than the UGV drives) 0.04 m/sqrt(m) of UGV
    travel plus 0.02 m/sqrt(s).

    Why: the periscope pose has ~0.1 m of fast noise (the relative pose) on top of a drift of ~1.5 % of
    the distance (VIO); the odometry is smooth over seconds but drifts with the distance too. The filter
    removes the fast noise (a goal test on the raw estimate stops where a noise excursion first touches
    the tolerance) and splits the slow error between the two drifts by their models.
    """

    def __init__(self, odo_along_m_per_sqrt_m: float = 0.06, odo_across_m_per_sqrt_m: float = 0.015,
                 odo_yaw_deg_per_sqrt_s: float = 0.05, vio_m_per_sqrt_m: float = 0.04,
                 vio_yaw_deg_per_sqrt_m: float = 0.1, vio_m_per_sqrt_s: float = 0.02, meas_xy_m: float = 0.15,
                 meas_yaw_deg: float = 3.0, gate_chi2: float = 16.3):
        self.q_along = float(odo_along_m_per_sqrt_m) ** 2
        self.q_across = float(odo_across_m_per_sqrt_m) ** 2
        self.q_yaw = np.radians(odo_yaw_deg_per_sqrt_s) ** 2
        self.q_b = float(vio_m_per_sqrt_m) ** 2
        self.q_byaw = np.radians(vio_yaw_deg_per_sqrt_m) ** 2
        self.q_bt = max(float(vio_m_per_sqrt_s) ** 2, 1e-6)  # a little over time at least: the gate never locks
        self.R = np.diag([meas_xy_m ** 2, meas_xy_m ** 2, np.radians(meas_yaw_deg) ** 2])
        self.gate = float(gate_chi2)
        self.x: np.ndarray | None = None
        self.P = np.zeros((6, 6))
        self.n_rejected = 0

    @property
    def pose(self) -> np.ndarray | None:
        """(x, y, yaw) of the UGV in the map's anchor frame, the periscope's drift removed (None before the
        first measurement): what the goal test uses."""
        return None if self.x is None else self.x[:3].copy()

    @property
    def map_pose(self) -> np.ndarray | None:
        """The filtered pose as the periscope sees it (pose + drift): consistent with the map, which the
        UAV's depth was registered into with the same drifting VIO; what the planner and tracker use."""
        if self.x is None:
            return None
        p = self.x[:3] + self.x[3:]
        p[2] = np.angle(np.exp(1j * p[2]))
        return p

    @property
    def bias(self) -> np.ndarray | None:
        """Estimated periscope drift (b_x, b_y, b_yaw)."""
        return None if self.x is None else self.x[3:].copy()

    def reset(self, pose, sigma_xy_m: float = 0.05, sigma_yaw_deg: float = 2.0) -> None:
        """Start at ``pose`` (x, y, yaw) with zero periscope bias (the map is anchored at this moment)."""
        self.x = np.zeros(6)
        self.x[:3] = np.asarray(pose, dtype=np.float64)
        self.P = np.diag([sigma_xy_m ** 2, sigma_xy_m ** 2, np.radians(sigma_yaw_deg) ** 2, 1e-6, 1e-6, 1e-6])

    def predict(self, d_body, dt_s: float) -> None:
        """Odometry increment ``(dx, dy, dyaw)`` in the previous body frame over ``dt_s``."""
        if self.x is None:
            return
        dx, dy, dyaw = (float(v) for v in d_body)
        th = self.x[2]
        c, s = np.cos(th), np.sin(th)
        self.x[0] += c * dx - s * dy
        self.x[1] += s * dx + c * dy
        self.x[2] = np.angle(np.exp(1j * (th + dyaw)))
        F = np.eye(6)
        F[0, 2] = -s * dx - c * dy
        F[1, 2] = c * dx - s * dy
        ds = float(np.hypot(dx, dy))
        G = np.array([[c, -s], [s, c]])
        Q = np.zeros((6, 6))
        Q[:2, :2] = G @ np.diag([self.q_along * ds, self.q_across * ds]) @ G.T
        Q[2, 2] = self.q_yaw * max(float(dt_s), 0.0)
        Q[3, 3] = Q[4, 4] = self.q_b * ds + self.q_bt * max(float(dt_s), 0.0)
        Q[5, 5] = self.q_byaw * ds + 1e-7 * max(float(dt_s), 0.0)
        self.P = F @ self.P @ F.T + Q

    def update(self, z_pose) -> bool:
        """Periscope pose (x, y, yaw) of the UGV; False when the gate rejects it (or it is not finite)."""
        z = np.asarray(z_pose, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(z)):
            return False
        if self.x is None:
            self.reset(z)
            return True
        H = np.hstack([np.eye(3), np.eye(3)])
        r = z - H @ self.x
        r[2] = np.angle(np.exp(1j * r[2]))
        S = H @ self.P @ H.T + self.R
        if float(r @ np.linalg.solve(S, r)) > self.gate:
            self.n_rejected += 1
            return False
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ r
        self.x[2] = np.angle(np.exp(1j * self.x[2]))
        IKH = np.eye(6) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ self.R @ K.T
        return True
