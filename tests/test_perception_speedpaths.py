"""The fast paths (incremental decay image, fused threshold, box-only morphology) against dense references.

The reference is the paper written out in full: a float64 image of every pixel multiplied by
exp(-window/tau) each window, each event added with exp(-(t_end - t_i)/tau) times its undistortion
weight, pixels at or below ``nonzero_floor`` set to zero, mean + k std (capped) of the non-zero pixels,
OpenCV opening and dilation on the whole image.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from evperiscope.bench.pipeline import PropellerEvents, hover_windows
from evperiscope.events import EVENT_DTYPE, Window
from evperiscope.geometry import T_from_pose
from evperiscope.perception import fastdecay
from evperiscope.perception.fastdecay import FastDecay
from evperiscope.perception.segment import PEAK_FRACTION, clean_roi, roi_margin
from evperiscope.pipeline import Pipeline

from decay_oracle import threshold

REL = 1e-5


class DenseReference:
    """Straightforward float64 decay image + threshold + full-image morphology."""

    def __init__(self, width, height, table, floor, tau_ms):
        self.W, self.H = width, height
        self.table = table
        self.floor = floor
        self.tau_us = tau_ms * 1000.0
        self.S = np.zeros(width * height, dtype=np.float64)

    def window(self, ev, t0_us, t1_us):
        self.S *= math.exp(-(t1_us - t0_us) / self.tau_us)
        x = ev["x"].astype(np.intp)
        y = ev["y"].astype(np.intp)
        wgt = np.exp(-(t1_us - ev["t"].astype(np.float64)) / self.tau_us)
        if self.table is None:
            np.add.at(self.S, y * self.W + x, wgt)
        else:
            u, v, w = self.table
            uu, vv = u[y, x].astype(np.intp), v[y, x].astype(np.intp)
            ok = uu >= 0
            np.add.at(self.S, vv[ok] * self.W + uu[ok], wgt[ok] * w[y[ok], x[ok]])
        self.S[self.S <= self.floor] = 0.0
        return self.S.reshape(self.H, self.W)

    def stats(self, k):
        nz = self.S[self.S > 0]
        if nz.size == 0:
            return 0.0, 0.0, 0.0, 0.0
        return nz.mean(), nz.std(), nz.max(), threshold(nz.mean(), nz.std(), nz.max(), k)


def _mixed_stream(n_windows, seed, window_us=5000, t0_us=1_700_000_000_000_000):
    """Windows of a hover whose rate jumps (20 Mev/s, a burst of uniform noise, 0.3 Mev/s, nothing, 3 Mev/s):
    the threshold falls by far more than one window's decay (the full-scan path) and pixels die in bulk."""
    rng = np.random.default_rng(seed)
    T = T_from_pose(0.05, -0.03, 1.5, 0.02, -0.01, 0.4)
    gens = {r: PropellerEvents(rate_ev_s=r, noise_frac=0.05, seed=seed + i) for i, r in enumerate((2e7, 3e5, 3e6))}
    for k in range(n_windows):
        a, b = t0_us + k * window_us, t0_us + (k + 1) * window_us
        if k < 12:
            ev = gens[2e7].events(a, b, T)
        elif k == 12:
            n = 60_000
            ev = np.zeros(n, dtype=EVENT_DTYPE)
            ev["x"] = rng.integers(0, 640, n)
            ev["y"] = rng.integers(0, 480, n)
            ev["t"] = np.sort(rng.integers(a, b, n))
        elif k < 30:
            ev = gens[3e5].events(a, b, T)
        elif k < 36:
            ev = np.zeros(0, dtype=EVENT_DTYPE)
        else:
            ev = gens[3e6].events(a, b, T)
        yield Window(k, a, b, ev)


def _check_image(got, ref, floor):
    """Same non-zero set (up to pixels at the floor itself) and the same values to REL."""
    both = (got > 0) & (ref > 0)
    only = (got > 0) != (ref > 0)
    assert both.sum() > 0
    np.testing.assert_allclose(got[both], ref[both], rtol=REL, atol=0)
    # a pixel in one set only must sit at the floor (float32 vs float64 rounding of the same value)
    assert np.all(np.maximum(got, ref)[only] <= floor * (1 + REL)), "non-zero sets differ away from the floor"


