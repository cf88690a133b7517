"""Setpoints and the setpoint-relative frame (docs/architecture.md §3).

The operator sees the state relative to the active setpoint (p_sp, yaw_sp): position error and
velocity rotated into the setpoint's heading frame, ``Rz(-yaw_sp) (p - p_sp)`` and
``Rz(-yaw_sp) v``, yaw - yaw_sp wrapped to (-pi, pi], roll, pitch and body rates unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.state import wrap_angle


@dataclass(frozen=True)
class Setpoint:
    """A position (m, local NED) and heading (rad) the vehicle is driven to, moving at
    ``vel_ned_mps`` (m/s, the velocity feed-forward of a trajectory reference; zero for a held
    setpoint) and accelerating at ``acc_ned_mps2`` (m/s^2, its acceleration feed-forward): at
    ``tau`` s later the reference is at ``pos_ned_m + vel_ned_mps tau + acc_ned_mps2 tau^2 / 2``.
    """

    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_ned_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        values = (*self.pos_ned_m, self.yaw_rad, *self.vel_ned_mps, *self.acc_ned_mps2)
        sizes = (len(self.pos_ned_m), len(self.vel_ned_mps), len(self.acc_ned_mps2))
        if sizes != (3, 3, 3) or not np.all(np.isfinite(values)):
            raise ValueError(
                "a setpoint needs three finite coordinates, a yaw, a velocity and an "
                f"acceleration, got {values}"
            )

    @property
    def moving(self) -> bool:
        """Whether the reference moves (a non-zero velocity or acceleration feed-forward)."""
        return any(v != 0.0 for v in (*self.vel_ned_mps, *self.acc_ned_mps2))


ORIGIN = Setpoint()


def _rotate_xy(x: np.ndarray, y: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the planar vectors (x, y) by ``angle`` (rad) about +z (NED down)."""
    c, s = np.cos(angle), np.sin(angle)
    return c * x - s * y, s * x + c * y


def _swap(x: np.ndarray, source: int, destination: int) -> np.ndarray:
    """``np.moveaxis(x, source, destination)`` with source and destination the first and the
    last axis: for the (12,) and (l, 12) arrays of a forecast that is the view ``x.T``, without
    moveaxis's checks (which cost more than the arithmetic here, once per forecast)."""
    return x.T if x.ndim in (1, 2) else np.moveaxis(x, source, destination)


def to_setpoint_frame_cf(s: np.ndarray, sp: Setpoint, wrap_yaw: bool = True) -> np.ndarray:
    """Component-first state (12, ...) in the local frame -> setpoint-relative (12, ...).

    With ``wrap_yaw=False`` the yaw error is ``yaw - yaw_sp`` as it is (continuous in yaw).
    """
    e = s.copy()
    px, py, pz = sp.pos_ned_m
    e[0], e[1] = _rotate_xy(s[0] - px, s[1] - py, -sp.yaw_rad)
    e[2] = s[2] - pz
    e[3], e[4] = _rotate_xy(s[3], s[4], -sp.yaw_rad)
    e[8] = wrap_angle(s[8] - sp.yaw_rad) if wrap_yaw else s[8] - sp.yaw_rad
    return e


def to_setpoint_frame(x: np.ndarray, sp: Setpoint) -> np.ndarray:
    """States (..., 12) in the local NED frame -> setpoint-relative states (..., 12)."""
    x = np.asarray(x, dtype=float)
    return _swap(to_setpoint_frame_cf(_swap(x, -1, 0), sp), 0, -1)


def from_setpoint_frame(e: np.ndarray, sp: Setpoint) -> np.ndarray:
    """Setpoint-relative states (..., 12) -> local NED states (..., 12).

    Yaw is mapped back as ``e_yaw + yaw_sp`` without wrapping, so a trajectory stays continuous;
    wrap it with ``twin.state.wrap_angle`` where a wrapped value is wanted.
    """
    e = np.asarray(e, dtype=float)
    s = _swap(e, -1, 0).copy()
    px, py, pz = sp.pos_ned_m
    x, y = _rotate_xy(s[0], s[1], sp.yaw_rad)
    s[0], s[1], s[2] = x + px, y + py, s[2] + pz
    s[3], s[4] = _rotate_xy(s[3], s[4], sp.yaw_rad)
    s[8] = s[8] + sp.yaw_rad
    return _swap(s, 0, -1)


def nearest_heading(sp: Setpoint, yaw_rad: float) -> Setpoint:
    """The same setpoint with its yaw shifted by a multiple of 2 pi to within pi of ``yaw_rad``.

    A controller whose yaw error is continuous turns the short way toward this representative.
    """
    yaw = float(yaw_rad) + float(wrap_angle(sp.yaw_rad - float(yaw_rad)))
    return Setpoint(sp.pos_ned_m, yaw, sp.vel_ned_mps, sp.acc_ned_mps2)


def rotate_about_z(x: np.ndarray, angle: float) -> np.ndarray:
    """Rotate states (..., 12) about the z axis by ``angle`` (rad): position, velocity, yaw.

    This is the paper's rotation of an initial condition; yaw is wrapped to (-pi, pi].
    """
    x = np.asarray(x, dtype=float)
    s = _swap(x, -1, 0).copy()
    s[0], s[1] = _rotate_xy(s[0], s[1], angle)
    s[3], s[4] = _rotate_xy(s[3], s[4], angle)
    s[8] = wrap_angle(s[8] + angle)
    return _swap(s, 0, -1)
