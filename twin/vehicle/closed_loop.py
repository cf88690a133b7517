"""The closed loop: the reference vehicle under LQR state feedback, ``xdot = f(x)``.

``u = [m g, 0, 0, 0] - K e`` where ``e`` is the state relative to the setpoint in the setpoint's
heading frame (``twin.frames``) and m the vehicle's own mass, so that the hover at the setpoint is
an equilibrium. With the origin as setpoint this is the paper's autonomous system with x = 0 the
equilibrium; toward any other setpoint it is the same closed loop in relative coordinates.

The yaw error is ``yaw - yaw_sp`` unwrapped, as in the paper's lineage (``u = u0 - K (x - x_sp)``),
so that f is smooth everywhere: a wrapped error jumps at +-pi and makes trajectories that reach
it chatter there. To turn the short way, give the setpoint's yaw within pi of the vehicle's
(``twin.frames.nearest_heading``), as the simulator does whenever a setpoint becomes active.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twin.frames import ORIGIN, Setpoint, to_setpoint_frame_cf
from twin.vehicle.dynamics import DEFAULT_PRESET, Dynamics, get_dynamics
from twin.vehicle.lqr import lqr_gain
from twin.vehicle.presets import (
    REFERENCE_CONTROLLER,
    REFERENCE_VEHICLE,
    ControllerDesign,
    VehicleParams,
)


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """A vehicle, a dynamics preset and an LQR gain: the autonomous system the operator learns."""

    vehicle: VehicleParams
    preset: str
    gain: np.ndarray  # (4, 12)
    design: ControllerDesign = REFERENCE_CONTROLLER
    _dynamics: Dynamics = field(init=False, repr=False)
    _u0: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        gain = np.asarray(self.gain, dtype=float)
        if gain.shape != (4, 12):
            raise ValueError(f"the gain must be 4 x 12, got {gain.shape}")
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "_dynamics", get_dynamics(self.preset))
        object.__setattr__(self, "_u0", np.array([self.vehicle.hover_thrust_n, 0.0, 0.0, 0.0]))

    @classmethod
    def reference(
        cls,
        preset: str = DEFAULT_PRESET,
        vehicle: VehicleParams = REFERENCE_VEHICLE,
        design: ControllerDesign = REFERENCE_CONTROLLER,
    ) -> ClosedLoop:
        """The paper's closed loop: LQR (Q = I, R = 100 I) designed on ``design``."""
        get_dynamics(preset)  # fail early, before the (slower) LQR solve
        return cls(vehicle, preset, lqr_gain(design, vehicle.gravity_mps2), design)

    def control_cf(self, s: np.ndarray, setpoint: Setpoint = ORIGIN) -> np.ndarray:
        """Control input u (4, ...) for component-first states s (12, ...)."""
        e = to_setpoint_frame_cf(s, setpoint, wrap_yaw=False)
        u0 = self._u0.reshape((4,) + (1,) * (s.ndim - 1))
        return u0 - np.tensordot(self.gain, e, axes=(1, 0))

    def rhs_cf(self, s: np.ndarray, setpoint: Setpoint = ORIGIN) -> np.ndarray:
        """Closed-loop derivative, component-first: s (12, ...) -> sdot (12, ...)."""
        return self._dynamics(s, self.control_cf(s, setpoint), self.vehicle)

    def rhs(self, x: np.ndarray, setpoint: Setpoint = ORIGIN) -> np.ndarray:
        """Closed-loop derivative f(x) for states x (..., 12) -> (..., 12)."""
        s = np.moveaxis(np.asarray(x, dtype=float), -1, 0)
        return np.moveaxis(self.rhs_cf(s, setpoint), 0, -1)

    def control(self, x: np.ndarray, setpoint: Setpoint = ORIGIN) -> np.ndarray:
        """Control input u (..., 4) = [thrust N, torques N m] for states x (..., 12)."""
        s = np.moveaxis(np.asarray(x, dtype=float), -1, 0)
        return np.moveaxis(self.control_cf(s, setpoint), 0, -1)

    def linearised(self) -> np.ndarray:
        """Closed-loop matrix A - B K (12, 12) of the *vehicle's* hover linearisation."""
        from twin.vehicle.lqr import hover_linearisation

        a, b = hover_linearisation(
            self.vehicle.mass_kg, self.vehicle.inertia_kgm2, self.vehicle.gravity_mps2
        )
        return a - b @ self.gain
