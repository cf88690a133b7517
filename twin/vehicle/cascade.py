"""Cascaded flight controllers of real autopilots, for foreign vehicles in the simulator.

Two controllers, each a discrete-time controller run at a fixed rate (zero-order hold between
ticks), pure-Python floats on one vehicle (no numpy overhead per tick):

- ``Px4Cascade``, after PX4's ``mc_pos_control`` / ``mc_att_control`` / ``mc_rate_control``:
  P position (+ velocity feed-forward) -> velocity setpoint limited horizontally and vertically ->
  PID velocity (derivative on the measured acceleration, integrator with anti-windup) +
  acceleration feed-forward -> acceleration limited -> thrust vector with a tilt limit, vertical
  acceleration kept first (``ControlMath``) -> attitude setpoint from the thrust direction and
  the yaw (``bodyzToAttitude``) -> quaternion P attitude control with yaw de-weighted
  (``AttitudeControl``, MC_YAW_WEIGHT) + yaw-rate feed-forward -> rate limits -> PID rates
  (derivative on the measured angular acceleration) -> torques, thrust and torques saturated.
- ``ArduCopterCascade``, after ArduPilot's ``AC_PosControl`` / ``AC_AttitudeControl``: the target
  (position, velocity, acceleration) is shaped toward the input by the jerk-limited
  ``shape_pos_vel_accel`` (``twin.vehicle.shaping``), so a GUIDED go-to that jumps is flown
  along a jerk-limited path; square-root position controller (``sqrt_controller``) + velocity
  feed-forward -> PID velocity + acceleration feed-forward -> lean angles
  (``accel_to_lean_angles``, ANGLE_MAX) and throttle with angle boost -> square-root attitude
  controller -> PID rates -> torques.

A controller keeps its state (integrators, filters, shaped target) in a ``ControllerState`` made
by ``init(x, ref)``; ``step(state, x, ref)`` updates that state in place and returns
``u = (thrust N, tau_x, tau_y, tau_z N m)``. ``x`` is the 12-D state (``twin.state`` order);
``ref`` the 11 numbers of a trajectory setpoint, ``REF_FIELDS``, NaN where absent (a NaN
feed-forward counts as zero, a NaN yaw as "hold the current heading").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from twin.errors import ConfigError
from twin.vehicle.presets import VehicleParams
from twin.vehicle.shaping import (
    MotionLimits,
    advance,
    shape_pos_vel_accel,
    shape_pos_vel_accel_vec,
    sqrt_controller,
)

#: A trajectory setpoint, as the controllers take it (NED; NaN = absent).
REF_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "yaw", "yaw_rate")
REF_DIM = len(REF_FIELDS)

Vec = list[float]


# --- rigid body and rotations in plain floats -----------------------------------------------


def rigid_body_py(x: Vec, u: Vec, m: float, g: float, j: tuple[float, float, float]) -> Vec:
    """``twin.vehicle.dynamics.rigid_body`` for one state, in Python floats (same equations)."""
    phi, theta, psi = x[6], x[7], x[8]
    p, q, r = x[9], x[10], x[11]
    t_m = u[0] / m
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    qs_rc = q * sphi + r * cphi
    jx, jy, jz = j
    return [
        x[3],
        x[4],
        x[5],
        -t_m * (cpsi * sth * cphi + spsi * sphi),
        -t_m * (spsi * sth * cphi - cpsi * sphi),
        g - t_m * (cth * cphi),
        p + qs_rc * (sth / cth),
        q * cphi - r * sphi,
        qs_rc / cth,
        ((jy - jz) * q * r + u[1]) / jx,
        ((jz - jx) * p * r + u[2]) / jy,
        ((jx - jy) * p * q + u[3]) / jz,
    ]


def rk4_step_py(x: Vec, u: Vec, h: float, vehicle: VehicleParams) -> Vec:
    """One classical RK4 step of the rigid body with the input held (zero-order hold)."""
    m, g, j = vehicle.mass_kg, vehicle.gravity_mps2, vehicle.inertia_kgm2
    k1 = rigid_body_py(x, u, m, g, j)
    k2 = rigid_body_py([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], u, m, g, j)
    k3 = rigid_body_py([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], u, m, g, j)
    k4 = rigid_body_py([a + h * b for a, b in zip(x, k3, strict=True)], u, m, g, j)
    s = h / 6.0
    return [
        xi + s * (a + 2.0 * (b + c) + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    ]


def euler_to_quat_py(phi: float, theta: float, psi: float) -> Vec:
    """ZYX Euler angles -> unit quaternion (w, x, y, z), body -> NED."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def qmul(a: Vec, b: Vec) -> Vec:
    """Hamilton product a * b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def qconj(q: Vec) -> Vec:
    return [q[0], -q[1], -q[2], -q[3]]


def qnormalise(q: Vec) -> Vec:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [c / n for c in q]


def q_dcm_z(q: Vec) -> Vec:
    """Third column of the rotation matrix of q: the body z axis in the world frame."""
    w, x, y, z = q
    return [2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z]


def q_from_matrix(r: list[Vec]) -> Vec:
    """Rotation matrix (rows) -> unit quaternion (w, x, y, z), w >= 0 (Shepperd)."""
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        q = [(r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s]
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2])
        q = [(r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1])
        q = [(r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s]
    if q[0] < 0.0:
        q = [-c for c in q]
    return qnormalise(q)


def q_between(v1: Vec, v2: Vec) -> Vec:
    """The shortest rotation taking direction v1 to v2 (PX4's ``Quatf(v1, v2)``)."""
    cx = v1[1] * v2[2] - v1[2] * v2[1]
    cy = v1[2] * v2[0] - v1[0] * v2[2]
    cz = v1[0] * v2[1] - v1[1] * v2[0]
    d = v1[0] * v2[0] + v1[1] * v2[1] + v1[2] * v2[2]
    n1 = v1[0] * v1[0] + v1[1] * v1[1] + v1[2] * v1[2]
    n2 = v2[0] * v2[0] + v2[1] * v2[1] + v2[2] * v2[2]
    if cx * cx + cy * cy + cz * cz < 1e-12 * n1 * n2 and d < 0.0:
        # opposite: half a turn about any axis orthogonal to v1
        ax = [0.0, -v1[2], v1[1]] if abs(v1[0]) < 0.9 else [-v1[2], 0.0, v1[0]]
        return qnormalise([0.0, *ax])
    return qnormalise([d + math.sqrt(n1 * n2), cx, cy, cz])


def attitude_from_thrust_dir(body_z: Vec, yaw: float) -> Vec:
    """PX4's ``bodyzToAttitude``: the attitude whose body z axis (down) is ``body_z`` (unit) and
    whose heading is ``yaw``; returns a quaternion."""
    y_c = [-math.sin(yaw), math.cos(yaw), 0.0]
    bx = [
        y_c[1] * body_z[2] - y_c[2] * body_z[1],
        y_c[2] * body_z[0] - y_c[0] * body_z[2],
        y_c[0] * body_z[1] - y_c[1] * body_z[0],
    ]
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = [1.0, 0.0, 0.0] if n < 1e-9 else [c / n for c in bx]  # horizontal thrust: any heading
    by = [
        body_z[1] * bx[2] - body_z[2] * bx[1],
        body_z[2] * bx[0] - body_z[0] * bx[2],
        body_z[0] * bx[1] - body_z[1] * bx[0],
    ]
    rows = [[bx[i], by[i], body_z[i]] for i in range(3)]
    return q_from_matrix(rows)


def _nan0(v: float) -> float:
    return 0.0 if v != v else v


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _lowpass_alpha(cutoff_hz: float, dt: float) -> float:
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt / (dt + rc)


# --- controller state -----------------------------------------------------------------------


@dataclass(slots=True)
class ControllerState:
    """What a cascade carries from tick to tick (mutated in place by ``step``)."""

    vel_int: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rate_int: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])
    prev_vel: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])
    vel_deriv: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])  # filtered d/dt
    prev_rates: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rate_deriv: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])  # filtered d/dt
    target_pos: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])  # shaped (ArduPilot)
    target_vel: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])
    target_acc: Vec = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw_hold: float = 0.0
    ticks: int = 0

    def snapshot(self) -> dict:
        """A copy as plain lists (tests, debugging)."""
        return {k: (list(v) if isinstance(v, list) else v) for k, v in _fields(self).items()}


