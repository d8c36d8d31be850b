"""Sensor model and closed-form propeller events (sim-events). Fast, synthetic."""

import numpy as np
import pytest

from evperiscope.sim.propellers import PropellerParams, Rotor, _blade_intervals, rotor_overrides
from evperiscope.sim.sensor_model import EventSensor, SensorParams

T0 = 1_700_000_000_000_000


def _run_static(sensor, S, n_windows, win_us=5000):
    """Drive a sensor with a constant scene; returns all events."""
    out = []
    last = None
    sensor.initialize(S)
    for k in range(n_windows):
        t0 = T0 + k * win_us
        ks = sensor.tick_index_range(t0, t0 + win_us)
        ticks = sensor.tick_times_rel(ks)
        a = last if last is not None else ticks[0] - sensor.params.readout_period_us
        scan = sensor.plan(a, float(ticks[-1]))  # no sky key frames: every pixel, leak every 40 ms
        out.append(sensor.readout(t0, t0 + win_us, S, S, a, float(ticks[-1]), ticks, scan=scan))
        last = float(ticks[-1])
    return np.concatenate(out)


def test_shot_noise_rate_matches_configuration():
    w, h = 160, 120
    p = SensorParams(shot_noise_hz=2.0, leak_rate_hz=0.0, hot_pixel_fraction=0.0)
    sens = EventSensor(w, h, p, seed=1, origin_us=T0)
    S = np.zeros(w * h, np.float32)
    ev = _run_static(sens, S, 200)  # 1 s of a static scene: only shot noise
    rate = ev.shape[0] / (w * h) / 1.0
    assert abs(rate - 2.0) < 0.1, rate
    # both polarities, roughly balanced
    assert 0.4 < ev["p"].mean() < 0.6


def test_leak_makes_on_events_at_the_leak_rate():
    w, h = 100, 100
    p = SensorParams(shot_noise_hz=0.0, leak_rate_hz=1.0, hot_pixel_fraction=0.0, leak_jitter=0.0)
    sens = EventSensor(w, h, p, seed=2, origin_us=T0)
    ev = _run_static(sens, np.zeros(w * h, np.float32), 400)  # 2 s
    rate = ev.shape[0] / (w * h) / 2.0
    assert 0.7 < rate < 1.3, rate
    assert np.all(ev["p"] == 1)  # leak only makes ON events


def test_hot_pixels_fire_at_their_rates_with_one_polarity():
    w, h = 200, 100
    p = SensorParams(shot_noise_hz=0.0, leak_rate_hz=0.0, hot_pixel_fraction=1e-3, hot_pixel_rate_hz=(50.0, 50.0))
    sens = EventSensor(w, h, p, seed=3, origin_us=T0)
    ev = _run_static(sens, np.zeros(w * h, np.float32), 200)
    pix = ev["y"].astype(int) * w + ev["x"]
    assert set(np.unique(pix)) <= set(sens.hot_idx.tolist())
    counts = np.bincount(pix, minlength=w * h)[sens.hot_idx]
    assert abs(counts.mean() - 50.0) < 8.0
    for i, hp in enumerate(sens.hot_idx):
        assert np.all(ev["p"][pix == hp] == sens.hot_pol[i])


def test_threshold_mismatch_statistics():
    sens = EventSensor(640, 480, SensorParams(c_on=0.3, c_sigma=0.03), seed=4)
    assert abs(sens.c_on.mean() - 0.3) < 0.002 and abs(sens.c_on.std() - 0.03) < 0.002
    assert abs(sens.c_off.mean() - 0.3) < 0.002


def test_step_gives_one_event_per_frame_with_refractory_and_polarity():
    """A big brightness step: the pixel fires ON at the next tick, at most once per frame, then resets."""
    w, h = 4, 4
    p = SensorParams(shot_noise_hz=0.0, leak_rate_hz=0.0, hot_pixel_fraction=0.0, c_sigma=0.0, jitter_us=0.0,
                     refractory_us=250.0)
    sens = EventSensor(w, h, p, seed=5, origin_us=T0)
    S0 = np.zeros(w * h, np.float32)
    sens.initialize(S0)
    sens.l_ref[:] = 0.0
    ks = sens.tick_index_range(T0 + 5000, T0 + 10000)
    ticks = sens.tick_times_rel(ks)
    a, b = ticks[0] - 200.0, float(ticks[-1])
    # override: pixel 5 sees a bright level (log +2) from 1000.5 us to 3000 us, then back to 0
    idx = np.array([5], np.int64)
    lv = np.array([2.0])
    ev = sens.readout(T0 + 5000, T0 + 10000, S0, S0, a, b, ticks,
                      (idx, np.array([1], np.int32), np.array([0]), np.array([6000.5]), np.array([8000.0]), lv))
    assert ev.shape[0] == 2
    assert ev["p"].tolist() == [1, 0]
    # reported on the readout clock: first tick at or after the crossing
    assert ev["t"][0] - T0 == 6200 and ev["t"][1] - T0 == 8000
    assert ev["x"][0] == 1 and ev["y"][0] == 1


