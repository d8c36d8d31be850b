"""A PX4-like velocity-commanded quadrotor: rigid body, rotors, drag, flight modes.

The vehicle is a rigid body of mass ``QuadGeometry.mass_kg`` driven by four
rotors at the real (asymmetric) arm positions. Each rotor's thrust is
``T = kT * omega**2`` and its reaction torque ``kM/kT * T``; each motor follows
its commanded speed with a first-order lag. A PX4-style cascade flies it:

    velocity setpoint (world) -> P + I velocity loop (+ nominal-drag feedforward)
    -> thrust vector, tilt limited -> attitude P loop (quaternion error)
    -> body-rate P loop -> thrust allocation over the arm geometry -> motors.

The loop gains are derived from the requested closed-loop time constants
(``tau_vxy_s``, ``tau_vz_s``, ``tau_att_s``) and the inner lags so that the
velocity step responses are first-order-like with those time constants
(``tests/test_sim_flight_dynamics.py`` measures them).

Everything that runs at the internal substep (1 ms by default) lives in one
numba kernel over flat float64 arrays (:mod:`~evperiscope.sim.flight_kernel`); the Python layer only handles flight
modes (PX4's arm / takeoff / hold / offboard / land / disarm and the offboard
loss failsafe) once per :meth:`Quadrotor.step`.

Frames: world ENU, body FLU, ``R_world_body`` maps body into world. Velocity
commands are body-frame FLU (:class:`~evperiscope.messages.VelocityCommand`)
and are rotated into the world by the current yaw, like PX4's
``MAV_FRAME_BODY_NED`` offboard setpoints.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..geometry import QuadGeometry, make_T, rot_from_quat_xyzw
from ..messages import VehicleAction, VelocityCommand
from .flight_kernel import (  # the kernel's array layout
    _AMOT, _ANG, _CX, _CZ, _DLX, _DLZ, _DQX, _DQZ, _FLY, _G, _GEAR, _IDLE, _IMAX, _JX, _JZ, _KATT, _KATTY,
    _KDRATE, _KDRATEY, _KIXY, _KIZ, _KM, _KPXY, _KPZ, _KRATE, _KRATEY, _KVXY, _KVZ, _LANDED, _M, _NC, _NPRM, _NSP,
    _NX, _OFF, _P, _Q, _RATERP, _RATEY, _ROT, _ROTD, _SGROUND, _SMODE, _SPADVX, _SPADVY, _SPADYAWR, _SPOSXY,
    _SPOSZ, _SPX, _SPY, _SPZ, _SVDN, _SVUP, _SVX, _SVY, _SVZ, _SWIDLE, _SYAWR, _TANTILT, _TAUXY, _TAUZ, _V,
    _VXYMAX, _W, _WMAX, _YAWSP, _step_kernel)

GRAVITY_MPS2 = 9.80665
AIR_DENSITY_KGPM3 = 1.225

MODES = ("disarmed", "armed", "takeoff", "hold", "offboard", "land")
"""Flight modes (PX4 names: disarmed, armed on ground, AUTO_TAKEOFF, AUTO_LOITER,
OFFBOARD, AUTO_LAND)."""


def rotor_kt_from_coefficients(ct: float = 0.11, diameter_m: float = 0.1778,
                               rho: float = AIR_DENSITY_KGPM3) -> float:
    """kT in N/(rad/s)^2 from a propeller thrust coefficient: T = CT rho n^2 D^4, n in rev/s."""
    return ct * rho * diameter_m ** 4 / (4.0 * math.pi ** 2)


def inertia_from_geometry(geometry: QuadGeometry, motor_mass_fraction: float = 0.18,
                          body_box_m: tuple[float, float, float] = (0.18, 0.10, 0.07)) -> np.ndarray:
    """Diagonal inertia (kg m^2) of a simple mass model of the frame.

    Motors + propellers (``motor_mass_fraction`` of the mass) are point masses at
    the rotor centres; the rest (battery, flight controller, Orin NX, ZED Mini,
    frame plates) is a solid box ``body_box_m`` (length, width, height) at the
    origin. For the 1.2 kg Kestrel this gives about diag(0.0046, 0.0051, 0.0089).
    """
    m = geometry.mass_kg
    pos = geometry.rotor_positions_body
    mm = m * motor_mass_fraction / len(pos)
    mb = m * (1.0 - motor_mass_fraction)
    lx, ly, lz = body_box_m
    ixx = mm * np.sum(pos[:, 1] ** 2 + pos[:, 2] ** 2) + mb / 12.0 * (ly ** 2 + lz ** 2)
    iyy = mm * np.sum(pos[:, 0] ** 2 + pos[:, 2] ** 2) + mb / 12.0 * (lx ** 2 + lz ** 2)
    izz = mm * np.sum(pos[:, 0] ** 2 + pos[:, 1] ** 2) + mb / 12.0 * (lx ** 2 + ly ** 2)
    return np.array([ixx, iyy, izz])


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical and flight-controller parameters. Defaults: the 1.2 kg Kestrel, 7-inch props, PX4 defaults.

    The simulated vehicle, not user configuration: not part of :class:`~evperiscope.config.Config`.
    """

    geometry: QuadGeometry = field(default_factory=QuadGeometry)
    tau_vxy_s: float = 0.55
    """Closed-loop time constant of the horizontal velocity response (s)."""
    tau_vz_s: float = 0.25
    """Closed-loop time constant of the vertical velocity response (s)."""
    tau_att_s: float = 0.15
    """Closed-loop time constant of the attitude (tilt) response (s)."""
    max_tilt_deg: float = 45.0
    """Tilt limit (PX4 MPC_TILTMAX_AIR = 45 deg)."""
    inertia_kg_m2: tuple[float, float, float] | None = None
    """Diagonal inertia; None = :func:`inertia_from_geometry`."""
    com_offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Centre of mass in the body frame (origin = centre of the rotor hubs)."""
    prop_ct: float = 0.11
    """Static thrust coefficient of the 7-inch 2-blade prop (T = CT rho n^2 D^4; APC/UIUC data ~0.10-0.12)."""
    km_over_kt_m: float = 0.012
    """Yaw-moment coefficient: rotor reaction torque = km_over_kt_m * thrust (CQ D / CT, CP ~0.045)."""
    kt_spread: float = 0.015
    """Relative 1-sigma spread of each rotor's kT (motor / prop manufacturing), drawn from the rng."""
    tau_motor_s: float = 0.025
    """Motor + ESC first-order time constant (s)."""
    rpm_max: float = 15000.0
    """Rotor speed at full throttle (thrust-to-weight about 2.9)."""
    rpm_idle: float = 2500.0
    """Armed idle rotor speed (PX4 spins the props at idle when armed)."""
    drag_lin_per_s: tuple[float, float, float] = (0.35, 0.35, 0.10)
    """Linear (rotor) drag per unit mass, body axes: F = -m * d * v_air_body (1/s)."""
    drag_quad_n_per_mps2: tuple[float, float, float] = (0.015, 0.015, 0.030)
    """Quadratic drag 0.5 rho Cd A per body axis: F = -c |v| v (N/(m/s)^2)."""
    rot_damping_nm_per_radps: float = 0.0005
    """Aerodynamic damping of body rates (N m / (rad/s))."""
    substep_s: float = 0.001
    """Fixed internal integration step (s)."""
    pos_gain_xy: float = 0.95
    """Position-hold gain (PX4 MPC_XY_P)."""
    pos_gain_z: float = 1.0
    """Altitude-hold gain (PX4 MPC_Z_P)."""
    max_speed_xy_mps: float = 12.0
    """Horizontal speed limit of every mode (PX4 MPC_XY_VEL_MAX)."""
    max_speed_up_mps: float = 3.0
    """Climb-rate limit (PX4 MPC_Z_VEL_MAX_UP)."""
    max_speed_down_mps: float = 1.5
    """Descent-rate limit (PX4 MPC_Z_VEL_MAX_DN)."""
    max_rate_rp_degps: float = 220.0
    """Roll/pitch rate limit (PX4 MC_ROLLRATE_MAX)."""
    max_rate_yaw_degps: float = 200.0
    """Yaw rate limit (PX4 MC_YAWRATE_MAX)."""
    takeoff_alt_m: float = 1.5
    """Default takeoff altitude above the takeoff surface (facts.md: takeoff to 1.5 m)."""
    takeoff_speed_mps: float = 1.5
    """Takeoff climb speed (PX4 MPC_TKO_SPEED)."""
    land_speed_mps: float = 0.6
    """Land-mode descent speed (PX4 MPC_LAND_SPEED 0.7; 0.6 used)."""
    offboard_timeout_s: float = 0.5
    """Offboard loss failsafe: hold position when no setpoint arrives for this long (PX4 COM_OF_LOSS_T)."""
    offboard_resume: bool = True
    """Resume offboard when setpoints come back after the failsafe (PX4 would need a new mode switch)."""
    auto_offboard: bool = True
    """A setpoint while hovering in hold switches to offboard (as if the companion computer requested it)."""
    disarm_preflight_s: float = 10.0
    """Auto-disarm when armed on the ground this long without taking off (PX4 COM_DISARM_PRFLT)."""
    disarm_land_s: float = 2.0
    """Auto-disarm after touching down in offboard (PX4 COM_DISARM_LAND)."""
    gear_height_m: float = 0.08
    """Height of the body origin above the contact surface when landed (landing legs)."""

    def __post_init__(self) -> None:
        pos = ("tau_vxy_s", "tau_vz_s", "tau_att_s", "tau_motor_s", "substep_s", "prop_ct", "rpm_max")
        for name in pos:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"QuadrotorParams.{name} must be positive, got {v}")
        if not 0 < self.max_tilt_deg < 89:
            raise ConfigError(f"max_tilt_deg must be in (0, 89), got {self.max_tilt_deg}")
        if self.tau_att_s <= 2.2 * self.tau_motor_s:
            raise ConfigError("tau_att_s must be well above the motor time constant")
        if self.tau_vxy_s <= 1.5 * self.tau_att_s or self.tau_vz_s <= 2 * self.tau_motor_s:
            raise ConfigError("velocity time constants must be well above the inner loops")

    @property
    def kt(self) -> float:
        """Nominal thrust constant, N/(rad/s)^2 (about 3.4e-6 for CT = 0.11, D = 7 in)."""
        return rotor_kt_from_coefficients(self.prop_ct, 2.0 * self.geometry.prop_radius_m)

    @property
    def inertia(self) -> np.ndarray:
        if self.inertia_kg_m2 is not None:
            return np.asarray(self.inertia_kg_m2, dtype=float)
        return inertia_from_geometry(self.geometry)

    @property
    def hover_rpm(self) -> float:
        """Nominal rotor speed at hover (equal thrust shares)."""
        t = self.geometry.mass_kg * GRAVITY_MPS2 / self.geometry.n_rotors
        return math.sqrt(t / self.kt) * 60.0 / (2.0 * math.pi)


