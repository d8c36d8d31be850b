"""Simulator-level properties of the simulated event stream (sim-events)."""

import subprocess
import sys

import numpy as np
import pytest

from evperiscope.camera import CameraModel, camera_rays
from evperiscope.geometry import QuadGeometry
from evperiscope.sim.propellers import PropellerParams, Rotor, disc_pixels
from evperiscope.sim.simulator import Simulator, T0_US


def _run(sim, n):
    outs = [sim.step() for _ in range(n)]
    return outs, np.concatenate([o.events for o in outs])


def _disc_mask(sim, T_cam_body, dilate_px=3):
    """Boolean HxW mask of the projected propeller discs (dilated) of the truth pose."""
    import cv2

    cam, geo = sim.camera, sim.geometry
    rays = np.asarray(camera_rays(cam), dtype=np.float64)
    m = np.zeros(cam.width * cam.height, np.uint8)
    for pos in geo.rotor_positions_body:
        rot = Rotor(T_cam_body[:3, :3] @ pos + T_cam_body[:3, 3], T_cam_body[:3, :3], geo.prop_radius_m, 0.0, 1,
                    1.0, 0.0, PropellerParams(hub_radius_frac=0.0))
        hit = disc_pixels(cam, rays, rot)
        if hit is not None:
            m[hit[0]] = 1
    m = m.reshape(cam.height, cam.width)
    return cv2.dilate(m, np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)).astype(bool)


@pytest.fixture(scope="module")
def hover2():
    sim = Simulator.from_scenario("hover-2m", seed=11, duration_s=1.0)
    outs, ev = _run(sim, 30)
    return sim, outs, ev


def test_events_inside_sensor_sorted_in_window_on_readout_clock(hover2):
    sim, outs, _ = hover2
    T = sim.sensor.params.readout_period_us
    for o in outs:
        e = o.events
        assert e.shape[0] > 0
        assert np.all(e["x"] < sim.camera.width) and np.all(e["y"] < sim.camera.height)
        assert np.all(np.diff(e["t"]) >= 0)
        assert e["t"].min() >= o.t0_us and e["t"].max() < o.t1_us
        off = (e["t"] - T0_US) % T
        assert off.max() < sim.sensor.params.jitter_us  # every timestamp is a readout tick
        assert len(np.unique(e["t"])) <= 25


def test_at_most_one_event_per_pixel_per_readout_frame(hover2):
    _, _, ev = hover2
    key = (ev["t"] - T0_US) * (640 * 480) + ev["y"].astype(np.int64) * 640 + ev["x"]
    assert np.unique(key).shape[0] == key.shape[0]


def test_events_lie_on_the_discs_plus_noise_at_the_configured_rate(hover2):
    sim, outs, ev = hover2
    mask = np.zeros((sim.camera.height, sim.camera.width), bool)
    for o in outs[::5]:
        mask |= _disc_mask(sim, o.T_cam_body)
    on = mask[ev["y"], ev["x"]]
    n_off = int((~on).sum())
    dur_s = len(outs) * 0.005
    off_rate = n_off / ((~mask).sum() * dur_s)
    p = sim.sensor_params
    hot = sim.sensor.hot_rate_hz.sum() / (640 * 480)
    expected = p.shot_noise_hz + hot + p.leak_rate_hz  # clouds add about 0.006 Hz
    assert expected * 0.8 < off_rate < expected * 1.25, (off_rate, expected)
    assert on.mean() > 0.9  # propellers dominate


def test_off_disc_rate_in_a_propeller_less_scene_equals_shot_noise():
    # the UAV far outside the field of view: only sky, clouds and sensor noise remain
    sim = Simulator.from_scenario("hover-2m", seed=5, duration_s=1.0, altitude_m=-5.0, clouds=0.0,
                                  shot_noise_hz=1.0)
    outs, ev = _run(sim, 40)
    hot = sim.sensor.hot_rate_hz.sum()
    rate = (ev.shape[0] - hot * 0.2) / (640 * 480 * 0.2)
    expected = 1.0 + sim.sensor_params.leak_rate_hz
    assert abs(rate - expected) < 0.1 * expected, (rate, expected)
    # noise and leak are spread in time, not bunched at the sky key frames (every 100 ms)
    per_window = np.array([o.events.shape[0] for o in outs])
    assert per_window.max() < 1.3 * per_window.mean()


def test_event_rate_falls_with_altitude():
    rates = []
    for h in (0.5, 2.0, 6.0):
        sim = Simulator.from_scenario(f"hover-{h:g}m", seed=2, duration_s=1.0)
        _, ev = _run(sim, 8)
        rates.append(ev.shape[0])
    assert rates[0] > 3 * rates[1] > 3 * rates[2] * 0.5 and rates[1] > rates[2], rates


def test_a_seed_reproduces_the_stream_exactly_and_another_seed_differs():
    a = _run(Simulator.from_scenario("hover-1m", seed=7, duration_s=1.0), 12)[1]
    b = _run(Simulator.from_scenario("hover-1m", seed=7, duration_s=1.0), 12)[1]
    c = _run(Simulator.from_scenario("hover-1m", seed=8, duration_s=1.0), 12)[1]
    assert a.shape == b.shape and np.array_equal(a, b)
    assert not (a.shape == c.shape and np.array_equal(a, c))


def test_sparse_scan_equals_full_scan_across_a_sky_key_frame():
    def run(full):
        sim = Simulator.from_scenario("hover-4m", seed=3, duration_s=1.0, clouds=0.8)
        sim.full_scan = full
        return _run(sim, 24)[1]  # crosses the 100 ms sky key frame

    a, b = run(False), run(True)
    assert a.shape == b.shape and np.array_equal(a, b)


