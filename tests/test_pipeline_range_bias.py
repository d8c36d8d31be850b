"""Range bias of the rim centres on small (far) discs: the mask's dilation ring must not push them outward."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evperiscope.perception.rim import rim_circles


def _far_discs(radius, centres, cut_px, dilate=True, shape=(80, 100)):
    """Event discs (pixel centres within ``radius``) whose side facing the frame centre is cut ``cut_px``
    deep (the body plate seen from below), the decay image of those events (1 inside, 0 outside) and the
    pipeline's mask of them (3 x 3 opening, then one 3 x 3 dilation)."""
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    ev = np.zeros(shape, bool)
    mid = np.mean(centres, axis=0)
    for c in centres:
        out = (c - mid) / np.linalg.norm(c - mid)
        disc = np.hypot(uu - c[0], vv - c[1]) <= radius
        disc &= (uu - c[0]) * out[0] + (vv - c[1]) * out[1] > -(radius - cut_px)
        ev |= disc
    m = ev.astype(np.uint8) * 255
    k = np.ones((3, 3), np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    if dilate:
        m = cv2.dilate(m, k)
    pts = cv2.findNonZero(m).reshape(-1, 2)
    acc = ev.astype(np.float32)
    return m, pts, acc


def _radial_bias(radius, cut_px, dilate=True, seed=0, trials=12):
    rng = np.random.default_rng(seed)
    errs = []
    for _ in range(trials):
        base = np.array([50.0, 40.0]) + rng.uniform(-0.5, 0.5, 2)
        ang = rng.uniform(0, 2 * np.pi) + np.array([0.65, 2.5, 3.8, 5.6])
        arm = 1.75 * radius
        centres = base + arm * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        mask, pts, acc = _far_discs(radius, centres, cut_px, dilate)
        h, w = mask.shape
        rc = rim_circles(pts, mask, 0, 0, centres + rng.normal(0, 0.3, (4, 2)), 1.5 * radius + 3, 0.7, 0.05,
                         decay=(acc.reshape(-1), w, h, 0.5))
        ok = np.isfinite(rc.centers[:, 0])
        assert ok.sum() >= 3
        mid = centres.mean(axis=0)
        out = (centres - mid) / np.linalg.norm(centres - mid, axis=1, keepdims=True)
        errs.extend(np.sum((rc.centers - centres) * out, axis=1)[ok])
    return float(np.mean(errs))


@pytest.mark.parametrize("radius", [4.2, 5.5])
@pytest.mark.parametrize("cut_px", [1.5, 2.5])
def test_far_discs_mask_dilation_adds_no_outward_shift(radius, cut_px):
    # a small disc cut on its inner side (the body plate over the rear discs at 4-6 m): the dilated mask's
    # envelope lies outside the events except along the cut; without the step back to the decay the
    # circle would move away from the cut
    extra = _radial_bias(radius, cut_px) - _radial_bias(radius, cut_px, dilate=False)
    assert abs(extra) < 0.12, extra


def test_far_discs_without_cut_are_unbiased():
    for radius in (4.2, 5.5, 8.0):
        assert abs(_radial_bias(radius, 0.0)) < 0.05


def test_hover_6m_rim_centres_and_range_are_unbiased(monkeypatch):
    """Simulated 6 m hover: rim centres vs the true hubs' rim model, radial mean, and the range."""
    from evperiscope.config import load_config
    from evperiscope.estimation.measurement import _ellipse_offsets
    from evperiscope.events import Window
    from evperiscope.geometry import pose_from_T
    from evperiscope.pipeline import Pipeline
    from evperiscope.sim.simulator import Simulator
    from evperiscope.stages import estimate

    cfg = load_config(None).replace(estimation={"max_altitude_m": 8.3})
    sim = Simulator.from_scenario("hover-6m", seed=0, duration_s=1.5)
    pl = Pipeline(cfg, sim.camera)
    K, B, rad = pl.K, pl.context.B, cfg.geometry.prop_radius_m
    cap = {}
    orig = estimate.rim_measurements

    def spy(*args):
        m, s = orig(*args)
        cap["c"] = m.copy()
        return m, s

    monkeypatch.setattr(estimate, "rim_measurements", spy)
    radial, dz = [], []
    k = 0
    while True:
        out = sim.step()
        cap.clear()
        r = pl.step(Window(k, out.t0_us, out.t1_us, out.events))
        k += 1
        if "c" in cap and r.pose_valid and k > 40:
            T = out.T_cam_body
            P = (T[:3, :3] @ B.T).T + T[:3, 3]
            hub = (K @ (P / P[:, 2:3]).T).T[:, :2]
            x = np.zeros(12)
            x[:6] = pose_from_T(T)
            model = hub + _ellipse_offsets(x, B, np.arange(4), rad, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            ur = hub - hub.mean(axis=0)
            ur /= np.linalg.norm(ur, axis=1, keepdims=True)
            e = np.sum((cap["c"] - model) * ur, axis=1)
            radial.extend(e[np.isfinite(e)])
            dz.append(r.T_cam_body[2, 3] - T[2, 3])
        if out.done:
            break
    assert len(dz) > 100
    # an outward rim bias of a few percent of the hub distance would show as a range clearly too short
    assert np.mean(radial) < 0.15, np.mean(radial)
    assert abs(np.mean(dz)) < 0.12, np.mean(dz)
