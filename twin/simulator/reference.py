"""A mission's reference (trajectory setpoint) on the controller's tick grid.

``mission_reference(mission, limits, tick_hz, n_ticks)`` gives (n_ticks + 1, 11) rows in
``twin.vehicle.cascade.REF_FIELDS`` order (position, velocity, acceleration, yaw, yaw rate, NED),
row k at mission time k / tick_hz:

- held setpoints: the active setpoint's position and yaw; velocity, acceleration and yaw rate
  NaN (a GUIDED go-to sends only a position);
- waypoints: the onboard jerk-limited generator (``twin.vehicle.shaping.JerkLimitedGenerator``
  with the vehicle's limits), started at rest at the first setpoint, steered toward the active
  waypoint; yaw from the active waypoint, yaw rate 0;
- circle: the first setpoint held (velocity and acceleration 0) until ``circle.start_s``, then the
  circle with the arc speed ramped by a jerk-limited one-axis shaper (the generator's horizontal
  acceleration and jerk limits); acceleration includes the centripetal part.

The reference depends on time alone (the generators run open loop), so it is computed before the
flight and the same for any vehicle with the same limits.
"""

from __future__ import annotations

import numpy as np

from twin.errors import ConfigError
from twin.simulator.mission import CIRCLE, HELD, WAYPOINTS, Mission
from twin.vehicle.cascade import REF_DIM
from twin.vehicle.shaping import JerkLimitedGenerator, MotionLimits, shape_vel_accel


def _active_indices(mission: Mission, tick_hz: int, n_ticks: int) -> np.ndarray:
    starts = np.array([round(t * tick_hz) for t, _ in mission.setpoints])
    return np.searchsorted(starts, np.arange(n_ticks + 1), side="right") - 1


def mission_reference(
    mission: Mission, limits: MotionLimits, tick_hz: int, n_ticks: int
) -> np.ndarray:
    """The reference at every tick: (n_ticks + 1, 11), NaN where a part is absent."""
    active = _active_indices(mission, tick_hz, n_ticks)
    pos = np.array([sp.pos_ned_m for _, sp in mission.setpoints], dtype=float)
    yaw = np.array([sp.yaw_rad for _, sp in mission.setpoints], dtype=float)
    out = np.full((n_ticks + 1, REF_DIM), np.nan)
    if mission.reference == HELD:
        out[:, 0:3] = pos[active]
        out[:, 9] = yaw[active]
        return out
    dt = 1.0 / tick_hz
    if mission.reference == WAYPOINTS:
        gen = JerkLimitedGenerator(limits, dt, tuple(pos[0]))
        rows = [[*gen.pos, *gen.vel, *gen.accel]]
        goals = pos.tolist()
        for k in range(1, n_ticks + 1):
            p, v, a = gen.step(goals[active[k]])
            rows.append([*p, *v, *a])
        out[:, 0:9] = rows
        out[:, 9] = yaw[active]
        out[:, 10] = 0.0
        return out
    if mission.reference == CIRCLE:
        c = mission.circle
        assert c is not None
        r, cx, cy, cz = c.radius_m, *c.center_ned_m
        k0 = round(c.start_s * tick_hz)
        sign = 1.0 if c.speed_mps > 0 else -1.0
        speed = abs(c.speed_mps)
        s = v = a = 0.0
        arc = np.zeros((n_ticks + 1, 3))  # arc length, speed, tangential acceleration
        for k in range(k0 + 1, n_ticks + 1):
            s += v * dt + 0.5 * a * dt * dt
            v += a * dt
            a = shape_vel_accel(speed, 0.0, v, a, -limits.accel_xy, limits.accel_xy,
                                limits.jerk, dt)  # fmt: skip
            arc[k] = (s, v, a)
        theta = c.start_angle_rad + sign * arc[:, 0] / r
        ct, st = np.cos(theta), np.sin(theta)
        tx, ty = -sign * st, sign * ct  # unit tangent
        out[:, 0] = cx + r * ct
        out[:, 1] = cy + r * st
        out[:, 2] = cz
        out[:, 3] = arc[:, 1] * tx
        out[:, 4] = arc[:, 1] * ty
        out[:, 5] = 0.0
        centripetal = arc[:, 1] ** 2 / r
        out[:, 6] = arc[:, 2] * tx - centripetal * ct
        out[:, 7] = arc[:, 2] * ty - centripetal * st
        out[:, 8] = 0.0
        out[:, 9] = c.yaw_rad
        out[:, 10] = 0.0
        return out
    raise ConfigError(f"unknown mission reference {mission.reference!r}")  # pragma: no cover
