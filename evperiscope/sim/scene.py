"""What the upward-facing camera sees apart from the blades: sky, clouds, sun,
the quadrotor's frame silhouette, occluders.

Everything here is a *slow* log-intensity field ``S`` (flat, one value per raw
pixel) evaluated at the end of each window; the sensor model ramps linearly
from the previous window's field, so moving edges (the UAV drifting, clouds,
an occluder sliding in) make sparse events at the right places.

* :class:`Sky`: a brightness gradient, drifting clouds (a smooth periodic noise
  texture on a plane 1.5 km up, advected by the wind aloft; sampled through
  each pixel's ray, so lens distortion is respected), and the sun: a bright
  saturated disc with a glare halo (flicker-free: no events unless something
  crosses it). Evaluated at key frames every ``key_interval_us`` and
  interpolated linearly in between (clouds move < 0.5 px per key interval).
* :func:`uav_parts` / :func:`render_silhouette`: the UAV's body plate, battery,
  arms (to the real, asymmetric rotor positions), motor bells and docking ring
  as 3D polygons in the body frame, projected through the camera model and
  filled anti-aliased (partial pixel coverage => sub-pixel motion makes events).
* :class:`DiscOccluder`: an opaque disc (a leaf, a hand) in the camera frame.

Linear intensities are relative to the daylight zenith sky (= 1). The
photoreceptor is lin-log: ``S = log(I + I_dark)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange  # noqa: F401  (prange kept for future parallel kernels)

from ..camera import camera_rays


@dataclass(frozen=True)
class Lighting:
    """Absolute intensities of the scene (daylight zenith sky = 1)."""

    sky_zenith: float = 1.0
    sky_horizon_gain: float = 0.5
    """Extra brightness toward the horizon (fraction of the zenith)."""
    cloud_log_amp: float = 0.5
    """Clouds brighten the blue sky by up to exp(amp)."""
    cloud_cover: float = 0.45
    """Fraction of the sky covered by clouds (0-1)."""
    body_intensity: float = 0.04
    """Shaded underside of the frame (carbon, battery)."""
    occluder_intensity: float = 0.08
    sun: bool = True
    sun_zenith_deg: float = 28.0
    sun_azimuth_deg: float = 135.0
    """Sun direction (ENU azimuth from +x = east toward +y = north)."""
    sun_radius_deg: float = 2.5
    """Saturated disc (sun plus bloom) on the sensor."""
    sun_glare_deg: float = 8.0
    saturation: float = 6.0
    """Linear intensity at which the photoreceptor saturates (log clips there)."""
    dark: float = 0.002
    """Dark-current floor of the lin-log photoreceptor."""

    @staticmethod
    def night() -> "Lighting":
        return Lighting(sky_zenith=0.0005, sky_horizon_gain=0.8, cloud_log_amp=0.2, body_intensity=0.0002,
                        occluder_intensity=0.0002, sun=False)

    @property
    def dark_level(self) -> float:
        return float(np.log(self.dark))


def _cloud_texture(seed: int, n: int = 256) -> np.ndarray:
    """Smooth periodic noise (zero mean, unit std) of size n x n, float32."""
    rng = np.random.default_rng(seed)
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fx, fy = np.meshgrid(f, f)
    k = np.hypot(fx, fy)
    k[0, 0] = 1.0
    spec = np.fft.fft2(white) * (k ** -1.8) * np.exp(-(k / 0.12) ** 2)
    spec[0, 0] = 0
    tex = np.real(np.fft.ifft2(spec))
    tex = (tex - tex.mean()) / (tex.std() + 1e-12)
    return tex.astype(np.float32)


class Sky:
    """Sky, clouds and sun seen by the event camera.

    ``R_world_cam`` is the camera orientation; ``pose_fn(t_rel_us) -> T_world_cam``
    (optional) gives the camera pose at any time, so that key frames follow a
    turning or driving UGV (the maps are recomputed when the heading changes).
    """

    CLOUD_HEIGHT_M = 1500.0
    TEXEL_M = 12.0

    def __init__(self, cam, R_world_cam: np.ndarray, lighting: Lighting, wind_aloft_mps=(9.0, 3.0), seed: int = 0,
                 key_interval_us: int = 100_000, pose_fn=None):
        self.cam = cam
        self.lighting = lighting
        self.key_interval_us = int(key_interval_us)
        self.pose_fn = pose_fn
        rays = np.asarray(camera_rays(cam), dtype=np.float64)
        self._d_cam = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        self.tex = _cloud_texture(seed)
        cc = lighting.cloud_cover
        self._thr = float(np.quantile(self.tex, 1.0 - cc)) if cc > 0 else np.inf
        self.wind_aloft = np.asarray(wind_aloft_mps, dtype=np.float64)
        self._keys: dict[int, np.ndarray] = {}
        self._R = None
        self._setup(np.asarray(R_world_cam, dtype=np.float64))

    def _setup(self, R_world_cam: np.ndarray) -> None:
        """Per-orientation maps: brightness gradient, sun, cloud-plane coordinates."""
        import cv2

        cam, L = self.cam, self.lighting
        self._R = R_world_cam.copy()
        dw = self._d_cam @ R_world_cam.T
        self.valid = np.all(np.isfinite(dw), axis=1)
        dw = np.where(self.valid[:, None], dw, np.array([0.0, 0.0, 1.0]))
        up = np.clip(dw[:, 2], 0.05, 1.0)
        base = L.sky_zenith * (1.0 + L.sky_horizon_gain * (1.0 - up) ** 2)
        sun_add = np.zeros_like(base)
        if L.sun:
            zs, az = np.radians(L.sun_zenith_deg), np.radians(L.sun_azimuth_deg)
            s = np.array([np.sin(zs) * np.cos(az), np.sin(zs) * np.sin(az), np.cos(zs)])
            ang = np.degrees(np.arccos(np.clip(dw @ s, -1, 1)))
            glare = L.saturation * 2.0 * np.exp(-((ang / L.sun_glare_deg) ** 2))
            sun_add = np.where(ang <= L.sun_radius_deg, 50.0 * L.saturation, glare)
        self.base = base
        self.sun_add = sun_add.astype(np.float32)
        # cloud-plane coordinates of each ray (texels), sampled on a 4x coarser grid (clouds are smooth)
        scale = self.CLOUD_HEIGHT_M / up / self.TEXEL_M
        self.lo = 4
        hl, wl = -(-cam.height // self.lo), -(-cam.width // self.lo)
        mxf = (dw[:, 0] * scale).reshape(cam.height, cam.width)
        myf = (dw[:, 1] * scale).reshape(cam.height, cam.width)
        self.map_x = cv2.resize(mxf, (wl, hl), interpolation=cv2.INTER_AREA).astype(np.float32)
        self.map_y = cv2.resize(myf, (wl, hl), interpolation=cv2.INTER_AREA).astype(np.float32)
        self.log_base = np.log(base).astype(np.float32)

    def field_at(self, t_rel_us: float, cam_xy=(0.0, 0.0)) -> np.ndarray:
        """Flat float32 log intensity at one time (no interpolation)."""
        import cv2

        L = self.lighting
        if self.pose_fn is not None:
            T = np.asarray(self.pose_fn(t_rel_us), dtype=np.float64)
            cam_xy = T[:2, 3]
            dR = self._R.T @ T[:3, :3]
            if np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)) > 1e-3:  # turned by > 0.06 deg
                self._setup(T[:3, :3])
        off = (np.asarray(cam_xy, dtype=np.float64) - self.wind_aloft * t_rel_us * 1e-6) / self.TEXEL_M
        n = self.tex.shape[0]
        mx = np.mod(self.map_x + np.float32(off[0]), n).astype(np.float32)
        my = np.mod(self.map_y + np.float32(off[1]), n).astype(np.float32)
        c = cv2.remap(self.tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        cloud = (L.cloud_log_amp / (1.0 + np.exp(-8.0 * (c - self._thr)))).astype(np.float32)
        cloud_full = cv2.resize(cloud, (self.cam.width, self.cam.height), interpolation=cv2.INTER_LINEAR).ravel()
        out = np.empty(cloud_full.shape[0], np.float32)
        _sky_combine(cloud_full, self.log_base, self.sun_add, float(L.saturation), float(L.dark),
                     out)
        return out

    def key(self, t_rel_us: float):
        """(k, K_k, K_k+1, T_k, T_k+1): the key frames around ``t_rel_us``."""
        ki = self.key_interval_us
        k0 = int(np.floor(t_rel_us / ki))
        for k in (k0, k0 + 1):
            if k not in self._keys:
                self._keys[k] = self.field_at(k * ki)
        for k in list(self._keys):
            if k < k0 - 1:
                del self._keys[k]
        return k0, self._keys[k0], self._keys[k0 + 1], float(k0 * ki), float((k0 + 1) * ki)

    def field(self, t_rel_us: float, out: np.ndarray | None = None, cam_xy=(0.0, 0.0)) -> np.ndarray:
        """Flat log intensity at ``t_rel_us``, interpolated between key frames."""
        ki = self.key_interval_us
        k0 = int(np.floor(t_rel_us / ki))
        for k in (k0, k0 + 1):
            if k not in self._keys:
                self._keys[k] = self.field_at(k * ki, cam_xy)
        for k in list(self._keys):
            if k < k0 - 1:
                del self._keys[k]
        w = (t_rel_us - k0 * ki) / ki
        if out is None:
            out = np.empty(self._keys[k0].shape[0], np.float32)
        _lerp(self._keys[k0], self._keys[k0 + 1], w, out)
        return out


@njit(cache=True, fastmath=True)
def _sky_combine(cloud, log_base, sun_add, sat, dark, out):
    for i in range(cloud.shape[0]):
        I = np.exp(log_base[i] + cloud[i]) + sun_add[i]
        if I > sat:
            I = sat
        out[i] = np.log(I + dark)


@njit(cache=True, fastmath=True)
def _lerp(a, b, w, out):
    for i in range(a.shape[0]):
        out[i] = a[i] + (b[i] - a[i]) * w


# ---------------------------------------------------------------- silhouettes

@dataclass(frozen=True, eq=False)
class Part:
    """A flat polygon in the body frame; ``ring_width_m`` > 0 draws a closed outline instead."""

    vertices_body: np.ndarray
    ring_width_m: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "dense", _subdivide(np.asarray(self.vertices_body, dtype=np.float64)))


def _rect(x0, x1, y0, y1, z) -> np.ndarray:
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])


def _circle(cx, cy, r, z, n=20) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(n, z)], axis=1)


def uav_parts(geometry) -> list[Part]:
    """Silhouette of the UAV underside, below the propeller plane (z < 0 in the body frame)."""
    parts = [Part(_rect(-0.085, 0.085, -0.045, 0.045, -0.030)),   # body plate / electronics
             Part(_rect(-0.070, 0.070, -0.023, 0.023, -0.055)),   # battery
             Part(_rect(0.085, 0.110, -0.020, 0.020, -0.040)),    # depth camera at the nose
             Part(_circle(0.0, 0.0, 0.070, -0.075, 40), ring_width_m=0.008)]  # docking ring (14 cm)
    for p in geometry.rotor_positions_body:
        ang = np.arctan2(p[1], p[0])
        length = np.hypot(p[0], p[1])
        hw = 0.009
        c, s = np.cos(ang), np.sin(ang)
        quad = np.array([[0.03 * c - hw * -s, 0.03 * s - hw * c], [length * c - hw * -s, length * s - hw * c],
                         [length * c + hw * -s, length * s + hw * c], [0.03 * c + hw * -s, 0.03 * s + hw * c]])
        parts.append(Part(np.column_stack([quad, np.full(4, -0.022)])))
        parts.append(Part(_circle(p[0], p[1], 0.0145, p[2] - 0.012, 16)))  # motor bell hides the hub
    return parts


def _subdivide(poly: np.ndarray, step_m: float = 0.01, closed: bool = True) -> np.ndarray:
    out = []
    n = poly.shape[0]
    for i in range(n if closed else n - 1):
        p, q = poly[i], poly[(i + 1) % n]
        k = max(1, int(np.ceil(np.linalg.norm(q - p) / step_m)))
        t = np.arange(k)[:, None] / k
        out.append(p + (q - p) * t)
    return np.concatenate(out)


_DENSE_CACHE: dict = {}


def _dense_parts(parts: list[Part]):
    key = tuple(id(p) for p in parts)
    hit = _DENSE_CACHE.get(key)
    if hit is None:
        dense = [part.dense for part in parts]
        hit = (np.concatenate(dense), np.cumsum([0] + [d.shape[0] for d in dense]), parts)
        if len(_DENSE_CACHE) > 64:
            _DENSE_CACHE.clear()
        _DENSE_CACHE[key] = hit
    return hit


def silhouette_points(T_cam_obj: np.ndarray, parts: list[Part]) -> np.ndarray:
    """The parts' outline points in the camera frame (what :func:`render_silhouette` projects)."""
    dense_all = _dense_parts(parts)[0]
    return dense_all @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]


