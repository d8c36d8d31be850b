"""Disturbance observer: it estimates a gust's acceleration and velocity, and cancelling it cuts the error."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from evperiscope.config import ControlConfig
from evperiscope.control.controller import DisturbanceObserver, VelocityController, with_gains, within_limits
from evperiscope.control.mission import Mission, VehicleState

T0 = 1_700_000_000_000_000
W = 5000
TAU = 0.55


def test_observer_estimates_velocity_and_a_constant_disturbance_of_a_first_order_loop():
    rng = np.random.default_rng(3)
    obs = DisturbanceObserver(TAU)
    p = np.zeros(2)
    v = np.zeros(2)
    b = np.array([0.6, -0.3])  # m/s^2
    dt = W * 1e-6
    b_est = []
    for k in range(1200):  # 6 s
        u = np.array([0.2 * math.sin(0.7 * k * dt), 0.1])
        v += ((u - v) / TAU + b) * dt
        p += v * dt
        x = obs.update(p + rng.normal(0, 0.003, 2), T0 * 1e-6 + (k + 1) * dt, u)
        b_est.append(x[:, 2])
    np.testing.assert_allclose(np.mean(b_est[-200:], axis=0), b, atol=0.05)  # the last second
    np.testing.assert_allclose(x[:, 1], v, atol=0.03)
    np.testing.assert_allclose(x[:, 0], p, atol=0.006)


def test_yaw_observer_wraps_across_pi_and_estimates_a_torque_disturbance():
    rng = np.random.default_rng(5)
    obs = DisturbanceObserver(0.3, n_axes=1, angular=True, sigma=0.012, q_v=0.5, q_b=20.0)
    yaw, r, b = 3.0, 0.0, 0.4  # starts near +pi, the disturbance turns it through the wrap
    dt = W * 1e-6
    b_est = []
    for k in range(800):  # 4 s
        r += ((0.0 - r) / 0.3 + b) * dt
        yaw = math.remainder(yaw + r * dt, 2 * math.pi)
        x = obs.update([yaw + rng.normal(0, 0.01)], (k + 1) * dt, [0.0])
        b_est.append(x[0, 2])
    assert abs(x[0, 1] - r) < 0.05  # no restart at the wrap: the rate estimate is continuous
    assert abs(np.mean(b_est[-200:]) - b) < 0.1
    assert obs.x is not None and abs(math.remainder(x[0, 0] - yaw, 2 * math.pi)) < 0.02


def _gusty_loop(cfg: ControlConfig, seconds: float = 20.0, seed: int = 0) -> float:
    """A first-order velocity loop (PX4-like, tau 0.55 s) hit by gusts; truth = measurement + noise."""
    rng = np.random.default_rng(seed)
    c = VelocityController(cfg)
    dt = W * 1e-6
    p = np.array([0.0, 0.0, 1.5])
    v = np.zeros(2)
    errs = []
    for k in range(int(seconds / dt)):
        t = k * dt
        # gusts: steps of +-1 m/s^2 every 2.5 s plus a slow swing
        b = np.array([1.0 if int(t / 2.5) % 2 else -0.6, 0.5 * math.sin(0.9 * t)])
        cmd = c.update_pose(p + rng.normal(0, 0.003, 3), 0.0, T0 + k * W)
        assert within_limits(cmd, cfg)
        u = np.array([cmd.vx_mps, cmd.vy_mps])
        v += ((u - v) / TAU + b) * dt
        p[:2] += v * dt
        if t > 2.0:
            errs.append(math.hypot(p[0], p[1]))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_cancelling_the_estimated_disturbance_cuts_the_gust_error():
    base = with_gains(ControlConfig(), "wind")
    off = _gusty_loop(base)
    on = _gusty_loop(dataclasses.replace(base, dob_gain=1.0))
    assert off > 0.05
    assert on < 0.75 * off


def test_observer_off_by_default_and_reset_with_the_controller():
    c = VelocityController(ControlConfig())
    c.update_pose((0.1, 0.0, 1.5), 0.0, T0)
    assert c.last_observer_state is None  # field gains: no observer
    g = VelocityController(with_gains(ControlConfig(), "gust"))
    for k in range(10):
        g.update_pose((0.1, 0.0, 1.5), 0.0, T0 + k * W)
    assert g.last_observer_state is not None and np.all(np.isfinite(g.last_observer_state))
    g.reset()
    assert g.last_observer_state is None and g.observer.x is None


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.lists(st.tuples(
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5, 5)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(0, 6)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-7, 7)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-3, 3)),
    st.booleans(), st.integers(0, 30_000)), min_size=1, max_size=150))
def test_gust_preset_with_feedforward_never_nan_never_out_of_limits_and_hovers_on_loss(seq):
    cfg = with_gains(ControlConfig(), "gust")
    m = Mission(cfg, land_after_s=0.2, acquire_confirm_s=0.0)
    t = T0
    for x, z, yaw, v_ff, valid, dt in seq:
        t += dt
        s = np.array([x, -x, z, 0, 0, yaw, 0, 0, 0, 0, 0, 0], dtype=float)
        r = SimpleNamespace(t1_us=t, pose_valid=valid, stable=True, state=s, track_state="tracking",
                            T_cam_body=None)
        cmd = m.step(r, t, VehicleState("hold", True, 1.5), feedforward_cam=((v_ff, 0.1, 0.0), v_ff))
        assert within_limits(cmd, cfg)
        if not valid or not np.all(np.isfinite(s[:6])):
            assert cmd.hover and (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps) == (0, 0, 0, 0)