@pytest.mark.parametrize("undistort, raw_sum", [(True, "auto"), (False, "auto"), (True, "always"), (True, "never")])
def test_fast_decay_equals_a_dense_float64_iir_and_its_threshold(undistort, raw_sum, monkeypatch):
    # both scatters (per event, and time weights summed per raw pixel first) against the reference
    if raw_sum != "auto":
        monkeypatch.setattr(fastdecay, "RAW_SUM_EVENTS_PER_PIXEL", 0 if raw_sum == "always" else 10**9)
    pl = Pipeline()
    pc = pl.config.perception
    W, H = pl.camera.width, pl.camera.height
    table = pl.undistort_table if undistort else None
    lookup = pl.lookup if undistort else None
    ref = DenseReference(W, H, table, pc.nonzero_floor, pc.tau_ms)
    fd = FastDecay(W, H)
    margin = roi_margin(pc.open_kernel_px, pc.dilate_kernel_px)
    n_checked = 0
    # 60 windows = 300 ms = 15 tau: the accumulator is renormalized on the way
    for w in _mixed_stream(60, seed=3):
        mean, std, vmax, thr, n_above, x0, y0, roi = fd.window(
            w.events, w.t0_us, w.t1_us, pc.tau_ms, lookup, pc.nonzero_floor, pc.threshold_k, PEAK_FRACTION, margin)
        S = ref.window(w.events, w.t0_us, w.t1_us)
        rmean, rstd, rmax, rthr = ref.stats(pc.threshold_k)
        if rmax == 0.0:
            assert n_above == 0 and roi.size == 0
            continue
        _check_image(fd.snapshot().image().astype(np.float64), S, pc.nonzero_floor)
        assert mean == pytest.approx(rmean, rel=REL)
        assert std == pytest.approx(rstd, rel=REL)
        assert vmax == pytest.approx(rmax, rel=REL)
        assert thr == pytest.approx(rthr, rel=REL)
        # the fused threshold gives the dense mask (pixels within REL of the threshold may go either way)
        dense = S > rthr
        got = np.zeros((H, W), dtype=bool)
        got[y0:y0 + roi.shape[0], x0:x0 + roi.shape[1]] = roi > 0
        diff = dense != got
        assert np.all(np.abs(S[diff] - rthr) <= REL * rthr), f"window {w.index}: {diff.sum()} mask pixels differ"
        assert abs(n_above - int(dense.sum())) <= int(diff.sum())
        # morphology on the box equals morphology on the whole image
        if not diff.any():
            seg = clean_roi(roi, x0, y0, thr, n_above, W, H, pc.open_kernel_px, pc.dilate_kernel_px)
            k3o = np.ones((pc.open_kernel_px,) * 2, np.uint8)
            k3d = np.ones((pc.dilate_kernel_px,) * 2, np.uint8)
            full = cv2.dilate(cv2.morphologyEx(dense.astype(np.uint8) * 255, cv2.MORPH_OPEN, k3o), k3d)
            np.testing.assert_array_equal(seg.mask(), full)
            vv, uu = np.nonzero(full)
            assert sorted(map(tuple, seg.points.tolist())) == sorted(zip(uu.tolist(), vv.tolist()))
        n_checked += 1
    assert fd.full_scans >= 2  # the first window and the noise burst took the full-image path
    assert n_checked >= 45


def test_pipeline_images_are_the_dense_reference():
    """Through ``Pipeline.step``: ``result.decay`` and ``result.mask`` against the dense computation."""
    pl = Pipeline(keep_images=True)
    pc = pl.config.perception
    W, H = pl.camera.width, pl.camera.height
    ref = DenseReference(W, H, pl.undistort_table, pc.nonzero_floor, pc.tau_ms)
    k3o = np.ones((pc.open_kernel_px,) * 2, np.uint8)
    k3d = np.ones((pc.dilate_kernel_px,) * 2, np.uint8)
    n_equal = 0
    for w, _T in hover_windows(50, rate_ev_s=1e6, seed=5, noise_frac=0.05):
        r = pl.step(w)
        S = ref.window(w.events, w.t0_us, w.t1_us)
        _check_image(r.decay.astype(np.float64), S, pc.nonzero_floor)
        _m, _s, _x, rthr = ref.stats(pc.threshold_k)
        assert r.threshold == pytest.approx(rthr, rel=REL)
        dense = (S > rthr).astype(np.uint8) * 255
        if np.any(np.abs(S - rthr) <= REL * rthr):
            continue  # a pixel on the threshold itself: either answer is right
        full = cv2.dilate(cv2.morphologyEx(dense, cv2.MORPH_OPEN, k3o), k3d)
        np.testing.assert_array_equal(r.mask, full)
        assert r.n_foreground == int(np.count_nonzero(full))
        n_equal += 1
    assert n_equal >= 45


