"""Mission state machine: every transition, the aborts, the failsafe, and never-NaN / never-out-of-limit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evperiscope.config import ControlConfig
from evperiscope.control.controller import within_limits
from evperiscope.control.mission import Mission, VehicleState
from evperiscope.messages import VehicleAction

from _util import MissionResult, mission_result

T0 = 1_700_000_000_000_000
W = 5000


R, res = MissionResult, mission_result


class Runner:
    def __init__(self, cfg=None, **kw):
        self.cfg = cfg or ControlConfig()
        self.logs = []
        self.m = Mission(self.cfg, on_log=lambda t, lvl, txt: self.logs.append((t, lvl, txt)), **kw)
        self.t = T0
        self.cmds = []

    def step(self, r=None, vs=None, **kw):
        self.t += W
        r = r if r is not None else res(self.t, **kw)
        cmd = self.m.step(r, self.t, vs)
        assert within_limits(cmd, self.cfg)
        self.cmds.append(cmd)
        return cmd

    def run(self, seconds, **kw):
        out = []
        for _ in range(int(round(seconds * 1e6 / W))):
            out.append(self.step(**kw))
        return out

    def to_tracking(self):
        c1 = self.step(valid=False, stable=False)  # idle -> takeoff
        c2 = self.step(valid=False, stable=False)
        assert self.m.state == "takeoff"
        assert [c1.action, c2.action] == [VehicleAction.ARM, VehicleAction.TAKEOFF]
        self.step(vs=VehicleState("takeoff", True, 1.45), valid=False, stable=False)
        assert self.m.state == "takeoff"  # PX4 still climbing
        self.run(0.5, vs=VehicleState("hold", True, 1.5), valid=False, stable=False)
        assert self.m.state == "acquiring"
        self.step(p=(0, 0, 1.5), stable=False)
        assert self.m.state == "acquiring"
        # stable for acquire_confirm_s (0.25 s) before control is handed over
        cmds = self.run(0.25, p=(0, 0, 1.5), stable=True)
        assert self.m.state == "acquiring" and all(c.hover for c in cmds)
        c = self.step(p=(0, 0, 1.5), stable=True)
        assert self.m.state == "tracking"
        assert c.action == VehicleAction.OFFBOARD


def states(m):
    return [(tr.src, tr.dst) for tr in m.transitions]


def test_full_mission_and_logs():
    r = Runner()
    r.to_tracking()
    r.run(1.0, p=(0.1, 0.0, 1.5))
    assert r.m.state == "tracking"
    r.m.request_land()
    r.step(p=(0, 0, 1.5))
    assert r.m.state == "landing"
    # the target descends at 0.3 m/s: after 1 s it is at 1.2 m
    r.run(1.0, p=(0, 0, 1.5))
    assert r.m.target.z_m == pytest.approx(1.5 - 0.3 * 1.0, abs=0.01)
    assert r.cmds[-1].vz_mps < 0  # commanded down
    # the UAV follows the target down; hold at 0.5 m for 3 s, then LAND
    while r.m.target.z_m > 0.5 + 1e-9:
        r.step(p=(0.0, 0.01, r.m.target.z_m))
    cmds = r.run(2.9, p=(0.01, 0.01, 0.52))
    assert r.m.state == "landing"
    assert all(c.action == VehicleAction.NONE for c in cmds)
    cmds = r.run(0.2, p=(0.01, 0.01, 0.52))
    assert r.m.state == "landed"
    assert sum(c.action == VehicleAction.LAND for c in cmds) == 1
    assert states(r.m) == [("idle", "takeoff"), ("takeoff", "acquiring"), ("acquiring", "tracking"),
                           ("tracking", "landing"), ("landing", "landed")]
    assert len(r.logs) == 5 and all("mission:" in txt for _, _, txt in r.logs)
    # landed: hovers only
    assert all(c.hover for c in r.run(0.5))


def test_airborne_start_skips_takeoff():
    r = Runner()
    c = r.step(vs=VehicleState("hold", True, 1.5, False), valid=False)
    assert r.m.state == "acquiring" and c.action == VehicleAction.NONE
    assert states(r.m) == [("idle", "takeoff"), ("takeoff", "acquiring")]


def test_takeoff_by_altitude_when_mode_unknown():
    r = Runner()
    r.step(valid=False)
    r.step(vs=VehicleState("unknown", True, 0.5), valid=False)
    assert r.m.state == "takeoff"
    r.step(vs=VehicleState("unknown", True, 1.4), valid=False)
    assert r.m.state == "acquiring"


def test_takeoff_timeout_without_vehicle_state():
    r = Runner(takeoff_timeout_s=1.0)
    r.run(0.5, valid=False, stable=False)
    assert r.m.state == "takeoff"
    r.run(0.6, valid=False, stable=False)
    assert r.m.state == "acquiring"
    assert "timeout" in r.m.transitions[-1].reason


def test_landing_hold_restarts_when_leaving_tolerance():
    r = Runner()
    r.to_tracking()
    r.m.request_land()
    r.step()
    while r.m.target.z_m > 0.5 + 1e-9:
        r.step(p=(0, 0, r.m.target.z_m))
    r.run(2.0, p=(0, 0, 0.5))
    r.step(p=(0.08, 0, 0.5))  # out of the 0.05 m tolerance: restart
    r.run(2.9, p=(0, 0, 0.5))
    assert r.m.state == "landing"
    r.run(0.2, p=(0, 0, 0.5))
    assert r.m.state == "landed"


def test_landing_timeout_aborts_to_tracking_with_hover():
    r = Runner()
    r.to_tracking()
    r.m.request_land()
    r.step()
    cmds = r.run(30.1, p=(0.2, 0.0, 0.5))  # never within 0.05 m
    assert r.m.state == "tracking"
    assert ("landing", "tracking") in states(r.m)
    idx = [i for i, c in enumerate(cmds) if c.hover]
    assert idx, "the abort window must be a hover"
    assert any(lvl == "warn" and "abort" in txt for _, lvl, txt in r.logs)
    assert r.m.target.z_m == pytest.approx(1.5)  # back at the tracking height


def test_pose_loss_in_tracking_hover_within_one_window_then_acquiring():
    r = Runner()
    r.to_tracking()
    r.run(0.5, p=(0.3, 0.0, 1.5))
    assert not r.cmds[-1].hover and r.cmds[-1].vx_mps != 0
    c = r.step(valid=False)
    assert c.hover and c.vx_mps == c.vy_mps == c.vz_mps == c.yaw_rate_radps == 0.0
    # within the grace period: still tracking, hovering
    cmds = r.run(0.45, valid=False)
    assert r.m.state == "tracking" and all(c.hover for c in cmds)
    r.run(0.1, valid=False)
    assert r.m.state == "acquiring"
    assert ("tracking", "acquiring") in states(r.m)
    # re-acquired: back to tracking (after the confirmation time) without a second OFFBOARD
    r.run(0.25, p=(0, 0, 1.5))
    c = r.step(p=(0, 0, 1.5))
    assert r.m.state == "tracking" and c.action == VehicleAction.NONE


def test_short_dropout_resumes_tracking():
    r = Runner()
    r.to_tracking()
    r.run(0.2, valid=False)
    assert r.m.state == "tracking"
    c = r.step(p=(0.3, 0, 1.5))
    assert not c.hover and c.vx_mps < 0


def test_pose_loss_during_landing_hold_beyond_grace_aborts():
    r = Runner()
    r.to_tracking()
    r.m.request_land()
    r.step()
    while r.m.target.z_m > 0.5 + 1e-9:
        r.step(p=(0, 0, r.m.target.z_m))
    r.run(1.0, p=(0, 0, 0.5))
    # a loss within grace is tolerated: the hold keeps counting
    r.run(0.3, valid=False)
    assert r.m.state == "landing"
    r.run(1.75, p=(0, 0, 0.5))
    assert r.m.state == "landed"  # 1.0 + 0.3 + 1.75 > 3 s

    r2 = Runner()
    r2.to_tracking()
    r2.m.request_land()
    r2.step()
    while r2.m.target.z_m > 0.5 + 1e-9:
        r2.step(p=(0, 0, r2.m.target.z_m))
    r2.run(1.0, p=(0, 0, 0.5))
    r2.run(0.6, valid=False)
    assert r2.m.state == "acquiring"
    assert ("landing", "acquiring") in states(r2.m)


def test_coasting_longer_than_grace_is_lost():
    r = Runner()
    r.to_tracking()
    cmds = r.run(0.4, p=(0.2, 0, 1.5), track="coasting")
    assert not cmds[-1].hover and r.m.state == "tracking"
    c = r.run(0.2, p=(0.2, 0, 1.5), track="coasting")[-1]
    assert c.hover


def test_stale_result_is_lost():
    r = Runner()
    r.to_tracking()
    old = res(r.t - 600_000, p=(0.2, 0, 1.5))
    c = r.step(r=old)
    assert c.hover


def test_divergence_abort_when_moving_away_under_command():
    r = Runner()
    r.to_tracking()
    # a wrong yaw: the UAV runs away from the target at 0.5 m/s
    x = 0.1
    while r.m.state == "tracking":
        x += 0.5 * 0.005
        r.step(p=(x, 0.0, 1.5))
        assert x < 1.0
    assert r.m.state == "acquiring" and "divergence" in r.m.transitions[-1].reason
    assert 0.5 <= x < 0.8 and r.cmds[-1].hover and r.m.reset_estimator
    # a large but shrinking error (coming back) does not abort
    r2 = Runner()
    r2.to_tracking()
    x = 0.9
    for _ in range(400):
        x -= 0.3 * 0.005
        r2.step(p=(x, 0.0, 1.5))
    assert r2.m.state == "tracking"


def test_auto_land_after():
    r = Runner(land_after_s=1.0)
    r.to_tracking()
    r.run(1.05)
    assert r.m.state == "landing"


@settings(max_examples=150, deadline=None, derandomize=True)
@given(st.lists(st.tuples(
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5, 5)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5, 5)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(0, 6)),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-7, 7)),
    st.booleans(), st.booleans(), st.sampled_from(["tracking", "coasting", "lost", "acquiring"]),
    st.integers(0, 30_000)), min_size=1, max_size=200))
def test_never_nan_never_out_of_limits(seq):
    cfg = ControlConfig()
    m = Mission(cfg, land_after_s=0.2)
    t = T0
    for x, y, z, yaw, valid, stable, track, dt in seq:
        t += dt
        s = np.array([x, y, z, 0, 0, yaw, 0, 0, 0, 0, 0, 0], dtype=float)
        cmd = m.step(R(t, valid, stable, s, track), t, VehicleState("x", True, 1.5))
        vals = [cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps]
        assert all(math.isfinite(v) for v in vals)
        assert within_limits(cmd, cfg)
        if not valid or not np.all(np.isfinite(s[:6])):
            assert cmd.hover
