"""Hover linearisation and the LQR gain of the reference controller.

Linearisation about hover (x = 0, T = m g), state order of ``twin.state``: position and angle rows
integrate their rates, ``A[vx, pitch] = -g``, ``A[vy, roll] = +g``; ``B[vz, T] = -1/m``,
``B[p, tau_x] = 1/Jx``, ``B[q, tau_y] = 1/Jy``, ``B[r, tau_z] = 1/Jz``.
"""

from __future__ import annotations

import numpy as np

from twin.state import IP, IPITCH, IQ, IR, IROLL, IVX, IVY, IVZ
from twin.vehicle.presets import ControllerDesign


def hover_linearisation(
    mass_kg: float, inertia_kgm2: tuple[float, float, float], gravity_mps2: float = 9.81
) -> tuple[np.ndarray, np.ndarray]:
    """Return (A (12, 12), B (12, 4)) of the hover linearisation."""
    a = np.zeros((12, 12))
    for i in range(3):
        a[i, 3 + i] = 1.0  # position integrates velocity
        a[6 + i, 9 + i] = 1.0  # angles integrate body rates
    a[IVX, IPITCH] = -gravity_mps2
    a[IVY, IROLL] = gravity_mps2
    b = np.zeros((12, 4))
    b[IVZ, 0] = -1.0 / mass_kg
    b[IP, 1] = 1.0 / inertia_kgm2[0]
    b[IQ, 2] = 1.0 / inertia_kgm2[1]
    b[IR, 3] = 1.0 / inertia_kgm2[2]
    return a, b


def lqr_gain(design: ControllerDesign, gravity_mps2: float = 9.81) -> np.ndarray:
    """LQR gain K (4, 12) from ``control.lqr`` with Q = q I_12, R = r I_4 on the design model."""
    import control  # python-control; imported here so that `twin --help` stays fast

    a, b = hover_linearisation(design.mass_kg, design.inertia_kgm2, gravity_mps2)
    k, _, _ = control.lqr(a, b, design.q_weight * np.eye(12), design.r_weight * np.eye(4))
    return np.asarray(k, dtype=float)
