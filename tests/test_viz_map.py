"""Map tiles of the Rerun bridge: the changed tiles of an integration against a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest

from evperiscope.mapping.occupancy import MapConfig, VoxelMap
from evperiscope.viz.map_logger import tile_update


def _reference(vmap, changed_linear, tile_m):
    """Every tile holding a changed voxel -> the occupied voxel centres in it (whole-map scan)."""
    per = max(1, int(round(tile_m / vmap.voxel_m)))
    ij = vmap.unravel(changed_linear)[:, :2] // per
    occ = vmap.occupied()
    out = {}
    for ti, tj in {(int(a), int(b)) for a, b in ij}:
        idx = np.argwhere(occ)
        keep = (idx[:, 0] // per == ti) & (idx[:, 1] // per == tj)
        out[(ti, tj)] = vmap.centers(idx[keep]).astype(np.float32)
    return out


@pytest.mark.parametrize("tile_m", [0.5, 2.0, 3.0])
def test_changed_tiles_equal_a_whole_map_scan(tile_m):
    rng = np.random.default_rng(int(tile_m * 10))
    vmap = VoxelMap((0.0, 0.0, 0.0), (7.3, 5.1, 2.0), MapConfig(max_range_m=20.0))
    o = np.array([[3.6, 2.5, 1.0]])
    for _ in range(3):  # rays into random points: hits become occupied, carving frees others
        ends = rng.uniform([0.2, 0.2, 0.1], [7.1, 4.9, 1.9], (400, 3))
        st = vmap.integrate_rays(o[0], ends, np.ones(len(ends), bool), max_range_m=20.0)
        changed = np.concatenate([np.asarray(st.became_occupied, np.int64), np.asarray(st.became_free, np.int64)])
        got = tile_update(vmap, st, tile_m)
        if changed.size == 0:
            assert got is None
            continue
        ref = _reference(vmap, changed, tile_m)
        assert got["voxel_m"] == pytest.approx(vmap.voxel_m)
        assert set(got["tiles"]) == set(ref)
        for k, c in ref.items():
            np.testing.assert_array_equal(np.sort(got["tiles"][k], axis=0), np.sort(c, axis=0))
    assert sum(len(c) for c in tile_update(vmap, None, tile_m)["tiles"].values()) == vmap.occupied_count()