def test_readout_clock_jitter_is_per_frame_and_bounded():
    sens = EventSensor(8, 8, SensorParams(jitter_us=3.0), origin_us=T0)
    ks = np.arange(10_000)
    tt = sens.tick_times_rel(ks)
    off = tt - ks * 200.0
    assert off.min() >= 0 and off.max() < 3.0 and len(np.unique(off)) == 3
    # tick ranges of adjacent windows partition the ticks
    a = sens.tick_index_range(T0, T0 + 5000)
    b = sens.tick_index_range(T0 + 5000, T0 + 10000)
    assert a[-1] + 1 == b[0] and len(a) == 25


def test_bus_rate_cap_drops_the_excess():
    w, h = 200, 200
    p = SensorParams(shot_noise_hz=200.0, leak_rate_hz=0.0, hot_pixel_fraction=0.0, bus_rate_mevps=2.0)
    sens = EventSensor(w, h, p, seed=6, origin_us=T0)
    ev = _run_static(sens, np.zeros(w * h, np.float32), 10)
    cap_per_frame = 2.0e6 * 200e-6
    _, counts = np.unique(ev["t"], return_counts=True)
    assert counts.max() <= cap_per_frame
    assert sens.dropped > 0


def test_blade_intervals_closed_form_matches_brute_force():
    rng = np.random.default_rng(0)
    m = 200
    phi = rng.uniform(-np.pi, np.pi, m)
    w_eff = rng.uniform(0.05, 0.3, m)
    which = np.zeros(m, np.int32)
    theta0, spin, omega = np.array([0.7]), np.array([-1.0]), np.array([9000 * 2 * np.pi / 60 * 1e-6])
    tref = np.array([0.0])
    n_iv = np.zeros(m, np.int32)
    t0 = np.empty(m * 24)
    t1 = np.empty(m * 24)
    lv = np.empty(m * 24)
    start = np.empty(m, np.int64)
    a, b = -200.0, 4800.0
    _blade_intervals(phi, w_eff, which, theta0, spin, omega, tref, np.zeros(1), np.full(m, -3.0), np.full(m, -3.0),
                     np.pi, a, b, False, 0.0, 0.5, n_iv, t0, t1, lv, start)
    assert start[0] == 0 and np.array_equal(start[1:], np.cumsum(n_iv)[:-1])  # compact layout
    ts = np.linspace(a + 0.05, b - 0.05, 20001)
    for q in range(0, m, 7):
        ang = theta0[0] + spin[0] * omega[0] * ts  # blade 0; blade 1 is pi away
        d = np.abs((phi[q] - ang + np.pi / 2) % np.pi - np.pi / 2)
        covered_bf = d < w_eff[q]
        covered = np.zeros_like(covered_bf)
        for j in range(n_iv[q]):
            covered |= (ts >= t0[start[q] + j]) & (ts < t1[start[q] + j])
        assert np.mean(covered != covered_bf) < 1e-3


def test_led_pwm_splits_intervals():
    m = 1
    n_iv = np.zeros(m, np.int32)
    t0 = np.empty(24)
    t1 = np.empty(24)
    lv = np.empty(24)
    # a slow blade so that one pass spans several PWM periods (1 kHz, 50 %)
    _blade_intervals(np.array([0.5]), np.array([0.3]), np.zeros(1, np.int32), np.array([0.0]), np.array([1.0]),
                     np.array([1e-4]), np.array([0.0]), np.zeros(1), np.array([-5.0]), np.array([1.0]),
                     np.pi, 0.0, 8000.0, True, 1000.0, 0.5, n_iv, t0, t1, lv, np.empty(1, np.int64))
    levels = lv[:n_iv[0]]
    assert n_iv[0] >= 5 and set(np.unique(levels)) == {-5.0, 1.0}
    on = levels == 1.0
    assert np.allclose((t1[:n_iv[0]] - t0[:n_iv[0]])[on][1:-1], 500.0)


