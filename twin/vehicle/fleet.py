"""Vehicles the simulator can fly, by name: the reference and foreign airframes.

- ``reference``: the shipped model's vehicle, 0.6 kg, LQR (``ClosedLoop.reference()``,
  docs/architecture.md §4); held setpoints fly exactly as they always have (DOP853 truth).
- ``px4-x500``: a 2.0 kg X500-class frame (J = diag(0.0217, 0.0217, 0.040) kg m^2, PX4's
  Gazebo x500), PX4's cascade (``twin.vehicle.cascade.Px4Cascade``) at 400 Hz; its onboard
  trajectory generator (waypoint missions) is jerk-limited at 4 m/s, 3 m/s^2, 4 m/s^3
  (MPC_XY_CRUISE, MPC_ACC_HOR, MPC_JERK_AUTO).
- ``arducopter-heavy``: a 3.5 kg heavy-lift frame (J = diag(0.075, 0.075, 0.13) kg m^2),
  ArduPilot's AC_PosControl / AC_AttitudeControl (``ArduCopterCascade``) at 400 Hz; its target
  shaping and waypoint generator use 4 m/s, 2 m/s^2, 4 m/s^3, ANGLE_MAX 30 deg.

``get_vehicle(name)`` returns a ``ClosedLoop`` (reference) or a ``ForeignVehicle``; an unknown
name raises ``ConfigError`` listing the valid ones. ``LqrTracker`` lets the reference LQR follow a
moving reference (position and velocity) in the fixed-rate simulation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from twin.errors import ConfigError
from twin.vehicle.cascade import (
    ArduCopterCascade,
    ArduCopterGains,
    ControllerState,
    Px4Cascade,
    Px4Gains,
)
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.presets import VehicleParams
from twin.vehicle.shaping import MotionLimits

#: The controllers' default tick rate (Hz): zero-order hold between ticks.
CONTROLLER_RATE_HZ = 400

X500 = VehicleParams(mass_kg=2.0, inertia_kgm2=(0.0217, 0.0217, 0.040))
HEAVY = VehicleParams(mass_kg=3.5, inertia_kgm2=(0.075, 0.075, 0.13))

#: Onboard trajectory generators (waypoint and circle missions).
PX4_TRAJECTORY = MotionLimits(
    vel_xy=4.0, accel_xy=3.0, jerk=4.0, vel_up=2.0, vel_down=1.5, accel_up=3.0, accel_down=2.0
)
ARDUCOPTER_TRAJECTORY = ArduCopterGains().shaping
#: The reference vehicle has no onboard generator; these limits fly it on moving references.
REFERENCE_TRAJECTORY = MotionLimits(
    vel_xy=2.0, accel_xy=1.0, jerk=1.0, vel_up=1.0, vel_down=1.0, accel_up=1.0, accel_down=1.0
)


class LqrTracker:
    """The reference LQR toward a moving setpoint: ``u = [m g, 0, 0, 0] - K e`` with ``e`` the
    state relative to (reference position, reference velocity, reference yaw) in the
    reference's heading frame; the yaw error is taken the short way at every tick."""

    kind = "lqr"

    def __init__(self, closed_loop: ClosedLoop, rate_hz: int) -> None:
        self.closed_loop = closed_loop
        self.vehicle = closed_loop.vehicle
        self.rate_hz = int(rate_hz)
        self._gain = np.asarray(closed_loop.gain, dtype=float).tolist()
        self._u0 = closed_loop.vehicle.hover_thrust_n

    def init(self, x: list[float], ref: list[float]) -> ControllerState:
        return ControllerState(yaw_hold=x[8])

    def error(self, x: list[float], ref: list[float], st: ControllerState) -> list[float]:
        """The state relative to the reference, in the reference's heading frame."""
        pos = [ref[i] if ref[i] == ref[i] else x[i] for i in range(3)]
        vel = [x[3 + i] - (ref[3 + i] if ref[3 + i] == ref[3 + i] else 0.0) for i in range(3)]
        yaw_ref = ref[9] if ref[9] == ref[9] else st.yaw_hold
        yaw_sp = x[8] + math.remainder(yaw_ref - x[8], 2.0 * math.pi)
        c, s = math.cos(yaw_sp), math.sin(yaw_sp)
        dx, dy = x[0] - pos[0], x[1] - pos[1]
        return [
            c * dx + s * dy, -s * dx + c * dy, x[2] - pos[2],
            c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1], vel[2],
            x[6], x[7], x[8] - yaw_sp, x[9], x[10], x[11],
        ]  # fmt: skip

    def step(self, st: ControllerState, x: list[float], ref: list[float], dt: float) -> list[float]:
        e = self.error(x, ref, st)
        u = [sum(k * v for k, v in zip(row, e, strict=True)) for row in self._gain]
        st.ticks += 1
        return [self._u0 - u[0], -u[1], -u[2], -u[3]]


