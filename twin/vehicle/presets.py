"""The reference quadrotor and its controller-side design parameters, as frozen records.

Reference vehicle (the paper's, after Romagnoli et al. 2023, "Software rejuvenation for safe
operation of cyber-physical systems"): mass 0.6 kg, Jx = Jy = 9.169e-3, Jz = 1.0081e-2 kg m^2.
The LQR is designed on the hover linearisation with the lineage's controller-side parameters
(m = 0.8 kg, Jx = Jy = 0.005, Jz = 0.009 kg m^2), Q = I_12, R = 100 I_4.
"""

from __future__ import annotations

from dataclasses import dataclass

from twin.errors import ConfigError


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body parameters of a quadrotor (SI units)."""

    mass_kg: float = 0.6
    gravity_mps2: float = 9.81
    inertia_kgm2: tuple[float, float, float] = (9.169e-3, 9.169e-3, 1.0081e-2)

    def __post_init__(self) -> None:
        if not self.mass_kg > 0:
            raise ConfigError(f"vehicle mass must be positive, got {self.mass_kg} kg")
        if len(self.inertia_kgm2) != 3 or not all(j > 0 for j in self.inertia_kgm2):
            raise ConfigError(f"inertia must be three positive values, got {self.inertia_kgm2}")

    @property
    def hover_thrust_n(self) -> float:
        """Thrust (N) that balances gravity."""
        return self.mass_kg * self.gravity_mps2


@dataclass(frozen=True)
class ControllerDesign:
    """Parameters the LQR is designed with (they need not equal the vehicle's)."""

    mass_kg: float = 0.8
    inertia_kgm2: tuple[float, float, float] = (0.005, 0.005, 0.009)
    q_weight: float = 1.0
    r_weight: float = 100.0

    def __post_init__(self) -> None:
        if not self.mass_kg > 0 or not all(j > 0 for j in self.inertia_kgm2):
            raise ConfigError("controller design mass and inertia must be positive")
        if not (self.q_weight > 0 and self.r_weight > 0):
            raise ConfigError("LQR weights must be positive")


REFERENCE_VEHICLE = VehicleParams()
REFERENCE_CONTROLLER = ControllerDesign()
