"""The simulated outdoor world: flat ground, tall grass and trees.

Geometry is analytic (a ground plane, vertical cylinder trunks, ellipsoid
crowns, axis-aligned boxes of grass), so ray casting is exact and cheap and the
ground-truth occupancy of any voxel grid can be computed from a signed
distance. Everything is in the ENU ``world`` frame, metres.

Grass is a *participating medium*, not a surface: a ray that enters a grass box
travels an exponentially distributed distance (mean ``1 / density``) before it
hits a blade. This is what blocks a camera or LiDAR sitting inside tall grass
while a camera above it sees the grass top. The draw is a deterministic hash of
(seed, ray index), so a render is reproducible for a given ``seed``.

Scenes (:meth:`World.scene`):

* ``orchard``: rows of trees beside the UGV's drive line in a grass field (mapping experiment;
  :func:`orchard_world` sets how far the block and the field extend).
* ``foliage``: a field of tall grass with a tree between the UGV and a waypoint
  behind it (localization-under-occlusion loop and closed-loop navigation).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..camera import camera_rays
from ..errors import InputError

# hit classes returned by :func:`cast_rays`
HIT_NONE, HIT_GROUND, HIT_TRUNK, HIT_CROWN, HIT_GRASS = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class Tree:
    """A tree: a vertical cylinder trunk from the ground and an ellipsoid crown."""

    x_m: float
    y_m: float
    trunk_radius_m: float = 0.18
    trunk_height_m: float = 1.8
    crown_center_z_m: float = 2.8
    crown_radius_m: float = 1.3
    """Horizontal semi-axis of the crown ellipsoid."""
    crown_half_height_m: float = 1.1
    """Vertical semi-axis of the crown ellipsoid."""

    def as_row(self) -> list[float]:
        return [self.x_m, self.y_m, self.trunk_radius_m, self.trunk_height_m, self.crown_center_z_m,
                self.crown_radius_m, self.crown_half_height_m]


@dataclass(frozen=True)
class GrassPatch:
    """An axis-aligned box of tall grass standing on the ground."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    height_m: float = 1.0
    density_per_m: float = 5.0
    """Extinction coefficient: mean free path of a ray inside the grass is 1 / density."""

    def as_row(self) -> list[float]:
        return [self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m, self.height_m, self.density_per_m]