def render_silhouette(cam, T_cam_obj: np.ndarray, parts: list[Part], margin_px: int = 3, projected=None):
    """Anti-aliased coverage of the parts: (u0, v0, coverage float32 patch) or None if out of view.

    ``projected``: optional ``(points, uv)`` = (:func:`silhouette_points`, their ``cam.project``), e.g. from
    one projection call shared with other geometry (projection is element-wise: same pixels)."""
    import cv2

    _, sizes, _ = _dense_parts(parts)
    if projected is None:
        pts_all = silhouette_points(T_cam_obj, parts)
        uv_all = cam.project(pts_all)
    else:
        pts_all, uv_all = projected
    # a part is drawn only if all its points are in front of the camera and project (one vectorized test)
    bad = (pts_all[:, 2] <= 0.02) | ~np.isfinite(uv_all).all(axis=1)
    bad_part = np.logical_or.reduceat(bad, sizes[:-1])
    polys = []
    for i in np.flatnonzero(~bad_part):
        part = parts[i]
        width_px = 0
        if part.ring_width_m > 0:
            width_px = max(1, int(round(part.ring_width_m * cam.fx / float(pts_all[sizes[i]:sizes[i + 1], 2].mean()))))
        polys.append((i, width_px))
    if not polys:
        return None
    if len(polys) == len(parts):
        allp = uv_all
    else:
        allp = np.concatenate([uv_all[sizes[i]:sizes[i + 1]] for i, _ in polys])
    lo = allp.min(axis=0)
    hi = allp.max(axis=0)
    u0 = max(int(np.floor(lo[0])) - margin_px, 0)
    v0 = max(int(np.floor(lo[1])) - margin_px, 0)
    u1 = min(int(np.ceil(hi[0])) + margin_px + 1, cam.width)
    v1 = min(int(np.ceil(hi[1])) + margin_px + 1, cam.height)
    if u0 >= u1 or v0 >= v1:
        return None
    canvas = np.zeros((v1 - v0, u1 - u0), np.uint8)
    sh = 4
    with np.errstate(invalid="ignore"):  # the points of skipped parts may be NaN
        q_all = np.round((uv_all - [u0, v0]) * (1 << sh)).astype(np.int32)
    for i, width_px in polys:
        q = q_all[sizes[i]:sizes[i + 1]].reshape(-1, 1, 2)
        if width_px:
            cv2.polylines(canvas, [q], True, 255, thickness=width_px, lineType=cv2.LINE_AA, shift=sh)
        else:
            cv2.fillPoly(canvas, [q], 255, lineType=cv2.LINE_AA, shift=sh)
    return u0, v0, canvas.astype(np.float32) / 255.0