def test_night_shows_led_rings():
    sim = Simulator.from_scenario("night", seed=1, duration_s=1.0, shot_noise_hz=0.0)
    outs, ev = _run(sim, 12)
    cam, geo = sim.camera, sim.geometry
    rays = np.asarray(camera_rays(cam), dtype=np.float64)
    T = outs[-1].T_cam_body
    r_of = np.full(cam.width * cam.height, np.nan)
    for pos in geo.rotor_positions_body:
        rot = Rotor(T[:3, :3] @ pos + T[:3, 3], T[:3, :3], geo.prop_radius_m, 0.0, 1, 1.0, 0.0,
                    PropellerParams(hub_radius_frac=0.0))
        idx, r, _, _ = disc_pixels(cam, rays, rot)
        r_of[idx] = r / geo.prop_radius_m
    rf = r_of[ev["y"].astype(int) * cam.width + ev["x"]]
    pix_r = r_of[np.isfinite(r_of)]

    def density(lo, hi):
        return ((rf >= lo) & (rf < hi)).sum() / max(((pix_r >= lo) & (pix_r < hi)).sum(), 1)

    ring, inner = density(0.6, 0.9), density(0.2, 0.45)
    assert ring > 5 * inner, (ring, inner)


def test_other_lens_and_geometry():
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    cam = CameraModel(320, 240, K, np.array([-0.2, 0.05, 0.0, 0.0, 0.0]), "pinhole", "test")
    geo = QuadGeometry(front_half_span_m=0.2, rear_half_span_m=0.15, longitudinal_offset_m=0.14, prop_radius_m=0.127,
                       mass_kg=2.0)
    sim = Simulator.from_scenario("hover-2m", seed=0, duration_s=1.0, camera=cam, geometry=geo)
    outs, ev = _run(sim, 10)
    assert np.all(ev["x"] < 320) and np.all(ev["y"] < 240)
    mask = _disc_mask(sim, outs[-1].T_cam_body)
    assert mask[ev["y"], ev["x"]].mean() > 0.8
    # hover RPM of a heavier quad with bigger props is still in a plausible range
    assert 3000 < outs[-1].rotor_rpm.mean() < 12000


def test_occlusion_hides_one_propeller_and_blackout_hides_all():
    sim = Simulator.from_scenario("blackout", seed=0, occlusion_start_s=0.25, occlusion_duration_s=1.0,
                                  shot_noise_hz=0.0)
    outs, _ = _run(sim, 60)  # 0.3 s: fully covered from 0.25 s on (after the 0.2 s slide)
    before = outs[2].events.shape[0]
    during = sum(o.events.shape[0] for o in outs[-5:]) / 5
    assert during < 0.05 * before
    sim = Simulator.from_scenario("occlusion", seed=0, occlusion_start_s=0.25, shot_noise_hz=0.0)
    outs, _ = _run(sim, 60)
    o = outs[-1]
    masks = []
    for i, pos in enumerate(sim.geometry.rotor_positions_body):
        g = QuadGeometry(front_half_span_m=1e-3, rear_half_span_m=1e-3, longitudinal_offset_m=1e-3)
        masks.append(i)
    counts = []
    cam = sim.camera
    c_px = cam.project((o.T_cam_body[:3, :3] @ sim.geometry.rotor_positions_body.T).T + o.T_cam_body[:3, 3])
    for c in c_px:
        d = np.hypot(o.events["x"] - c[0], o.events["y"] - c[1])
        counts.append(int((d < 0.0889 * cam.fx / 1.5 * 0.9).sum()))
    assert counts[1] < 0.05 * max(counts)
    assert min(counts[0], counts[2], counts[3]) > 0.3 * max(counts)


def test_cli_list_and_unknown_scenario():
    r = subprocess.run([sys.executable, "-m", "evperiscope", "simulate", "--list"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "hover-2m" in r.stdout and "blackout" in r.stdout and "night" in r.stdout
    r = subprocess.run([sys.executable, "-m", "evperiscope", "simulate", "nope", "--out", "/tmp/x.mcap"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert len(r.stderr.strip().splitlines()) == 1 and "hover-2m" in r.stderr


def test_render_events_off_keeps_the_flight_and_restarts_cleanly():
    from evperiscope.sim.simulator import Simulator

    ref = Simulator.from_scenario("hover-2m", seed=5, duration_s=1.0)
    sim = Simulator.from_scenario("hover-2m", seed=5, duration_s=1.0)
    full = Simulator.from_scenario("hover-2m", seed=5, duration_s=1.0)
    full.full_scan = True
    assert sim.render_events
    counts_ref, counts = [], []
    for k in range(50):
        if k == 10:
            sim.set_render_events(False)
            full.set_render_events(False)
        if k == 30:
            sim.set_render_events(True)
            full.set_render_events(True)
        o_ref, o, o_full = ref.step(), sim.step(), full.step()
        # flight, truth and the UAV's own sensors do not depend on rendering
        assert np.array_equal(o.T_cam_body, o_ref.T_cam_body) and np.array_equal(o.rotor_rpm, o_ref.rotor_rpm)
        assert (o.vio is None) == (o_ref.vio is None)
        if 10 <= k < 30:
            assert o.events.shape[0] == 0 and not sim.render_events
        else:
            assert o.events.shape[0] > 0
            counts_ref.append(o_ref.events.shape[0])
            counts.append(o.events.shape[0])
            if k >= 30:  # the restarted sensor: sparse scan still equals the full scan, no burst
                assert np.array_equal(o.events, o_full.events)
    assert np.array_equal(np.array(counts[:10]), np.array(counts_ref[:10]))
    assert max(counts[10:]) < 2.0 * np.median(counts_ref)
    assert np.median(counts[10:]) > 0.5 * np.median(counts_ref)
