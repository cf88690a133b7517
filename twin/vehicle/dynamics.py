"""Open-loop quadrotor dynamics presets: ``xdot = f(x, u)``.

Both presets take the state in component-first layout, ``s`` of shape (12, ...), and the input
``u = [thrust N, tau_x, tau_y, tau_z N m]`` of shape (4, ...), and return (12, ...). The
component-first layout keeps each component contiguous, which is what a batched integrator wants.

- ``rigid-body`` (default): NED velocity, ``vdot = g e3 - (T/m) R e3`` with R = Rz(yaw) Ry(pitch)
  Rx(roll), ZYX Euler kinematics, ``J wdot = -w x Jw + tau``.
- ``paper-plain``: the paper lineage's near-hover simplification: the velocity components obey
  the body-frame equations (Coriolis and gravity in body axes) yet are integrated as world
  velocities, and Euler angle rates equal body rates.

Both have the same hover linearisation (see ``twin.vehicle.lqr``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from twin.errors import ConfigError
from twin.vehicle.presets import VehicleParams

Dynamics = Callable[[np.ndarray, np.ndarray, VehicleParams], np.ndarray]


def rigid_body(s: np.ndarray, u: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """Rigid-body dynamics, component-first: s (12, ...), u (4, ...) -> sdot (12, ...)."""
    g = vehicle.gravity_mps2
    jx, jy, jz = vehicle.inertia_kgm2
    phi, theta, psi = s[6], s[7], s[8]
    p, q, r = s[9], s[10], s[11]
    thrust_over_m = u[0] / vehicle.mass_kg
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    out = np.empty_like(s)
    out[0:3] = s[3:6]
    # vdot = g e3 - (T/m) R e3, R e3 = third column of Rz Ry Rx
    out[3] = -thrust_over_m * (cpsi * sth * cphi + spsi * sphi)
    out[4] = -thrust_over_m * (spsi * sth * cphi - cpsi * sphi)
    out[5] = g - thrust_over_m * (cth * cphi)
    # ZYX Euler kinematics
    qs_rc = q * sphi + r * cphi
    out[6] = p + qs_rc * (sth / cth)
    out[7] = q * cphi - r * sphi
    out[8] = qs_rc / cth
    # J wdot = -w x J w + tau (diagonal J)
    out[9] = ((jy - jz) * q * r + u[1]) / jx
    out[10] = ((jz - jx) * p * r + u[2]) / jy
    out[11] = ((jx - jy) * p * q + u[3]) / jz
    return out


def paper_plain(s: np.ndarray, u: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """The lineage's plain model, component-first: s (12, ...), u (4, ...) -> sdot (12, ...)."""
    g = vehicle.gravity_mps2
    jx, jy, jz = vehicle.inertia_kgm2
    vu, vv, vw = s[3], s[4], s[5]
    phi, theta = s[6], s[7]
    p, q, r = s[9], s[10], s[11]
    cth = np.cos(theta)
    out = np.empty_like(s)
    out[0:3] = s[3:6]
    out[3] = r * vv - q * vw - g * np.sin(theta)
    out[4] = p * vw - r * vu + g * cth * np.sin(phi)
    out[5] = q * vu - p * vv + g * cth * np.cos(phi) - u[0] / vehicle.mass_kg
    out[6:9] = s[9:12]
    out[9] = ((jy - jz) * q * r + u[1]) / jx
    out[10] = ((jz - jx) * p * r + u[2]) / jy
    out[11] = ((jx - jy) * p * q + u[3]) / jz
    return out


#: Dynamics presets by name; ``rigid-body`` is the default.
DYNAMICS: dict[str, Dynamics] = {"rigid-body": rigid_body, "paper-plain": paper_plain}
DEFAULT_PRESET = "rigid-body"


def get_dynamics(preset: str) -> Dynamics:
    """Return the dynamics function registered under ``preset``."""
    try:
        return DYNAMICS[preset]
    except KeyError:
        choices = ", ".join(sorted(DYNAMICS))
        raise ConfigError(f"unknown dynamics preset {preset!r}; choose one of: {choices}") from None
