"""Log-odds voxel occupancy map with free-space carving along every ray.

Storage is a dense, bounded ``float32`` log-odds grid over the area of interest
(``origin`` .. ``origin + size``): at 0.1 m an orchard row of 40 x 14 x 6 m is
3.4 M voxels, 13 MB, and a dense array gives O(1) access from numba with no
hashing. Rays are traversed with a 3D DDA (Amanatides & Woo) compiled by numba.

Per integrated scan (one depth image or one LiDAR sweep), like OctoMap's
``insertPointCloud``:

* endpoints are binned into voxels and a ray is cast once per *distinct*
  endpoint voxel (the "merged" integration of voxblox): nearby pixels that land
  in the same voxel carve the same path, so the work scales with the number of
  distinct surface voxels, not with the pixel count;
* each voxel gets at most one update per scan, and a hit wins over a miss
  (carving never erases a surface seen in the same scan);
* carving stops ``carve_margin_m`` before the endpoint so grazing rays do not
  eat the surface they end on;
* returns beyond ``max_range_m`` carve free space up to ``max_range_m`` and mark
  nothing occupied; pixels without a return (NaN) are skipped.

A voxel is occupied when its log-odds exceeds ``occupied_logodds``.
The occupied volume is (number of occupied voxels) x voxel volume, as the paper
computes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..camera import camera_rays
from ..errors import ConfigError, InputError


@dataclass(frozen=True)
class MapConfig:
    """The log-odds voxel map's resolution, sensor model and limits (separate from
    :class:`~evperiscope.config.Config`, which configures the ``run`` loop: only the mapping experiments
    and benchmarks build maps)."""

    voxel_m: float = 0.1
    logodds_hit: float = 0.85
    """Log-odds added to an endpoint voxel (p = 0.7)."""
    logodds_miss: float = -0.4
    """Log-odds added to a voxel a ray passes through (p = 0.4)."""
    logodds_min: float = -2.0
    logodds_max: float = 3.5
    occupied_logodds: float = 0.0
    """Occupied when the log-odds is above this (p > 0.5)."""
    max_range_m: float = 10.0
    """Returns farther than this carve free space up to it and mark nothing."""
    carve_margin_m: float = 0.1
    """Stop carving this far before each endpoint."""
    pixel_stride: int = 1
    """Use every n-th pixel of a depth image in each direction."""
    bundled_carving: bool = False
    """Carve each ray from its end back toward the sensor and stop where it meets space another ray of the
    same scan already carved (rays from one origin converge, so the rest of the path is shared within a
    voxel). Cheaper than carving every ray whole; may leave a few voxels between converging rays un-carved in that scan."""

    def __post_init__(self) -> None:
        if not (self.voxel_m > 0 and np.isfinite(self.voxel_m)):
            raise ConfigError(f"voxel_m must be positive, got {self.voxel_m}")
        if not (self.logodds_hit > 0 > self.logodds_miss):
            raise ConfigError("logodds_hit must be > 0 and logodds_miss < 0")
        if not self.logodds_min < self.occupied_logodds < self.logodds_max:
            raise ConfigError("need logodds_min < occupied_logodds < logodds_max")
        if self.pixel_stride < 1:
            raise ConfigError(f"pixel_stride must be >= 1, got {self.pixel_stride}")


@dataclass
class IntegrationStats:
    n_rays: int
    n_cast: int
    became_occupied: np.ndarray
    """Linear voxel indices that turned occupied during this scan."""
    became_free: np.ndarray
    """Linear voxel indices that stopped being occupied during this scan."""
    overflow: bool = False
    """True when more voxels flipped than the change buffer holds (re-read the whole map)."""


class VoxelMap:
    """A bounded dense log-odds voxel map in the world frame."""

    def __init__(self, origin, size_m, config: MapConfig | None = None):
        self.config = config or MapConfig()
        vs = self.config.voxel_m
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        size = np.asarray(size_m, dtype=np.float64).reshape(3)
        if np.any(size <= 0) or not np.all(np.isfinite(size)):
            raise InputError(f"map size must be positive, got {size.tolist()}")
        self.shape = tuple(int(np.ceil(s / vs - 1e-9)) for s in size)
        n = int(np.prod(self.shape))
        if n > 400_000_000:
            raise InputError(f"map of {self.shape} voxels is too large; use a coarser voxel or a smaller area")
        self.logodds = np.zeros(self.shape, dtype=np.float32)
        self._stamp = np.zeros(self.shape, dtype=np.uint8)  # per-scan visit codes (1 byte: cache friendly)
        self._scan = 0
        self.n_scans = 0

    @classmethod
    def around(cls, bounds_xy, z_range=(-0.3, 5.0), config: MapConfig | None = None) -> "VoxelMap":
        """A map covering ``bounds_xy`` = (x_min, x_max, y_min, y_max) and ``z_range``."""
        x0, x1, y0, y1 = bounds_xy
        return cls((x0, y0, z_range[0]), (x1 - x0, y1 - y0, z_range[1] - z_range[0]), config)

    # ------------------------------------------------------------ geometry
    @property
    def voxel_m(self) -> float:
        return self.config.voxel_m

    def index_of(self, pts) -> np.ndarray:
        """Integer voxel indices (N, 3) of world points (may fall outside the grid)."""
        return np.floor((np.asarray(pts, dtype=np.float64).reshape(-1, 3) - self.origin) / self.voxel_m).astype(np.int64)

    def centers(self, idx) -> np.ndarray:
        """World centres (N, 3) of voxel indices (N, 3)."""
        return self.origin + (np.asarray(idx, dtype=np.float64) + 0.5) * self.voxel_m

    def unravel(self, linear) -> np.ndarray:
        return np.stack(np.unravel_index(np.asarray(linear, dtype=np.int64), self.shape), axis=1)

    # ------------------------------------------------------------ queries
    def occupied(self) -> np.ndarray:
        """Boolean occupancy (shape)."""
        return self.logodds > self.config.occupied_logodds

    def observed(self) -> np.ndarray:
        """Boolean: voxel has been updated at least once."""
        return self.logodds != 0.0

    def occupied_indices(self) -> np.ndarray:
        return np.argwhere(self.occupied())

    def occupied_centers(self) -> np.ndarray:
        return self.centers(self.occupied_indices())

    def occupied_count(self) -> int:
        return int(np.count_nonzero(self.occupied()))

    def occupied_volume_m3(self) -> float:
        """Occupied voxels x voxel volume (the paper's 'volume mapped')."""
        return self.occupied_count() * self.voxel_m ** 3

    def is_occupied_at(self, pts) -> np.ndarray:
        idx = self.index_of(pts)
        ok = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        out = np.zeros(idx.shape[0], dtype=bool)
        i = idx[ok]
        out[ok] = self.logodds[i[:, 0], i[:, 1], i[:, 2]] > self.config.occupied_logodds
        return out

    # ------------------------------------------------------------ integration
    def integrate_depth(self, depth: np.ndarray, cam, T_world_cam: np.ndarray, stride: int | None = None,
                        max_range_m: float | None = None) -> IntegrationStats:
        """Integrate a depth image (metres along the optical axis, NaN/<=0 = no return)."""

        depth = np.asarray(depth)
        if depth.shape != (cam.height, cam.width):
            raise InputError(f"depth image is {depth.shape}, camera is {cam.height}x{cam.width}")
        T = np.asarray(T_world_cam, dtype=np.float64)
        s = stride or self.config.pixel_stride
        rays = camera_rays(cam)
        pts = _unproject(np.ascontiguousarray(depth, dtype=np.float32), rays, T[:3, :3].copy(), T[:3, 3].copy(),
                         int(s))
        return self.integrate_rays(T[:3, 3], pts, max_range_m=max_range_m)

    def integrate_rays(self, origin_world, endpoints_world, hit=None,
                       max_range_m: float | None = None) -> IntegrationStats:
        """Integrate rays from one sensor origin (3,) to endpoints (N, 3) in the world frame.

        ``hit`` (N,) bool: False marks a ray that returned nothing (carve only). Endpoints
        beyond ``max_range_m`` are treated as misses up to that range.
        """
        c = self.config
        o = np.asarray(origin_world, dtype=np.float64).reshape(3)
        e = np.ascontiguousarray(endpoints_world, dtype=np.float64).reshape(-1, 3)
        h = np.ones(e.shape[0], dtype=np.bool_) if hit is None else np.ascontiguousarray(hit, dtype=np.bool_)
        self._scan += 1
        if self._scan > 127:  # codes 2*scan and 2*scan+1 must fit in a byte: restart the cycle
            self._stamp.fill(0)
            self._scan = 1
        self.n_scans += 1
        cap = e.shape[0] + 100_000
        flips = np.empty(cap, dtype=np.int64)
        n_cast, n_flip, overflow = _integrate(
            self.logodds, self._stamp, np.uint8(self._scan), self.origin, 1.0 / c.voxel_m, o, e, h,
            float(max_range_m or c.max_range_m), float(c.carve_margin_m), np.float32(c.logodds_hit),
            np.float32(c.logodds_miss), np.float32(c.logodds_min), np.float32(c.logodds_max),
            np.float32(c.occupied_logodds), flips, bool(c.bundled_carving))
        f = flips[:n_flip]
        if n_flip:
            f = np.unique(f)
            now = self.logodds.reshape(-1)[f] > c.occupied_logodds
            occ, free = f[now], f[~now]
        else:
            occ = free = np.zeros(0, dtype=np.int64)
        return IntegrationStats(e.shape[0], int(n_cast), occ, free, bool(overflow))


def depth_points(depth: np.ndarray, cam, T_world_cam: np.ndarray, stride: int = 1) -> np.ndarray:
    """World points (N, 3) of the valid pixels of a depth image (every ``stride``-th pixel in u and v).

    The same points :meth:`VoxelMap.integrate_depth` integrates (for point-cloud maps without carving).
    """

    depth = np.asarray(depth)
    if depth.shape != (cam.height, cam.width):
        raise InputError(f"depth image is {depth.shape}, camera is {cam.height}x{cam.width}")
    T = np.asarray(T_world_cam, dtype=np.float64)
    return _unproject(np.ascontiguousarray(depth, dtype=np.float32), camera_rays(cam), T[:3, :3].copy(),
                      T[:3, 3].copy(), int(stride))


@njit(cache=True)
def _unproject(depth, rays, R, t, stride):
    """World points of the valid pixels of a depth image (every ``stride``-th pixel in each direction)."""
    h, w = depth.shape
    out = np.empty(((h + stride - 1) // stride * ((w + stride - 1) // stride), 3))
    n = 0
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            z = depth[v, u]
            if not (z > 0.0) or not np.isfinite(z):
                continue
            k = v * w + u
            x = rays[k, 0] * z
            y = rays[k, 1] * z
            zz = rays[k, 2] * z
            out[n, 0] = R[0, 0] * x + R[0, 1] * y + R[0, 2] * zz + t[0]
            out[n, 1] = R[1, 0] * x + R[1, 1] * y + R[1, 2] * zz + t[1]
            out[n, 2] = R[2, 0] * x + R[2, 1] * y + R[2, 2] * zz + t[2]
            n += 1
    return out[:n]


@njit(cache=True)
def _integrate(L, stamp, scan, origin, inv_vs, o, ends, hit, max_range, margin, l_hit, l_miss, l_min, l_max,
               l_occ, flips, bundled):
    nx, ny, nz = L.shape
    n = ends.shape[0]
    hit_stamp = np.uint8(2 * scan + 1)
    free_stamp = np.uint8(2 * scan)
    # pass 1: distinct endpoint voxels, marked as hit for this scan
    ray_ok = np.zeros(n, dtype=np.bool_)
    is_hit = np.zeros(n, dtype=np.bool_)
    carve_len = np.zeros(n)
    hx = np.empty(n, dtype=np.int64)
    hy = np.empty(n, dtype=np.int64)
    hz = np.empty(n, dtype=np.int64)
    n_hits = 0
    for i in range(n):
        dx = ends[i, 0] - o[0]
        dy = ends[i, 1] - o[1]
        dz = ends[i, 2] - o[2]
        rng = np.sqrt(dx * dx + dy * dy + dz * dz)
        if not (rng > 1e-6):
            continue
        if hit[i] and rng <= max_range:
            ix = int(np.floor((ends[i, 0] - origin[0]) * inv_vs))
            iy = int(np.floor((ends[i, 1] - origin[1]) * inv_vs))
            iz = int(np.floor((ends[i, 2] - origin[2]) * inv_vs))
            inside = 0 <= ix < nx and 0 <= iy < ny and 0 <= iz < nz
            if inside:
                if stamp[ix, iy, iz] == hit_stamp:
                    continue  # this endpoint voxel already has a ray this scan
                stamp[ix, iy, iz] = hit_stamp
                hx[n_hits] = ix
                hy[n_hits] = iy
                hz[n_hits] = iz
                n_hits += 1
                is_hit[i] = True
            carve_len[i] = rng - margin
        else:
            carve_len[i] = min(rng, max_range)
        ray_ok[i] = True
    # pass 2: carve free space (one miss per voxel per scan, never over this scan's hits)
    n_flip = 0
    overflow = False
    cap = flips.shape[0]
    n_cast = 0
    for i in range(n):
        if not ray_ok[i] or carve_len[i] <= 0:
            continue
        n_cast += 1
        dx = ends[i, 0] - o[0]
        dy = ends[i, 1] - o[1]
        dz = ends[i, 2] - o[2]
        rng = np.sqrt(dx * dx + dy * dy + dz * dz)
        ux, uy, uz = dx / rng, dy / rng, dz / rng
        # ray in voxel coordinates
        px = (o[0] - origin[0]) * inv_vs
        py = (o[1] - origin[1]) * inv_vs
        pz = (o[2] - origin[2]) * inv_vs
        t_end = carve_len[i] * inv_vs
        if bundled:
            # walk back from the end of the carved segment toward the sensor
            px += ux * t_end
            py += uy * t_end
            pz += uz * t_end
            ux, uy, uz = -ux, -uy, -uz
        # clip [0, t_end] to the grid box
        t0 = 0.0
        t1 = t_end
        ok = True
        for ax in range(3):
            if ax == 0:
                p, u, hi = px, ux, nx
            elif ax == 1:
                p, u, hi = py, uy, ny
            else:
                p, u, hi = pz, uz, nz
            if abs(u) < 1e-12:
                if p < 0.0 or p >= hi:
                    ok = False
                    break
            else:
                ta = (0.0 - p) / u
                tb = (hi - p) / u
                if ta > tb:
                    ta, tb = tb, ta
                if ta > t0:
                    t0 = ta
                if tb < t1:
                    t1 = tb
        if not ok or t0 >= t1:
            continue
        # starting voxel (nudge inside)
        ts = t0 + 1e-6
        cx = px + ts * ux
        cy = py + ts * uy
        cz = pz + ts * uz
        ix = min(max(int(np.floor(cx)), 0), nx - 1)
        iy = min(max(int(np.floor(cy)), 0), ny - 1)
        iz = min(max(int(np.floor(cz)), 0), nz - 1)
        sx = 1 if ux > 0 else -1
        sy = 1 if uy > 0 else -1
        sz = 1 if uz > 0 else -1
        big = 1e30
        if abs(ux) > 1e-12:
            tmx = ts + ((ix + (1 if sx > 0 else 0)) - cx) / ux
            tdx = abs(1.0 / ux)
        else:
            tmx = big
            tdx = big
        if abs(uy) > 1e-12:
            tmy = ts + ((iy + (1 if sy > 0 else 0)) - cy) / uy
            tdy = abs(1.0 / uy)
        else:
            tmy = big
            tdy = big
        if abs(uz) > 1e-12:
            tmz = ts + ((iz + (1 if sz > 0 else 0)) - cz) / uz
            tdz = abs(1.0 / uz)
        else:
            tmz = big
            tdz = big
        t = ts
        Lf = L.reshape(-1)
        Sf = stamp.reshape(-1)
        strx = sx * ny * nz
        stry = sy * nz
        strz = sz
        idx = (ix * ny + iy) * nz + iz
        while t < t1:
            st = Sf[idx]
            if bundled and st == free_stamp:
                break  # joined a path another ray of this scan already carved toward the sensor
            if st != hit_stamp and st != free_stamp:
                Sf[idx] = free_stamp
                before = Lf[idx]
                v = before + l_miss
                if v < l_min:
                    v = l_min
                Lf[idx] = v
                if before > l_occ and v <= l_occ:
                    if n_flip < cap:
                        flips[n_flip] = idx
                        n_flip += 1
                    else:
                        overflow = True
            if tmx < tmy:
                if tmx < tmz:
                    t = tmx
                    ix += sx
                    idx += strx
                    tmx += tdx
                    if ix < 0 or ix >= nx:
                        break
                else:
                    t = tmz
                    iz += sz
                    idx += strz
                    tmz += tdz
                    if iz < 0 or iz >= nz:
                        break
            else:
                if tmy < tmz:
                    t = tmy
                    iy += sy
                    idx += stry
                    tmy += tdy
                    if iy < 0 or iy >= ny:
                        break
                else:
                    t = tmz
                    iz += sz
                    idx += strz
                    tmz += tdz
                    if iz < 0 or iz >= nz:
                        break
    # pass 3: hits
    for k in range(n_hits):
        ix, iy, iz = hx[k], hy[k], hz[k]
        before = L[ix, iy, iz]
        v = before + l_hit
        if v > l_max:
            v = l_max
        L[ix, iy, iz] = v
        if before <= l_occ and v > l_occ:
            if n_flip < cap:
                flips[n_flip] = (ix * ny + iy) * nz + iz
                n_flip += 1
            else:
                overflow = True
    return n_cast, n_flip, overflow
