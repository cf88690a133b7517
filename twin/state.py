"""The 12-D state vector convention, shared by every part of the core.

``x = [x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r]``: position (m) and velocity (m/s) in a
local NED frame, ZYX Euler angles (rad), body rates FRD (rad/s).
"""

from __future__ import annotations

import math

import numpy as np

STATE_NAMES: tuple[str, ...] = (
    "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r",
)  # fmt: skip
STATE_UNITS: tuple[str, ...] = (
    "m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad", "rad", "rad/s", "rad/s", "rad/s",
)  # fmt: skip
STATE_DIM = 12

#: Component groups for error reports: name -> slice into the state vector.
GROUPS: dict[str, slice] = {
    "position": slice(0, 3),
    "velocity": slice(3, 6),
    "attitude": slice(6, 9),
    "rates": slice(9, 12),
}

IX, IY, IZ, IVX, IVY, IVZ, IROLL, IPITCH, IYAW, IP, IQ, IR = range(12)

#: The paper's sampling box for initial conditions: |component| <= bound.
PAPER_BOX: np.ndarray = np.array([2.0] * 3 + [2.0] * 3 + [np.pi / 4] * 3 + [5.0] * 3, dtype=float)


_TWO_PI = 2.0 * math.pi


def wrap_float(a: float) -> float:
    """``wrap_angle`` for one float (rad -> (-pi, pi]), without numpy: the same IEEE operations,
    for per-record code."""
    return math.pi - (math.pi - a) % _TWO_PI


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (rad) to (-pi, pi]."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
    return float(w) if np.ndim(w) == 0 else w
