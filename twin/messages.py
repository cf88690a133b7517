"""Telemetry records: small frozen dataclasses, the bottom layer every other module builds on.

Timestamps are integer nanoseconds on the autopilot's boot clock (``t_ns``). Units and frames are
in the field names; quaternions are w-first. NaN means "unknown" (as in MAVLink). These records
import nothing else of the project.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, fields
from typing import Any, TypeVar

Vec3 = tuple[float, float, float]


_T = TypeVar("_T")


def pickled_by_fields(cls: type[_T]) -> type[_T]:
    """Makes a frozen slots dataclass pickle as ``(cls, its field values)``: the dataclass
    default for slots classes looks the fields up on every call (several times the cost of
    the values themselves), and records cross process boundaries by the ten thousand."""
    names = tuple(f.name for f in fields(cls))  # type: ignore[arg-type]
    get = operator.attrgetter(*names)
    if len(names) > 1:

        def reduce(self: Any) -> tuple[Any, ...]:
            return (cls, get(self))
    else:

        def reduce(self: Any) -> tuple[Any, ...]:
            return (cls, (get(self),))

    cls.__reduce__ = reduce  # type: ignore[method-assign, assignment]
    return cls


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Vehicle type and mode, ~1 Hz."""

    t_ns: int
    vehicle_type: int  # MAV_TYPE, 2 = quadrotor
    autopilot: int  # MAV_AUTOPILOT
    base_mode: int  # MAV_MODE_FLAG bits; 128 = armed
    custom_mode: int
    system_status: int  # MAV_STATE

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & 128)


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class SystemTime:
    """Maps the boot clock to Unix time: ``unix_ns`` at boot time ``t_ns``."""

    t_ns: int
    unix_ns: int


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class Attitude:
    """ZYX Euler angles (rad) and body rates FRD (rad/s)."""

    t_ns: int
    rpy_rad: Vec3
    rates_frd_rps: Vec3


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class AttitudeQuaternion:
    """Attitude as a unit quaternion (w, x, y, z), body FRD to local NED, and body rates."""

    t_ns: int
    q_wxyz: tuple[float, float, float, float]
    rates_frd_rps: Vec3


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class LocalPositionNed:
    """Position (m) and velocity (m/s) in the local NED frame."""

    t_ns: int
    pos_ned_m: Vec3
    vel_ned_mps: Vec3


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class HighresImu:
    """Specific force (m/s^2) and angular rate (rad/s) in body FRD, plus mag and baro."""

    t_ns: int
    accel_frd_mps2: Vec3
    gyro_frd_rps: Vec3
    mag_frd_gauss: Vec3
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class GlobalPosition:
    """WGS-84 position (deg, m above mean sea level), NED velocity (m/s) and heading (rad)."""

    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    rel_alt_m: float  # above home, positive up
    vel_ned_mps: Vec3
    heading_rad: float  # NaN when unknown


_NAN3: Vec3 = (math.nan, math.nan, math.nan)


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class PositionTarget:
    """A setpoint as an autopilot sends it, in the local NED frame: position (m), velocity
    feed-forward (m/s), acceleration feed-forward (m/s^2), yaw (rad) and yaw rate (rad/s).

    Every part may be absent, per component: NaN means "not controlled" (a ``type_mask`` ignore
    bit, a NaN in the message, or a log that does not carry it). A trajectory generator's
    setpoint moves: ``pos_ned_m`` at ``t_ns`` with ``vel_ned_mps`` along it.
    """

    t_ns: int
    pos_ned_m: Vec3
    yaw_rad: float
    vel_ned_mps: Vec3 = _NAN3
    acc_ned_mps2: Vec3 = _NAN3
    yaw_rate_rps: float = math.nan


#: ``GlobalPositionTarget.alt_frame``: what the altitude is measured from.
ALT_MSL, ALT_RELATIVE, ALT_TERRAIN = "msl", "relative", "terrain"


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class GlobalPositionTarget:
    """A setpoint in WGS-84 (POSITION_TARGET_GLOBAL_INT): latitude and longitude (deg), altitude
    (m, positive up) above ``alt_frame`` (``"msl"``, ``"relative"`` to home, or ``"terrain"``),
    and the same feed-forward parts as ``PositionTarget`` (local NED, NaN where absent).

    The estimator maps it into the local frame through the origin its GPS positions use
    (``localise_target``), so both share one frame.
    """

    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    alt_frame: str
    yaw_rad: float
    vel_ned_mps: Vec3 = _NAN3
    acc_ned_mps2: Vec3 = _NAN3
    yaw_rate_rps: float = math.nan


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class Odometry:
    """Position (m, local NED), velocity (m/s, local NED), attitude (w, x, y, z), body rates FRD
    (rad/s), with 1-sigma values per component where the sender gives them (NaN otherwise).

    The adapter rotates a body-frame velocity into NED, so the record is always in the local
    frame. ``pos_sigma_m`` / ``vel_sigma_mps`` / ``rpy_sigma_rad`` come from the MAVLink
    covariance diagonals.
    """

    t_ns: int
    pos_ned_m: Vec3
    vel_ned_mps: Vec3
    q_wxyz: tuple[float, float, float, float]
    rates_frd_rps: Vec3
    pos_sigma_m: Vec3 = (math.nan, math.nan, math.nan)
    vel_sigma_mps: Vec3 = (math.nan, math.nan, math.nan)
    rpy_sigma_rad: Vec3 = (math.nan, math.nan, math.nan)


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class GpsGlobalOrigin:
    """The geodetic origin of the local NED frame (deg, m above mean sea level)."""

    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class TruthState:
    """The simulator's true state (``/truth/state``): 12 components in our state order."""

    t_ns: int
    x: tuple[float, ...]


@pickled_by_fields
@dataclass(frozen=True, slots=True)
class ClockReset:
    """The autopilot clock jumped backwards (a reboot): times before ``t_ns`` are a new epoch.

    Emitted by a source in the stream, before the first message of the new epoch.
    """

    t_ns: int
    previous_t_ns: int


Telemetry = (
    Heartbeat
    | SystemTime
    | Attitude
    | AttitudeQuaternion
    | LocalPositionNed
    | HighresImu
    | GlobalPosition
    | PositionTarget
    | GlobalPositionTarget
    | Odometry
    | GpsGlobalOrigin
)
"""Records that travel as MAVLink messages (each has an encoder and a decoder in adapters)."""

StreamRecord = Telemetry | TruthState | ClockReset
"""Everything a source yields: telemetry, the simulator's truth, and clock-reset markers."""