@dataclass(frozen=True, eq=False)
class ForeignVehicle:
    """An airframe with an autopilot's cascade, flown at the controller's rate.

    ``controller`` has ``init(x, ref) -> ControllerState`` and ``step(state, x, ref, dt) -> u``;
    ``trajectory`` the limits of its onboard trajectory generator (waypoints, circles).
    """

    name: str
    controller: Px4Cascade | ArduCopterCascade | LqrTracker
    trajectory: MotionLimits
    description: str = ""
    preset: str = "rigid-body"

    @property
    def vehicle(self) -> VehicleParams:
        return self.controller.vehicle

    @property
    def controller_rate_hz(self) -> int:
        return self.controller.rate_hz

    def with_rate(self, rate_hz: int) -> ForeignVehicle:
        """The same vehicle with its controller run at ``rate_hz``."""
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, int) or rate_hz <= 0:
            raise ConfigError(f"the controller rate must be a positive integer (Hz), got {rate_hz}")
        c = self.controller
        if isinstance(c, LqrTracker):
            new = LqrTracker(c.closed_loop, rate_hz)
        else:
            new = type(c)(c.vehicle, c.gains, rate_hz)
        return replace(self, controller=new)


def px4_x500(rate_hz: int = CONTROLLER_RATE_HZ) -> ForeignVehicle:
    """2.0 kg X500 frame with PX4's cascade."""
    return ForeignVehicle(
        "px4-x500",
        Px4Cascade(X500, Px4Gains(), rate_hz),
        PX4_TRAJECTORY,
        "2.0 kg X500, PX4 cascade (P pos, PID vel, P att, PID rates), jerk-limited generator",
    )


def arducopter_heavy(rate_hz: int = CONTROLLER_RATE_HZ) -> ForeignVehicle:
    """3.5 kg heavy-lift frame with ArduPilot's position and attitude controllers."""
    return ForeignVehicle(
        "arducopter-heavy",
        ArduCopterCascade(HEAVY, ArduCopterGains(), rate_hz),
        ARDUCOPTER_TRAJECTORY,
        "3.5 kg heavy frame, ArduPilot AC_PosControl (jerk-limited shaping, sqrt controller)",
    )


def reference_tracker(rate_hz: int = CONTROLLER_RATE_HZ) -> ForeignVehicle:
    """The reference vehicle's LQR following a moving reference (fixed-rate simulation)."""
    return ForeignVehicle(
        "reference",
        LqrTracker(ClosedLoop.reference(), rate_hz),
        REFERENCE_TRAJECTORY,
        "the reference 0.6 kg vehicle, LQR tracking position and velocity",
    )


Vehicle = ClosedLoop | ForeignVehicle

#: Vehicles by name; ``reference`` is the default.
VEHICLES: dict[str, Callable[[], Vehicle]] = {
    "reference": ClosedLoop.reference,
    "px4-x500": px4_x500,
    "arducopter-heavy": arducopter_heavy,
}
DEFAULT_VEHICLE = "reference"

#: One line per vehicle, for ``--help``.
VEHICLE_HELP: dict[str, str] = {
    "reference": "0.6 kg, LQR (the shipped model's training vehicle)",
    "px4-x500": "2.0 kg, PX4-style cascade, jerk-limited trajectory generator",
    "arducopter-heavy": "3.5 kg, ArduPilot-style sqrt position controller, jerk-limited shaping",
}


def get_vehicle(name: str) -> Vehicle:
    """The vehicle registered under ``name``."""
    try:
        factory = VEHICLES[name]
    except (KeyError, TypeError):
        choices = ", ".join(VEHICLES)
        raise ConfigError(f"unknown vehicle {name!r}; choose one of: {choices}") from None
    return factory()
