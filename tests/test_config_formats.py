"""evperiscope.config: TOML round trip, the original ROS 2 parameter YAML unchanged, validation, field docs."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from evperiscope.config import (SECTIONS, Config, field_info, from_dict, load_config, save_config, to_toml,
                                validate_value)
from evperiscope.errors import ConfigError, DataWarning

ORIGINAL_YAML = """epa_controller:
  ros__parameters:
    use_sim_time: false
    event_topic: /dvs/events
    calib_file: /home/user/calib/DVXplorerM_DXU00051.xml
    tau: 0.01
    duration: 0.004
    n_centroids: 4
    front_arm_length: 0.14
    rear_arm_length: 0.12
    front_back_offset: 0.1
    pid_kp: 1.2
    pid_ki: 0.25
    pid_kd: 0.05
    pid_kp_yaw: 1.4
    pid_ki_yaw: 0.12
    pid_kd_yaw: 0.06
    max_vel_xy: 0.4
    max_vel_z: 0.15
    landing_altitude: 0.6
    landing_hold_time: 2.5
"""


def test_defaults_follow_the_field_configuration():
    c = Config()
    assert c.perception.window_ms == 5.0 and c.perception.tau_ms == 20.0
    assert (c.control.kp_xy, c.control.ki_xy, c.control.kd_xy) == (1.5, 0.2, 0.1)
    assert (c.control.kp_yaw, c.control.ki_yaw, c.control.kd_yaw) == (1.5, 0.1, 0.05)
    assert (c.control.max_vel_xy_mps, c.control.max_vel_z_mps, c.control.max_yaw_rate_radps) == (0.5, 0.2, 3.14)
    assert c.geometry.front_half_span_m == 0.13125 and c.geometry.rear_half_span_m == 0.11625


def test_toml_roundtrip_of_changed_config(tmp_path):
    cfg = Config().replace(perception={"tau_ms": 12.5, "window_ms": 2.0}, control={"kp_xy": 0.9},
                           estimation={"position_only": True}, geometry={"n_rotors": 4, "mass_kg": 1.5})
    p = tmp_path / "c.toml"
    save_config(cfg, p)
    back = load_config(p)
    assert back == cfg
    assert back.perception.window_us == 2000
    assert tomllib.loads(p.read_text())["perception"]["tau_ms"] == 12.5


def test_toml_documents_every_field_with_its_unit():
    text = to_toml(Config())
    for name, cls in SECTIONS.items():
        assert f"[{name}]" in text
        for f in dataclasses.fields(cls):
            info = field_info(name, f.name)
            assert info["doc"], (name, f.name)
            assert f"{f.name} = " in text
    assert "# length of each non-overlapping event window [ms]" in text


def test_original_ros2_yaml_accepted_unchanged(tmp_path):
    p = tmp_path / "epa_params.yaml"
    p.write_text(ORIGINAL_YAML)
    cfg = load_config(p)
    assert cfg.perception.tau_ms == pytest.approx(10.0)  # seconds in the original
    assert cfg.perception.window_ms == pytest.approx(4.0)
    assert cfg.geometry.front_half_span_m == 0.14 and cfg.geometry.rear_half_span_m == 0.12
    assert cfg.geometry.longitudinal_offset_m == 0.1 and cfg.geometry.n_rotors == 4
    assert (cfg.control.kp_xy, cfg.control.ki_xy, cfg.control.kd_xy) == (1.2, 0.25, 0.05)
    assert (cfg.control.kp_yaw, cfg.control.ki_yaw, cfg.control.kd_yaw) == (1.4, 0.12, 0.06)
    assert cfg.control.max_vel_xy_mps == 0.4 and cfg.control.max_vel_z_mps == 0.15
    assert cfg.control.landing_altitude_m == 0.6 and cfg.control.landing_hold_s == 2.5


def test_original_yaml_unknown_parameters_warn_not_fail(tmp_path):
    p = tmp_path / "p.yml"
    p.write_text(ORIGINAL_YAML + "    some_new_knob: 3\n")
    with pytest.warns(DataWarning, match="some_new_knob"):
        cfg = load_config(p)
    assert cfg.control.kp_xy == 1.2


def test_original_yaml_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("epa_controller:\n  not_params: {}\n")
    with pytest.raises(ConfigError, match="ros__parameters"):
        load_config(p)
    p.write_text("epa_controller:\n  ros__parameters:\n    tau: -1.0\n")
    with pytest.raises(ConfigError, match="tau_ms"):
        load_config(p)
    p.write_text("epa_controller: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)


def test_toml_errors(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[perception]\ntau_ms = 'fast'\n")
    with pytest.raises(ConfigError, match="must be a number"):
        load_config(p)
    p.write_text("[percepton]\ntau_ms = 1\n")
    with pytest.raises(ConfigError, match="unknown config section"):
        load_config(p)
    p.write_text("[perception]\ntau = 1\n")
    with pytest.raises(ConfigError, match="unknown field"):
        load_config(p)
    p.write_text("[perception\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_validation_bounds_types_and_nan():
    with pytest.raises(ConfigError, match="below its minimum"):
        validate_value("perception", "window_ms", 0.0)
    with pytest.raises(ConfigError, match="above its maximum"):
        validate_value("control", "max_vel_xy_mps", 100.0)
    with pytest.raises(ConfigError, match="finite"):
        validate_value("control", "kp_xy", float("nan"))
    with pytest.raises(ConfigError, match="integer"):
        validate_value("geometry", "n_rotors", 3.5)
    with pytest.raises(ConfigError, match="true or false"):
        validate_value("estimation", "position_only", "yes")
    assert validate_value("estimation", "position_only", True) is True
    assert validate_value("geometry", "n_rotors", 4.0) == 4
    with pytest.raises(ConfigError):
        from_dict({"geometry": {"prop_radius_m": 0.0}})


def test_config_is_frozen_and_replace_makes_a_new_one():
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.perception.tau_ms = 1.0  # type: ignore[misc]
    d = c.replace(perception={"tau_ms": 7.0})
    assert d.perception.tau_ms == 7.0 and c.perception.tau_ms == 20.0
    with pytest.raises(ConfigError, match="unknown config section"):
        c.replace(nope={})