def test_a_seek_backwards_starts_a_fresh_image():
    pl = Pipeline()
    pc = pl.config.perception
    W, H = pl.camera.width, pl.camera.height
    fd = FastDecay(W, H)
    wins = [w for w, _ in hover_windows(12, rate_ev_s=1e6, seed=9)]
    for w in wins:
        fd.window(w.events, w.t0_us, w.t1_us, pc.tau_ms, pl.lookup, pc.nonzero_floor, pc.threshold_k,
                  PEAK_FRACTION, 7)
    ref = DenseReference(W, H, pl.undistort_table, pc.nonzero_floor, pc.tau_ms)
    for w in wins[2:5]:  # back in time
        fd.window(w.events, w.t0_us, w.t1_us, pc.tau_ms, pl.lookup, pc.nonzero_floor, pc.threshold_k,
                  PEAK_FRACTION, 7)
        S = ref.window(w.events, w.t0_us, w.t1_us)
    _check_image(fd.snapshot().image().astype(np.float64), S, pc.nonzero_floor)


def test_death_buckets_hold_every_pixel_of_the_image_alive_at_once():
    """Every pixel live (full-frame bursts at several levels), then all dying: the chunked death buckets
    never run out of chunks and the live set follows the dense reference window by window."""
    W, H = 640, 480
    fd = FastDecay(W, H)
    ref = DenseReference(W, H, None, 1e-3, 20.0)
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:H, 0:W]
    t0 = 1_700_000_000_000_000
    for k in range(100):  # the last burst's pixels live up to ~180 ms = 36 windows
        a, b = t0 + k * 5000, t0 + (k + 1) * 5000
        if k < 6 or 40 <= k < 43:  # a burst: every pixel, 1-3 events each (lifetimes spread over many buckets)
            reps = rng.integers(1, 4, W * H)
            x = np.repeat(xx.ravel(), reps)
            y = np.repeat(yy.ravel(), reps)
            ev = np.zeros(x.size, dtype=EVENT_DTYPE)
            ev["x"], ev["y"] = x, y
            ev["t"] = np.sort(rng.integers(a, b, x.size))
        else:
            ev = np.zeros(0, dtype=EVENT_DTYPE)
        fd.window(ev, a, b, 20.0, None, 1e-3, 1.0, PEAK_FRACTION, 7)
        S = ref.window(ev, a, b)
        n_ref = int(np.count_nonzero(S))
        # float32 vs float64 at the floor: a handful of pixels may go either way
        assert abs(fd.n_live - n_ref) <= max(2, n_ref // 10000), (k, fd.n_live, n_ref)
        assert fd.meta[0] >= 0
    assert fd.n_live == 0 and int(np.count_nonzero(fd.acc)) == 0


def test_compiled_ekf_step_equals_filterpy():
    """One predict + update of the compiled kernels against filterpy's ExtendedKalmanFilter (the reference
    path, ``compiled=False``): same state and covariance to 1e-9, with 4 or 3 propellers and the level prior."""
    from evperiscope.estimation.ekf import PoseEKF, state_from_T
    from evperiscope.estimation.measurement import hx

    pl = Pipeline()
    B, K = pl.config.geometry.rotor_positions_body, pl.camera.K_rect
    rng = np.random.default_rng(21)
    for trial in range(40):
        T = T_from_pose(*rng.normal(0, 0.2, 2), rng.uniform(0.5, 6.0), *rng.normal(0, 0.1, 2), rng.uniform(-3, 3))
        x0 = state_from_T(T)
        x0[6:] = rng.normal(0, 0.1, 6)
        fast, ref = PoseEKF(B, K, compiled=True), PoseEKF(B, K, compiled=False)
        A = rng.normal(0, 0.05, (12, 12))
        P0 = A @ A.T + np.eye(12) * 1e-3
        for f in (fast, ref):
            f.initialize(x0, 0)
            f.kf.P = P0.copy()
        sel = np.arange(4) if trial % 2 else np.sort(rng.choice(4, 3, replace=False))
        dt_us = int(rng.integers(3000, 7000))
        z = hx(x0, np.ascontiguousarray(B), sel, K).reshape(-1, 2) + rng.normal(0, 1.0, (sel.size, 2))
        prior = 0.05 if trial % 3 == 0 else 0.0
        for f in (fast, ref):
            f.predict(dt_us)
            f.update(z, sel, prior)
        np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(fast.P, ref.P, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fast.T_cam_body(), ref.T_cam_body(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("inline", [False, True])
def test_bench_pipeline_reports_target_ratio_and_meets_columns(inline):
    """``bench pipeline`` (tiny run): ours and the baseline timed on the same windows, the target, both
    "meets" columns and the ratio; stored windows (default) or generated just before timing (--inline)."""
    import argparse

    from evperiscope.bench import pipeline as bp

    ap = argparse.ArgumentParser()
    bp.add_arguments(ap)
    args = ap.parse_args(["--rates", "1", "--windows", "12"] + (["--inline"] if inline else []))
    rep = bp.run(args)
    ratio = next(t for t in rep.tables if t.title.startswith("speed-up"))
    row = dict(zip(ratio.columns, ratio.rows[0]))
    assert row["target ms"] == "median <= 0.4"
    assert row["meets (wall)"] in ("yes", "NO") and row["meets (cpu)"] in ("yes", "NO")
    assert row["ratio"] == pytest.approx(row["baseline ms"] / row["ours ms"], rel=0.02)
    d = rep.data["1"]
    assert d["windows"] == 12 and set(d["baseline"]) == set(d["ours"])
    assert d["events_per_window"] == pytest.approx(5000, rel=0.05)
    assert ("--inline: each window generated just before" in rep.notes[0]) == inline
    sec = next(t for t in rep.tables if t.title.startswith("inside the decay kernel"))
    srow = dict(zip(sec.columns, sec.rows[0]))
    if inline:
        assert srow["read events"] == "-" and d["read_events_ms"] is None
    else:  # the memory floor: positive, below our decay stage (which reads the same events and does more)
        assert srow["read events"] == pytest.approx(d["read_events_ms"], abs=1e-4)
        assert 0 < d["read_events_ms"] < d["ours"]["decay"]["median_ms"]
    # the kernel's own sections: each positive, none longer than the kernel, the kernel within the stage
    dep, ind = rep.data["random_read_ns"]["dependent"], rep.data["random_read_ns"]["independent"]
    assert 0 < ind < dep  # a gather overlaps its misses, a pointer chase cannot
    mem = next(t for t in rep.tables if t.title.startswith("this machine"))
    assert mem.rows[0][0] == pytest.approx(dep, abs=0.06)
    ds = d["decay_sections_ms"]
    assert set(ds) == {"events pass", "births", "deaths", "threshold", "kernel"}
    assert all(v > 0 for v in ds.values()) and max(v for k, v in ds.items() if k != "kernel") <= ds["kernel"]
    assert ds["kernel"] <= d["ours"]["decay"]["p95_ms"]


def test_read_floor_touches_every_event():
    """The bench's memory-floor kernel reads x, y and t of every event (the sum proves nothing is skipped)."""
    from evperiscope.bench.pipeline import _read_events, read_floor_ms

    ev = np.zeros(1000, dtype=EVENT_DTYPE)
    rng = np.random.default_rng(3)
    ev["x"], ev["y"], ev["t"] = rng.integers(0, 640, 1000), rng.integers(0, 480, 1000), rng.integers(0, 10**12, 1000)
    want = int(ev["x"].astype(np.int64).sum() + ev["y"].astype(np.int64).sum() + ev["t"].sum())
    assert _read_events(ev) == want
    win = Window(0, 0, 5000, ev)
    ms = read_floor_ms([win, win])
    assert len(ms) == 2 and all(m >= 0 for m in ms)


def test_capture_is_the_snapshot_of_its_window_even_after_the_state_moves_on():
    """FastDecay.capture() copies now and scans later: its pixels are those of the window it was taken in."""
    pl = Pipeline()
    pc = pl.config.perception
    W, H = pl.camera.width, pl.camera.height
    fd = FastDecay(W, H)
    margin = roi_margin(pc.open_kernel_px, pc.dilate_kernel_px)
    pairs = []
    for i, w in enumerate(_mixed_stream(12, seed=5)):
        fd.window(w.events, w.t0_us, w.t1_us, pc.tau_ms, pl.lookup, pc.nonzero_floor, pc.threshold_k,
                  PEAK_FRACTION, margin)
        if i in (4, 8):
            pairs.append((fd.capture(), fd.snapshot()))
    assert len(pairs) == 2 and pairs[0][1].idx.size > 0
    for cap, snap in pairs:  # read only now, after later windows changed the accumulator
        # the viewer's uint8 image straight from the copy = the sparse pixels scaled to their maximum (+-1 LSB:
        # the time scale is applied before rounding on one side only)
        ref = np.zeros(W * H, np.uint8)
        ref[snap.idx] = cv2.convertScaleAbs(snap.val, alpha=255.0 / float(snap.val.max())).ravel()
        got = cap.u8()
        assert got.shape == (H, W) and got.max() == 255
        assert int(np.abs(got.astype(int).ravel() - ref.astype(int)).max()) <= 1
        np.testing.assert_array_equal(cap.idx, snap.idx)
        np.testing.assert_array_equal(cap.val, snap.val)
        np.testing.assert_array_equal(cap.image(), snap.image())
        assert int(np.abs(cap.u8().astype(int) - got.astype(int)).max()) <= 1  # after the scan: the sparse path
    assert not np.array_equal(pairs[0][0].val, pairs[1][0].val)


def test_four_cluster_lloyd_is_the_general_one_bit_for_bit():
    """The k = 4 Lloyd's (sums in registers) gives the general kernel's centroids, counts, inertia and
    iteration count exactly: blobs of every spread, outlier radii on and off, tied (duplicate) seeds."""
    from evperiscope.perception.cluster import _lloyd, _lloyd4

    rng = np.random.default_rng(11)
    for trial in range(120):
        C = rng.uniform(20, 600, (4, 2))
        n = int(rng.integers(0, 3000))
        pts = np.round(C[rng.integers(0, 4, n)] + rng.normal(0, rng.uniform(1, 40), (n, 2))).astype(np.int32)
        init = C + rng.normal(0, 6, C.shape)
        if trial % 5 == 0:
            init[1] = init[2]
        radius = (0.0, 50.0, 8.0)[trial % 3]
        iters = int(rng.integers(1, 12))
        a, b = init.copy(), init.copy()
        ra, rb = _lloyd(pts, a, radius, iters), _lloyd4(pts, b, radius, iters)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1] and ra[2] == rb[2]


def test_segment_point_offset_is_the_numpy_add():
    """clean_roi's int64 offset of (N, 2) int32 points equals ``pts + (x0, y0)`` (no carry between u and v)."""
    from evperiscope.perception.segment import _offset

    rng = np.random.default_rng(4)
    for n, hi in ((0, 10), (1, 10), (4057, 700), (500, 40000)):
        pts = rng.integers(0, hi, (n, 2)).astype(np.int32)
        for x0, y0 in ((0, 7), (13, 0), (639, 479), (30000, 20000)):
            got = _offset(pts, x0, y0)
            assert got.dtype == np.int32 and got.shape == pts.shape
            np.testing.assert_array_equal(got, pts + np.array([x0, y0], dtype=np.int32))


def test_decay_kernel_section_cycles_add_up_within_the_call():
    """FastDecay.section_cycles: the four sections of each window add up to at most the kernel's count,
    and the kernel's count (at the measured cycle rate) fits inside the wall time of the window() call."""
    import time

    from evperiscope.perception.fastdecay import SECTIONS, cycles_per_second

    hz = cycles_per_second(0.02)
    assert 1e8 < hz < 1e11
    pl = Pipeline()
    pc = pl.config.perception
    fd = FastDecay(pl.camera.width, pl.camera.height)
    margin = roi_margin(pc.open_kernel_px, pc.dilate_kernel_px)
    assert fd.section_cycles.shape == (len(SECTIONS),)
    for i, w in enumerate(_mixed_stream(10, seed=2)):
        t0 = time.perf_counter()
        fd.window(w.events, w.t0_us, w.t1_us, pc.tau_ms, pl.lookup, pc.nonzero_floor, pc.threshold_k,
                  PEAK_FRACTION, margin)
        wall = time.perf_counter() - t0
        c = fd.section_cycles
        assert np.all(c >= 0) and c[:4].sum() <= c[4]
        assert c[4] / hz <= wall * 1.05 + 1e-6
        if len(w) > 1000:
            assert c[0] > 0  # the events pass took time
