"""Jerk-limited shaping of a reference, after ArduPilot's ``AP_Math/control.cpp``.

Pure-Python floats (one vehicle, one tick at a time: no numpy overhead per call).

- ``sqrt_controller(error, p, second_ord_lim, dt)``: linear (gain ``p``) near zero, a square root
  of the error further out, so that the correction never asks more than ``second_ord_lim`` of the
  next derivative; clipped so as not to overshoot the error within one step ``dt``.
- ``shape_pos_vel_accel`` (one axis, asymmetric limits) and ``shape_pos_vel_accel_vec`` (a vector,
  one limit on its length): from a shaped state (pos, vel, accel) toward an input (pos, vel, accel),
  with velocity, acceleration and jerk limits; the acceleration changes by at most ``jerk_max dt``
  per step (the jerk limit is exact); velocity and acceleration approach their limits without
  overshoot in continuous time (a discrete step may pass them by a fraction of ``jerk_max dt``).
- ``JerkLimitedGenerator``: a trajectory generator built on them: horizontal (vector) and vertical
  (axis) shaping toward a goal position, advanced at a fixed rate, giving the position, velocity and
  acceleration feed-forward a trajectory setpoint carries (PX4 ``trajectory_setpoint``, ArduPilot
  PSCN/PSCE/PSCD "desired").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from twin.errors import ConfigError


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """ArduPilot's ``sqrt_controller`` for one axis."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error) if error else 0.0
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            rate = math.sqrt(2.0 * second_ord_lim * (error - 0.5 * linear_dist))
        elif error < -linear_dist:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - 0.5 * linear_dist))
        else:
            rate = error * p
    if dt > 0.0:
        bound = abs(error) / dt
        rate = min(max(rate, -bound), bound)
    return rate


def sqrt_controller_vec(
    error: list[float], p: float, second_ord_lim: float, dt: float
) -> list[float]:
    """The vector form: the correction is along the error, its length as for ``|error|``."""
    norm = math.sqrt(sum(e * e for e in error))
    if norm == 0.0:
        return [0.0] * len(error)
    scale = sqrt_controller(norm, p, second_ord_lim, dt) / norm
    return [e * scale for e in error]


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _limit_length(v: list[float], limit: float) -> list[float]:
    norm = math.sqrt(sum(c * c for c in v))
    if limit > 0.0 and norm > limit:
        s = limit / norm
        return [c * s for c in v]
    return v


def shape_vel_accel(
    vel_input: float,
    accel_input: float,
    vel: float,
    accel: float,
    accel_min: float,
    accel_max: float,
    jerk_max: float,
    dt: float,
) -> float:
    """One axis: the new (jerk-limited) acceleration that drives ``vel`` toward ``vel_input``."""
    vel_error = vel_input - vel
    kpa = jerk_max / accel_max if vel_error > 0.0 else jerk_max / -accel_min
    accel_target = _clip(sqrt_controller(vel_error, kpa, jerk_max, dt), accel_min, accel_max)
    accel_target = _clip(accel_target + accel_input, accel_min, accel_max)
    return accel + _clip(accel_target - accel, -jerk_max * dt, jerk_max * dt)


def shape_pos_vel_accel(
    pos_input: float,
    vel_input: float,
    accel_input: float,
    pos: float,
    vel: float,
    accel: float,
    vel_min: float,
    vel_max: float,
    accel_min: float,
    accel_max: float,
    jerk_max: float,
    dt: float,
    approach: float = 0.5,
    lead_s: float = 0.0,
) -> float:
    """One axis: the new acceleration driving (pos, vel) toward (pos_input, vel_input).

    ``*_min`` < 0 < ``*_max``. Returns the acceleration; advance pos and vel with it
    (``advance``). ``approach`` (ArduPilot: 0.5) scales the braking acceleration and gain of the
    position stage; ``lead_s`` (ArduPilot: 0) aims at where the velocity will have carried the
    position that much later, which anticipates the jerk-limited braking (no overshoot)."""
    pos_error = pos_input - pos - (vel - vel_input) * lead_s
    if pos_error > 0.0:
        accel_tc_max, kpv = -approach * accel_min, approach * jerk_max / -accel_min
    else:
        accel_tc_max, kpv = approach * accel_max, approach * jerk_max / accel_max
    vel_target = _clip(sqrt_controller(pos_error, kpv, accel_tc_max, dt), vel_min, vel_max)
    vel_target = _clip(vel_target + vel_input, vel_min, vel_max)
    return shape_vel_accel(vel_target, accel_input, vel, accel, accel_min, accel_max, jerk_max, dt)


