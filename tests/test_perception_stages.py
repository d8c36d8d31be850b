"""Decay image, segmentation, k-means and tracker: each stage against a direct computation."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from evperiscope.camera import default_camera
from evperiscope.events import make_events
from evperiscope.perception.cluster import kmeans
from evperiscope.perception.decay import fused_lookup, undistort_lookup
from evperiscope.perception.segment import clean_roi, roi_margin
from evperiscope.perception.tracker import TrackerState, update_tracker

from decay_oracle import DecayState, accumulate, decay_stats, decay_window, segment, threshold

W, H = 64, 48
T0 = 1_700_000_000_000_000


def _random_events(rng, t0, t1, n):
    t = np.sort(rng.integers(t0, t1, n))
    return make_events(rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n))


def test_decay_matches_the_paper_formula_across_renormalizations():
    rng = np.random.default_rng(1)
    tau_ms, w_us = 20.0, 5000
    st = DecayState(W, H)
    allev = []
    for k in range(120):  # 600 ms = 30 tau: several renormalizations of the accumulator
        a, b = T0 + k * w_us, T0 + (k + 1) * w_us
        ev = _random_events(rng, a, b, int(rng.integers(0, 400)))
        allev.append(ev)
        accumulate(st, ev, a, b, tau_ms, None)
    snap, mean, std, vmax = decay_stats(st, tau_ms, 0.0)
    ev = np.concatenate(allev)
    t_end = T0 + 120 * w_us
    ref = np.zeros(W * H)
    np.add.at(ref, ev["y"].astype(int) * W + ev["x"], np.exp(-(t_end - ev["t"]) / (tau_ms * 1000)))
    got = snap.image().ravel()
    np.testing.assert_allclose(got, ref, rtol=2e-4, atol=1e-6)
    nz = ref[ref > 0]
    assert mean == pytest.approx(nz.mean(), rel=1e-4)
    assert std == pytest.approx(nz.std(), rel=1e-3)
    assert vmax == pytest.approx(nz.max(), rel=1e-4)


def test_empty_windows_decay_the_image_and_empty_the_active_set():
    rng = np.random.default_rng(2)
    st = DecayState(W, H)
    ev = _random_events(rng, T0, T0 + 5000, 300)
    accumulate(st, ev, T0, T0 + 5000, 20.0, None)
    s0, *_ = decay_stats(st, 20.0, 1e-3)
    peak0 = s0.val.max()
    empty = ev[:0]
    t = T0 + 5000
    for _ in range(4):
        accumulate(st, empty, t, t + 5000, 20.0, None)
        t += 5000
    s1, *_ = decay_stats(st, 20.0, 1e-3)
    assert s1.val.max() == pytest.approx(peak0 * math.exp(-20_000 / 20_000), rel=1e-4)
    for _ in range(60):  # 300 ms: everything falls under the floor
        snap, mean, std, vmax, thr, n_above, x0, y0, roi = decay_window(st, empty, t, t + 5000, 20.0, None,
                                                                        1e-3, 1.0, 0.35, 7)
        t += 5000
    assert st.n_active == 0 and snap.idx.size == 0 and n_above == 0
    assert np.all(np.isfinite(snap.image()))


def test_fused_window_equals_the_separate_stages_with_undistortion():
    cam = default_camera()
    rng = np.random.default_rng(3)
    table = undistort_lookup(cam)
    look = fused_lookup(table)
    a_st, b_st = DecayState(cam.width, cam.height), DecayState(cam.width, cam.height)
    for k in range(12):
        a, b = T0 + k * 5000, T0 + (k + 1) * 5000
        n = 3000
        # two bright blobs and uniform noise
        cx = np.where(rng.random(n) < 0.5, 200, 420) + rng.normal(0, 6, n)
        cy = np.where(rng.random(n) < 0.5, 150, 300) + rng.normal(0, 6, n)
        x = np.concatenate([np.clip(cx, 0, 639), rng.integers(0, 640, 500)]).astype(int)
        y = np.concatenate([np.clip(cy, 0, 479), rng.integers(0, 480, 500)]).astype(int)
        t = np.sort(rng.integers(a, b, x.size))
        ev = make_events(x, y, t)
        accumulate(a_st, ev, a, b, 20.0, table)
        snap_a, m_a, s_a, v_a = decay_stats(a_st, 20.0, 1e-3)
        seg_a = segment(snap_a, m_a, s_a, 1.0, 3, 3, v_a)
        snap_b, m_b, s_b, v_b, thr, n_above, x0, y0, roi = decay_window(b_st, ev, a, b, 20.0, look, 1e-3, 1.0,
                                                                        0.35, roi_margin(3, 3))
        seg_b = clean_roi(roi, x0, y0, thr, n_above, cam.width, cam.height, 3, 3)
        assert thr == pytest.approx(threshold(m_a, s_a, v_a, 1.0), rel=1e-5)
        np.testing.assert_array_equal(seg_a.mask(), seg_b.mask())
    assert seg_b.points.shape[0] > 100


def test_roi_morphology_equals_full_image_morphology():
    rng = np.random.default_rng(4)
    st = DecayState(W, H)
    ev = make_events(np.r_[rng.integers(20, 30, 400), rng.integers(0, W, 60)],
                     np.r_[rng.integers(10, 22, 400), rng.integers(0, H, 60)], np.full(460, T0 + 100))
    accumulate(st, ev, T0, T0 + 5000, 20.0, None)
    snap, mean, std, vmax = decay_stats(st, 20.0, 1e-3)
    seg = segment(snap, mean, std, 0.0, 3, 3, vmax)
    full = (snap.image() > seg.threshold).astype(np.uint8) * 255
    full = cv2.dilate(cv2.morphologyEx(full, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)), np.ones((3, 3), np.uint8))
    np.testing.assert_array_equal(seg.mask(), full)


def test_threshold_is_mean_plus_k_std_capped_by_the_peak():
    assert threshold(1.0, 2.0, 100.0, 1.0) == pytest.approx(3.0)
    assert threshold(10.0, 8.0, 20.0, 1.0) == pytest.approx(0.35 * 20.0)


def _blobs(rng, centres, n=300, sd=3.0):
    pts = np.concatenate([c + rng.normal(0, sd, (n, 2)) for c in centres])
    return np.rint(pts).astype(np.int32)


def test_kmeans_finds_four_blobs_and_warm_start_ignores_far_pixels():
    rng = np.random.default_rng(5)
    centres = np.array([[100, 100], [160, 100], [160, 150], [100, 150]], float)
    pts = _blobs(rng, centres)
    cl = kmeans(pts, 4, None, 50.0, 5, np.random.default_rng(0))
    got = cl.centroids[np.lexsort((np.round(cl.centroids[:, 1]), np.round(cl.centroids[:, 0])))]
    exp = centres[np.lexsort((centres[:, 1], centres[:, 0]))]
    np.testing.assert_allclose(got, exp, atol=1.0)
    # an intruder blob 200 px away does not move a warm-started solution
    intr = _blobs(rng, [np.array([400.0, 400.0])], n=2000)
    cl2 = kmeans(np.concatenate([pts, intr]), 4, centres + 2.0, 50.0, 5)
    np.testing.assert_allclose(cl2.centroids, centres, atol=1.0)
    assert cl2.counts.sum() == pts.shape[0]


def test_tracker_stable_after_five_consistent_windows_only():
    st = TrackerState(5)
    c = np.array([[100, 100], [160, 100], [160, 150], [100, 150]], float)
    counts = np.full(4, 50)
    for i in range(4):
        update_tracker(st, c + i, counts, 200, 5, 0.5, 20, 8)
        assert not st.stable
    update_tracker(st, c, counts, 200, 5, 0.5, 20, 8)
    assert st.stable
    # a window whose spacing doubles breaks the run
    wild = c.copy()
    wild[1] = [400, 100]
    update_tracker(st, wild, counts, 200, 5, 0.5, 20, 8)
    assert not st.stable
    # twenty windows without a detection: warm start dropped, lost
    for _ in range(20):
        update_tracker(st, c, np.zeros(4, int), 0, 5, 0.5, 20, 8)
    assert st.centroids is None and st.lost


def test_incremental_decay_equals_the_reference_stages_window_by_window():
    from evperiscope.perception.fastdecay import FastDecay

    cam = default_camera()
    rng = np.random.default_rng(8)
    table = undistort_lookup(cam)
    ref, fast = DecayState(cam.width, cam.height), FastDecay(cam.width, cam.height)
    for k in range(90):  # 450 ms: pixels die, renormalizations, a burst that makes the threshold fall
        a, b = T0 + k * 5000, T0 + (k + 1) * 5000
        n_sig = 0 if 40 <= k < 55 else 2500
        cx = np.where(rng.random(n_sig) < 0.5, 250, 380) + rng.normal(0, 8, n_sig)
        cy = np.where(rng.random(n_sig) < 0.5, 180, 290) + rng.normal(0, 8, n_sig)
        n_noise = int(rng.integers(100, 3000))
        x = np.concatenate([np.clip(cx, 0, 639), rng.integers(0, 640, n_noise)]).astype(int)
        y = np.concatenate([np.clip(cy, 0, 479), rng.integers(0, 480, n_noise)]).astype(int)
        ev = make_events(x, y, np.sort(rng.integers(a, b, x.size)))
        accumulate(ref, ev, a, b, 20.0, table)
        snap, m, s, v = decay_stats(ref, 20.0, 1e-3)
        seg = segment(snap, m, s, 1.0, 3, 3, v)
        mean, std, vmax, thr, n_above, x0, y0, roi = fast.window(ev, a, b, 20.0, fused_lookup(table), 1e-3, 1.0,
                                                                0.35, roi_margin(3, 3))
        assert fast.n_live == snap.idx.size
        assert mean == pytest.approx(m, rel=1e-4) and std == pytest.approx(s, rel=1e-3)
        assert thr == pytest.approx(seg.threshold, rel=1e-3)
        got = clean_roi(roi, x0, y0, thr, n_above, cam.width, cam.height, 3, 3)
        assert np.count_nonzero(got.mask() != seg.mask()) <= 2, k  # float32 ties at the threshold only
        fs = fast.snapshot()
        np.testing.assert_array_equal(np.sort(fs.idx), np.sort(snap.idx))
    assert fast.full_scans < 20