def test_rotor_overrides_cover_the_projected_disc():
    from evperiscope.camera import default_camera
    from evperiscope.camera import camera_rays

    cam = default_camera()
    rays = np.asarray(camera_rays(cam), dtype=np.float64)
    R = np.eye(3)
    rot = Rotor(np.array([0.1, -0.05, 1.5]), R, 0.0889, 0.0, 1, 9000 * 2 * np.pi / 60, 0.0, PropellerParams())
    S1 = np.zeros(cam.width * cam.height, np.float32)
    res = rotor_overrides(cam, rays, [rot], S1, [None], -200.0, 4800.0, np.log(0.002))
    idx = res[0]
    u, v = idx % cam.width, idx // cam.width
    c = cam.project(rot.center_cam[None])[0]
    r_px = np.hypot(u - c[0], v - c[1])
    rad_px = 0.0889 * cam.fx / 1.5
    assert r_px.max() <= rad_px * 1.08 + 1
    assert idx.shape[0] > 0.8 * np.pi * rad_px ** 2 * (1 - 0.14 ** 2)
    # at 9000 rpm, 2 blades, 5 ms: every disc pixel is crossed at least once
    assert np.all(res[1] >= 1)


def test_readout_sort_paths_agree_and_first_source_wins():
    """The radix-sorted and the bitmap readout give the same events (noisy scene with collisions)."""
    w, h = 120, 90
    p = SensorParams(shot_noise_hz=300.0, leak_rate_hz=5.0, hot_pixel_fraction=0.01)
    S = np.random.default_rng(1).normal(0.0, 0.5, w * h).astype(np.float32)
    outs = []
    for radix_max in (10 ** 9, 0):
        sens = EventSensor(w, h, p, seed=4, origin_us=T0)
        sens.RADIX_MAX_EVENTS = radix_max
        outs.append(_run_static(sens, S, 12))
    a, b = outs
    assert a.shape[0] > 1000 and np.array_equal(a, b)
    key = (a["t"] - T0) * (w * h) + a["y"].astype(np.int64) * w + a["x"]
    assert np.all(np.diff(key) > 0)  # sorted by (time, row, column), one event per pixel and frame


def test_numba_blade_and_blend_arithmetic_is_bit_identical_to_numpy():
    """The kernels that replaced numpy expressions keep their exact arithmetic (outputs byte-identical by seed)."""
    from evperiscope.sim.propellers import _blade_geometry, _blade_levels
    from evperiscope.sim.scene import _blend_arg

    rng = np.random.default_rng(3)
    pp = PropellerParams(led=True)
    m = 5000
    radius = np.array([0.0889, 0.07])
    which = rng.integers(0, 2, m).astype(np.int32)
    r = rng.uniform(0.14, 1.0, m) * radius[which]
    rng_m = rng.uniform(0.3, 7.0, m)
    fpx = 356.8
    arg, w_pix, rf = np.empty(m), np.empty(m), np.empty(m)
    _blade_geometry(r, rng_m, which, radius, fpx, pp.hub_radius_frac, pp.r_chord_max_frac, pp.chord_root_m,
                    pp.chord_max_m - pp.chord_root_m, max(pp.r_chord_max_frac - pp.hub_radius_frac, 1e-6),
                    pp.chord_max_m, pp.chord_tip_m - pp.chord_max_m, max(1 - pp.r_chord_max_frac, 1e-6), arg, w_pix, rf)
    assert np.array_equal(rf, r / radius[which])
    assert np.array_equal(arg, 0.5 * pp.chord_m(r / radius[which]) / r)
    assert np.array_equal(w_pix, 0.5 * (rng_m / fpx) / r)
    w_blade = np.arctan(arg)
    S1 = rng.normal(-1.0, 1.5, m).astype(np.float32)
    i_dark = np.exp(np.log(0.002))
    w_eff, xb, xo = np.empty(m), np.empty(m), np.empty(m)
    share = min(1.0, pp.led_width_m / pp.chord_max_m)
    _blade_levels(w_blade, w_pix, np.exp(S1), float(i_dark), pp.blade_intensity, True, share, pp.led_intensity,
                  w_eff, xb, xo)
    frac = np.minimum(1.0, w_blade / w_pix)
    i_bg = np.maximum(np.exp(S1) - i_dark, 0.0)
    assert np.array_equal(w_eff, np.maximum(w_blade, w_pix))
    assert np.array_equal(xb, frac * pp.blade_intensity + (1 - frac) * i_bg + i_dark)
    f_led = frac * share
    assert np.array_equal(xo, f_led * pp.led_intensity + (frac - f_led) * pp.blade_intensity + (1 - frac) * i_bg
                          + i_dark)
    f = rng.uniform(0.0, 1.0, m)
    out = np.empty(m)
    _blend_arg(np.exp(S1), f, 0.04, 0.002, out)
    assert np.array_equal(out, (1 - f) * np.maximum(np.exp(S1) - 0.002, 0.0) + f * 0.04 + 0.002)
