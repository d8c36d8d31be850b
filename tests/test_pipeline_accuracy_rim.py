"""Rim-centre measurements: the robust circle fit on partly hidden discs and the EKF's ellipse-centre model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evperiscope.camera import default_camera
from evperiscope.estimation.ekf import PoseEKF, T_from_state
from evperiscope.estimation.measurement import disc_hx, disc_jacobian, hx
from evperiscope.geometry import QuadGeometry
from evperiscope.perception.rim import rim_circles


def _mask_of_discs(centres, radius, hide_inner=True, shape=(240, 320)):
    """Discs with the inner part hidden like the UAV's arm and body do (seen from below)."""
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w]
    m = np.zeros(shape, np.uint8)
    mid = np.mean(centres, axis=0)
    for c in centres:
        d = np.hypot(uu - c[0], vv - c[1])
        disc = d <= radius
        if hide_inner:
            # body: everything closer to the frame centre than a chord at 0.6 r from the hub
            out = (np.asarray(c) - mid) / np.linalg.norm(np.asarray(c) - mid)
            s = (uu - c[0]) * out[0] + (vv - c[1]) * out[1]
            disc &= s > -0.6 * radius
            # arm: a strip from the hub toward the frame centre
            t = -(uu - c[0]) * out[1] + (vv - c[1]) * out[0]
            disc &= ~((np.abs(t) < 3) & (s < 0))
            disc &= d > 0.15 * radius  # motor bell over the hub
        m[disc] = 255
    pts = cv2.findNonZero(m).reshape(-1, 2)
    return m, pts


def _centroids(pts, centres):
    d = np.linalg.norm(pts[:, None, :].astype(float) - np.asarray(centres)[None], axis=2)
    lab = np.argmin(d, axis=1)
    return np.array([pts[lab == i].mean(axis=0) for i in range(len(centres))])


@pytest.mark.parametrize("radius", [6.0, 14.0, 40.0])
def test_rim_fit_finds_the_hub_of_partly_hidden_discs_where_the_centroid_does_not(radius):
    rng = np.random.default_rng(1)
    arm = 2.6 * radius
    base = np.array([160.0, 120.0])
    ang = rng.uniform(0, 2 * np.pi) + np.array([0.6, 2.4, 3.9, 5.6])
    centres = base + arm * np.stack([np.cos(ang), np.sin(ang)], axis=1) + rng.uniform(-0.5, 0.5, (4, 2))
    mask, pts = _mask_of_discs(centres, radius)
    cent = _centroids(pts, centres)
    bias = np.linalg.norm(cent - centres, axis=1)
    assert np.all(bias > 0.08 * radius)  # the occlusion does pull the centroids away
    rc = rim_circles(pts, mask, 0, 0, cent, radius * 1.5 + 3, 1.0, 0.05)
    err = np.linalg.norm(rc.centers - centres, axis=1)
    assert np.all(err < max(0.4, 0.03 * radius)) and np.all(err < 0.5 * bias), (err, bias)
    assert np.all(np.abs(rc.radii - radius) < 1.0)
    assert np.all(rc.n_rim > 0)


def test_rim_fit_uses_the_roi_offset_and_reports_failures_as_nan():
    centres = np.array([[40.0, 40.0], [110.0, 40.0], [110.0, 100.0], [40.0, 100.0]])
    mask, pts = _mask_of_discs(centres, 15.0, hide_inner=False, shape=(150, 160))
    x0, y0 = 30, 20
    roi = mask[y0:, x0:]
    sub = pts[(pts[:, 0] >= x0) & (pts[:, 1] >= y0)]
    cent = _centroids(sub, centres)
    rc = rim_circles(sub, roi, x0, y0, cent, 30.0)
    assert np.all(np.linalg.norm(rc.centers - centres, axis=1) < 0.5)
    # a cluster far from every pixel, and no pixels at all, give nan (never a made-up circle)
    far = cent.copy()
    far[2] = [1000.0, 1000.0]
    rc2 = rim_circles(sub, roi, x0, y0, far, 30.0)
    assert np.isnan(rc2.centers[2]).all() and rc2.n_rim[2] == 0
    assert np.isfinite(rc2.centers[0]).all()
    rc3 = rim_circles(np.zeros((0, 2), np.int32), roi, x0, y0, cent, 30.0)
    assert np.isnan(rc3.centers).all()