def _fields(st: ControllerState) -> dict:
    return {name: getattr(st, name) for name in ControllerState.__slots__}


def _rate_pid(
    st: ControllerState,
    rates: Vec,
    rates_sp: Vec,
    kp: tuple[float, float, float],
    ki: tuple[float, float, float],
    kd: tuple[float, float, float],
    int_lim: tuple[float, float, float],
    alpha: float,
    dt: float,
    inertia: tuple[float, float, float],
    torque_max: tuple[float, float, float],
) -> Vec:
    """PID on body rates, derivative on the measured angular acceleration (both autopilots
    filter it); output torques (N m) = J (P e + I - D wdot), integrator clamped, saturated."""
    tau = [0.0, 0.0, 0.0]
    for i in range(3):
        e = rates_sp[i] - rates[i]
        d_raw = (rates[i] - st.prev_rates[i]) / dt if st.ticks else 0.0
        st.rate_deriv[i] += alpha * (d_raw - st.rate_deriv[i])
        st.prev_rates[i] = rates[i]
        cmd = kp[i] * e + st.rate_int[i] - kd[i] * st.rate_deriv[i]
        t = inertia[i] * cmd
        tau[i] = _clip(t, -torque_max[i], torque_max[i])
        if tau[i] == t:  # integrate only while unsaturated (anti-windup)
            st.rate_int[i] = _clip(st.rate_int[i] + ki[i] * e * dt, -int_lim[i], int_lim[i])
    return tau


