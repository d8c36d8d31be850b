"""A short closed-loop flight over loopback MAVLink: takeoff, tracking, landing; the MCAP command log."""

from __future__ import annotations

import math

import pytest

from evperiscope.camera import default_camera
from evperiscope.config import Config
from evperiscope.runtime.closed_loop import fly
from evperiscope.observe import Observer


class Collect(Observer):
    def __init__(self) -> None:
        self.logs: list[str] = []
        self.frames = 0
        self.states: set[str] = set()
        self.commands = []
        self.started = False
        self.events_after_land: list[int] = []
        self.events_before_land: list[int] = []
        self._landed = False

    def on_start(self, info) -> None:
        self.started = info.closed_loop

    def on_log(self, t_us, level, text) -> None:
        self.logs.append(text)

    def on_window(self, frame) -> None:
        self.frames += 1
        self.states.add(frame.mission_state)
        assert frame.truth_T_cam_body is not None and frame.command is not None
        self.commands.append(frame.command)
        (self.events_after_land if self._landed else self.events_before_land).append(len(frame.window.events))
        if frame.command.action.value == "land":
            self._landed = True  # the LAND command goes out with this window's command


@pytest.mark.timeout(240)
def test_closed_loop_over_loopback_mavlink_takes_off_tracks_and_lands(tmp_path):
    # a quick configuration: 1 m tracking height, 0.5 s landing hold, a 320 x 240 sensor, no wind
    cfg = Config().replace(control=dict(target_z_m=1.0, takeoff_altitude_m=1.0, landing_hold_s=0.5,
                                        landing_descent_mps=0.5))
    obs = Collect()
    log = tmp_path / "cmd.mcap"
    s = fly("hover-1m", seed=1, duration_s=12.0, land_after_s=0.5, observers=[obs], config=cfg, mavlink=True,
            mcap_log=str(log), sim_kwargs=dict(camera=default_camera().with_size(320, 240), wind_mps=0.0),
            render_after_land=False)
    path = [(src, dst) for _, src, dst, _ in s["transitions"]]
    assert path == [("idle", "takeoff"), ("takeoff", "acquiring"), ("acquiring", "tracking"),
                    ("tracking", "landing"), ("landing", "landed")]
    assert s["final_state"] == "landed"
    assert s["landing"]["touchdown"] and s["landing"]["touchdown_error_m"] < 0.05
    assert s["n_nan_commands"] == 0 and s["n_out_of_limit_commands"] == 0
    # render_after_land=False: events up to the land command, none after it (PX4 lands on its own)
    assert sum(obs.events_before_land) > 0 and len(obs.events_after_land) > 10
    assert sum(obs.events_after_land) == 0
    # every action went over MAVLink and was acknowledged
    assert s["mavlink"] and not s["mavlink_failed"]
    for name in ("arm", "takeoff", "offboard", "land"):
        assert any(f"mavlink: {name} accepted" in t for t in obs.logs), name
    assert s["mavlink_setpoints_sent"] >= s["windows"] - 1
    # observers saw every window and the transitions
    assert obs.started and obs.frames == s["windows"]
    assert {"takeoff", "tracking", "landing", "landed"} <= obs.states
    assert sum("mission:" in t for t in obs.logs) == 5
    # the commands, as TwistStamped on /cmd/velocity (frame uav_body, FLU)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(log, "rb") as f:
        msgs = [(ch.topic, m) for _, ch, _, m in make_reader(f, decoder_factories=[DecoderFactory()])
                .iter_decoded_messages()]
    assert len(msgs) == s["windows"]
    assert all(t == "/cmd/velocity" and m.header.frame_id == "uav_body" for t, m in msgs)
    i = next(k for k, c in enumerate(obs.commands) if abs(c.vz_mps) > 1e-3)
    assert math.isclose(msgs[i][1].twist.linear.z, obs.commands[i].vz_mps, abs_tol=1e-9)
    assert math.isclose(msgs[i][1].twist.angular.z, obs.commands[i].yaw_rate_radps, abs_tol=1e-9)