def _ellipse_centre_by_fit(T, b, radius, K):
    """Independent reference: fit an ellipse to densely projected rim points."""
    a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    rim = b + radius * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    P = rim @ T[:3, :3].T + T[:3, 3]
    uv = (P[:, :2] / P[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    (cu, cv), _, _ = cv2.fitEllipse(uv.astype(np.float32))
    return np.array([cu, cv])


def test_disc_model_is_the_projected_rim_centre_and_its_jacobian_matches_numeric():
    K = default_camera().K_rect
    g = QuadGeometry()
    B = g.rotor_positions_body
    sel = np.arange(4)
    x = np.zeros(12)
    x[:6] = [0.04, -0.03, 0.5, 0.0, 0.0, 0.7]
    # level: a disc parallel to the image plane projects to a circle around the hub's image
    assert np.allclose(disc_hx(x, B, sel, K, g.prop_radius_m), hx(x, B, sel, K), atol=1e-9)
    x[3:5] = np.radians([4.0, -6.0])
    h = disc_hx(x, B, sel, K, g.prop_radius_m).reshape(-1, 2)
    T = T_from_state(x)
    ref = np.array([_ellipse_centre_by_fit(T, b, g.prop_radius_m, K) for b in B])
    off = h - hx(x, B, sel, K).reshape(-1, 2)
    assert np.all(np.linalg.norm(off, axis=1) > 0.5)  # tilted at 0.5 m: the rim centre is not the hub
    assert np.allclose(h, ref, atol=0.02)
    J = disc_jacobian(x, B, sel, K, g.prop_radius_m)
    Jn = np.zeros_like(J)
    for j in range(12):
        d = np.zeros(12)
        d[j] = 1e-6
        Jn[:, j] = (disc_hx(x + d, B, sel, K, g.prop_radius_m) - disc_hx(x - d, B, sel, K, g.prop_radius_m)) / 2e-6
    assert np.allclose(J, Jn, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("compiled", [True, False])
def test_ekf_on_rim_centres_recovers_the_pose_the_hub_model_shifts(compiled):
    K = default_camera().K_rect
    g = QuadGeometry()
    B = g.rotor_positions_body
    sel = np.arange(4)
    truth = np.zeros(12)
    truth[:6] = [0.02, 0.01, 0.5, np.radians(1.5), np.radians(-3.5), 0.3]
    z = disc_hx(truth, B, sel, K, g.prop_radius_m).reshape(-1, 2)
    rng = np.random.default_rng(4)
    est = {}
    for rad in (g.prop_radius_m, 0.0):
        ekf = PoseEKF(B, K, q_pose=1e-6, q_vel=1e-6, r_px2=0.05, compiled=compiled)
        ekf.disc_radius_m = rad
        x0 = truth.copy()
        x0[3:5] = 0.0
        ekf.initialize(x0, 0)
        for i in range(1, 300):
            ekf.predict(i * 5000)
            ekf.update(z + rng.normal(0, 0.05, z.shape), sel)
        est[rad] = ekf.x.copy()
    e_rim = np.abs(est[g.prop_radius_m][:6] - truth[:6])
    e_hub = np.abs(est[0.0][:6] - truth[:6])
    assert np.all(np.degrees(e_rim[3:6]) < 0.05) and np.all(e_rim[:3] < 1e-4), e_rim
    assert e_hub[:2].max() > 5 * max(e_rim[:2].max(), 1e-5), e_hub  # the hub model moves the UAV instead


def _ellipse_discs(centres, radius, stretch_v, shape):
    """Discs seen through non-square pixels (rows ``stretch_v`` times taller), the inner part hidden."""
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w]
    vs = vv / stretch_v  # square-pixel coordinates of each pixel
    m = np.zeros(shape, np.uint8)
    sq = np.asarray(centres, dtype=float) * [1.0, 1.0 / stretch_v]
    mid = sq.mean(axis=0)
    for c in sq:
        d = np.hypot(uu - c[0], vs - c[1])
        out = (c - mid) / np.linalg.norm(c - mid)
        s = (uu - c[0]) * out[0] + (vs - c[1]) * out[1]
        disc = (d <= radius) & (s > -0.3 * radius) & (d > 0.15 * radius)
        m[disc] = 255
    return m, cv2.findNonZero(m).reshape(-1, 2)


def test_rim_fit_on_non_square_pixels_needs_the_aspect():
    # a rectification with alpha 0 often stretches one axis (the unseen lens: fy / fx = 1.097)
    stretch = 1.097
    centres = np.array([[80.0, 80.0], [200.0, 85.0], [205.0, 215.0], [75.0, 210.0]])
    mask, pts = _ellipse_discs(centres, 30.0, stretch, (300, 290))
    cent = _centroids(pts, centres)
    plain = rim_circles(pts, mask, 0, 0, cent, 50.0)
    fixed = rim_circles(pts, mask, 0, 0, cent, 50.0, aspect=1.0 / stretch)
    e_plain = np.linalg.norm(plain.centers - centres, axis=1)
    e_fixed = np.linalg.norm(fixed.centers - centres, axis=1)
    assert e_plain.max() > 1.0, e_plain  # a circle through part of the ellipse is off by pixels
    assert e_fixed.max() < 0.4, e_fixed
    assert np.all(np.abs(fixed.radii - 30.0) < 1.0)


def test_rim_fit_ignores_the_image_border_that_cuts_a_disc():
    centres = np.array([[60.0, 60.0], [160.0, 60.0], [160.0, 136.0], [60.0, 150.0]])
    mask, pts = _mask_of_discs(centres, 28.0, hide_inner=True, shape=(220, 230))
    # the image ends at row 160: disc 3 loses its lower part; the box ends there too (no margin)
    mask = mask[:160]
    pts = pts[pts[:, 1] < 160]
    cent = _centroids(pts, centres)
    rc = rim_circles(pts, mask, 0, 0, cent, 45.0)
    err = np.linalg.norm(rc.centers - centres, axis=1)
    assert err[3] < 0.5 and err[2] < 0.5, err
    # the same pixels with background below them (a real edge of the blob): the straight cut is taken
    # for rim and the circle moves, which is what the border rule avoids
    padded = np.vstack([mask, np.zeros((8, mask.shape[1]), np.uint8)])
    rc_pad = rim_circles(pts, padded, 0, 0, cent, 45.0)
    assert np.linalg.norm(rc_pad.centers[3] - centres[3]) > 1.0


def test_rim_walk_reaches_the_rim_the_global_threshold_ate_into():
    shape = (240, 320)
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w]
    centres = np.array([[90.0, 70.0], [230.0, 72.0], [228.0, 170.0], [92.0, 168.0]])
    radius = 34.0
    acc = np.zeros(shape, np.float32)
    mid = centres.mean(axis=0)
    for c in centres:
        d = np.hypot(uu - c[0], vv - c[1])
        out = (c - mid) / np.linalg.norm(c - mid)
        s = (uu - c[0]) * out[0] + (vv - c[1]) * out[1]
        disc = (d <= radius) & (s > -0.5 * radius) & (d > 0.15 * radius)
        acc[disc] = 10.0
        # the outer crescent has sparser events (dimmer sky, the lens's edge): below the threshold
        acc[disc & (d > radius - 5) & (s > 0.3 * radius)] = 4.0
        acc[disc & (d > radius - 2.5) & (s > 0.5 * radius)] = 2.5
    thr = 7.0
    mask = np.where(acc > thr, 255, 0).astype(np.uint8)
    pts = cv2.findNonZero(mask).reshape(-1, 2)
    cent = _centroids(pts, centres)
    eroded = rim_circles(pts, mask, 0, 0, cent, 55.0)
    walked = rim_circles(pts, mask, 0, 0, cent, 55.0, decay=(acc.ravel(), w, h, 0.3 * thr))
    e0 = np.linalg.norm(eroded.centers - centres, axis=1)
    e1 = np.linalg.norm(walked.centers - centres, axis=1)
    assert e0.min() > 1.0, e0  # the mask's rim is pulled inward on one side
    assert e1.max() < 0.5, e1
    assert np.all(np.abs(walked.radii - radius) < 1.0)
    # a bright neighbour right beyond the rim does not drag the walk along: that bin is dropped
    acc2 = acc.copy()
    acc2[(np.abs(uu - centres[0, 0]) < 2) & (vv < centres[0, 1] - radius) & (vv > centres[0, 1] - radius - 30)] = 10.0
    walked2 = rim_circles(pts, mask, 0, 0, cent, 55.0, decay=(acc2.ravel(), w, h, 0.3 * thr))
    assert np.linalg.norm(walked2.centers[0] - centres[0]) < 0.5
