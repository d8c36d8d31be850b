"""Analytic blade-edge events of spinning propellers.

No frames are rendered at tens of kHz. For every pixel whose viewing ray meets
a propeller disc, the ray is intersected with the (tilted) propeller plane to
get its polar coordinates ``(r, phi)`` in the propeller frame. A blade of
angular half-width ``w(r)`` (the chord narrows toward the tip) covers the pixel
whenever the blade angle ``theta(t) = theta0 + s * |omega| * (t - t_ref)``
passes ``phi``; with constant angular speed inside a 5 ms window the entry and
exit times of each blade are closed form:

    t_center = t_ref + ((s * (phi - theta0)) mod (2 pi / n_blades) + m * 2 pi / n_blades) / |omega|
    [t_center - w_eff / |omega|, t_center + w_eff / |omega|)

The pixel footprint (``distance / f`` metres) blurs a thin blade: when it is
wider than the chord the blade only darkens the pixel by the covered fraction
(same integral, longer and shallower step). Each interval is a constant log
intensity that overrides the sky for the sensor model
(:func:`evperiscope.sim.sensor_model.EventSensor.readout`).

Night: LED strips on the blades between ``led_r0`` and ``led_r1`` of the radius,
driven by PWM (``led_pwm_hz``, ``led_duty``): covered intervals are split at the
PWM edges, bright when on and dark when off. That makes bright rings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

MAX_IV = 24
"""Maximum override intervals per pixel and window (blade passes x PWM splits)."""


@dataclass(frozen=True)
class PropellerParams:
    """Blade shape and appearance (7-inch 2-blade propellers by default).

    Simulated physics, not user configuration: not part of :class:`~evperiscope.config.Config`.
    """

    n_blades: int = 2
    hub_radius_frac: float = 0.14
    """Hub / motor bell radius as a fraction of the propeller radius (12 mm for 7-inch)."""
    chord_root_m: float = 0.014
    chord_max_m: float = 0.021
    """Maximum blade chord (7-inch props: about 20 mm at 30-40 % of the radius)."""
    r_chord_max_frac: float = 0.35
    chord_tip_m: float = 0.008
    blade_intensity: float = 0.06
    """Linear intensity of the blade's shaded underside (sky = 1 by day)."""
    led: bool = False
    led_r0_frac: float = 0.55
    led_r1_frac: float = 0.95
    led_width_m: float = 0.006
    led_intensity: float = 3.0
    led_pwm_hz: float = 800.0
    led_duty: float = 0.5

    def chord_m(self, r_frac: np.ndarray) -> np.ndarray:
        rf = np.asarray(r_frac, dtype=np.float64)
        up = self.chord_root_m + (self.chord_max_m - self.chord_root_m) * np.clip(
            (rf - self.hub_radius_frac) / max(self.r_chord_max_frac - self.hub_radius_frac, 1e-6), 0, 1)
        down = self.chord_max_m + (self.chord_tip_m - self.chord_max_m) * np.clip(
            (rf - self.r_chord_max_frac) / max(1 - self.r_chord_max_frac, 1e-6), 0, 1)
        return np.where(rf < self.r_chord_max_frac, up, down)


@dataclass
class Rotor:
    """One propeller at the window: pose in the camera frame and spin state."""

    center_cam: np.ndarray
    """(3,) hub centre in the camera frame (m)."""
    R_cam_prop: np.ndarray
    """(3, 3) propeller frame (x = body forward, y = body left, z = body up) in the camera frame."""
    radius_m: float
    theta0_rad: float
    """Blade-0 angle at ``t_ref`` in the propeller frame (from +x toward +y)."""
    spin: int
    """+1 counter-clockwise seen from above, -1 clockwise."""
    omega_radps: float
    """Angular speed magnitude (rad/s)."""
    t_ref_rel_us: float
    params: PropellerParams
    pwm_phase_us: float = 0.0


