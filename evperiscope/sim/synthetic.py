"""Seeded synthetic propeller events: a stand-in for the simulator where no scene is needed.

:class:`PropellerEvents` projects the blade points of spinning two-blade
propellers through a camera model (raw distorted pixels) and adds uniform
background noise; :func:`hover_windows` slices such a stream of a slowly
moving hover into 5 ms windows with their true ``T_cam_body``. The run loop's
warm-up, the pipeline benchmark and tests use them.
"""

from __future__ import annotations

import numpy as np

from ..camera import CameraModel, default_camera
from ..events import EVENT_DTYPE, Window
from ..geometry import QuadGeometry, T_from_pose, transform_points


class PropellerEvents:
    """Seeded synthetic propeller events (raw distorted pixels), a stand-in for the simulator."""

    def __init__(self, camera: CameraModel | None = None, geometry: QuadGeometry | None = None,
                 rate_ev_s: float = 1e6, noise_frac: float = 0.1, rpm: float = 6000.0, seed: int = 0) -> None:
        self.camera = camera if camera is not None else default_camera()
        self.geometry = geometry if geometry is not None else QuadGeometry()
        self.rate = float(rate_ev_s)
        self.noise_frac = float(noise_frac)
        self.rng = np.random.default_rng(seed)
        # each rotor at its own speed (no stroboscopic lock with the 5 ms windows)
        self.omega = rpm * 2 * np.pi / 60.0 * self.rng.uniform(0.85, 1.2, self.geometry.n_rotors)
        self.phase = self.rng.uniform(0, 2 * np.pi, self.geometry.n_rotors)

    def events(self, t0_us: int, t1_us: int, T_cam_body: np.ndarray | None, occluded=()) -> np.ndarray:
        rng = self.rng
        dt = (t1_us - t0_us) * 1e-6
        n = int(rng.poisson(self.rate * dt))
        n_sig = int(round(n * (1 - self.noise_frac))) if T_cam_body is not None else 0
        n_noise = n - n_sig
        cam = self.camera
        g = self.geometry
        B = g.rotor_positions_body
        out_x, out_y, out_t = [], [], []
        if n_sig:
            t = rng.integers(t0_us, t1_us, n_sig)
            i = rng.integers(0, g.n_rotors, n_sig)
            keep = ~np.isin(i, np.asarray(occluded, dtype=int))
            t, i = t[keep], i[keep]
            ts = (t - t0_us) * 1e-6 + t0_us * 1e-6 % 1.0
            blade = rng.integers(0, 2, t.shape[0])
            th = g.spin_directions[i] * self.omega[i] * ts + self.phase[i] + np.pi * blade
            r = g.prop_radius_m * np.sqrt(rng.uniform(0.05, 1.0, t.shape[0]))
            pb = B[i] + np.stack([r * np.cos(th), r * np.sin(th), np.zeros_like(r)], axis=1)
            uv = cam.project(transform_points(T_cam_body, pb))
            uv = np.rint(uv + rng.normal(0, 0.3, uv.shape))
            ok = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & \
                (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            out_x.append(uv[ok, 0])
            out_y.append(uv[ok, 1])
            out_t.append(t[ok])
        if n_noise:
            out_x.append(rng.integers(0, cam.width, n_noise))
            out_y.append(rng.integers(0, cam.height, n_noise))
            out_t.append(rng.integers(t0_us, t1_us, n_noise))
        if not out_t:
            return np.zeros(0, dtype=EVENT_DTYPE)
        t = np.concatenate(out_t)
        o = np.argsort(t, kind="stable")
        ev = np.empty(t.shape[0], dtype=EVENT_DTYPE)
        ev["x"] = np.concatenate(out_x)[o]
        ev["y"] = np.concatenate(out_y)[o]
        ev["t"] = t[o]
        ev["p"] = rng.integers(0, 2, t.shape[0])
        return ev


def hover_windows(n_windows: int, z_m: float = 1.5, yaw: float = 0.3, rate_ev_s: float | None = 1e6,
                  seed: int = 0, camera: CameraModel | None = None, geometry: QuadGeometry | None = None,
                  window_us: int = 5000, t0_us: int = 1_700_000_000_000_000, motion: bool = True,
                  noise_frac: float = 0.1, density_ev_px_s: float = 300.0):
    """Yield ``(Window, T_cam_body truth)`` of a slowly moving synthetic hover.

    ``rate_ev_s=None`` scales the rate with the discs' image area (``density_ev_px_s``
    events per disc pixel per second), as a real sensor does.
    """
    if rate_ev_s is None:
        cam = camera if camera is not None else default_camera()
        g = geometry if geometry is not None else QuadGeometry()
        r_px = g.prop_radius_m * cam.K_rect[0, 0] / z_m
        rate_ev_s = density_ev_px_s * g.n_rotors * np.pi * r_px ** 2 / (1 - noise_frac)
    gen = PropellerEvents(camera, geometry, rate_ev_s, noise_frac=noise_frac, seed=seed)
    for k in range(n_windows):
        a, b = t0_us + k * window_us, t0_us + (k + 1) * window_us
        ts = (k + 1) * window_us * 1e-6
        if motion:
            T = T_from_pose(0.10 * np.sin(0.7 * ts), 0.08 * np.cos(0.5 * ts), z_m + 0.05 * np.sin(0.3 * ts),
                            0.03 * np.sin(1.1 * ts), 0.02 * np.cos(0.9 * ts), yaw + 0.2 * np.sin(0.2 * ts))
        else:
            T = T_from_pose(0.0, 0.0, z_m, 0.0, 0.0, yaw)
        yield Window(k, a, b, gen.events(a, b, T)), T


__all__ = ["PropellerEvents", "hover_windows"]