@dataclass(frozen=True)
class QuadState:
    """Snapshot of the vehicle (copies)."""

    t_s: float
    p_world: np.ndarray
    v_world: np.ndarray
    R_world_body: np.ndarray
    omega_body: np.ndarray
    rotor_rpm: np.ndarray
    rotor_angle_rad: np.ndarray
    thrusts_n: np.ndarray
    mode: str
    landed: bool
    armed: bool
    failsafe: bool


def _t63(num_const: float, den: np.ndarray, t_end_s: float) -> float:
    """63.2 % rise time of the step response of num_const / den(s) (den highest power first)."""
    den = np.asarray(den, dtype=float)
    num_const = num_const / den[0]
    den = den / den[0]
    n = len(den) - 1
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros(n)
    B[0] = 1.0
    C = np.zeros(n)
    C[-1] = num_const
    # y(t) = C A^-1 (e^{At} - I) B via the eigen-decomposition
    lam, V = np.linalg.eig(A)
    Vi = np.linalg.inv(V)
    ts = np.linspace(0.0, t_end_s, 4001)
    g = (C @ V) * (Vi @ B)  # modal weights
    y = np.real(((np.exp(np.outer(ts, lam)) - 1.0) / lam) @ g)
    i = int(np.argmax(y >= 1.0 - math.exp(-1.0)))
    return float(ts[i])


