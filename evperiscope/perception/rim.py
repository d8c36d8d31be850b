"""Propeller discs from the outer rim of their mask blobs: circles fitted per cluster.

The arms and body hide the inner part of each disc (seen from below), which pulls a blob's centroid
outward, away from the hub; the outer rim is never hidden. :func:`rim_circles` fits a circle to each
cluster's outer envelope (optionally walked outward along the decay image, :func:`decay_view`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

RIM_LOW_FRACTION = 0.5
"""The rim walk (:func:`rim_circles` with ``decay``) goes on while the decay exceeds this share of the threshold."""
RIM_GAP_PX = 2.0
"""Gaps the rim walk crosses (rectified pixels no raw pixel maps to)."""
RIM_WALK_FRAC = 0.3
"""The rim walk goes at most this share of the radius (+3 px) beyond the mask."""
RIM_MAX_BINS = 128
"""Angular bins of the rim envelope at most (large discs get up to two per pixel of radius)."""
RIM_RETREAT_PX = 1.5
"""Small discs: each rim envelope point first steps back up to this far inside the mask while the decay is
below the walk's level (the mask's extra dilation puts its boundary beyond the events; where a body part
or the neighbour's half-plane cuts a small disc's rim by less than the inlier band, that ring would shift
the circle away from the cut)."""
RIM_RETREAT_R0_PX = 9.0
RIM_RETREAT_R1_PX = 12.0
"""The step back is ``RIM_RETREAT_PX`` for an envelope of median radius <= R0, none from R1 (px; larger
discs' cuts lie outside the band, and there the step back only adds noise); the ramp between is coarse
(0.5 px steps)."""
_NO_ACC = np.zeros(1, dtype=np.float32)


def decay_view(state, threshold: float, fraction: float = RIM_LOW_FRACTION) -> tuple | None:
    """``(acc, width, height, level)`` for :func:`rim_circles`: the decay accumulator of a
    :class:`~evperiscope.perception.fastdecay.FastDecay` after a window and the accumulator value
    of ``fraction * threshold`` (the accumulator is time-scaled; no copy is made)."""
    if state is None or state.t_end_us is None or state.t_ref_us is None or not state.tau_us or not threshold > 0:
        return None
    scale = math.exp(-(state.t_end_us - state.t_ref_us) / state.tau_us)
    if not scale > 0:
        return None
    return state.acc, int(state.width), int(state.height), float(fraction * threshold / scale)


@njit(cache=True, nogil=True)
def _circle3(x1, y1, x2, y2, x3, y3):
    """Circle through three points: (cx, cy, r), r = -1 when they are (nearly) collinear."""
    ax, ay = x2 - x1, y2 - y1
    bx, by = x3 - x1, y3 - y1
    d = 2.0 * (ax * by - ay * bx)
    if abs(d) < 1e-9:
        return 0.0, 0.0, -1.0
    a2 = ax * ax + ay * ay
    b2 = bx * bx + by * by
    ux = (by * a2 - ay * b2) / d
    uy = (ax * b2 - bx * a2) / d
    return x1 + ux, y1 + uy, np.sqrt(ux * ux + uy * uy)


@njit(cache=True)
def _refine_circle(xs, ys, cand, cx, cy, r, tau_px, tau_frac, spread):
    """Two rounds of Kasa fits on the candidate points within the band ``max(tau_px, tau_frac r, spread)``
    of the current circle: (ok, cx, cy, r, points used, rms misfit of those points)."""
    n = xs.shape[0]
    sel = np.zeros(n, np.bool_)
    used = 0
    for it in range(2):
        tau = max(tau_px, tau_frac * r, spread)
        used = 0
        for i in range(n):
            s_ = False
            if cand[i]:
                e = np.sqrt((xs[i] - cx) ** 2 + (ys[i] - cy) ** 2) - r
                s_ = abs(e) <= tau
            sel[i] = s_
            if s_:
                used += 1
        ncx, ncy, nr = _kasa(xs, ys, sel, cx, cy)
        if nr <= 0:
            return False, cx, cy, r, used, 0.0
        cx, cy, r = ncx, ncy, nr
    ss = 0.0
    for i in range(n):
        if sel[i]:
            e = np.sqrt((xs[i] - cx) ** 2 + (ys[i] - cy) ** 2) - r
            ss += e * e
    return True, cx, cy, r, used, np.sqrt(ss / max(used, 1))


@njit(cache=True, nogil=True)
def _kasa(xs, ys, sel, ox, oy):
    """Algebraic (Kasa) circle fit of the selected points, about the origin (ox, oy): (cx, cy, r) or r = -1."""
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    m = 0
    for i in range(xs.shape[0]):
        if not sel[i]:
            continue
        u = xs[i] - ox
        v = ys[i] - oy
        z = u * u + v * v
        A[0, 0] += u * u
        A[0, 1] += u * v
        A[0, 2] += u
        A[1, 1] += v * v
        A[1, 2] += v
        A[2, 2] += 1.0
        rhs[0] += u * z
        rhs[1] += v * z
        rhs[2] += z
        m += 1
    if m < 4:
        return 0.0, 0.0, -1.0
    A[1, 0] = A[0, 1]
    A[2, 0] = A[0, 2]
    A[2, 1] = A[1, 2]
    if not (abs(np.linalg.det(A)) > 1e-9):
        return 0.0, 0.0, -1.0
    sol = np.linalg.solve(A, rhs)
    a = 0.5 * sol[0]
    b = 0.5 * sol[1]
    rr = sol[2] + a * a + b * b
    if not (rr > 0):
        return 0.0, 0.0, -1.0
    return ox + a, oy + b, np.sqrt(rr)


@njit(cache=True, nogil=True)
def _extend_envelope(c, cent, sv, acc, img_w, img_h, level, hx, hy, hd, hb, retreat=0.0):
    """Walk each envelope point of cluster ``c`` outward while the decay stays above ``level``.

    The mask's threshold (mean + k std of the whole image) eats into the rim of a disc whose
    events are sparser (dimmer sky behind it, the lens's edge): the rim is where the events end,
    not where they drop below the global threshold. Steps of 0.5 px along the ray from the
    centroid; gaps up to ``RIM_GAP_PX`` (holes of the undistortion table) are crossed; a walk
    that reaches another cluster's half-plane stops there, one that leaves the image or
    runs more than ``RIM_WALK_FRAC`` of the radius (+3 px) drops its bin. ``retreat`` > 0: a point
    first steps back (0.5 px steps, at most that far) to where the decay is above ``level``.
    """
    k = cent.shape[0]
    ox = cent[c, 0]
    oy = cent[c, 1] * sv
    for j in range(hd.shape[0]):
        d0 = hd[j]
        if d0 < 1.0 or hb[j]:
            continue
        ux = (hx[j] - ox) / d0
        uy = (hy[j] - oy) / d0
        # the mask's dilation puts its boundary up to a pixel beyond the last events: step back to
        # where the decay is above the level (else a disc whose rim is cut on one side, by the
        # neighbour's half-plane or the body's shadow, fits a circle shifted away from that side)
        last = d0
        d = d0
        while d >= d0 - retreat and d >= 0.5:
            iu = int(np.floor(ox + d * ux + 0.5))
            iv = int(np.floor((oy + d * uy) / sv + 0.5))
            if 0 <= iu < img_w and 0 <= iv < img_h and acc[iv * img_w + iu] > level:
                last = d
                break
            d -= 0.5
        dmax = d0 + 3.0 + RIM_WALK_FRAC * d0
        d = last + 0.5
        bad = False
        while True:
            if d > dmax:
                bad = d - last <= RIM_GAP_PX  # still inside: something bright beyond the disc
                break
            sx = ox + d * ux
            sy = oy + d * uy
            iu = int(np.floor(sx + 0.5))
            iv = int(np.floor(sy / sv + 0.5))
            if iu < 0 or iv < 0 or iu >= img_w or iv >= img_h:
                bad = d - last <= RIM_GAP_PX
                break
            dc = (sx - ox) ** 2 + (sy - oy) ** 2
            other = False
            for q in range(k):
                if q != c:
                    dq = (sx - cent[q, 0]) ** 2 + (sy - cent[q, 1] * sv) ** 2
                    if dq < dc:
                        other = True
            if other:
                break
            if acc[iv * img_w + iu] > level:
                last = d
            elif d - last > RIM_GAP_PX:
                break
            d += 0.5
        if bad:
            hb[j] = True
            continue
        hx[j] = ox + last * ux
        hy[j] = oy + last * uy
        hd[j] = last


@njit(cache=True, nogil=True)
def _rim_fit(pts, roi, x0, y0, cent, radius, tau_px, tau_frac, n_bins, sv, acc, img_w, img_h, level,
             out_c, out_r, out_n, out_rms):
    """Per cluster: circle through the outer boundary of its mask pixels (see :func:`rim_circles`).

    Rows are scaled by ``sv`` (fx / fy) first, so the fit runs on square pixels. ``level`` > 0: each
    envelope point walks outward along its ray while the decay accumulator ``acc`` (flat,
    ``img_w`` x ``img_h``) stays above ``level`` and the fit uses those points.
    """
    n = pts.shape[0]
    k = cent.shape[0]
    h, w = roi.shape
    r2 = radius * radius if radius > 0 else 1e300
    # boundary pixels (a 4-neighbour outside the mask) and their nearest centroid
    bx = np.empty(n, np.float64)
    by = np.empty(n, np.float64)
    bl = np.empty(n, np.int64)
    be = np.empty(n, np.bool_)
    nb = 0
    for i in range(n):
        u = pts[i, 0] - x0
        v = pts[i, 1] - y0
        # the box keeps a background margin around the mask, so a mask pixel on its edge lies on
        # the image border: the disc goes on beyond it, that edge is no rim
        at_edge = u <= 0 or v <= 0 or u >= w - 1 or v >= h - 1
        if not at_edge:
            if roi[v, u - 1] != 0 and roi[v, u + 1] != 0 and roi[v - 1, u] != 0 and roi[v + 1, u] != 0:
                continue
        px = np.float64(pts[i, 0])
        py = np.float64(pts[i, 1]) * sv
        best = 1e300
        bc = -1
        for c in range(k):
            dx = px - cent[c, 0]
            dy = py - cent[c, 1] * sv
            d = dx * dx + dy * dy
            if d < best:
                best = d
                bc = c
        if best > r2 or bc < 0:
            continue
        bx[nb] = px
        by[nb] = py
        bl[nb] = bc
        be[nb] = at_edge
        nb += 1
    two_pi = 2.0 * np.pi
    hx = np.empty(n_bins)
    hy = np.empty(n_bins)
    hd = np.empty(n_bins)
    hb = np.empty(n_bins, np.bool_)
    dtmp = np.empty(n_bins)
    for c in range(k):
        out_c[c, 0] = np.nan
        out_c[c, 1] = np.nan
        out_r[c] = np.nan
        out_n[c] = 0
        out_rms[c] = np.nan
        ox = cent[c, 0]
        oy = cent[c, 1] * sv
        if not (ox == ox and oy == oy):
            continue
        # the outer envelope: in each angular bin around the centroid, the farthest boundary pixel
        for j in range(n_bins):
            hd[j] = -1.0
            hb[j] = False
        m = 0
        for i in range(nb):
            if bl[i] != c:
                continue
            m += 1
            dx = bx[i] - ox
            dy = by[i] - oy
            d = np.sqrt(dx * dx + dy * dy)
            j = int((np.arctan2(dy, dx) + np.pi) / two_pi * n_bins)
            if j >= n_bins:
                j = n_bins - 1
            if be[i]:
                hb[j] = True  # the image border cuts the disc in this direction
                continue
            if d > hd[j]:
                hd[j] = d
                hx[j] = bx[i]
                hy[j] = by[i]
        if level > 0:
            retreat = 0.0
            if RIM_RETREAT_PX > 0:
                nv = 0
                for j in range(n_bins):
                    if hd[j] >= 0 and not hb[j]:
                        dtmp[nv] = hd[j]
                        nv += 1
                if nv > 0:
                    rm = np.median(dtmp[:nv])
                    retreat = RIM_RETREAT_PX * min(1.0, max(0.0, (RIM_RETREAT_R1_PX - rm)
                                                            / (RIM_RETREAT_R1_PX - RIM_RETREAT_R0_PX)))
            _extend_envelope(c, cent, sv, acc, img_w, img_h, level, hx, hy, hd, hb, retreat)
        ex = np.empty(n_bins)
        ey = np.empty(n_bins)
        ne = 0
        for j in range(n_bins):
            if hd[j] >= 0 and not hb[j]:
                ex[ne] = hx[j]
                ey[ne] = hy[j]
                ne += 1
        if ne < 6:
            continue
        # deterministic sample consensus: circles through envelope points spread in angle, the one
        # most envelope points agree with wins (a hidden sector of the rim cannot outvote the rest)
        bcx = bcy = 0.0
        br = -1.0
        bscore = -1
        for step in (ne // 3, ne // 5):
            if step < 1:
                continue
            for a in range(0, ne, 2):
                b = (a + step) % ne
                q = (a + 2 * step) % ne
                cx, cy, r = _circle3(ex[a], ey[a], ex[b], ey[b], ex[q], ey[q])
                if r <= 0 or r > 2.0 * radius + 10.0:
                    continue
                tau = max(tau_px, tau_frac * r)
                lo = max(r - tau, 0.0) ** 2
                hi = (r + tau) ** 2
                score = 0
                for j in range(ne):
                    d2 = (ex[j] - cx) ** 2 + (ey[j] - cy) ** 2
                    if lo <= d2 <= hi:
                        score += 1
                if score > bscore:
                    bscore = score
                    bcx, bcy, br = cx, cy, r
        if br <= 0 or bscore < 5:
            continue
        # refine on every boundary pixel of the cluster near that circle; a ragged rim (sparse events)
        # widens the band to twice the envelope's median misfit, so enough of it is used
        cx, cy, r = bcx, bcy, br
        for j in range(ne):
            hd[j] = abs(np.sqrt((ex[j] - cx) ** 2 + (ey[j] - cy) ** 2) - r)
        spread = 2.0 * np.median(hd[:ne])
        if level > 0:
            # the walked envelope is the rim: refine on it
            ok, cx, cy, r, used, rms = _refine_circle(ex[:ne], ey[:ne], np.ones(ne, np.bool_), cx, cy, r,
                                                      tau_px, tau_frac, spread)
        else:
            cand = np.empty(nb, np.bool_)
            for i in range(nb):
                cand[i] = bl[i] == c and not be[i]
            ok, cx, cy, r, used, rms = _refine_circle(bx[:nb], by[:nb], cand, cx, cy, r, tau_px, tau_frac, spread)
        if not ok:
            continue
        out_c[c, 0] = cx
        out_c[c, 1] = cy / sv
        out_r[c] = r
        out_n[c] = used
        out_rms[c] = rms


@dataclass(frozen=True)
class RimCircles:
    """Circles fitted to the outer boundary of each cluster (nan where a fit failed)."""

    centers: np.ndarray = field(repr=False)  # (k, 2) float64 (u, v)
    radii: np.ndarray = field(repr=False)  # (k,) px
    n_rim: np.ndarray = field(repr=False)  # (k,) boundary pixels used
    rms: np.ndarray = field(repr=False)  # (k,) px rms radial residual of those pixels


def rim_circles(points: np.ndarray, roi: np.ndarray, x0: int, y0: int, centroids: np.ndarray,
                radius_px: float, tau_px: float = 1.0, tau_frac: float = 0.05, n_bins: int = 48,
                aspect: float = 1.0, decay: tuple | None = None) -> RimCircles:
    """Centre and radius of each spinning disc from the outer rim of its mask blob.

    The UAV's arms and body hide the inner part of each disc (seen from below),
    which pulls a blob's centroid outward, away from the hub; the outer rim is
    never hidden. Boundary pixels of the mask (a 4-neighbour outside it) go to
    the nearest centroid within ``radius_px`` (use at least the disc radius: the
    k-means outlier radius may be smaller). Around each centroid the farthest
    boundary pixel per angular bin (``n_bins``) is the outer envelope (an arm's
    notch and the hub hole drop out); circles through envelope points spread in
    angle vote (inliers within ``max(tau_px, tau_frac * r)``), so the straight
    edge of the body's shadow cannot outvote the rim; the winner is refined by
    an algebraic (Kasa) fit to every boundary pixel within that tolerance.
    Bounded work: O(points + k * n_bins^2). Rows are nan where a fit failed.

    ``aspect`` = fx / fy of the (rectified) camera: rows are scaled by it before the fit, so a level
    disc's rim is a circle even when the pixels are not square (a rectification with alpha 0 often
    stretches one axis; a circle fitted to the visible arc of such an ellipse moves its centre when
    the body hides part of the disc). Radii are in column pixels.

    ``decay`` = :func:`decay_view` of the window's decay image: each envelope point then walks
    outward while the decay stays above a fraction of the threshold (where a disc's events are
    sparse the threshold cuts into its rim unevenly, most at the lens's edge), and
    the fit uses those points (more angular bins for large discs).
    """
    k = int(centroids.shape[0])
    # (np.empty + fill: less Python overhead than np.full, per-window glue)
    c = np.empty((k, 2))
    c.fill(np.nan)
    r = np.empty(k)
    r.fill(np.nan)
    rms = np.empty(k)
    rms.fill(np.nan)
    nr = np.zeros(k, dtype=np.int64)
    if points.shape[0] == 0 or roi is None or roi.size == 0:
        return RimCircles(c, r, nr, rms)
    if decay is not None:
        acc, w, h, level = decay
        acc = np.ascontiguousarray(acc).reshape(-1)
        nbins = max(int(n_bins), min(RIM_MAX_BINS, int(2.0 * radius_px)))
    else:
        acc, w, h, level = _NO_ACC, 0, 0, -1.0
        nbins = int(n_bins)
    _rim_fit(np.ascontiguousarray(points), np.ascontiguousarray(roi), int(x0), int(y0),
             np.ascontiguousarray(centroids, dtype=np.float64), float(radius_px), float(tau_px),
             float(tau_frac), nbins, float(aspect), acc, int(w), int(h), float(level), c, r, nr, rms)
    return RimCircles(c, r, nr, rms)


__all__ = ["RimCircles", "rim_circles", "decay_view"]