@dataclass(frozen=True)
class World:
    """Ground plane + trees + grass. ``bounds`` = (x_min, x_max, y_min, y_max) of the area of interest."""

    trees: tuple[Tree, ...] = ()
    grass: tuple[GrassPatch, ...] = ()
    ground_z_m: float = 0.0
    bounds: tuple[float, float, float, float] = (-10.0, 10.0, -10.0, 10.0)
    name: str = "custom"
    ugv_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """UGV start (x, y, yaw) of the scene's experiment."""
    waypoint: tuple[float, float] | None = None
    """Navigation goal (x, y), when the scene has one."""
    drive_path: tuple[tuple[float, float], ...] = ()
    """Teleoperation path (x, y) waypoints the UGV follows in the scene's mapping/localization run."""
    max_height_m: float = field(default=0.0)

    def __post_init__(self) -> None:
        top = max([t.crown_center_z_m + t.crown_half_height_m for t in self.trees] +
                  [g.height_m for g in self.grass] + [1.0])
        object.__setattr__(self, "max_height_m", float(top) + self.ground_z_m)

    # ------------------------------------------------------------ arrays for the kernels
    @functools.cached_property
    def tree_array(self) -> np.ndarray:
        a = np.array([t.as_row() for t in self.trees], dtype=np.float64).reshape(-1, 7)
        a[:, 4] += self.ground_z_m
        a[:, 3] += self.ground_z_m  # trunk top as an absolute height
        return a

    @functools.cached_property
    def grass_array(self) -> np.ndarray:
        a = np.array([g.as_row() for g in self.grass], dtype=np.float64).reshape(-1, 6)
        a[:, 4] += self.ground_z_m
        return a

    # ------------------------------------------------------------ scenes
    @staticmethod
    def scene(name: str, seed: int = 0) -> "World":
        """A named scene; ``seed`` jitters the layout (seed 0 is the reference layout)."""
        if name == "orchard":
            return _orchard(seed)
        if name == "foliage":
            return _foliage(seed)
        raise InputError(f"unknown world scene {name!r}; choose from: orchard, foliage")

    @staticmethod
    def scene_names() -> list[str]:
        return ["orchard", "foliage"]

    # ------------------------------------------------------------ queries
    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_range_m: float, seed: int = 0,
             grass: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays: ``origins`` (N,3) or (3,), unit ``dirs`` (N,3).

        Returns (range (N,) float64, inf where nothing is hit within ``max_range_m``;
        hit class (N,) int8, one of HIT_*).
        """
        d = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
        o = np.ascontiguousarray(origins, dtype=np.float64)
        if o.ndim == 1:
            o = np.broadcast_to(o, d.shape)
        o = np.ascontiguousarray(o).reshape(-1, 3)
        g = self.grass_array if grass else np.zeros((0, 6))
        return cast_rays(o, d, float(max_range_m), self.tree_array, g, float(self.ground_z_m),
                         np.uint64(seed & 0xFFFFFFFFFFFF))

    def sdf(self, pts: np.ndarray, grass: bool = True, ground: bool = True) -> np.ndarray:
        """Signed distance (N,) of points (N,3) to the nearest solid (negative inside).

        Solids: the ground half-space, trunks (capped cylinders), crowns
        (ellipsoids, approximate distance) and, when ``grass``, the grass boxes.
        """
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        d = p[:, 2] - self.ground_z_m if ground else np.full(p.shape[0], np.inf)
        for t in self.tree_array:
            d = np.minimum(d, _sdf_trunk(p, t))
            d = np.minimum(d, _sdf_ellipsoid(p, t))
        if grass:
            for g in self.grass_array:
                d = np.minimum(d, _sdf_box(p, g))
        return d

    def height_at(self, xy: np.ndarray, grass: bool = False) -> np.ndarray:
        """Top height (N,) of the solid column above each (x, y) (ground, trunk, crown[, grass])."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        h = np.full(xy.shape[0], self.ground_z_m)
        for t in self.tree_array:
            r2 = (xy[:, 0] - t[0]) ** 2 + (xy[:, 1] - t[1]) ** 2
            h = np.where(r2 <= t[2] ** 2, np.maximum(h, t[3]), h)
            s = 1.0 - r2 / t[5] ** 2
            top = t[4] + t[6] * np.sqrt(np.clip(s, 0.0, None))
            h = np.where(s > 0, np.maximum(h, top), h)
        if grass:
            for g in self.grass_array:
                inside = (xy[:, 0] >= g[0]) & (xy[:, 0] <= g[1]) & (xy[:, 1] >= g[2]) & (xy[:, 1] <= g[3])
                h = np.where(inside, np.maximum(h, g[4]), h)
        return h

    def ugv_collides(self, xy, radius_m: float) -> np.ndarray:
        """True where a disc of ``radius_m`` at (x, y) overlaps a tree trunk."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        hit = np.zeros(xy.shape[0], dtype=bool)
        for t in self.tree_array:
            hit |= np.hypot(xy[:, 0] - t[0], xy[:, 1] - t[1]) < t[2] + radius_m
        return hit

    def point_in_solid(self, pts, radius_m: float = 0.0, grass: bool = False) -> np.ndarray:
        """True where a sphere of ``radius_m`` around each point touches a tree (or grass)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        d = np.full(p.shape[0], np.inf)
        for t in self.tree_array:
            d = np.minimum(d, np.minimum(_sdf_trunk(p, t), _sdf_ellipsoid(p, t)))
        if grass:
            for g in self.grass_array:
                d = np.minimum(d, _sdf_box(p, g))
        return d < radius_m

    def in_grass(self, xy) -> np.ndarray:
        """True where (x, y) is inside a grass patch."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.zeros(xy.shape[0], dtype=bool)
        for g in self.grass_array:
            out |= (xy[:, 0] >= g[0]) & (xy[:, 0] <= g[1]) & (xy[:, 1] >= g[2]) & (xy[:, 1] <= g[3])
        return out

    def occupancy_truth(self, origin: np.ndarray, shape: tuple[int, int, int], voxel_m: float,
                        grass: bool = True) -> np.ndarray:
        """Ground-truth occupancy of a voxel grid: a voxel is occupied when it touches a solid.

        ``origin`` is the world position of the grid's corner (voxel (0,0,0) spans
        origin .. origin + voxel_m). "Touches" = signed distance at the centre at
        most half the voxel diagonal. Returns a bool array of ``shape``.
        """
        nx, ny, nz = shape
        origin = np.asarray(origin, dtype=np.float64)
        half_diag = 0.5 * np.sqrt(3.0) * voxel_m
        out = np.zeros(shape, dtype=bool)
        xs = origin[0] + (np.arange(nx) + 0.5) * voxel_m
        ys = origin[1] + (np.arange(ny) + 0.5) * voxel_m
        zs = origin[2] + (np.arange(nz) + 0.5) * voxel_m
        Y, Z = np.meshgrid(ys, zs, indexing="ij")
        for i, x in enumerate(xs):
            pts = np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], axis=1)
            out[i] = (self.sdf(pts, grass=grass) <= half_diag).reshape(ny, nz)
        return out


# ---------------------------------------------------------------- scenes

ORCHARD_OUTER_ROWS = 6
"""Rows of the orchard block beyond the mapped four on each side (6 m apart: out to 45 m from the drive line)."""
ORCHARD_FIELD_MARGIN_M = 45.0
"""How far the grass field reaches beyond the mapped block (m)."""


def _orchard(seed: int, outer_rows: int = ORCHARD_OUTER_ROWS,
             field_margin_m: float = ORCHARD_FIELD_MARGIN_M) -> World:
    """An orchard block with rows 6 m apart along +x; the UGV drives between the rows at y = -3 and +3.

    ``bounds`` (the area of interest every dense map covers) holds the four middle rows (y = -9..9).
    The block goes on beyond them: ``outer_rows`` more rows each side (default 6, out to +-45 m: past the
    40 m reach of the OS0-128, so no sensor sees an edge of the block sideways), and the orchard floor,
    unmown grass 0.5 m tall (a sparse medium: mean free path 0.25 m), reaches ``field_margin_m`` beyond the
    area of interest (default 45 m). ``outer_rows=0, field_margin_m=0`` is a 4-row block whose
    field ends at the area of interest. The four middle rows are the same for any ``outer_rows``
    (they draw their seed jitter first).
    """
    rng = np.random.default_rng(seed)
    trees = []
    for row, y in enumerate((-9.0, -3.0, 3.0, 9.0)):
        for i in range(8):
            jx, jy = (rng.uniform(-0.3, 0.3, 2) if seed else (0.0, 0.0))
            k = (i * 7 + row * 3) % 3
            trees.append(Tree(x_m=2.0 + 4.0 * i + jx + (1.0 if row % 2 else 0.0), y_m=y + jy,
                              trunk_radius_m=0.15 + 0.02 * k, trunk_height_m=1.6,
                              crown_center_z_m=2.9 + 0.2 * (k - 1), crown_radius_m=1.4, crown_half_height_m=1.2))
    for j in range(1, int(outer_rows) + 1):
        for row, y in ((-j, -9.0 - 6.0 * j), (3 + j, 9.0 + 6.0 * j)):  # same alternation of the x offset
            for i in range(8):
                jx, jy = (rng.uniform(-0.3, 0.3, 2) if seed else (0.0, 0.0))
                k = (i * 7 + row * 3) % 3
                trees.append(Tree(x_m=2.0 + 4.0 * i + jx + (1.0 if row % 2 else 0.0), y_m=y + jy,
                                  trunk_radius_m=0.15 + 0.02 * k, trunk_height_m=1.6,
                                  crown_center_z_m=2.9 + 0.2 * (k - 1), crown_radius_m=1.4,
                                  crown_half_height_m=1.2))
    m = float(field_margin_m)
    grass = (GrassPatch(-4.0 - m, 37.0 + m, -12.0 - m, 12.0 + m, height_m=0.5, density_per_m=4.0),)
    return World(trees=tuple(trees), grass=grass, bounds=(-4.0, 37.0, -12.0, 12.0), name="orchard",
                 ugv_start=(-2.0, 0.0, 0.0), waypoint=None,
                 drive_path=((-2.0, 0.0), (33.0, 0.0)))


def orchard_world(seed: int = 0, outer_rows: int = ORCHARD_OUTER_ROWS,
                  field_margin_m: float = ORCHARD_FIELD_MARGIN_M) -> World:
    """The ``orchard`` scene with a chosen extent (see :func:`_orchard`); ``World.scene("orchard")`` = defaults."""
    if outer_rows < 0 or not field_margin_m >= 0:
        raise InputError(f"outer_rows and field_margin_m must be >= 0, got {outer_rows}, {field_margin_m}")
    return _orchard(seed, int(outer_rows), float(field_margin_m))


def _foliage(seed: int) -> World:
    rng = np.random.default_rng(seed)
    j = rng.uniform(-1.0, 1.0, 4) if seed else np.zeros(4)
    main = Tree(x_m=6.0 + 0.5 * j[0], y_m=0.0 + 0.4 * j[1], trunk_radius_m=0.2, trunk_height_m=1.7,
                crown_center_z_m=2.7, crown_radius_m=1.2, crown_half_height_m=1.0)
    others = (Tree(x_m=3.0, y_m=5.0, crown_radius_m=1.3), Tree(x_m=10.0, y_m=-5.0, crown_radius_m=1.4),
              Tree(x_m=-3.0, y_m=-4.5, crown_radius_m=1.1))
    grass = (GrassPatch(-6.0, 15.0, -7.0, 7.0, height_m=1.0 + 0.1 * j[2], density_per_m=5.0),)
    wp = (11.0 + 0.5 * j[3], 0.3 * j[1])
    loop = tuple((float(4.0 + 4.5 * np.cos(a)), float(3.0 * np.sin(a) - 1.5))
                 for a in np.linspace(-np.pi, np.pi, 41))
    return World(trees=(main,) + others, grass=grass, bounds=(-8.0, 17.0, -9.0, 9.0), name="foliage",
                 ugv_start=(0.0, 0.0, 0.0), waypoint=wp, drive_path=loop)


# ---------------------------------------------------------------- signed distances (numpy)

def _sdf_trunk(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    r = np.hypot(p[:, 0] - t[0], p[:, 1] - t[1]) - t[2]
    zc = 0.5 * t[3]
    h = np.abs(p[:, 2] - zc) - 0.5 * t[3]
    return np.minimum(np.maximum(r, h), 0.0) + np.hypot(np.maximum(r, 0.0), np.maximum(h, 0.0))


def _sdf_ellipsoid(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    rad = np.array([t[5], t[5], t[6]])
    q = (p - np.array([t[0], t[1], t[4]])) / rad
    k0 = np.linalg.norm(q, axis=1)
    k1 = np.linalg.norm(q / rad, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(k1 > 1e-12, k0 * (k0 - 1.0) / k1, -min(t[5], t[6]))
    return d


def _sdf_box(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    c = np.array([0.5 * (g[0] + g[1]), 0.5 * (g[2] + g[3]), 0.5 * g[4]])
    h = np.array([0.5 * (g[1] - g[0]), 0.5 * (g[3] - g[2]), 0.5 * g[4]])
    q = np.abs(p - c) - h
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


# ---------------------------------------------------------------- ray casting (numba)

@njit(cache=True)
def _hash_uniform(seed, i):
    z = seed * np.uint64(0x9E3779B97F4A7C15) + np.uint64(i) + np.uint64(0x632BE59BD9B4E019)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(11)) + np.uint64(1)) * (1.0 / 9007199254740993.0)  # (0, 1]


@njit(cache=True)
def _cast_one(ox, oy, oz, dx, dy, dz, i, max_range, trees, grass, ground_z, seed):
    """Nearest hit of one ray (unit direction): (range, class); class 0 = nothing within max_range."""
    best = max_range
    c = 0
    # ground plane
    if dz < -1e-12:
        t = (ground_z - oz) / dz
        if 0.0 <= t < best:
            best = t
            c = 1
    a2 = dx * dx + dy * dy
    for k in range(trees.shape[0]):
        tx, ty = trees[k, 0], trees[k, 1]
        rx, ry = ox - tx, oy - ty
        # bounding cylinder cull (crown radius)
        rb = max(trees[k, 5], trees[k, 2])
        if a2 > 1e-12:
            tc = -(rx * dx + ry * dy) / a2
            if tc < 0.0:
                tc = 0.0
            px, py = rx + tc * dx, ry + tc * dy
            if px * px + py * py > rb * rb and (rx * rx + ry * ry) > rb * rb:
                continue
        # trunk: vertical cylinder, z in [ground, trunk_top]
        rt = trees[k, 2]
        if a2 > 1e-12:
            b = rx * dx + ry * dy
            cc = rx * rx + ry * ry - rt * rt
            disc = b * b - a2 * cc
            if disc >= 0.0:
                sq = np.sqrt(disc)
                t = (-b - sq) / a2
                if t < 0.0:
                    t = (-b + sq) / a2
                if 0.0 <= t < best:
                    z = oz + t * dz
                    if ground_z <= z <= trees[k, 3]:
                        best = t
                        c = 2
        # crown: ellipsoid, scale z to a sphere of radius rxy
        s = trees[k, 5] / trees[k, 6]
        qz = (oz - trees[k, 4]) * s
        ez = dz * s
        A = a2 + ez * ez
        B = rx * dx + ry * dy + qz * ez
        C = rx * rx + ry * ry + qz * qz - trees[k, 5] * trees[k, 5]
        disc = B * B - A * C
        if disc >= 0.0 and A > 1e-18:
            sq = np.sqrt(disc)
            t = (-B - sq) / A
            if t < 0.0:
                t = (-B + sq) / A if C < 0.0 else -1.0
                if C < 0.0:
                    t = 0.0  # origin inside the crown: immediate return
            if 0.0 <= t < best:
                best = t
                c = 3
    # grass boxes: exponential free path inside
    for k in range(grass.shape[0]):
        tmin, tmax = 0.0, best
        ok = True
        for ax in range(3):
            if ax == 0:
                o, d, lo, hi = ox, dx, grass[k, 0], grass[k, 1]
            elif ax == 1:
                o, d, lo, hi = oy, dy, grass[k, 2], grass[k, 3]
            else:
                o, d, lo, hi = oz, dz, ground_z, grass[k, 4]
            if abs(d) < 1e-12:
                if o < lo or o > hi:
                    ok = False
                    break
            else:
                t1 = (lo - o) / d
                t2 = (hi - o) / d
                if t1 > t2:
                    t1, t2 = t2, t1
                if t1 > tmin:
                    tmin = t1
                if t2 < tmax:
                    tmax = t2
                if tmin > tmax:
                    ok = False
                    break
        if ok and tmax > tmin:
            u = _hash_uniform(seed + np.uint64(k) * np.uint64(1000003), i)
            t = tmin - np.log(u) / grass[k, 5]
            if t < best and t < tmax:
                best = t
                c = 4
    return best, c


@njit(cache=True)
def cast_rays(origins, dirs, max_range, trees, grass, ground_z, seed):
    """Nearest hit of each ray (unit dirs). Returns (range or inf, hit class int8)."""
    n = dirs.shape[0]
    out = np.full(n, np.inf)
    cls = np.zeros(n, dtype=np.int8)
    for i in range(n):
        r, c = _cast_one(origins[i, 0], origins[i, 1], origins[i, 2], dirs[i, 0], dirs[i, 1], dirs[i, 2], i,
                         max_range, trees, grass, ground_z, seed)
        if c != 0:
            out[i] = r
            cls[i] = c
    return out, cls


@njit(cache=True)
def cast_camera(rays_c, R, t, max_range, trees, grass, ground_z, seed):
    """Render: rays_c (N,3) camera-frame directions with z = 1; returns (z-depth or NaN, class)."""
    n = rays_c.shape[0]
    depth = np.full(n, np.nan, dtype=np.float32)
    cls = np.zeros(n, dtype=np.uint8)
    for i in range(n):
        a, b, c3 = rays_c[i, 0], rays_c[i, 1], rays_c[i, 2]
        nrm = np.sqrt(a * a + b * b + c3 * c3)
        a /= nrm
        b /= nrm
        c3 /= nrm
        dx = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c3
        dy = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c3
        dz = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c3
        r, c = _cast_one(t[0], t[1], t[2], dx, dy, dz, i, max_range, trees, grass, ground_z, seed)
        if c != 0:
            depth[i] = r / nrm * rays_c[i, 2]
            cls[i] = c
    return depth, cls


def render_depth(world: World, T_world_cam: np.ndarray, cam, max_range_m: float = 10.0, seed: int = 0,
                 grass: bool = True, return_class: bool = False):
    """Depth image (float32 HxW, metres along the optical axis, NaN = no return within ``max_range_m``).

    ``T_world_cam`` is the pose of an OpenCV camera (z = optical axis).
    ``max_range_m`` bounds the Euclidean range of a return. ``seed`` draws the
    grass blades (vary it per frame for moving grass). With ``return_class`` also
    returns the per-pixel hit class (uint8, HIT_*).
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"T_world_cam must be a finite 4x4 transform, got shape {T.shape}")
    g = world.grass_array if grass else np.zeros((0, 6))
    depth, cls = cast_camera(camera_rays(cam), T[:3, :3].copy(), T[:3, 3].copy(), float(max_range_m),
                             world.tree_array, g, float(world.ground_z_m), np.uint64(seed & 0xFFFFFFFFFFFF))
    depth = depth.reshape(cam.height, cam.width)
    if return_class:
        return depth, cls.reshape(cam.height, cam.width)
    return depth