@functools.lru_cache(maxsize=64)
def _outer_gain(tau_total_s: float, inner_den: tuple[float, ...]) -> float:
    """P gain K (1/s) of an outer loop over the inner transfer 1/inner_den(s) with an integrator:
    the closed loop K / (s inner_den(s) + K) reaches 63.2 % of a step at tau_total_s."""
    lo, hi = 0.01 / tau_total_s, 5.0 / tau_total_s
    inner = np.asarray(inner_den, dtype=float)
    for _ in range(40):
        k = 0.5 * (lo + hi)
        den = np.append(inner, 0.0)
        den[-1] += k
        if _t63(k, den, 8.0 * tau_total_s) > tau_total_s:
            lo = k
        else:
            hi = k
    return 0.5 * (lo + hi)


class Quadrotor:
    """The simulated UAV. ``step(dt_s, cmd, wind_world_mps)`` advances it by ``dt_s``.

    ``p_world0`` is the body origin; when ``landed`` the contact surface is taken
    as ``p_world0[2] - params.gear_height_m`` (call :meth:`set_ground` to move it,
    e.g. with the UGV's pad). ``rng`` draws the per-rotor kT spread and the
    initial propeller angles; the flight itself is deterministic.
    """

    def __init__(self, params: QuadrotorParams | None = None, p_world0=(0.0, 0.0, 0.0), yaw0: float = 0.0,
                 landed: bool = True, rng: np.random.Generator | None = None) -> None:
        self.params = p = params or QuadrotorParams()
        geo = p.geometry
        rng = rng if rng is not None else np.random.default_rng(0)
        self._rotpos = np.ascontiguousarray(geo.rotor_positions_body, dtype=float)
        self._spin = np.ascontiguousarray(geo.spin_directions, dtype=float)
        n = len(self._rotpos)
        self._kt = p.kt * (1.0 + p.kt_spread * rng.standard_normal(n))
        com = np.asarray(p.com_offset_body_m, dtype=float)
        A = np.vstack([np.ones(n), self._rotpos[:, 1] - com[1], -(self._rotpos[:, 0] - com[0]),
                       -self._spin * p.km_over_kt_m])
        self._ainv = np.ascontiguousarray(np.linalg.pinv(A))
        self._A = A
        J = p.inertia
        m = geo.mass_kg
        tau_m = p.tau_motor_s
        # attitude loop  tau_m s^3 + (1 + Kd) s^2 + Kr s + Kr Ka  placed as a triple real pole -p
        # (no overshoot, so the tilt limit holds), p chosen for a 63 % rise at tau_att_s
        pa = 3.2608 / p.tau_att_s
        k_drate, k_rate, k_att = 3 * pa * tau_m - 1.0, 3 * pa * pa * tau_m, pa / 3.0
        py = 1.0 / (3.0 * tau_m)  # yaw: the slowest triple pole that needs no D
        k_drate_y, k_rate_y, k_att_y = 0.0, 3 * py * py * tau_m, py / 3.0
        k_vz = _outer_gain(p.tau_vz_s, (tau_m, 1.0))
        k_vxy = _outer_gain(p.tau_vxy_s, (1.0 / pa ** 3, 3.0 / pa ** 2, 3.0 / pa, 1.0))
        prm = np.zeros(_NPRM)
        prm[_M], prm[_G], prm[_JX:_JZ + 1] = m, GRAVITY_MPS2, J
        prm[_KVXY], prm[_KVZ], prm[_KIXY], prm[_KIZ] = k_vxy, k_vz, 0.4, 2.0  # PX4 MPC_*_VEL_I_ACC
        prm[_KATT], prm[_KATTY], prm[_KRATE], prm[_KRATEY] = k_att, k_att_y, k_rate, k_rate_y
        prm[_KDRATE], prm[_KDRATEY] = max(k_drate, 0.0), k_drate_y
        prm[_TAUXY], prm[_TAUZ] = p.tau_vxy_s, p.tau_vz_s
        prm[_AMOT] = 1.0 - math.exp(-p.substep_s / tau_m)
        prm[_TANTILT] = math.tan(math.radians(p.max_tilt_deg))
        prm[_DLX:_DLZ + 1] = p.drag_lin_per_s
        prm[_DQX:_DQZ + 1] = p.drag_quad_n_per_mps2
        prm[_KM] = p.km_over_kt_m
        prm[_WMAX] = p.rpm_max * 2 * math.pi / 60.0
        prm[_CX:_CZ + 1] = com
        prm[_KPXY], prm[_KPZ], prm[_VXYMAX] = p.pos_gain_xy, p.pos_gain_z, p.max_speed_xy_mps
        prm[_RATERP], prm[_RATEY] = math.radians(p.max_rate_rp_degps), math.radians(p.max_rate_yaw_degps)
        prm[_ROTD], prm[_GEAR], prm[_IMAX] = p.rot_damping_nm_per_radps, p.gear_height_m, 0.5 * GRAVITY_MPS2
        self._prm = prm
        self.gains = dict(k_vxy=k_vxy, k_vz=k_vz, k_att=k_att, k_rate=k_rate, k_drate=k_drate,
                          k_att_yaw=k_att_y, k_rate_yaw=k_rate_y)
        x = np.zeros(_NX)
        x[_P:_P + 3] = np.asarray(p_world0, dtype=float).reshape(3)
        x[_Q], x[_Q + 3] = math.cos(yaw0 / 2), math.sin(yaw0 / 2)
        x[_ANG:_ANG + n] = rng.uniform(0.0, 2 * math.pi, n)
        x[_LANDED] = 1.0 if landed else 0.0
        self._x = x
        self._c = np.zeros(_NC)
        self._c[_YAWSP] = yaw0
        self._sp = np.zeros(_NSP)
        self._sp[_SVUP], self._sp[_SVDN] = p.max_speed_up_mps, p.max_speed_down_mps
        self._sp[_SGROUND] = x[_P + 2] - p.gear_height_m if landed else 0.0
        self._thrust = np.zeros(n)
        self._wind = np.zeros(3)
        self.t_s = 0.0
        self._sp_key = None
        self._sp_version = 0
        self._hold_xy = (float(x[_P]), float(x[_P + 1]))
        self._hold_z = float(x[_P + 2])
        self.failsafe = False
        self.rejected: list[str] = []
        """Actions PX4 would have refused (e.g. DISARM in the air), newest last."""
        if landed:
            self._mode = "disarmed"
        else:
            # start airborne, hovering in hold, motors at the hover speed
            self._mode = "hold"
            x[_ROT:_ROT + n] = np.sqrt(m * GRAVITY_MPS2 / n / self._kt)
            self._thrust[:] = m * GRAVITY_MPS2 / n
            self._hold_here()
        self._t_mode = 0.0
        self._t_last_sp = -np.inf
        self._has_flown = not landed
        self._t_landed = 0.0
        self._takeoff_z = 0.0
        self._cmd_body = (0.0, 0.0, 0.0, 0.0)
        self._apply_mode()

    # ------------------------------------------------------------------ properties
    @property
    def mode(self) -> str:
        return self._mode

    @property
    def landed(self) -> bool:
        return bool(self._x[_LANDED] > 0.5)

    @property
    def armed(self) -> bool:
        return self._mode != "disarmed"

    @property
    def p_world(self) -> np.ndarray:
        return self._x[_P:_P + 3].copy()

    @property
    def v_world(self) -> np.ndarray:
        return self._x[_V:_V + 3].copy()

    @property
    def q_xyzw(self) -> np.ndarray:
        q = self._x[_Q:_Q + 4]
        return np.array([q[1], q[2], q[3], q[0]])

    @property
    def R_world_body(self) -> np.ndarray:
        return rot_from_quat_xyzw(self.q_xyzw)

    @property
    def T_world_body(self) -> np.ndarray:
        return make_T(self.R_world_body, self._x[_P:_P + 3])

    @property
    def omega_body(self) -> np.ndarray:
        return self._x[_W:_W + 3].copy()

    @property
    def yaw(self) -> float:
        w, x, y, z = self._x[_Q:_Q + 4]
        return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

    @property
    def rotor_rpm(self) -> np.ndarray:
        n = len(self._kt)
        return self._x[_ROT:_ROT + n] * (60.0 / (2 * math.pi))

    @property
    def rotor_angle_rad(self) -> np.ndarray:
        n = len(self._kt)
        return self._x[_ANG:_ANG + n].copy()

    @property
    def thrusts_n(self) -> np.ndarray:
        return self._thrust.copy()

    @property
    def rotor_kt(self) -> np.ndarray:
        """Per-rotor thrust constants (N/(rad/s)^2) including the manufacturing spread."""
        return self._kt.copy()

    @property
    def allocation_matrix(self) -> np.ndarray:
        """A (4 x n): [collective, roll, pitch, yaw moments about the CoM] = A @ thrusts."""
        return self._A.copy()

    @property
    def state(self) -> QuadState:
        return QuadState(self.t_s, self.p_world, self.v_world, self.R_world_body, self.omega_body,
                         self.rotor_rpm, self.rotor_angle_rad, self.thrusts_n, self._mode, self.landed,
                         self.armed, self.failsafe)

    # ------------------------------------------------------------------ commands
    def set_ground(self, z_m: float, v_world=(0.0, 0.0), yaw_rate_radps: float = 0.0) -> None:
        """Height of the contact surface under the UAV (the UGV's pad or the ground) and, while
        landed, the pad's horizontal velocity and yaw rate (the UAV rides on it)."""
        self._sp[_SGROUND] = float(z_m)
        self._sp[_SPADVX], self._sp[_SPADVY] = float(v_world[0]), float(v_world[1])
        self._sp[_SPADYAWR] = float(yaw_rate_radps)

    def arm(self) -> bool:
        if self._mode == "disarmed":
            self._set_mode("armed")
        return self.armed

    def disarm(self) -> bool:
        if not self.landed:
            self.rejected.append(f"t={self.t_s:.3f}s disarm refused: in the air")
            return False
        self._set_mode("disarmed")
        return True

    def takeoff(self, alt_m: float | None = None) -> None:
        """PX4 takeoff: arm if needed, climb at takeoff speed to ``alt_m`` above the takeoff surface, then hold."""
        alt = self.params.takeoff_alt_m if alt_m is None else float(alt_m)
        if not math.isfinite(alt) or alt <= 0:
            raise ConfigError(f"takeoff altitude must be positive, got {alt_m}")
        if self.landed:
            self._takeoff_z = self._sp[_SGROUND] + alt
        else:
            self._takeoff_z = self._x[_P + 2] + alt if self._mode == "disarmed" else self._sp[_SGROUND] + alt
        self._hold_xy = (float(self._x[_P]), float(self._x[_P + 1]))
        self._sp_version += 1
        self._set_mode("takeoff")

    def land(self) -> None:
        """PX4 land mode: hold the horizontal position, descend at land speed, disarm on touchdown."""
        if self._mode == "disarmed":
            return
        self._hold_xy = (float(self._x[_P]), float(self._x[_P + 1]))
        self._sp_version += 1
        self._set_mode("land")

    def offboard(self) -> bool:
        if self._mode == "disarmed":
            self.rejected.append(f"t={self.t_s:.3f}s offboard refused: disarmed")
            return False
        self.failsafe = False
        self._set_mode("offboard")
        return True

    def step(self, dt_s: float, cmd: VelocityCommand | None = None, wind_world_mps=None) -> None:
        """Advance ``dt_s`` seconds (a whole number of substeps) under setpoint ``cmd`` and wind.

        ``cmd=None`` means no setpoint arrived this step (offboard loss is counted).
        """
        p = self.params
        if cmd is not None:
            act = cmd.action
            if act is not VehicleAction.NONE:
                self._handle_action(act)
            self._t_last_sp = self.t_s
            self._cmd_body = (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rate_radps)
            if self._mode == "hold" and ((self.failsafe and p.offboard_resume)
                                         or (not self.failsafe and p.auto_offboard and act is VehicleAction.NONE)):
                self.failsafe = False
                self._set_mode("offboard")
        if self._mode == "offboard" and self.t_s - self._t_last_sp > p.offboard_timeout_s:
            self.failsafe = True
            self._hold_here()
            self._set_mode("hold")
        self._apply_mode()
        if wind_world_mps is None:
            self._wind[:] = 0.0
        else:
            self._wind[:] = wind_world_mps
        n_sub = max(1, int(round(dt_s / p.substep_s)))
        h = dt_s / n_sub
        _step_kernel(self._x, self._c, self._prm, self._sp, self._wind, self._rotpos, self._spin, self._kt,
                     self._ainv, n_sub, h, self._thrust)
        self.t_s += dt_s
        self._t_mode += dt_s
        self._post_step(dt_s)

    # ------------------------------------------------------------------ internals
    def _handle_action(self, act: VehicleAction) -> None:
        if act is VehicleAction.ARM:
            self.arm()
        elif act is VehicleAction.TAKEOFF:
            self.takeoff()
        elif act is VehicleAction.OFFBOARD:
            self.offboard()
        elif act is VehicleAction.LAND:
            self.land()
        elif act is VehicleAction.DISARM:
            self.disarm()

    def _set_mode(self, mode: str) -> None:
        if mode != self._mode:
            self._mode = mode
            self._t_mode = 0.0

    def _hold_here(self) -> None:
        self._hold_xy = (float(self._x[_P]), float(self._x[_P + 1]))
        self._hold_z = float(self._x[_P + 2])
        self._sp_version += 1

    def _apply_mode(self) -> None:
        sp, p, mode = self._sp, self.params, self._mode
        if mode == "offboard" and self._sp_key is not None and self._sp_key[0] == "offboard" \
                and self._sp_key[1] is p:
            # hot path: only the setpoint moves (rotated by the current yaw)
            q = self._x
            w, x, y, z = q[_Q], q[_Q + 1], q[_Q + 2], q[_Q + 3]
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            c, s = math.cos(yaw), math.sin(yaw)
            bx, by, bz, yr = self._cmd_body
            sp[_SVX], sp[_SVY], sp[_SVZ], sp[_SYAWR] = c * bx - s * by, s * bx + c * by, bz, yr
            return
        key = (mode, p, self._sp_version)
        if key == self._sp_key:
            return
        self._sp_key = key
        sp[_SWIDLE] = p.rpm_idle * 2 * math.pi / 60.0
        sp[_SVUP], sp[_SVDN] = p.max_speed_up_mps, p.max_speed_down_mps
        sp[_SYAWR] = 0.0
        sp[_SPOSXY] = sp[_SPOSZ] = 0.0
        if mode == "disarmed":
            sp[_SMODE] = _OFF
        elif mode == "armed":
            sp[_SMODE] = _IDLE
        elif mode == "offboard":
            sp[_SMODE] = _FLY
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            bx, by, bz, yr = self._cmd_body
            sp[_SVX], sp[_SVY], sp[_SVZ], sp[_SYAWR] = c * bx - s * by, s * bx + c * by, bz, yr
            self._sp_key = ("offboard", p, self._sp_version)
        else:
            sp[_SMODE] = _FLY
            sp[_SPOSXY] = 1.0
            sp[_SPX], sp[_SPY] = self._hold_xy
            if mode == "hold":
                sp[_SPOSZ], sp[_SPZ] = 1.0, self._hold_z
            elif mode == "takeoff":
                sp[_SPOSZ], sp[_SPZ] = 1.0, self._takeoff_z
                sp[_SVUP] = p.takeoff_speed_mps
            elif mode == "land":
                sp[_SVX] = sp[_SVY] = 0.0
                sp[_SVZ] = -p.land_speed_mps
                sp[_SVDN] = p.land_speed_mps

    def _post_step(self, dt_s: float) -> None:
        p = self.params
        landed = self.landed
        self._t_landed = self._t_landed + dt_s if landed else 0.0
        if not landed:
            self._has_flown = True
        mode = self._mode
        if mode == "takeoff" and not landed and abs(self._x[_P + 2] - self._takeoff_z) < 0.05:
            self._hold_here()
            self._hold_z = self._takeoff_z
            self._set_mode("hold")
        elif mode == "land" and landed and self._t_landed >= 0.3:
            self._set_mode("disarmed")
        elif mode == "armed" and self._t_mode >= p.disarm_preflight_s:
            self._set_mode("disarmed")
        elif mode in ("offboard", "hold") and landed and self._has_flown and self._t_landed >= p.disarm_land_s:
            self._set_mode("disarmed")
        elif mode == "offboard" and landed and not self._has_flown and self._t_mode >= p.disarm_preflight_s:
            self._set_mode("disarmed")
