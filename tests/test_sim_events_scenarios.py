"""Scenario behaviour: step API commands, intruder, takeoff-land profile, overrides (sim-events)."""

import numpy as np
import pytest

from evperiscope.errors import InputError
from evperiscope.messages import VelocityCommand
from evperiscope.rig import CAM_HEIGHT_M
from evperiscope.sim.scenarios import ScriptedPilot, get_scenario, list_scenarios
from evperiscope.sim.simulator import Simulator


def test_list_has_every_required_scenario():
    names = [n for n, _ in list_scenarios()]
    for n in ("hover-0.5m", "hover-1m", "hover-2m", "hover-4m", "hover-6m", "wind", "night", "intruder",
              "occlusion", "blackout", "takeoff-land", "orchard", "foliage"):
        assert n in names
    assert get_scenario("hover-2m").duration_s == 60.0 and get_scenario("hover-4m").altitude_m == 4.0
    with pytest.raises(InputError):
        get_scenario("hover-3m")
    with pytest.raises(InputError):
        get_scenario("hover-2m", not_a_field=1)


def test_body_frame_command_moves_the_uav_and_truth_follows():
    sim = Simulator.from_scenario("hover-2m", seed=0, duration_s=2.0, yaw_deg=90.0, wind_mps=0.0)
    p0 = sim.step().T_world_uav[:3, 3].copy()
    for _ in range(200):  # 1 s forward at 0.8 m/s in the body frame (yaw 90 deg: world +y)
        out = sim.step(VelocityCommand(0, 0.8, 0.0, 0.0, 0.0))
    d = out.T_world_uav[:3, 3] - p0
    assert d[1] > 0.25 and abs(d[0]) < 0.05
    assert out.mode == "offboard"
    # truth is consistent: T_cam_body = inv(T_world_cam) T_world_body with the camera 0.35 m over the UGV
    T_world_cam = out.T_world_ugv.copy()
    T_world_cam[2, 3] += CAM_HEIGHT_M
    assert np.allclose(np.linalg.inv(T_world_cam) @ out.T_world_uav, out.T_cam_body, atol=1e-9)
    # a level UAV above the camera: R_cam_body ~ Rz(yaw)
    yaw = np.arctan2(out.T_cam_body[1, 0], out.T_cam_body[0, 0])
    assert abs(np.degrees(yaw) - 90.0) < 5.0


def test_intruder_adds_a_second_set_of_propeller_events():
    sim = Simulator.from_scenario("intruder", seed=0, duration_s=1.0, shot_noise_hz=0.0)
    for _ in range(6):
        out = sim.step()
    cam = sim.camera
    T_cam_int = np.linalg.inv(out.T_world_ugv @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, CAM_HEIGHT_M],
                                                          [0, 0, 0, 1.0]])) @ out.T_world_intruder
    uv = cam.project(T_cam_int[:3, 3][None])[0]
    d = np.hypot(out.events["x"] - uv[0], out.events["y"] - uv[1])
    near = int((d < 40).sum())
    assert near > 300  # the intruder (3 m up) makes its own blade events


def test_takeoff_land_profile_flies_the_px4_modes():
    from evperiscope.sim.dynamics import Quadrotor, QuadrotorParams

    scn = get_scenario("takeoff-land")
    cam = np.array([0.0, 0.0, CAM_HEIGHT_M])
    q = Quadrotor(QuadrotorParams(), (1.0, 0.0, 0.08), 0.0, landed=True)
    pilot = ScriptedPilot(scn, 0, cam, 0.0)
    modes, zmax, above = [], 0.0, False
    for i in range(int(scn.duration_s / 0.005)):
        t = i * 0.005
        q.step(0.005, pilot.command(int(t * 1e6), t, q, cam))
        if not modes or modes[-1] != q.mode:
            modes.append(q.mode)
        zmax = max(zmax, q.p_world[2])
        above |= bool(np.hypot(*q.p_world[:2]) < 0.1 and abs(q.p_world[2] - cam[2] - 1.5) < 0.1)
    for m in ("disarmed", "armed", "takeoff", "offboard", "land"):
        assert m in modes
    assert modes[-1] == "disarmed" and above and zmax < 2.2


def test_sky_follows_a_turning_camera():
    from evperiscope.camera import default_camera
    from evperiscope.geometry import make_T, rot_z
    from evperiscope.sim.scene import Lighting, Sky

    cam = default_camera()
    yaw_rate = np.radians(90.0)  # rad/s
    sky = Sky(cam, np.eye(3), Lighting(cloud_cover=0.0, sun_zenith_deg=25.0, sun_azimuth_deg=0.0),
              pose_fn=lambda t_rel_us: make_T(rot_z(yaw_rate * t_rel_us * 1e-6), (0.0, 0.0, 0.35)))

    def sun_px(t_us):
        f = sky.field_at(t_us).reshape(cam.height, cam.width)
        v, u = np.unravel_index(np.argmax(f), f.shape)
        return np.array([u - cam.cx, v - cam.cy])

    a, b = sun_px(0.0), sun_px(500_000.0)  # the camera turned 45 deg counter-clockwise
    ang = np.degrees(np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0]))
    assert abs(((ang + 180) % 360) - 180 + 45.0) < 6.0, ang  # the sun turns the other way in the image