_ANG = np.linspace(0, 2 * np.pi, 24, endpoint=False)
_UNIT_CIRCLE = np.stack([np.cos(_ANG), np.sin(_ANG), np.zeros_like(_ANG)], axis=1)


def disc_rim_points(rotors: list[Rotor]) -> np.ndarray:
    """(24 * n_rotors, 3) points just outside each disc's rim, camera frame (what :func:`disc_bboxes` projects)."""
    circ = _UNIT_CIRCLE
    return np.concatenate([(circ * (rt.radius_m * 1.03)) @ rt.R_cam_prop.T + rt.center_cam for rt in rotors])


def disc_bboxes(cam, rotors: list[Rotor], margin_px: int = 2,
                projected=None) -> list[tuple[int, int, int, int] | None]:
    """(u0, v0, u1, v1) half-open pixel box of each projected disc (None if not visible); one projection call.

    ``projected``: optional ``(points, uv)`` = (:func:`disc_rim_points`, their ``cam.project``)."""
    if not rotors:
        return []
    if projected is None:
        pts = disc_rim_points(rotors)
        uv = cam.project(pts).reshape(len(rotors), 24, 2)
    else:
        pts, uv = projected[0], projected[1].reshape(len(rotors), 24, 2)
    z = pts[:, 2].reshape(len(rotors), 24)
    bad = np.any(z <= 0.02, axis=1) | ~np.isfinite(uv).all(axis=(1, 2))
    lo = np.floor(uv.min(axis=1))
    hi = np.ceil(uv.max(axis=1))
    out = []
    for k in range(len(rotors)):
        if bad[k]:
            out.append(None)
            continue
        u0 = max(int(lo[k, 0]) - margin_px, 0)
        v0 = max(int(lo[k, 1]) - margin_px, 0)
        u1 = min(int(hi[k, 0]) + margin_px + 1, cam.width)
        v1 = min(int(hi[k, 1]) + margin_px + 1, cam.height)
        out.append((u0, v0, u1, v1) if (u0 < u1 and v0 < v1) else None)
    return out


def disc_pixels(cam, rays: np.ndarray, rotor: Rotor, box=None, occluded: np.ndarray | None = None, out=None):
    """Pixels whose ray hits the disc: (flat idx int64, r_m, phi_rad, range_m) or None.

    ``rays``: (H*W, 3) float64 per-raw-pixel ray directions (z = 1) in the camera frame.
    ``occluded``: optional flat bool mask of pixels hidden by something nearer (skipped).
    ``out``: optional (idx, r, phi, range) arrays of at least the box's size to write into.
    """
    if box is None:
        box = disc_bboxes(cam, [rotor])[0]
    if box is None:
        return None
    u0, v0, u1, v1 = box
    m = (u1 - u0) * (v1 - v0)
    idx, r, phi, rng_m = out if out is not None else (np.empty(m, np.int64), np.empty(m), np.empty(m), np.empty(m))
    n = _disc_kernel(rays, cam.width, u0, v0, u1, v1, np.ascontiguousarray(rotor.R_cam_prop, dtype=np.float64),
                     np.ascontiguousarray(rotor.center_cam, dtype=np.float64), rotor.radius_m,
                     rotor.params.hub_radius_frac * rotor.radius_m, idx, r, phi, rng_m,
                     _NO_MASK if occluded is None else occluded, occluded is not None)
    if n == 0:
        return None
    return idx[:n], r[:n], phi[:n], rng_m[:n]


_NO_MASK = np.zeros(1, np.bool_)


