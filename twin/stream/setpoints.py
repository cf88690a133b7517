"""Setpoints as references over time: what the forecaster and the error tracker share.

An autopilot's ``PositionTarget`` may give any part of a setpoint (docs/architecture.md §6):
position, velocity feed-forward, yaw, each component possibly absent (NaN). ``TargetValue`` is
that record made usable: absent velocity and acceleration components are 0, and a target without any
finite position or velocity component is no setpoint at all. Between messages the reference is
held and extrapolated along its velocity (``p + v dt``), for at most ``stale_s`` seconds: a
sparse stream (1 Hz over a radio) keeps moving between its messages, a stream that stopped does
not carry the reference away.

``resolve`` turns a target into the concrete ``Setpoint`` a forecast is made against at time
t: absent position components are the vehicle's own (no error along an uncontrolled axis, the
reference still moving with its velocity), an absent yaw is the vehicle's heading.

``toward_waypoint`` turns a held setpoint far beyond the operator's domain (a waypoint of an
AUTO mission) into a reference moving toward it from the vehicle.

``same_target`` says whether a later target continues an earlier one (a repeat of a held
setpoint, or the next sample of the same moving reference): only a break of the reference
counts as a setpoint change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from twin.frames import Setpoint
from twin.messages import PositionTarget, Vec3
from twin.state import wrap_float as _wrap

#: A held setpoint repeats its value within this (m, rad): a change is a change of value.
HELD_TOL_M = 1e-6
HELD_TOL_RAD = 1e-6
#: A moving reference is continued by a new sample within this of its extrapolation (m), with
#: a velocity within ``MOVING_VEL_TOL_MPS``: trajectory generators curve and accelerate between
#: samples, a waypoint change jumps by more.
MOVING_TOL_M = 0.25
MOVING_VEL_TOL_MPS = 0.5
#: The default limit of the extrapolation (s).
DEFAULT_STALE_S = 2.0
#: An acceleration feed-forward is taken to fade as exp(-tau / ACCEL_DECAY_S): a trajectory
#: generator accelerates in bursts (to cruise speed, into a turn) of about a second; held for
#: the whole horizon it would carry the reference metres away.
DEFAULT_ACCEL_DECAY_S = 1.0


def accel_shapes(tau_s: float, decay_s: float) -> tuple[float, float, float]:
    """(position, velocity, acceleration) gains of an acceleration fading with time constant
    ``decay_s`` after ``tau_s``: ``a (T^2 (tau/T - 1 + e^(-tau/T)), T (1 - e^(-tau/T)),
    e^(-tau/T))``; ``inf``: constant, ``(tau^2 / 2, tau, 1)``."""
    if math.isinf(decay_s):
        return 0.5 * tau_s * tau_s, tau_s, 1.0
    x = tau_s / decay_s
    fade = math.exp(-x)
    return decay_s * decay_s * (x - 1.0 + fade), decay_s * (1.0 - fade), fade


@dataclass(frozen=True, slots=True)
class TargetValue:
    """A setpoint as received: ``t_ns`` (boot clock), position (m, local NED; NaN where not
    controlled), velocity (m/s, local NED; 0 where absent), yaw (rad; NaN where absent)."""

    t_ns: int
    pos_ned_m: Vec3
    vel_ned_mps: Vec3
    yaw_rad: float
    acc_ned_mps2: Vec3 = (0.0, 0.0, 0.0)

    @property
    def moving(self) -> bool:
        return any(v != 0.0 for v in (*self.vel_ned_mps, *self.acc_ned_mps2))

    def _dt(self, t_ns: int, stale_s: float) -> float:
        return min(max((t_ns - self.t_ns) / 1e9, 0.0), stale_s)

    def velocity_at(
        self, t_ns: int, stale_s: float = DEFAULT_STALE_S, decay_s: float = DEFAULT_ACCEL_DECAY_S
    ) -> Vec3:
        """The reference velocity at ``t_ns``: ``v`` plus the fading acceleration's share
        (``accel_shapes``), dt at most ``stale_s``."""
        _, gv, _ = accel_shapes(self._dt(t_ns, stale_s), decay_s)
        v, a = self.vel_ned_mps, self.acc_ned_mps2
        return (v[0] + a[0] * gv, v[1] + a[1] * gv, v[2] + a[2] * gv)

    def acceleration_at(
        self, t_ns: int, stale_s: float = DEFAULT_STALE_S, decay_s: float = DEFAULT_ACCEL_DECAY_S
    ) -> Vec3:
        """The fading acceleration at ``t_ns`` (dt at most ``stale_s``)."""
        _, _, ga = accel_shapes(self._dt(t_ns, stale_s), decay_s)
        a = self.acc_ned_mps2
        return (a[0] * ga, a[1] * ga, a[2] * ga)

    def as_setpoint(self) -> Setpoint | None:
        """The target as a ``Setpoint`` when every part is given (None otherwise)."""
        try:
            return Setpoint(self.pos_ned_m, self.yaw_rad, self.vel_ned_mps, self.acc_ned_mps2)
        except ValueError:
            return None

    def position_at(
        self, t_ns: int, stale_s: float = DEFAULT_STALE_S, decay_s: float = DEFAULT_ACCEL_DECAY_S
    ) -> Vec3:
        """The reference position at ``t_ns``: extrapolated along the velocity and the fading
        acceleration (``accel_shapes``) for at most ``stale_s`` s after the message (NaN
        components stay NaN)."""
        dt = self._dt(t_ns, stale_s)
        gp, _, _ = accel_shapes(dt, decay_s)
        p, v, a = self.pos_ned_m, self.vel_ned_mps, self.acc_ned_mps2
        return (
            p[0] + v[0] * dt + a[0] * gp,
            p[1] + v[1] * dt + a[1] * gp,
            p[2] + v[2] * dt + a[2] * gp,
        )


def target_value(msg: PositionTarget) -> TargetValue | None:
    """The usable setpoint of a target record, or None when it has no finite position or
    velocity component (or a value that is infinite)."""
    try:
        pos = tuple(float(v) for v in msg.pos_ned_m)
        vel = tuple(float(v) for v in msg.vel_ned_mps)
        acc = tuple(float(v) for v in msg.acc_ned_mps2)
        yaw = float(msg.yaw_rad)
    except (TypeError, ValueError):
        return None
    if len(pos) != 3 or len(vel) != 3 or len(acc) != 3:
        return None
    if any(math.isinf(v) for v in (*pos, *vel, *acc, yaw)):
        return None
    if all(math.isnan(v) for v in (*pos, *vel)):
        return None
    vel = tuple(0.0 if math.isnan(v) else v for v in vel)
    acc = tuple(0.0 if math.isnan(v) else v for v in acc)
    return TargetValue(int(msg.t_ns), pos, vel, yaw, acc)  # type: ignore[arg-type]


def resolve(
    target: TargetValue, t_ns: int, x0: tuple[float, ...], stale_s: float = DEFAULT_STALE_S
) -> Setpoint:
    """The setpoint a forecast from state ``x0`` (12 values, local NED) at ``t_ns`` is made
    against: the reference position then (absent components: the vehicle's own), its velocity
    (zero once the target is older than ``stale_s``: the extrapolation has stopped), its yaw
    (absent: the vehicle's heading)."""
    p = target.position_at(t_ns, stale_s)
    pos = tuple(x0[i] if math.isnan(p[i]) else p[i] for i in range(3))
    fresh = (t_ns - target.t_ns) / 1e9 <= stale_s
    zero = (0.0, 0.0, 0.0)
    vel = target.velocity_at(t_ns, stale_s) if fresh else zero
    acc = target.acceleration_at(t_ns, stale_s) if fresh else zero
    yaw = x0[8] if math.isnan(target.yaw_rad) else target.yaw_rad
    return Setpoint(pos, float(yaw), vel, acc)  # type: ignore[arg-type]


def toward_waypoint(sp: Setpoint, x0: tuple[float, ...], horizon_s: float) -> Setpoint:
    """A far, held setpoint as a waypoint is flown: ArduPilot in AUTO sends the waypoint it
    flies to (tens of metres away), not the position controller's moving target. The reference
    then starts at the vehicle and moves toward the waypoint along the straight line at the
    vehicle's own speed toward it (never backwards), slowed so that it does not pass the
    waypoint within ``horizon_s``; the operator sees the cross-track velocity as its error.
    The heading is the setpoint's."""
    p = x0[0:3]
    d = [sp.pos_ned_m[i] - p[i] for i in range(3)]
    dist = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    if dist == 0.0:
        return sp
    u = [c / dist for c in d]
    speed = max(0.0, x0[3] * u[0] + x0[4] * u[1] + x0[5] * u[2])
    speed = min(speed, dist / horizon_s)
    return Setpoint(
        (float(p[0]), float(p[1]), float(p[2])),
        sp.yaw_rad,
        (speed * u[0], speed * u[1], speed * u[2]),
    )


def _close(a: float, b: float, tol: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= tol


def same_target(before: TargetValue, after: TargetValue, stale_s: float = DEFAULT_STALE_S) -> bool:
    """Whether ``after`` continues ``before``: for held setpoints the same value (within
    ``HELD_TOL_M`` / ``HELD_TOL_RAD``), for a moving reference a position within
    ``MOVING_TOL_M`` of ``before`` extrapolated to ``after``'s time and a velocity within
    ``MOVING_VEL_TOL_MPS``; the same components absent in both, the same yaw."""
    moving = before.moving or after.moving
    tol = MOVING_TOL_M if moving else HELD_TOL_M
    expected = before.position_at(after.t_ns, stale_s)
    if not all(_close(a, b, tol) for a, b in zip(expected, after.pos_ned_m, strict=True)):
        return False
    vtol = MOVING_VEL_TOL_MPS if moving else HELD_TOL_M
    if not all(
        _close(a, b, vtol) for a, b in zip(before.vel_ned_mps, after.vel_ned_mps, strict=True)
    ):
        return False
    ya, yb = before.yaw_rad, after.yaw_rad
    if math.isnan(ya) or math.isnan(yb):
        return math.isnan(ya) and math.isnan(yb)
    return abs(_wrap(ya - yb)) <= (HELD_TOL_RAD if not moving else 0.05)


def matches(target: TargetValue, sp: Setpoint, t_ns: int, stale_s: float = DEFAULT_STALE_S) -> bool:
    """Whether a forecast's setpoint ``sp`` at ``t_ns`` was made from ``target`` (its
    controlled components, extrapolated; yaw where it has one)."""
    tol = MOVING_TOL_M if target.moving or sp.moving else HELD_TOL_M
    p = target.position_at(t_ns, stale_s)
    for a, b in zip(p, sp.pos_ned_m, strict=True):
        if not math.isnan(a) and abs(a - b) > tol:
            return False
    if math.isnan(target.yaw_rad):
        return True
    return abs(_wrap(target.yaw_rad - sp.yaw_rad)) <= (HELD_TOL_RAD if tol == HELD_TOL_M else 0.05)


__all__ = [
    "DEFAULT_STALE_S",
    "HELD_TOL_M",
    "MOVING_TOL_M",
    "TargetValue",
    "matches",
    "resolve",
    "same_target",
    "target_value",
    "toward_waypoint",
]
