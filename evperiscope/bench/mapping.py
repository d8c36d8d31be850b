"""``evperiscope bench mapping``: depth frames integrated per second, and the rest of the mapping stack.

Frames are rendered once from the ``orchard`` scene along the UGV's drive line
(UAV 1.85 m above the ground, forward depth camera 640 x 360, 12 m range),
then integrated into a fresh 0.1 m map (8 m range, as in ``eval mapping``); only the integration is timed:
every pixel, every 2nd pixel, and every pixel with bundled carving (``MapConfig.bundled_carving``). All
kernels are single-threaded numba (one core); they are compiled (cached) and
warmed up before timing. Also timed: rendering a depth frame, a LiDAR sweep
cast + integration, 2.5D grid + A* and a motion-primitive plan.
"""

from __future__ import annotations

import time

import numpy as np

from ..geometry import make_T
from ..mapping.astar import astar, simplify_path
from ..mapping.grid2d import Grid2D
from ..mapping.occupancy import MapConfig, VoxelMap
from ..mapping.primitives import PrimitivePlanner
from ..report import Report
from ..sim.world import World, render_depth
from ..sim.world_sensors import UgvLidar, uav_depth_sensor


def _timeit(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def report(frames: int = 40) -> Report:
    """Time ``frames`` depth-frame integrations and the other mapping stages."""
    n = max(2, int(frames))
    world = World.scene("orchard")
    sensor = uav_depth_sensor(seed=0)
    cam = sensor.cam
    frames = []
    for i in range(n + 1):
        T_w_uav = make_T(np.eye(3), (-2.0 + 0.08 * i, 0.05 * np.sin(i), 1.85))  # 0.8 m/s at 10 Hz
        frames.append(sensor.render(world, T_w_uav))
    res = {}
    valid = float(np.mean([np.isfinite(d).mean() for d, _ in frames]))
    variants = {"all pixels": (1, False), "every 2nd (u, v)": (2, False), "all pixels, bundled carving": (1, True)}
    for label, (stride, bundled) in variants.items():
        vmap = VoxelMap.around(world.bounds, (-0.3, 5.5), MapConfig(max_range_m=8.0, bundled_carving=bundled))
        vmap.integrate_depth(frames[0][0], cam, frames[0][1], stride=stride)  # warm-up / compile
        t0 = time.perf_counter()
        c0 = time.process_time()
        n_cast = 0
        for d, T in frames[1:]:
            st = vmap.integrate_depth(d, cam, T, stride=stride)
            n_cast += st.n_cast
        wall = (time.perf_counter() - t0) / n
        cpu = (time.process_time() - c0) / n
        res[label] = {"ms_wall": wall * 1e3, "ms_cpu": cpu * 1e3, "fps_wall": 1.0 / wall,
                                            "fps_cpu": 1.0 / cpu, "rays_cast_per_frame": n_cast / n}
    T0 = frames[0][1]
    res["render_depth"] = {"ms_wall": _timeit(lambda: render_depth(world, T0, cam, 12.0), 10) * 1e3}
    lidar = UgvLidar()
    T_ugv = make_T(np.eye(3), (10.0, 0.0, 0.0))
    lidar.scan(world, T_ugv)
    res["lidar_cast"] = {"ms_wall": _timeit(lambda: lidar.scan(world, T_ugv), 5) * 1e3}
    o, e, h, _ = lidar.scan(world, T_ugv)
    vmap = VoxelMap.around(world.bounds, (-0.3, 5.5), MapConfig(max_range_m=12.0))
    vmap.integrate_rays(o, e, h, max_range_m=40.0)
    res["lidar_integrate"] = {"ms_wall": _timeit(lambda: vmap.integrate_rays(o, e, h, max_range_m=40.0), 5) * 1e3}
    for d, T in frames:
        vmap.integrate_depth(d, cam, T)
    grid = Grid2D.from_voxels(vmap)
    s, g = grid.cell_of([0.0, 0.0])[0], grid.cell_of([30.0, 0.0])[0]
    astar(grid.cost, s, g)
    res["grid2d"] = {"ms_wall": _timeit(lambda: Grid2D.from_voxels(vmap), 3) * 1e3, "cells": int(grid.cost.size)}
    res["astar_30m"] = {"ms_wall": _timeit(lambda: astar(grid.cost, s, g), 3) * 1e3}
    cells, _ = astar(grid.cost, s, g)
    path = simplify_path(grid.center_of(cells)) if cells is not None else np.array([[0.0, 0.0], [30.0, 0.0]])
    planner = PrimitivePlanner()
    res["primitives_plan"] = {"ms_wall": _timeit(lambda: planner.plan((0.0, 0.0, 0.0, 0.5), grid, path,
                                                                       (30.0, 0.0)), 3) * 1e3}
    rep = Report("evperiscope bench mapping: one core, orchard, 0.1 m voxels")
    t = rep.table(f"Depth integration, 640x360 frames ({valid * 100:.0f} % valid pixels), log-odds + carving",
                  ["pixels used", "ms/frame (wall)", "ms/frame (cpu)", "frames/s (wall)", "frames/s (cpu)",
                   "rays cast/frame"])
    for label in variants:
        r = res[label]
        t.add(label, r["ms_wall"], r["ms_cpu"], r["fps_wall"], r["fps_cpu"], r["rays_cast_per_frame"])
    t2 = rep.table("Other stages", ["stage", "ms (wall)"])
    for k in ("render_depth", "lidar_cast", "lidar_integrate", "grid2d", "astar_30m", "primitives_plan"):
        t2.add(k, res[k]["ms_wall"])
    r = res["all pixels"]
    rep.notes.append(f"full-resolution exact integration {r['fps_cpu']:.1f} frames/s of CPU time, {r['fps_wall']:.1f} "
                     "wall (target >= 30 on one core); wall time on a shared machine includes other load")
    rep.data = res
    return rep
