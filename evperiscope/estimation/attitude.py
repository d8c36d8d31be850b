"""Attitude input: the UAV's own gravity-aligned roll/pitch as an optional EKF measurement.

Far away (4-6 m) the UAV's steady tilt in the wind moves the four rim centres by a few
hundredths of a pixel, well under their noise: the tilt is not observable from the image
and the level prior reports about 0 deg. The UAV itself knows its tilt: its autopilot
(PX4's attitude, MAVLink ``ATTITUDE`` / ``ATTITUDE_QUATERNION``) or its VIO (e.g. a bag's
``/uav/vio/odom``: roll and pitch are gravity-aligned, the yaw drifts). The UGV knows its
own tilt (its IMU), which gives gravity in the camera frame.

The measurement is the gravity direction in the UAV body frame,
``g_body = R_world_body^T (0, 0, -1)``, predicted by the EKF as ``R_cam_body^T g_cam``
(:func:`~evperiscope.estimation.measurement.gravity_hx_jac`): two degrees of freedom, no yaw.

Here: :class:`AttitudeSample` (one stamped gravity direction), :class:`AttitudeTable`
(a sorted table, e.g. a bag's odometry topic), :class:`AttitudeLoader` (the table filled by a
background thread) and :func:`camera_gravity`. The poses of a bag topic come from
:mod:`evperiscope.io.attitude`: ``AttitudeTable.from_poses(*attitude_poses(path, topic))``,
``AttitudeLoader(*attitude_pose_stream(path, topic))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import rot_from_quat_xyzw

GRAVITY_WORLD = np.array([0.0, 0.0, -1.0])
"""Unit gravity direction in a gravity-aligned frame with +Z up (ENU, the VIO's odom frame)."""


def gravity_in(R_up_frame: np.ndarray) -> np.ndarray:
    """Unit gravity in a frame whose rotation from a gravity-aligned, Z-up frame is ``R_up_frame``."""
    return np.asarray(R_up_frame, dtype=np.float64).T @ GRAVITY_WORLD


def _rot_roll_pitch(roll: float, pitch: float) -> np.ndarray:
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Ry @ Rx


def camera_gravity(roll_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    """Gravity in the camera frame of a camera tilted by ``roll_deg`` (about X) then ``pitch_deg`` (about Y).

    0, 0: the camera looks straight up and gravity is ``-Z_cam``. The angles are the ZYX roll and
    pitch of ``R_level_cam`` (a gravity-aligned frame with +Z up): the UGV IMU's roll/pitch composed
    with the camera mount.
    """
    return gravity_in(_rot_roll_pitch(math.radians(roll_deg), math.radians(pitch_deg)))


@dataclass(frozen=True)
class AttitudeSample:
    """One stamped attitude measurement of the UAV (and optionally of the camera).

    ``gravity_body``: unit gravity direction in the UAV body frame (FLU). ``gravity_cam``: gravity in
    the camera frame at that time (the UGV's IMU), or None for the configured camera tilt.
    """

    t_us: int
    gravity_body: np.ndarray
    gravity_cam: np.ndarray | None = None

    @classmethod
    def from_rotation(cls, t_us: int, R_world_body: np.ndarray, gravity_cam=None) -> "AttitudeSample":
        """From a gravity-aligned orientation (any yaw: the VIO's drifting odom frame is fine)."""
        return cls(int(t_us), gravity_in(R_world_body), gravity_cam)

    @classmethod
    def from_quaternion(cls, t_us: int, q_xyzw, gravity_cam=None) -> "AttitudeSample":
        """From the body's orientation quaternion (x, y, z, w) in a gravity-aligned ENU/FLU frame."""
        return cls.from_rotation(t_us, rot_from_quat_xyzw(np.asarray(q_xyzw, dtype=np.float64)), gravity_cam)

    @classmethod
    def from_mavlink(cls, t_us: int, roll_rad: float, pitch_rad: float, gravity_cam=None) -> "AttitudeSample":
        """From MAVLink ``ATTITUDE`` roll/pitch (PX4: body FRD in NED).

        FRD/NED to FLU/ENU keeps the roll and flips the pitch (nose up is positive in FRD).
        """
        return cls(int(t_us), gravity_in(_rot_roll_pitch(float(roll_rad), -float(pitch_rad))), gravity_cam)


class AttitudeTable:
    """Stamped gravity directions sorted by time; :meth:`nearest` picks the sample for a window."""

    def __init__(self, t_us, gravity_body, gravity_cam=None) -> None:
        t = np.asarray(t_us, dtype=np.int64).ravel()
        g = np.asarray(gravity_body, dtype=np.float64).reshape(-1, 3)
        if g.shape[0] != t.shape[0]:
            raise InputError(f"attitude table: {t.shape[0]} stamps but {g.shape[0]} gravity vectors")
        n = np.linalg.norm(g, axis=1)
        ok = np.isfinite(n) & (n > 0)
        order = np.argsort(t[ok], kind="stable")
        self.t_us = t[ok][order]
        self.gravity_body = (g[ok] / n[ok, None])[order]
        self.gravity_cam = None if gravity_cam is None else \
            np.asarray(gravity_cam, dtype=np.float64).reshape(-1, 3)[ok][order]

    @classmethod
    def from_poses(cls, t_us, T_world_body) -> "AttitudeTable":
        """From gravity-aligned poses (N, 4, 4) or rotations (N, 3, 3): ``g = R^T (0, 0, -1)``."""
        T = np.asarray(T_world_body, dtype=np.float64)
        R = T[:, :3, :3]
        return cls(t_us, -R[:, 2, :])

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    def nearest(self, t_us: int, max_age_us: int) -> AttitudeSample | None:
        """The sample nearest in time to ``t_us`` (before or after), or None when none is within ``max_age_us``."""
        ts = self.t_us
        if ts.shape[0] == 0:
            return None
        j = int(np.searchsorted(ts, t_us))
        best = -1
        bd = max_age_us + 1
        for c in (j - 1, j):
            if 0 <= c < ts.shape[0]:
                d = abs(int(ts[c]) - int(t_us))
                if d < bd:
                    best, bd = c, d
        if best < 0 or bd > max_age_us:
            return None
        gc = None if self.gravity_cam is None else self.gravity_cam[best]
        return AttitudeSample(int(ts[best]), self.gravity_body[best], gc)


class AttitudeLoader:
    """An attitude table filled by a background thread while the run goes
    (``AttitudeLoader(*attitude_pose_stream(path, topic))``): the run starts at once instead of after a
    pass over the whole bag.

    ``make_iter()`` yields ``(t_us, T_world_body (4, 4))`` in the bag's order (gravity-aligned poses, as
    :meth:`AttitudeTable.from_poses`). :meth:`nearest` (same answer as the finished table's) waits,
    when needed, until the loader has read past ``t_us + max_age_us`` or reached the end; an error of the
    loader is raised there. ``expected``: the topic's message count, when known. Every sample is kept
    (32 bytes each: 30 Hz for an hour is 3.5 MB), so seeking back needs no re-read.
    """

    def __init__(self, make_iter, expected: int | None = None, name: str = "evperiscope-attitude") -> None:
        import threading

        self.expected = expected
        self._t: list[int] = []
        self._g: list[np.ndarray] = []
        self._done = False
        self._error: BaseException | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, args=(make_iter,), name=name, daemon=True)
        self._thread.start()

    def _work(self, make_iter) -> None:
        import bisect

        try:
            for t_us, T in make_iter():
                if self._stop.is_set():
                    break
                g = -np.asarray(T, dtype=np.float64)[2, :3]  # R^T (0, 0, -1): minus R's third row
                n = float(np.linalg.norm(g))
                if not (math.isfinite(n) and n > 0):
                    continue
                with self._cond:
                    i = bisect.bisect_right(self._t, int(t_us))  # stamps are almost always in order
                    self._t.insert(i, int(t_us))
                    self._g.insert(i, g / n)
                    self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller of nearest()
            self._error = exc
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()

    def _wait_past(self, t_us: int) -> None:
        with self._cond:
            while not self._done and (not self._t or self._t[-1] < t_us):
                self._cond.wait(0.5)
        if self._error is not None:
            raise self._error

    def wait(self) -> "AttitudeLoader":
        """Block until the whole topic is read (raises the loader's error); returns self."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self

    def nearest(self, t_us: int, max_age_us: int) -> AttitudeSample | None:
        """As :meth:`AttitudeTable.nearest` (after waiting until the loader has read far enough)."""
        import bisect

        self._wait_past(int(t_us) + int(max_age_us))
        with self._cond:
            ts = self._t
            j = bisect.bisect_left(ts, int(t_us))
            best, bd = -1, max_age_us + 1
            for c in (j - 1, j):
                if 0 <= c < len(ts):
                    d = abs(ts[c] - int(t_us))
                    if d < bd:
                        best, bd = c, d
            if best < 0 or bd > max_age_us:
                return None
            return AttitudeSample(ts[best], self._g[best])

    def __len__(self) -> int:
        """Samples read so far (the whole topic once :meth:`wait` returned)."""
        with self._cond:
            return len(self._t)

    def close(self) -> None:
        """Stop reading (the thread ends at its next message)."""
        self._stop.set()


def pick_sample(attitude, t_us: int, max_age_us: int) -> AttitudeSample | None:
    """The sample to use at ``t_us``: a table's nearest, or a single sample when it is recent enough."""
    if attitude is None:
        return None
    if isinstance(attitude, AttitudeSample):
        return attitude if abs(int(attitude.t_us) - int(t_us)) <= max_age_us else None
    return attitude.nearest(t_us, max_age_us)


__all__ = ["AttitudeLoader", "AttitudeSample", "AttitudeTable", "GRAVITY_WORLD", "camera_gravity", "gravity_in", "pick_sample"]