@njit(cache=True)
def _disc_kernel(rays, width, u0, v0, u1, v1, R, c, radius, r_hub, idx, r_out, phi_out, rng_out, occ, use_occ):
    n0, n1, n2 = R[0, 2], R[1, 2], R[2, 2]
    cn = c[0] * n0 + c[1] * n1 + c[2] * n2
    k = 0
    for v in range(v0, v1):
        for u in range(u0, u1):
            p = v * width + u
            if use_occ and occ[p]:
                continue
            dx, dy, dz = rays[p, 0], rays[p, 1], rays[p, 2]
            den = dx * n0 + dy * n1 + dz * n2
            if not (abs(den) > 1e-12):
                continue
            s = cn / den
            if not (s > 0):
                continue
            px, py, pz = dx * s - c[0], dy * s - c[1], dz * s - c[2]
            x = px * R[0, 0] + py * R[1, 0] + pz * R[2, 0]
            y = px * R[0, 1] + py * R[1, 1] + pz * R[2, 1]
            rr = np.sqrt(x * x + y * y)
            if rr > radius or rr < r_hub:
                continue
            idx[k] = p
            r_out[k] = rr
            phi_out[k] = np.arctan2(y, x)
            rng_out[k] = s * np.sqrt(dx * dx + dy * dy + dz * dz)
            k += 1
    return k


def rotor_overrides(cam, rays: np.ndarray, rotors: list[Rotor], S1: np.ndarray, occluded: list,
                    a_rel: float, b_rel: float, dark_level: float, boxes_out: list | None = None,
                    boxes: list | None = None, scratch: np.ndarray | None = None):
    """Override intervals of every propeller pixel in (a, b].

    ``S1``: flat slow log intensity (what the blade hides); ``occluded``: one flat
    bool array (or None) per rotor: pixels where something nearer than that disc
    (frame, arms, occluders) hides it. ``scratch``: optional int64 array of H*W
    entries, all -1 (kept so), reused across calls.
    Returns (idx, n_iv, iv_start, iv_t0, iv_t1, iv_level) for the sensor model,
    or None when no disc is visible.
    """
    fpx = 0.5 * (cam.fx + cam.fy)
    if boxes is None:
        boxes = disc_bboxes(cam, rotors)
    if boxes_out is not None:
        boxes_out.extend(b for b in boxes if b is not None)
    total = sum((bx[2] - bx[0]) * (bx[3] - bx[1]) for bx in boxes if bx is not None)
    if total == 0:
        return None
    idx, r, phi, rng_m = np.empty(total, np.int64), np.empty(total), np.empty(total), np.empty(total)
    which = np.empty(total, np.int32)
    n = n_parts = 0
    for k, rot in enumerate(rotors):
        if boxes[k] is None:
            continue
        hit = disc_pixels(cam, rays, rot, boxes[k], occluded[k], (idx[n:], r[n:], phi[n:], rng_m[n:]))
        if hit is None:
            continue
        which[n:n + hit[0].shape[0]] = k
        n += hit[0].shape[0]
        n_parts += 1
    if n == 0:
        return None
    idx, r, phi, rng_m, which = idx[:n], r[:n], phi[:n], rng_m[:n], which[:n]
    if n_parts > 1 and _boxes_overlap([boxes[k] for k in range(len(rotors)) if boxes[k] is not None]):
        if scratch is None:
            scratch = np.full(S1.shape[0], -1, np.int64)
        keep = _nearest_unique(idx, rng_m, scratch)  # a pixel seen through two discs: the nearer one wins
        if not keep.all():
            idx, r, phi, rng_m, which = idx[keep], r[keep], phi[keep], rng_m[keep], which[keep]
    theta0 = np.array([rt.theta0_rad for rt in rotors])
    spin = np.array([float(rt.spin) for rt in rotors])
    omega = np.array([rt.omega_radps * 1e-6 for rt in rotors])  # rad/us
    tref = np.array([rt.t_ref_rel_us for rt in rotors])
    radius = np.array([rt.radius_m for rt in rotors])
    pwm_phase = np.array([rt.pwm_phase_us for rt in rotors])
    pp = rotors[0].params
    m = idx.shape[0]
    # angular half-width of the blade (chord narrows toward the tip) and of the pixel footprint at radius r;
    # the transcendental functions stay numpy's (vectorized, and the outputs stay byte-identical by seed)
    arg, w_pix, rf = np.empty(m), np.empty(m), np.empty(m)
    _blade_geometry(r, rng_m, which, radius, fpx, pp.hub_radius_frac, pp.r_chord_max_frac, pp.chord_root_m,
                    pp.chord_max_m - pp.chord_root_m, max(pp.r_chord_max_frac - pp.hub_radius_frac, 1e-6),
                    pp.chord_max_m, pp.chord_tip_m - pp.chord_max_m, max(1 - pp.r_chord_max_frac, 1e-6),
                    arg, w_pix, rf)
    w_blade = np.arctan(arg)
    e_bg = np.exp(S1[idx])
    i_dark = float(np.exp(dark_level))
    w_eff, x_blade, x_on = np.empty(m), np.empty(m), np.empty(m)
    led_any = bool(pp.led)
    _blade_levels(w_blade, w_pix, e_bg, i_dark, pp.blade_intensity, led_any, min(1.0, pp.led_width_m / pp.chord_max_m),
                  pp.led_intensity, w_eff, x_blade, x_on)
    lv_blade = np.log(x_blade)
    if led_any:
        led_here = (rf >= pp.led_r0_frac) & (rf <= pp.led_r1_frac)
        lv_on = np.where(led_here, np.log(x_on), lv_blade)
    else:
        lv_on = lv_blade
    period = 2 * np.pi / pp.n_blades
    pwm_T = 1e6 / pp.led_pwm_hz if pp.led_pwm_hz > 0 else 0.0
    n_iv = np.zeros(m, np.int32)
    iv_start = np.empty(m, np.int64)
    iv_t0 = np.empty(m * MAX_IV)  # written compactly (iv_start): only the used pages are ever touched
    iv_t1 = np.empty(m * MAX_IV)
    iv_lv = np.empty(m * MAX_IV)
    _blade_intervals(phi, w_eff, which, theta0, spin, omega, tref, pwm_phase, lv_blade, lv_on, period, a_rel, b_rel,
                     led_any, pwm_T, pp.led_duty, n_iv, iv_t0, iv_t1, iv_lv, iv_start)
    return idx, n_iv, iv_start, iv_t0, iv_t1, iv_lv


