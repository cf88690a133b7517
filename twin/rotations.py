"""Attitude conversions: ZYX Euler angles, w-first quaternions and rotation matrices.

Conventions (docs/architecture.md §3): Euler angles are ``(roll, pitch, yaw)`` in rad, applied as
``R = Rz(yaw) Ry(pitch) Rx(roll)``; ``R`` maps body FRD vectors to local NED, ``v_ned = R v_frd``.
Quaternions are w-first, ``(w, x, y, z)``, describing the same body-FRD -> NED rotation (MAVLink's
convention). Every function is vectorised over leading dimensions.
"""

from __future__ import annotations

import numpy as np

from twin.errors import ConfigError


def _last_dim(a: np.ndarray | tuple | list, n: int, what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim < 1 or arr.shape[-1] != n:
        raise ConfigError(f"{what} must have a last dimension of {n}, got shape {arr.shape}")
    return arr


def euler_to_quat(rpy_rad: np.ndarray | tuple | list) -> np.ndarray:
    """ZYX Euler angles (..., 3) rad -> unit quaternions (..., 4), w-first, body FRD -> NED."""
    rpy = _last_dim(rpy_rad, 3, "Euler angles")
    half = 0.5 * rpy
    cr, cp, cy = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sr, sp, sy = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    # q = qz(yaw) * qy(pitch) * qx(roll)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return np.stack([w, x, y, z], axis=-1)


def quat_to_euler(q_wxyz: np.ndarray | tuple | list) -> np.ndarray:
    """Quaternions (..., 4), w-first (normalised here) -> ZYX Euler angles (..., 3) rad.

    Roll and yaw are in (-pi, pi], pitch in [-pi/2, pi/2]. A zero quaternion is rejected.
    """
    q = _last_dim(q_wxyz, 4, "a quaternion")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ConfigError("quaternions must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_matrix(rpy_rad: np.ndarray | tuple | list) -> np.ndarray:
    """ZYX Euler angles (..., 3) rad -> rotation matrices (..., 3, 3), body FRD -> NED."""
    rpy = _last_dim(rpy_rad, 3, "Euler angles")
    cr, cp, cy = np.cos(rpy[..., 0]), np.cos(rpy[..., 1]), np.cos(rpy[..., 2])
    sr, sp, sy = np.sin(rpy[..., 0]), np.sin(rpy[..., 1]), np.sin(rpy[..., 2])
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def quat_to_matrix(q_wxyz: np.ndarray | tuple | list) -> np.ndarray:
    """Quaternions (..., 4), w-first (normalised here) -> rotation matrices (..., 3, 3)."""
    q = _last_dim(q_wxyz, 4, "a quaternion")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ConfigError("quaternions must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)