def shape_pos_vel_accel_vec(
    pos_input: list[float],
    vel_input: list[float],
    accel_input: list[float],
    pos: list[float],
    vel: list[float],
    accel: list[float],
    vel_max: float,
    accel_max: float,
    jerk_max: float,
    dt: float,
    approach: float = 0.5,
    lead_s: float = 0.0,
) -> list[float]:
    """Vector form (ArduPilot's ``_xy``): limits on the lengths of velocity, acceleration and
    the acceleration's change; returns the new acceleration. ``approach`` and ``lead_s`` as in
    ``shape_pos_vel_accel``."""
    n = len(pos)
    pos_error = [pos_input[i] - pos[i] - (vel[i] - vel_input[i]) * lead_s for i in range(n)]
    vel_target = sqrt_controller_vec(
        pos_error, approach * jerk_max / accel_max, approach * accel_max, dt
    )
    vel_target = _limit_length(vel_target, vel_max)
    vel_target = _limit_length([vel_target[i] + vel_input[i] for i in range(n)], vel_max)
    vel_error = [vel_target[i] - vel[i] for i in range(n)]
    accel_target = _limit_length(
        sqrt_controller_vec(vel_error, jerk_max / accel_max, jerk_max, dt), accel_max
    )
    accel_target = _limit_length([accel_target[i] + accel_input[i] for i in range(n)], accel_max)
    delta = _limit_length([accel_target[i] - accel[i] for i in range(n)], jerk_max * dt)
    return [accel[i] + delta[i] for i in range(n)]


def advance(pos: float, vel: float, accel: float, dt: float) -> tuple[float, float]:
    """ArduPilot's ``update_pos_vel_accel``: constant acceleration over ``dt``."""
    return pos + vel * dt + 0.5 * accel * dt * dt, vel + accel * dt


@dataclass(frozen=True)
class MotionLimits:
    """Limits of a trajectory generator or a reference shaper (SI, NED: z down).

    ``vel_xy`` / ``accel_xy`` / ``jerk`` apply to the horizontal vector's length;
    ``vel_up`` / ``vel_down`` and ``accel_up`` / ``accel_down`` to the vertical axis (positive
    numbers); ``jerk`` to both.
    """

    vel_xy: float
    accel_xy: float
    jerk: float
    vel_up: float
    vel_down: float
    accel_up: float
    accel_down: float

    def __post_init__(self) -> None:
        for name in ("vel_xy", "accel_xy", "jerk", "vel_up", "vel_down", "accel_up", "accel_down"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"motion limit {name} must be a positive number, got {v}")


class JerkLimitedGenerator:
    """A jerk-limited trajectory generator toward a goal position (m, NED), one tick at a time.

    ``state`` is ``[pos (3), vel (3), accel (3)]``; ``step(goal)`` advances it by ``dt`` (update
    then shape, as ArduPilot's ``input_pos_xyz``) and returns the new state. Starting at rest, the
    path to a goal is a straight line (the horizontal and vertical parts are shaped separately, so a
    climbing leg may curve a little). Unlike ArduPilot's target shaping (which may pass a goal by
    a few per cent of the leg), the position stage brakes earlier (``APPROACH``, ``LEAD``), so the
    generator stops at the waypoint (within a millimetre).
    """

    #: The position stage's braking share and anticipation (in units of accel / jerk).
    APPROACH = 0.4
    LEAD = 0.5

    def __init__(self, limits: MotionLimits, dt: float, pos: tuple[float, float, float]) -> None:
        if not dt > 0:
            raise ConfigError(f"the generator's step must be positive, got {dt}")
        self.limits = limits
        self.dt = float(dt)
        self.pos = [float(v) for v in pos]
        self.vel = [0.0, 0.0, 0.0]
        self.accel = [0.0, 0.0, 0.0]

    def step(
        self,
        goal: tuple[float, float, float] | list[float],
        vel_input: tuple[float, float, float] = (0.0, 0.0, 0.0),
        accel_input: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> tuple[list[float], list[float], list[float]]:
        """Advance one tick toward ``goal`` (itself possibly moving); returns (pos, vel, accel)."""
        lim, dt = self.limits, self.dt
        p, v, a = self.pos, self.vel, self.accel
        for i in range(3):
            p[i], v[i] = advance(p[i], v[i], a[i], dt)
        lead_xy = self.LEAD * lim.accel_xy / lim.jerk
        lead_z = self.LEAD * max(lim.accel_up, lim.accel_down) / lim.jerk
        a[0], a[1] = shape_pos_vel_accel_vec(
            [goal[0], goal[1]], [vel_input[0], vel_input[1]], [accel_input[0], accel_input[1]],
            [p[0], p[1]], [v[0], v[1]], [a[0], a[1]], lim.vel_xy, lim.accel_xy, lim.jerk, dt,
            self.APPROACH, lead_xy,
        )  # fmt: skip
        a[2] = shape_pos_vel_accel(
            goal[2], vel_input[2], accel_input[2], p[2], v[2], a[2],
            -lim.vel_up, lim.vel_down, -lim.accel_up, lim.accel_down, lim.jerk, dt,
            self.APPROACH, lead_z,
        )  # fmt: skip
        return p, v, a