def _check_positive(obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        v = getattr(obj, name)
        vals = v if isinstance(v, tuple) else (v,)
        if not all(math.isfinite(c) and c > 0 for c in vals):
            raise ConfigError(f"{type(obj).__name__}.{name} must be positive, got {v!r}")


# --- PX4 ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Px4Gains:
    """PX4-style gains and limits, SI (parameter names of PX4 in comments).

    Velocity gains act on m/s -> m/s^2; rate gains on rad/s -> rad/s^2 (multiplied by the
    inertia to give torques).
    """

    pos_p_xy: float = 0.95  # MPC_XY_P
    pos_p_z: float = 1.0  # MPC_Z_P
    vel_p_xy: float = 1.8  # MPC_XY_VEL_P_ACC
    vel_i_xy: float = 0.4  # MPC_XY_VEL_I_ACC
    vel_d_xy: float = 0.2  # MPC_XY_VEL_D_ACC
    vel_p_z: float = 4.0  # MPC_Z_VEL_P_ACC
    vel_i_z: float = 2.0  # MPC_Z_VEL_I_ACC
    vel_d_z: float = 0.0  # MPC_Z_VEL_D_ACC
    vel_int_lim: float = 3.0  # m/s^2
    vel_deriv_cutoff_hz: float = 5.0
    vel_max_xy: float = 5.0  # MPC_XY_VEL_MAX (well, cruise)
    vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP
    vel_max_down: float = 1.5  # MPC_Z_VEL_MAX_DN
    acc_max_xy: float = 5.0  # m/s^2, horizontal acceleration limit
    acc_max_up: float = 4.0  # MPC_ACC_UP_MAX
    acc_max_down: float = 3.0  # MPC_ACC_DOWN_MAX
    tilt_max_rad: float = math.radians(35.0)  # MPC_TILTMAX_AIR
    thrust_min_frac: float = 0.12  # MPC_THR_MIN, of the maximum thrust
    thrust_to_weight: float = 2.0  # hover at half throttle (MPC_THR_HOVER 0.5)
    att_p: tuple[float, float, float] = (6.5, 6.5, 2.8)  # MC_ROLL_P, MC_PITCH_P, MC_YAW_P
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT
    rate_max: tuple[float, float, float] = (3.8, 3.8, 3.5)  # MC_*RATE_MAX (rad/s)
    rate_p: tuple[float, float, float] = (22.0, 22.0, 12.0)
    rate_i: tuple[float, float, float] = (20.0, 20.0, 10.0)
    rate_d: tuple[float, float, float] = (0.05, 0.05, 0.0)  # s
    rate_int_lim: tuple[float, float, float] = (3.0, 3.0, 3.0)  # rad/s^2
    rate_deriv_cutoff_hz: float = 30.0  # MC_DTERM_CUTOFF
    torque_max: tuple[float, float, float] = (2.0, 2.0, 0.4)  # N m

    def __post_init__(self) -> None:
        _check_positive(
            self,
            ("pos_p_xy", "pos_p_z", "vel_p_xy", "vel_p_z", "vel_max_xy", "vel_max_up",
             "vel_max_down", "acc_max_xy", "acc_max_up", "acc_max_down", "tilt_max_rad",
             "thrust_to_weight", "att_p", "yaw_weight", "rate_max", "rate_p", "torque_max"),
        )  # fmt: skip
        if not 0 < self.tilt_max_rad < math.pi / 2 or not 0 < self.yaw_weight <= 1:
            raise ConfigError("tilt_max_rad must lie in (0, pi/2) and yaw_weight in (0, 1]")
        if not self.thrust_to_weight > 1.0 or not 0 <= self.thrust_min_frac < 1:
            raise ConfigError("thrust_to_weight must exceed 1 and thrust_min_frac lie in [0, 1)")


class Px4Cascade:
    """PX4's multicopter position, attitude and rate controllers, at ``rate_hz``."""

    kind = "px4"

    def __init__(self, vehicle: VehicleParams, gains: Px4Gains, rate_hz: int) -> None:
        self.vehicle = vehicle
        self.gains = gains
        self.rate_hz = int(rate_hz)

    def init(self, x: Vec, ref: Vec) -> ControllerState:
        """Fresh state (integrators zero) for a vehicle at ``x``."""
        st = ControllerState()
        st.prev_vel = [x[3], x[4], x[5]]
        st.prev_rates = [x[9], x[10], x[11]]
        st.yaw_hold = x[8]
        return st

    def step(self, st: ControllerState, x: Vec, ref: Vec, dt: float) -> Vec:
        """One tick: state ``x``, trajectory setpoint ``ref`` -> u; updates ``st``."""
        gn, veh = self.gains, self.vehicle
        m, g = veh.mass_kg, veh.gravity_mps2
        pos, vel = x[0:3], x[3:6]
        # --- position P + velocity feed-forward, velocity limits
        vsp = [0.0, 0.0, 0.0]
        for i, kp in ((0, gn.pos_p_xy), (1, gn.pos_p_xy), (2, gn.pos_p_z)):
            r = ref[i]
            vsp[i] = _nan0(ref[3 + i]) + (kp * (r - pos[i]) if r == r else 0.0)
        nxy = math.hypot(vsp[0], vsp[1])
        if nxy > gn.vel_max_xy:
            vsp[0] *= gn.vel_max_xy / nxy
            vsp[1] *= gn.vel_max_xy / nxy
        vsp[2] = _clip(vsp[2], -gn.vel_max_up, gn.vel_max_down)
        # --- velocity PID (D on the measured acceleration) + acceleration feed-forward
        alpha = _lowpass_alpha(gn.vel_deriv_cutoff_hz, dt)
        err = [vsp[i] - vel[i] for i in range(3)]
        acc = [0.0, 0.0, 0.0]
        for i, (kp, kd) in enumerate(
            ((gn.vel_p_xy, gn.vel_d_xy), (gn.vel_p_xy, gn.vel_d_xy), (gn.vel_p_z, gn.vel_d_z))
        ):
            d_raw = (vel[i] - st.prev_vel[i]) / dt if st.ticks else 0.0
            st.vel_deriv[i] += alpha * (d_raw - st.vel_deriv[i])
            st.prev_vel[i] = vel[i]
            acc[i] = _nan0(ref[6 + i]) + kp * err[i] + st.vel_int[i] - kd * st.vel_deriv[i]
        # acceleration limits
        axy = math.hypot(acc[0], acc[1])
        sat_xy = axy > gn.acc_max_xy
        if sat_xy:
            acc[0] *= gn.acc_max_xy / axy
            acc[1] *= gn.acc_max_xy / axy
        acc_z = _clip(acc[2], -gn.acc_max_up, gn.acc_max_down)
        sat_z = acc_z != acc[2]
        # --- thrust direction with the tilt limit (horizontal from acc, vertical g)
        bz = [-acc[0], -acc[1], g]  # body z (down) points along -(a - g e3) with a_z = 0
        nb = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
        bz = [c / nb for c in bz]
        if bz[2] < math.cos(gn.tilt_max_rad):  # limit the tilt, keep the direction
            h = math.hypot(bz[0], bz[1])
            s = math.sin(gn.tilt_max_rad) / h
            bz = [bz[0] * s, bz[1] * s, math.cos(gn.tilt_max_rad)]
            sat_xy = True
        # collective thrust: the vertical acceleration first
        t_max = gn.thrust_to_weight * m * g
        thrust = m * (g - acc_z) / bz[2]
        t_clip = _clip(thrust, gn.thrust_min_frac * t_max, t_max)
        sat_z = sat_z or t_clip != thrust
        # integrators with anti-windup: hold while the output saturates in the error's direction
        for i, ki, sat in (
            (0, gn.vel_i_xy, sat_xy),
            (1, gn.vel_i_xy, sat_xy),
            (2, gn.vel_i_z, sat_z),
        ):
            if not sat:
                st.vel_int[i] = _clip(
                    st.vel_int[i] + ki * err[i] * dt, -gn.vel_int_lim, gn.vel_int_lim
                )
        # --- attitude setpoint and quaternion P attitude control (PX4 AttitudeControl)
        yaw_sp = ref[9] if ref[9] == ref[9] else st.yaw_hold
        qd = attitude_from_thrust_dir(bz, yaw_sp)
        q = euler_to_quat_py(x[6], x[7], x[8])
        rates_sp = _px4_attitude(q, qd, gn.att_p, gn.yaw_weight)
        yaw_rate_ff = ref[10]
        if yaw_rate_ff == yaw_rate_ff:
            ez = q_dcm_z(qconj(q))  # world z in body axes
            rates_sp = [rates_sp[i] + ez[i] * yaw_rate_ff for i in range(3)]
        rates_sp = [_clip(rates_sp[i], -gn.rate_max[i], gn.rate_max[i]) for i in range(3)]
        # --- rate PID -> torques
        tau = _rate_pid(
            st, [x[9], x[10], x[11]], rates_sp, gn.rate_p, gn.rate_i, gn.rate_d,
            gn.rate_int_lim, _lowpass_alpha(gn.rate_deriv_cutoff_hz, dt), dt,
            veh.inertia_kgm2, gn.torque_max,
        )  # fmt: skip
        st.ticks += 1
        return [t_clip, tau[0], tau[1], tau[2]]


def _px4_attitude(q: Vec, qd: Vec, gains: tuple[float, float, float], yaw_weight: float) -> Vec:
    """PX4 ``AttitudeControl::update``: tilt first, yaw de-weighted; returns body-rate setpoints."""
    e_z, e_z_d = q_dcm_z(q), q_dcm_z(qd)
    qd_red = q_between(e_z, e_z_d)
    opposite = abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5
    qd_red = qd if opposite else qmul(qd_red, q)
    q_mix = qmul(qconj(qd_red), qd)
    if q_mix[0] < 0.0:
        q_mix = [-c for c in q_mix]
    w, z = _clip(q_mix[0], -1.0, 1.0), _clip(q_mix[3], -1.0, 1.0)
    qd_w = qmul(
        qd_red, [math.cos(yaw_weight * math.acos(w)), 0.0, 0.0, math.sin(yaw_weight * math.asin(z))]
    )
    qe = qmul(qconj(q), qd_w)
    sgn = 1.0 if qe[0] >= 0.0 else -1.0
    kp = (gains[0], gains[1], gains[2] / yaw_weight)
    return [2.0 * sgn * qe[1 + i] * kp[i] for i in range(3)]


# --- ArduPilot ------------------------------------------------------------------------------


#: WPNAV_SPEED, WPNAV_ACCEL, PSC_JERK_XY, WPNAV_SPEED_UP / _DN, PILOT_ACCEL_Z of a heavy frame.
ARDUCOPTER_SHAPING = MotionLimits(
    vel_xy=4.0, accel_xy=2.0, jerk=4.0, vel_up=2.0, vel_down=1.5, accel_up=2.0, accel_down=1.5
)


@dataclass(frozen=True)
class ArduCopterGains:
    """ArduPilot-style gains and limits, SI (parameter names in comments, ArduPilot's units
    converted: cm -> m, centidegrees -> rad)."""

    pos_p_xy: float = 1.0  # PSC_POSXY_P
    pos_p_z: float = 1.0  # PSC_POSZ_P
    vel_p_xy: float = 2.0  # PSC_VELXY_P
    vel_i_xy: float = 1.0  # PSC_VELXY_I
    vel_d_xy: float = 0.5  # PSC_VELXY_D
    vel_int_lim_xy: float = 1.0  # PSC_VELXY_IMAX (m/s^2)
    vel_p_z: float = 5.0  # PSC_VELZ_P
    vel_i_z: float = 2.0  # (PSC_ACCZ_I folded into the velocity loop)
    vel_int_lim_z: float = 2.0
    vel_deriv_cutoff_hz: float = 5.0  # PSC_VELXY_FLTD
    shaping: MotionLimits = ARDUCOPTER_SHAPING
    angle_max_rad: float = math.radians(30.0)  # ANGLE_MAX
    thrust_min_frac: float = 0.1
    thrust_to_weight: float = 1.8  # MOT_THST_HOVER ~ 0.55
    ang_p: tuple[float, float, float] = (4.5, 4.5, 4.5)  # ATC_ANG_RLL_P, _PIT_P, _YAW_P
    ang_accel_max: tuple[float, float, float] = (8.0, 8.0, 3.0)  # ATC_ACCEL_*_MAX (rad/s^2)
    rate_max: tuple[float, float, float] = (3.0, 3.0, 1.5)  # ATC_RATE_*_MAX
    rate_p: tuple[float, float, float] = (14.0, 14.0, 8.0)
    rate_i: tuple[float, float, float] = (14.0, 14.0, 3.0)
    rate_d: tuple[float, float, float] = (0.03, 0.03, 0.0)  # s
    rate_int_lim: tuple[float, float, float] = (2.0, 2.0, 1.0)  # rad/s^2
    rate_deriv_cutoff_hz: float = 20.0  # ATC_RAT_*_FLTD
    torque_max: tuple[float, float, float] = (4.0, 4.0, 0.8)  # N m

    def __post_init__(self) -> None:
        _check_positive(
            self,
            ("pos_p_xy", "pos_p_z", "vel_p_xy", "vel_p_z", "angle_max_rad", "thrust_to_weight",
             "ang_p", "ang_accel_max", "rate_max", "rate_p", "torque_max"),
        )  # fmt: skip
        if not 0 < self.angle_max_rad < math.pi / 2:
            raise ConfigError("angle_max_rad must lie in (0, pi/2)")
        if not self.thrust_to_weight > 1.0 or not 0 <= self.thrust_min_frac < 1:
            raise ConfigError("thrust_to_weight must exceed 1 and thrust_min_frac lie in [0, 1)")


class ArduCopterCascade:
    """ArduPilot's AC_PosControl (with its jerk-limited target shaping) and AC_AttitudeControl,
    at ``rate_hz``."""

    kind = "ardupilot"

    def __init__(self, vehicle: VehicleParams, gains: ArduCopterGains, rate_hz: int) -> None:
        self.vehicle = vehicle
        self.gains = gains
        self.rate_hz = int(rate_hz)

    def init(self, x: Vec, ref: Vec) -> ControllerState:
        """Fresh state: the shaped target starts at the vehicle (as ``init_xy_controller``)."""
        st = ControllerState()
        st.prev_vel = [0.0, 0.0, 0.0]  # here: the previous velocity error
        st.prev_rates = [x[9], x[10], x[11]]
        st.target_pos = [x[0], x[1], x[2]]
        st.target_vel = [x[3], x[4], x[5]]
        st.yaw_hold = x[8]
        return st

    def step(self, st: ControllerState, x: Vec, ref: Vec, dt: float) -> Vec:
        """One tick: state ``x``, input ``ref`` -> u; updates ``st``."""
        gn, veh = self.gains, self.vehicle
        lim = gn.shaping
        m, g = veh.mass_kg, veh.gravity_mps2
        pos, vel = x[0:3], x[3:6]
        # --- shape the target toward the input (input_pos_vel_accel_xyz): update, then shape
        tp, tv, ta = st.target_pos, st.target_vel, st.target_acc
        for i in range(3):
            tp[i], tv[i] = advance(tp[i], tv[i], ta[i], dt)
        goal = [ref[i] if ref[i] == ref[i] else pos[i] for i in range(3)]
        vin = [_nan0(ref[3 + i]) for i in range(3)]
        ain = [_nan0(ref[6 + i]) for i in range(3)]
        ta[0], ta[1] = shape_pos_vel_accel_vec(
            goal[0:2], vin[0:2], ain[0:2], tp[0:2], tv[0:2], ta[0:2],
            lim.vel_xy, lim.accel_xy, lim.jerk, dt,
        )  # fmt: skip
        ta[2] = shape_pos_vel_accel(
            goal[2], vin[2], ain[2], tp[2], tv[2], ta[2],
            -lim.vel_up, lim.vel_down, -lim.accel_up, lim.accel_down, lim.jerk, dt,
        )  # fmt: skip
        # --- position: sqrt controller + velocity feed-forward
        acc_lim_xy = g * math.tan(gn.angle_max_rad)
        exy = [tp[0] - pos[0], tp[1] - pos[1]]
        n = math.hypot(exy[0], exy[1])
        scale = sqrt_controller(n, gn.pos_p_xy, lim.accel_xy, dt) / n if n > 0 else 0.0
        vt = [exy[0] * scale + tv[0], exy[1] * scale + tv[1],
              sqrt_controller(tp[2] - pos[2], gn.pos_p_z, lim.accel_down, dt) + tv[2]]  # fmt: skip
        # --- velocity PID (D on the filtered error derivative) + acceleration feed-forward
        alpha = _lowpass_alpha(gn.vel_deriv_cutoff_hz, dt)
        acc = [0.0, 0.0, 0.0]
        err = [vt[i] - vel[i] for i in range(3)]
        for i in range(3):  # AC_PID_2D: D on the filtered derivative of the error
            d_raw = (err[i] - st.prev_vel[i]) / dt if st.ticks else 0.0
            st.vel_deriv[i] += alpha * (d_raw - st.vel_deriv[i])
            st.prev_vel[i] = err[i]
        for i in range(2):
            acc[i] = ta[i] + gn.vel_p_xy * err[i] + st.vel_int[i] + gn.vel_d_xy * st.vel_deriv[i]
        acc[2] = ta[2] + gn.vel_p_z * err[2] + st.vel_int[2]
        axy = math.hypot(acc[0], acc[1])
        sat_xy = axy > acc_lim_xy
        if sat_xy:
            acc[0] *= acc_lim_xy / axy
            acc[1] *= acc_lim_xy / axy
        # --- lean angles in the heading frame (accel_to_lean_angles), throttle with angle boost
        yaw_sp = ref[9] if ref[9] == ref[9] else st.yaw_hold
        cy, sy = math.cos(x[8]), math.sin(x[8])
        fwd = acc[0] * cy + acc[1] * sy
        right = -acc[0] * sy + acc[1] * cy
        pitch_t = math.atan(-fwd / g)
        roll_t = math.atan(right * math.cos(pitch_t) / g)
        amax = gn.angle_max_rad
        pitch_t = _clip(pitch_t, -amax, amax)
        roll_t = _clip(roll_t, -amax, amax)
        t_max = gn.thrust_to_weight * m * g
        boost = max(math.cos(x[6]) * math.cos(x[7]), 0.5)
        thrust = m * (g - acc[2]) / boost
        t_clip = _clip(thrust, gn.thrust_min_frac * t_max, t_max)
        sat_z = t_clip != thrust
        for i, ki, il, sat in (
            (0, gn.vel_i_xy, gn.vel_int_lim_xy, sat_xy),
            (1, gn.vel_i_xy, gn.vel_int_lim_xy, sat_xy),
            (2, gn.vel_i_z, gn.vel_int_lim_z, sat_z),
        ):
            if not sat:
                st.vel_int[i] = _clip(st.vel_int[i] + ki * err[i] * dt, -il, il)
        # --- attitude: quaternion error -> square-root controller per axis (+ yaw-rate ff)
        q = euler_to_quat_py(x[6], x[7], x[8])
        qd = euler_to_quat_py(roll_t, pitch_t, yaw_sp)
        qe = qmul(qconj(q), qd)
        if qe[0] < 0.0:
            qe = [-c for c in qe]
        angle = 2.0 * math.acos(_clip(qe[0], -1.0, 1.0))
        sn = math.sqrt(qe[1] ** 2 + qe[2] ** 2 + qe[3] ** 2)
        rot = [angle * qe[1 + i] / sn for i in range(3)] if sn > 1e-12 else [0.0, 0.0, 0.0]
        rates_sp = [sqrt_controller(rot[i], gn.ang_p[i], gn.ang_accel_max[i], dt) for i in range(3)]
        yaw_rate_ff = ref[10]
        if yaw_rate_ff == yaw_rate_ff:
            ez = q_dcm_z(qconj(q))
            rates_sp = [rates_sp[i] + ez[i] * yaw_rate_ff for i in range(3)]
        rates_sp = [_clip(rates_sp[i], -gn.rate_max[i], gn.rate_max[i]) for i in range(3)]
        tau = _rate_pid(
            st, [x[9], x[10], x[11]], rates_sp, gn.rate_p, gn.rate_i, gn.rate_d,
            gn.rate_int_lim, _lowpass_alpha(gn.rate_deriv_cutoff_hz, dt), dt,
            veh.inertia_kgm2, gn.torque_max,
        )  # fmt: skip
        st.ticks += 1
        return [t_clip, tau[0], tau[1], tau[2]]