@njit(cache=True)
def _blade_geometry(r, rng_m, which, radius, fpx, hub, rcm, c_root, d_up, den_up, c_max, d_down, den_down,
                    arg_out, w_pix_out, rf_out):
    """Per pixel: arctan argument of the blade half-width, the pixel footprint's half-width, r / R.

    Same arithmetic, in the same order, as :meth:`PropellerParams.chord_m` and the numpy expressions
    ``0.5 * chord / r`` and ``0.5 * (range / f) / r`` (so the results are bit-identical)."""
    for q in range(r.shape[0]):
        rr = r[q]
        rf = rr / radius[which[q]]
        if rf < rcm:
            cl = (rf - hub) / den_up
            cl = 0.0 if cl < 0.0 else (1.0 if cl > 1.0 else cl)
            chord = c_root + d_up * cl
        else:
            cl = (rf - rcm) / den_down
            cl = 0.0 if cl < 0.0 else (1.0 if cl > 1.0 else cl)
            chord = c_max + d_down * cl
        arg_out[q] = 0.5 * chord / rr
        w_pix_out[q] = 0.5 * (rng_m[q] / fpx) / rr
        rf_out[q] = rf


@njit(cache=True)
def _blade_levels(w_blade, w_pix, e_bg, i_dark, blade_i, led, led_share, led_i, w_eff_out, x_blade_out, x_on_out):
    """Effective angular half-width, and the linear intensities (before the log) of a pixel covered by
    the blade and by its LED strip: blade coverage ``frac`` over the background sky ``e_bg - i_dark``."""
    for q in range(w_blade.shape[0]):
        wb = w_blade[q]
        wp = w_pix[q]
        w_eff_out[q] = wb if wb >= wp else wp
        fr = wb / wp
        frac = fr if fr < 1.0 else 1.0
        i_bg = np.float64(e_bg[q]) - i_dark
        if i_bg < 0.0:
            i_bg = 0.0
        x_blade_out[q] = frac * blade_i + (1 - frac) * i_bg + i_dark
        if led:
            f_led = frac * led_share
            x_on_out[q] = f_led * led_i + (frac - f_led) * blade_i + (1 - frac) * i_bg + i_dark


