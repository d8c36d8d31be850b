"""The one typed configuration model.

A :class:`Config` is frozen; a change (the tuning panel, a command-line flag)
makes a new one with :func:`dataclasses.replace` or :meth:`Config.replace`.
Every field carries its unit and meaning in its metadata, which the TOML
writer emits as comments and the docs list.

On disk: TOML (``[perception]``, ``[estimation]``, ``[geometry]``,
``[control]``, ``[runtime]`` tables), or, unchanged, the original system's
ROS 2 parameter YAML (``epa_controller: ros__parameters: ...``).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import tomllib
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .errors import ConfigError, DataWarning
from .geometry import MAX_ROTORS, QuadGeometry


def _f(default, unit: str, doc: str, lo: float | None = None, hi: float | None = None):
    return field(default=default, metadata={"unit": unit, "doc": doc, "min": lo, "max": hi})


@dataclass(frozen=True)
class PerceptionConfig:
    """Propeller detection: decay image, segmentation, clustering, tracking."""

    window_ms: float = _f(5.0, "ms", "length of each non-overlapping event window", 0.1, 1000.0)
    tau_ms: float = _f(20.0, "ms", "time constant of the leaky decay image", 0.1, 10000.0)
    threshold_k: float = _f(1.0, "std", "binarize at mean + k * std of the non-zero decay pixels", -3.0, 10.0)
    nonzero_floor: float = _f(1e-3, "event weight", "decay pixels at or below this count as zero", 0.0, 1.0)
    open_kernel_px: int = _f(3, "px", "square kernel of the morphological opening (erode then dilate); 0 or 1 disables", 0, 15)
    dilate_kernel_px: int = _f(3, "px", "square kernel of the extra dilation after the opening; 0 or 1 disables", 0, 15)
    kmeans_max_iter: int = _f(5, "iterations", "Lloyd iterations per window", 1, 100)
    outlier_radius_px: float = _f(50.0, "px", "mask pixels farther than this from every centroid are ignored", 1.0, 1000.0)
    stable_windows: int = _f(5, "windows", "consecutive consistent windows before a detection is stable", 1, 1000)
    stable_tolerance: float = _f(0.5, "fraction", "pairwise centroid distances must stay within this fraction of their mean", 0.01, 10.0)
    lost_windows: int = _f(20, "windows", "windows without a valid detection before the track is lost", 1, 10000)
    min_mask_pixels: int = _f(8, "px", "fewer foreground pixels than this means no detection", 1, 100000)
    undistort: bool = _f(True, "", "undistort events through the per-pixel lookup table")
    rim_fit: bool = _f(True, "", "while tracking, measure each propeller at the centre of a circle fitted to the outer rim of its blob (the arms and body hide the inner disc and pull the centroid outward); false: the blob centroid (the paper)")
    rim_tolerance_px: float = _f(0.7, "px", "rim fit: boundary pixels farther than max(this, rim_tolerance_frac * radius) from the circle are not rim", 0.1, 20.0)
    rim_tolerance_frac: float = _f(0.05, "fraction", "rim fit: the tolerance as a fraction of the disc radius (see rim_tolerance_px)", 0.0, 0.5)

    @property
    def window_us(self) -> int:
        return int(round(self.window_ms * 1000))


@dataclass(frozen=True)
class EstimationConfig:
    """First pose (PnP) and the 12-state constant-velocity EKF."""

    q_pose: float = _f(1e-5, "m^2 or rad^2 per step", "process noise on position and attitude per 5 ms (field value 1e-3: it lets partly hidden propellers through the gate and the tilt wander)", 0.0, 10.0)
    q_vel: float = _f(1e-3, "(m/s)^2 or (rad/s)^2 per step", "process noise on the velocity block per 5 ms (field value 1e-2)", 0.0, 100.0)
    r_px2: float = _f(5.0, "px^2", "measurement noise per centroid coordinate (also sets the association gate)", 1e-6, 1e4)
    p0_pose: float = _f(0.1, "m^2 or rad^2", "initial covariance of position and attitude", 1e-9, 100.0)
    p0_vel: float = _f(1.0, "(m/s)^2", "initial covariance of the velocities", 1e-9, 100.0)
    max_tilt_deg: float = _f(20.0, "deg", "reject a first pose with |roll| or |pitch| above this", 0.0, 90.0)
    min_altitude_m: float = _f(0.0, "m", "reject a first pose below this altitude", -10.0, 100.0)
    max_altitude_m: float = _f(5.0, "m", "reject a first pose above this altitude (raise for high flights)", 0.0, 100.0)
    gate_chi2: float = _f(16.0, "chi^2 (2 dof)", "Mahalanobis gate per centroid; larger innovations are rejected", 0.0, 1e6)
    min_propellers: int = _f(3, "count", "fewest associated propellers for a full-pose update", 1, 8)
    position_only: bool = _f(False, "", "estimate position only (symmetric frames: yaw unobservable)")
    max_predict_s: float = _f(0.5, "s", "coast on prediction at most this long before the pose is invalid", 0.0, 10.0)
    tilt_prior_deg: float = _f(3.6, "deg", "level-hover prior on roll and pitch: its std for one second of updates up to tilt_prior_range_m; 0 disables", 0.0, 90.0)
    tilt_prior_range_m: float = _f(2.0, "m", "beyond this range the level prior's std shrinks with (this / range)^2, as the tilt information of the propeller centres does (far away the tilt is barely observable and the estimate stays near level); 0: the same std at every range", 0.0, 100.0)
    attitude_sigma_deg: float = _f(1.0, "deg", "attitude input (the UAV's gravity-aligned roll/pitch: autopilot IMU or VIO): std of its tilt per sample; used only when an attitude input is given (evperiscope run --attitude-topic, eval pose --attitude), it then replaces the level prior; 0 ignores the input", 0.0, 90.0)
    attitude_max_age_s: float = _f(0.1, "s", "attitude input: use the sample nearest in time to the window end, none farther than this", 0.0, 10.0)
    camera_roll_deg: float = _f(0.0, "deg", "attitude input: tilt of the event camera against gravity about its X axis (UGV IMU roll with the mount); 0 and camera_pitch_deg 0 = looking straight up, gravity = -Z_cam", -90.0, 90.0)
    camera_pitch_deg: float = _f(0.0, "deg", "attitude input: tilt of the event camera against gravity about its Y axis (UGV IMU pitch with the mount)", -90.0, 90.0)


@dataclass(frozen=True)
class ControlConfig:
    """PID velocity control and the takeoff / tracking / landing mission."""

    kp_xy: float = _f(1.5, "1/s", "planar proportional gain", 0.0, 50.0)
    ki_xy: float = _f(0.2, "1/s^2", "planar integral gain", 0.0, 50.0)
    kd_xy: float = _f(0.1, "-", "planar derivative gain", 0.0, 50.0)
    kp_z: float = _f(1.5, "1/s", "vertical proportional gain", 0.0, 50.0)
    ki_z: float = _f(0.2, "1/s^2", "vertical integral gain", 0.0, 50.0)
    kd_z: float = _f(0.1, "-", "vertical derivative gain", 0.0, 50.0)
    kp_yaw: float = _f(1.5, "1/s", "yaw proportional gain", 0.0, 50.0)
    ki_yaw: float = _f(0.1, "1/s^2", "yaw integral gain", 0.0, 50.0)
    kd_yaw: float = _f(0.05, "-", "yaw derivative gain", 0.0, 50.0)
    max_vel_xy_mps: float = _f(0.5, "m/s", "planar velocity limit (per axis)", 0.0, 20.0)
    max_vel_z_mps: float = _f(0.2, "m/s", "vertical velocity limit", 0.0, 10.0)
    max_yaw_rate_radps: float = _f(3.14, "rad/s", "yaw-rate limit", 0.0, 20.0)
    target_x_m: float = _f(0.0, "m", "target UAV position in the camera frame, X", -10.0, 10.0)
    target_y_m: float = _f(0.0, "m", "target UAV position in the camera frame, Y", -10.0, 10.0)
    target_z_m: float = _f(1.5, "m", "target height above the camera (the paper tracks at 1.5 m)", 0.0, 20.0)
    target_yaw_rad: float = _f(0.0, "rad", "target yaw of T_cam_body", -math.pi, math.pi)
    takeoff_altitude_m: float = _f(1.5, "m", "altitude the UAV climbs to on its own", 0.1, 20.0)
    landing_altitude_m: float = _f(0.5, "m", "height the target is lowered to before landing", 0.05, 10.0)
    landing_descent_mps: float = _f(0.3, "m/s", "rate at which the landing target is lowered", 0.01, 5.0)
    landing_hold_s: float = _f(3.0, "s", "time within tolerance before PX4 land mode is triggered", 0.0, 60.0)
    landing_tol_xy_m: float = _f(0.05, "m", "horizontal tolerance of the landing hold", 0.001, 5.0)
    landing_tol_z_m: float = _f(0.1, "m", "vertical tolerance of the landing hold", 0.001, 5.0)
    landing_timeout_s: float = _f(30.0, "s", "give up landing (hover and return to tracking) after this", 1.0, 600.0)
    pose_loss_grace_s: float = _f(0.5, "s", "pose loss tolerated before the failsafe hover", 0.0, 10.0)
    rate_hz: float = _f(200.0, "Hz", "control rate (one command per window)", 1.0, 2000.0)
    dob_gain: float = _f(0.0, "-", "planar disturbance-observer compensation (0 = off, the field PID; 1 = cancel "
                         "the estimated disturbance acceleration)", 0.0, 2.0)
    vel_loop_tau_s: float = _f(0.55, "s", "time constant of the vehicle's velocity loop (PX4), model of the "
                               "disturbance observer", 0.05, 5.0)
    dob_yaw_gain: float = _f(0.0, "-", "yaw disturbance-observer compensation (0 = off, the field PID)", 0.0, 2.0)
    yaw_loop_tau_s: float = _f(0.3, "s", "time constant of the vehicle's yaw-rate response, model of the yaw "
                               "disturbance observer", 0.02, 5.0)


@dataclass(frozen=True)
class RuntimeConfig:
    """How sources are replayed."""

    reorder_buffer_ms: float = _f(10.0, "ms", "bounded reorder buffer for out-of-order timestamps", 0.0, 10000.0)
    chunk_events: int = _f(1_000_000, "events", "reader chunk size", 1000, 100_000_000)


# geometry field -> (unit, doc, min, max)
GEOMETRY_DOCS = {
    "front_half_span_m": ("m", "lateral distance of each front propeller from the centre line", 0.0, 10.0),
    "rear_half_span_m": ("m", "lateral distance of each rear propeller from the centre line", 0.0, 10.0),
    "longitudinal_offset_m": ("m", "forward offset of the front pair, backward of the rear pair", 0.0, 10.0),
    "prop_radius_m": ("m", "propeller radius", 0.0, 5.0),
    "n_rotors": ("count", "number of rotors = k of k-means (1 or 2: detection only)", 1, MAX_ROTORS),
    "mass_kg": ("kg", "take-off mass", 0.0, 1000.0),
}


@dataclass(frozen=True)
class Config:
    """Everything tunable, in one frozen tree."""

    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    geometry: QuadGeometry = field(default_factory=QuadGeometry)
    control: ControlConfig = field(default_factory=ControlConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def replace(self, **sections: dict[str, Any]) -> "Config":
        """A new config with some fields changed: ``cfg.replace(perception={"tau_ms": 10})``."""
        out = self
        for name, changes in sections.items():
            if name not in SECTIONS:
                raise ConfigError(f"unknown config section {name!r}; known: {', '.join(SECTIONS)}")
            sec = getattr(out, name)
            new = _coerce_section(type(sec), changes, name, base=sec)
            out = dataclasses.replace(out, **{name: new})
        return out

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: dataclasses.asdict(getattr(self, name)) for name in SECTIONS}


SECTIONS: dict[str, type] = {
    "perception": PerceptionConfig,
    "estimation": EstimationConfig,
    "geometry": QuadGeometry,
    "control": ControlConfig,
    "runtime": RuntimeConfig,
}


def field_info(section: str, name: str) -> dict[str, Any]:
    """Unit, doc and bounds of one config field."""
    cls = SECTIONS[section]
    for f in fields(cls):
        if f.name == name:
            if cls is QuadGeometry:
                unit, doc, lo, hi = GEOMETRY_DOCS[name]
                return {"unit": unit, "doc": doc, "min": lo, "max": hi, "default": f.default}
            return {**f.metadata, "default": f.default}
    raise ConfigError(f"unknown field {section}.{name}")


def validate_value(section: str, name: str, value: Any) -> Any:
    """``value`` as the field's type, checked; raise ConfigError naming the field otherwise.

    Strict: a switch takes only true / false, a number is never a boolean or a string, an integer
    field takes only integral values, and every number is finite and within the field's bounds.
    """
    info = field_info(section, name)
    default = info["default"]
    is_bool = isinstance(value, bool) or type(value).__name__ == "bool_"  # numpy's bool too
    if isinstance(default, bool):
        if not is_bool:
            raise ConfigError(f"{section}.{name} must be true or false, got {value!r}")
        return bool(value)
    if is_bool or not isinstance(value, numbers.Real):
        raise ConfigError(f"{section}.{name} must be a number, got {value!r}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer beyond any float
        raise ConfigError(f"{section}.{name} is out of range, got {value!r}"[:200]) from None
    if not finite:
        raise ConfigError(f"{section}.{name} must be finite, got {value!r}"[:200])
    v: Any
    if isinstance(default, int):
        if float(value) != int(value):
            raise ConfigError(f"{section}.{name} must be an integer, got {value!r}")
        v = int(value)
    else:
        v = float(value)
    lo, hi = info.get("min"), info.get("max")
    if lo is not None and v < lo:
        raise ConfigError(f"{section}.{name} = {v} is below its minimum {lo} {info['unit']}".rstrip())
    if hi is not None and v > hi:
        raise ConfigError(f"{section}.{name} = {v} is above its maximum {hi} {info['unit']}".rstrip())
    return v


def _coerce_section(cls, values: dict[str, Any], section: str, base=None):
    if not isinstance(values, dict):
        raise ConfigError(f"[{section}] must be a table")
    names = {f.name for f in fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ConfigError(f"unknown field(s) in [{section}]: {', '.join(sorted(unknown))}")
    clean = {k: validate_value(section, k, v) for k, v in values.items()}
    try:
        return dataclasses.replace(base, **clean) if base is not None else cls(**clean)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[{section}]: {exc}") from None


# ---------------------------------------------------------------- TOML

def load_config(path: str | Path | None) -> Config:
    """Load a TOML config or an original ROS 2 parameter YAML; ``None`` gives the defaults."""
    if path is None:
        return Config()
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    if path.suffix.lower() in (".yaml", ".yml"):
        return from_ros_yaml(path)
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    return from_dict(data)


def from_dict(data: dict[str, Any]) -> Config:
    unknown = set(data) - set(SECTIONS)
    if unknown:
        raise ConfigError(f"unknown config section(s): {', '.join(sorted(unknown))}; known: {', '.join(SECTIONS)}")
    return Config().replace(**data)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(cfg: Config) -> str:
    """The config as documented TOML (every field with its unit as a comment)."""
    lines = ["# EVPeriscope configuration (evperiscope run --config FILE)", ""]
    for name in SECTIONS:
        sec = getattr(cfg, name)
        lines.append(f"[{name}]")
        for f in fields(sec):
            info = field_info(name, f.name)
            unit = f" [{info['unit']}]" if info.get("unit") else ""
            lines.append(f"# {info['doc']}{unit}")
            lines.append(f"{f.name} = {_toml_value(getattr(sec, f.name))}")
        lines.append("")
    return "\n".join(lines)


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(to_toml(cfg))


# ---------------------------------------------------------------- original ROS 2 YAML

# original parameter name -> (section, field, scale to our unit)
ROS_PARAM_MAP: dict[str, tuple[str, str, float]] = {
    "tau": ("perception", "tau_ms", 1000.0),          # seconds in the original
    "duration": ("perception", "window_ms", 1000.0),  # seconds in the original
    "n_centroids": ("geometry", "n_rotors", 1.0),
    "threshold_std": ("perception", "threshold_k", 1.0),
    "outlier_distance": ("perception", "outlier_radius_px", 1.0),
    "kmeans_max_iter": ("perception", "kmeans_max_iter", 1.0),
    "stable_count": ("perception", "stable_windows", 1.0),
    "stable_tolerance": ("perception", "stable_tolerance", 1.0),
    "front_arm_length": ("geometry", "front_half_span_m", 1.0),
    "rear_arm_length": ("geometry", "rear_half_span_m", 1.0),
    "front_back_offset": ("geometry", "longitudinal_offset_m", 1.0),
    "prop_radius": ("geometry", "prop_radius_m", 1.0),
    "pid_kp": ("control", "kp_xy", 1.0),
    "pid_ki": ("control", "ki_xy", 1.0),
    "pid_kd": ("control", "kd_xy", 1.0),
    "pid_kp_z": ("control", "kp_z", 1.0),
    "pid_ki_z": ("control", "ki_z", 1.0),
    "pid_kd_z": ("control", "kd_z", 1.0),
    "pid_kp_yaw": ("control", "kp_yaw", 1.0),
    "pid_ki_yaw": ("control", "ki_yaw", 1.0),
    "pid_kd_yaw": ("control", "kd_yaw", 1.0),
    "max_vel_xy": ("control", "max_vel_xy_mps", 1.0),
    "max_vel_z": ("control", "max_vel_z_mps", 1.0),
    "max_yaw_rate": ("control", "max_yaw_rate_radps", 1.0),
    "target_x": ("control", "target_x_m", 1.0),
    "target_y": ("control", "target_y_m", 1.0),
    "target_z": ("control", "target_z_m", 1.0),
    "target_yaw": ("control", "target_yaw_rad", 1.0),
    "takeoff_altitude": ("control", "takeoff_altitude_m", 1.0),
    "landing_altitude": ("control", "landing_altitude_m", 1.0),
    "landing_hold_time": ("control", "landing_hold_s", 1.0),
    "landing_tolerance": ("control", "landing_tol_xy_m", 1.0),
    "landing_tolerance_xy": ("control", "landing_tol_xy_m", 1.0),
    "landing_tolerance_z": ("control", "landing_tol_z_m", 1.0),
    "landing_descent_rate": ("control", "landing_descent_mps", 1.0),
    "landing_timeout": ("control", "landing_timeout_s", 1.0),
    "pose_loss_timeout": ("control", "pose_loss_grace_s", 1.0),
    "max_tilt": ("estimation", "max_tilt_deg", 1.0),
    "max_altitude": ("estimation", "max_altitude_m", 1.0),
    "min_altitude": ("estimation", "min_altitude_m", 1.0),
    "measurement_noise": ("estimation", "r_px2", 1.0),
    "process_noise": ("estimation", "q_pose", 1.0),
}
# parameters of the original node that have no meaning here (topics, frame ids, ...)
ROS_PARAM_IGNORED_PREFIXES = ("topic", "frame", "calib", "use_sim_time", "event_topic", "output", "log", "debug")


def from_ros_yaml(path: str | Path) -> Config:
    """Read the original system's ROS 2 parameter YAML, unchanged."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML ({exc.__class__.__name__})") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a ROS 2 parameter file (node: ros__parameters: ...)")
    params: dict[str, Any] | None = None
    for node, body in doc.items():
        if isinstance(body, dict) and isinstance(body.get("ros__parameters"), dict):
            params = body["ros__parameters"]
            if node in ("epa_controller", "/epa_controller", "/**"):
                break
    if params is None:
        raise ConfigError(f"{path}: no 'ros__parameters' block found")
    # the EKF / PID could also be nested one level; flatten a.b -> a_b
    flat: dict[str, Any] = {}
    for k, v in params.items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                flat[f"{k}_{k2}"] = v2
        else:
            flat[k] = v
    sections: dict[str, dict[str, Any]] = {}
    ignored: list[str] = []
    for k, v in flat.items():
        if k in ROS_PARAM_MAP:
            sec, name, scale = ROS_PARAM_MAP[k]
            if isinstance(v, (int, float)) and not isinstance(v, bool) and scale != 1.0:
                v = v * scale
            sections.setdefault(sec, {})[name] = v
        else:
            ignored.append(k)
    unknown = [k for k in ignored if not k.startswith(ROS_PARAM_IGNORED_PREFIXES)]
    if unknown:
        warnings.warn(f"{path.name}: ignored parameters with no EVPeriscope equivalent: {', '.join(sorted(unknown))}",
                      DataWarning, stacklevel=2)
    return Config().replace(**sections)