@dataclass
class DiscOccluder:
    """An opaque disc facing the camera: centre in the camera frame (m), radius (m)."""

    center_cam: np.ndarray
    radius_m: float

    def parts(self) -> list[Part]:
        return [Part(_circle(0.0, 0.0, self.radius_m, 0.0, 48))]

    @property
    def T_cam_obj(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.center_cam
        return T


def composite(S: np.ndarray, width: int, patch, intensity: float, dark: float) -> np.ndarray | None:
    """Blend a coverage patch of linear ``intensity`` over the flat log field ``S`` in place.

    Returns the flat indices of the pixels covered more than half (occluding), or None.
    """
    if patch is None:
        return None
    u0, v0, cov = patch
    idx = np.empty(cov.size, np.int64)
    f = np.empty(cov.size)
    n = _patch_gather(np.ascontiguousarray(cov, dtype=np.float32), u0, v0, width, idx, f)
    if n == 0:
        return None
    idx, f = idx[:n], f[:n]
    x = np.empty(n)
    _blend_arg(np.exp(S[idx]), f, float(intensity), float(dark), x)  # numpy's exp/log: bit-identical outputs
    S[idx] = np.log(x)
    return idx[f > 0.5]


@njit(cache=True)
def _patch_gather(cov, u0, v0, width, idx, f):
    """Flat pixel index and float64 coverage of the patch's covered (> 0) pixels, row-major."""
    n = 0
    for i in range(cov.shape[0]):
        for j in range(cov.shape[1]):
            c = cov[i, j]
            if c > 0:
                idx[n] = (v0 + i) * width + (u0 + j)
                f[n] = np.float64(c)
                n += 1
    return n


@njit(cache=True)
def _blend_arg(e_bg, f, intensity, dark, out):
    """Linear intensity of a pixel covered by the fraction f: float32 background ``e_bg - dark`` (>= 0)
    blended with ``intensity``, plus the dark floor (the arithmetic, types and order of the numpy original)."""
    d32 = np.float32(dark)
    z = np.float32(0.0)
    for q in range(f.shape[0]):
        ib = e_bg[q] - d32
        if ib < z:
            ib = z
        out[q] = (1 - f[q]) * np.float64(ib) + f[q] * intensity + dark


@dataclass
class SceneState:
    """Scratch state kept across windows by the simulator."""

    S_prev: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