def _boxes_overlap(boxes) -> bool:
    """Whether any two half-open pixel boxes (u0, v0, u1, v1) intersect (else no pixel is in two discs)."""
    for i in range(len(boxes)):
        a = boxes[i]
        for j in range(i + 1, len(boxes)):
            b = boxes[j]
            if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                return True
    return False


@njit(cache=True)
def _blade_intervals(phi, w_eff, which, theta0, spin, omega, tref, pwm_phase, lv_blade, lv_on, period, a, b,
                     led, pwm_T, duty, n_iv, iv_t0, iv_t1, iv_lv, iv_start):
    """Intervals of pixel q at iv_*[iv_start[q] : iv_start[q] + n_iv[q]] (compact, at most 24 per pixel)."""
    base = 0
    for q in range(phi.shape[0]):
        base += n_iv[q - 1] if q > 0 else 0
        iv_start[q] = base
        k = which[q]
        om = omega[k]
        cnt = 0
        if om <= 1e-12:
            n_iv[q] = 0
            continue
        half = w_eff[q] / om
        if 2 * w_eff[q] >= period:  # fully covered (never for real blades)
            iv_t0[base] = a
            iv_t1[base] = b
            iv_lv[base] = lv_blade[q]
            n_iv[q] = 1
            continue
        psi = (spin[k] * (phi[q] - theta0[k])) % period
        # centre times tref + (psi + m * period) / om; first m with centre + half > a
        t_first = tref[k] + psi / om
        mm = np.floor((a - half - t_first) / (period / om))
        tc = t_first + mm * (period / om)
        while tc - half < b and cnt < 24:
            s = tc - half
            e = tc + half
            if e > a:
                if s < a:
                    s = a
                if e > b:
                    e = b
                if not led or pwm_T <= 0:
                    iv_t0[base + cnt] = s
                    iv_t1[base + cnt] = e
                    iv_lv[base + cnt] = lv_blade[q]
                    cnt += 1
                else:
                    t = s
                    while t < e and cnt < 24:
                        ph = (t + pwm_phase[k]) % pwm_T
                        if ph < duty * pwm_T:
                            nxt = t + (duty * pwm_T - ph)
                            lv = lv_on[q]
                        else:
                            nxt = t + (pwm_T - ph)
                            lv = lv_blade[q]
                        if nxt > e:
                            nxt = e
                        if nxt <= t:
                            nxt = t + 1e-6
                        if cnt > 0 and iv_lv[base + cnt - 1] == lv and iv_t1[base + cnt - 1] >= t:
                            iv_t1[base + cnt - 1] = nxt
                        else:
                            iv_t0[base + cnt] = t
                            iv_t1[base + cnt] = nxt
                            iv_lv[base + cnt] = lv
                            cnt += 1
                        t = nxt
            tc += period / om
        n_iv[q] = cnt


@njit(cache=True)
def _nearest_unique(idx, rng_m, best):
    """Mask keeping, for every pixel index seen more than once, only its nearest (first on ties) entry.

    ``best``: int64 scratch over all pixels, all -1 on entry and on return. O(n)."""
    n = idx.shape[0]
    keep = np.zeros(n, np.bool_)
    for q in range(n):
        p = idx[q]
        bq = best[p]
        if bq < 0 or rng_m[q] < rng_m[bq]:
            best[p] = q
    for q in range(n):
        keep[q] = best[idx[q]] == q
    for q in range(n):
        best[idx[q]] = -1
    return keep
