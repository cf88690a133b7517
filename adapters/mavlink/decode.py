"""MAVLink 2 messages (pymavlink, common dialect) → ``twin.messages`` records.

One function per message name in the registry ``DECODERS``; each takes the pymavlink message and
the ``SystemClock`` of the system that sent it, and returns a record, or None when the message
is well formed but carries no state the twin uses (a ground station's HEARTBEAT, a GPS without a
fix, a velocity-only setpoint). A message whose fields are unusable raises ``InvalidMessage``
(counted ``invalid``); one whose time cannot be put on the boot clock raises ``UntimedMessage``
(counted ``untimed``). ``MavlinkDecoder`` applies the registry and keeps the counts.

Units (the MAVLink message definitions):

- ``time_boot_ms`` (ms) x 1e6 → ns on the boot clock. ``time_usec`` is boot time or Unix time,
  told apart by size: above ``UNIX_USEC_MIN`` (1e15 µs, ~31.7 years) it is Unix time, mapped to
  the boot clock with the latest SYSTEM_TIME of that system (Unix minus boot); before the first
  SYSTEM_TIME such a message is untimed. Messages without a time field (HEARTBEAT, and
  GPS_GLOBAL_ORIGIN with ``time_usec`` 0) get the latest boot time seen from that system.
- SCALED_IMU / SCALED_IMU2 / SCALED_IMU3: mG → m/s² (x g0 / 1000), mrad/s → rad/s, mgauss →
  gauss; temperature cdegC (0 = not provided → NaN). ArduPilot's RAW_IMU carries the same
  scaled units (it fills RAW_IMU from the same scaled sensor values), so it is decoded the same
  way. Pressure and pressure altitude are NaN (those messages do not carry them).
- GLOBAL_POSITION_INT: degE7, mm (MSL and relative), cm/s NED, heading cdeg (UINT16_MAX =
  unknown → NaN). lat = lon = 0 is how autopilots say "no position yet" → None.
- GPS_RAW_INT: degE7, mm MSL; ground speed ``vel`` (cm/s) along course ``cog`` (cdeg) as north
  and east velocity, down unknown (NaN); either one UINT16_MAX → NaN; heading from the ``yaw``
  field (cdeg, 0 = not available → NaN, 36000 = north); relative altitude NaN; fix_type < 2D
  → None.
- ATTITUDE_QUATERNION: q1..q4 are w, x, y, z (MAVLink is w-first, as the records are).
- ODOMETRY: pose in ``frame_id`` (LOCAL_NED, or LOCAL_FRD taken as the local frame), velocity in
  ``child_frame_id`` (LOCAL_NED / LOCAL_FRD / BODY_NED as they are; BODY_FRD rotated to NED with
  the message's attitude); covariances (21-element upper triangles, row-major) → 1-sigma from
  their diagonals (velocity ones rotated with the velocity); a NaN first element means the whole
  covariance is unknown → NaN sigmas.
- POSITION_TARGET_LOCAL_NED / POSITION_TARGET_GLOBAL_INT (docs/architecture.md §6): ``type_mask``
  bits mean IGNORE (1/2/4 position, 8/16/32 velocity, 64/128/256 acceleration, 512 "the
  acceleration is a force", 1024 yaw, 2048 yaw rate); every ignored or NaN component is NaN in
  the record (PositionTarget / GlobalPositionTarget), and a target with no position, velocity
  or acceleration left is None. Local targets: frame LOCAL_NED only (offset and body frames →
  None: not supported). Global targets: degE7 lat/lon (0, 0 = none), altitude in m above MSL
  (frames GLOBAL, GLOBAL_INT), home (GLOBAL_RELATIVE_ALT[_INT]) or terrain
  (GLOBAL_TERRAIN_ALT[_INT]); other frames → None. The estimator maps them into its local frame.

NaN in a field the estimator uses (position, velocity, attitude, rates, accelerations) and
absurd values (|position| > 1e6 m, |velocity| > 1e3 m/s, |rate| > 100 rad/s, a quaternion whose
norm is not 1 within 1e-3) make a message invalid. NaN stays only where the record documents it
as "unknown" (sigmas, mag/baro/temperature, GPS velocity and heading, setpoint yaw).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Final, NamedTuple

import numpy as np

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.messages import (
    ALT_MSL,
    ALT_RELATIVE,
    ALT_TERRAIN,
    Attitude,
    AttitudeQuaternion,
    GlobalPosition,
    GlobalPositionTarget,
    GpsGlobalOrigin,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Odometry,
    PositionTarget,
    StreamRecord,
    SystemTime,
    Vec3,
)
from twin.rotations import quat_to_matrix
from twin.stream.source import SourceStats

UNIX_USEC_MIN: Final = 10**15  # time_usec above this is Unix time (µs), below it boot time
UINT16_MAX: Final = 0xFFFF
G0_MPS2: Final = 9.80665  # standard gravity: 1 mG = G0 / 1000 m/s^2

POS_LIMIT_M: Final = 1e6
VEL_LIMIT_MPS: Final = 1e3
RATE_LIMIT_RPS: Final = 100.0
ACCEL_LIMIT_MPS2: Final = 2e3  # ~200 g
ANGLE_LIMIT_RAD: Final = 2.0 * math.pi
QUAT_NORM_TOL: Final = 1e-3

#: Indices of the diagonal in a MAVLink 6x6 upper-triangular covariance (21 elements).
COVARIANCE_DIAGONAL: Final = (0, 6, 11, 15, 18, 20)


class InvalidMessage(Exception):  # noqa: N818 - the name says what it is
    """A message whose fields are unusable (NaN where a value is required, absurd values).

    Internal to the adapters: sources count it as ``invalid`` and go on."""


class UntimedMessage(Exception):  # noqa: N818
    """A message whose time cannot be put on the boot clock yet (a Unix ``time_usec`` before
    any SYSTEM_TIME, a HEARTBEAT before any timed message). Counted ``untimed``."""


@dataclass
class SystemClock:
    """What is known of one system's clocks: its Unix-minus-boot offset (from SYSTEM_TIME) and
    the latest boot time it reported. Decoders turn message times into boot ns through it."""

    unix_minus_boot_ns: int | None = None
    latest_boot_ns: int | None = None
    derived: bool = field(default=False, repr=False)  # set when now() gave the last time

    def boot_ms(self, time_boot_ms: int) -> int:
        """``time_boot_ms`` → boot ns."""
        boot_ns = int(time_boot_ms) * 1_000_000
        self.latest_boot_ns = boot_ns
        return boot_ns

    def usec(self, time_usec: int) -> int:
        """``time_usec`` (boot or Unix µs, told apart by size) → boot ns."""
        us = int(time_usec)
        if us <= UNIX_USEC_MIN:
            return self._seen(us * 1_000)
        if self.unix_minus_boot_ns is None:
            raise UntimedMessage("Unix time_usec before any SYSTEM_TIME")
        boot_ns = us * 1_000 - self.unix_minus_boot_ns
        if boot_ns < 0:
            raise UntimedMessage("Unix time_usec before the system booted")
        return self._seen(boot_ns)

    def now(self) -> int:
        """The latest boot time seen from this system, for messages without a time of their
        own."""
        if self.latest_boot_ns is None:
            raise UntimedMessage("no boot time seen from this system yet")
        self.derived = True
        return self.latest_boot_ns

    def set_unix(self, boot_ns: int, unix_ns: int) -> None:
        """Records a SYSTEM_TIME pair (boot ns, Unix ns)."""
        self.unix_minus_boot_ns = unix_ns - boot_ns

    def _seen(self, boot_ns: int) -> int:
        self.latest_boot_ns = boot_ns
        return boot_ns


Decoder = Callable[[MAVLinkMessage, SystemClock], StreamRecord | None]


# -- checks ---------------------------------------------------------------------------------


def _vec(values: Sequence[float], what: str, limit: float) -> Vec3:
    """Three finite floats with |v| <= limit, else InvalidMessage."""
    x, y, z = values
    x, y, z = float(x), float(y), float(z)
    if -limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit:
        return (x, y, z)  # the usual case (NaN and infinities fail these comparisons)
    for v in (x, y, z):
        if not math.isfinite(v):
            raise InvalidMessage(f"{what} is not finite: {(x, y, z)}")
        if abs(v) > limit:
            raise InvalidMessage(f"{what} out of range (|v| > {limit:g}): {(x, y, z)}")
    return (x, y, z)


def _optional(value: float) -> float:
    """A float that may be unknown: NaN and infinities → NaN."""
    v = float(value)
    return v if math.isfinite(v) else math.nan


def _unit_quaternion(q: Sequence[float], what: str) -> tuple[float, float, float, float]:
    """The unit quaternion ``q`` (w, x, y, z), normalized, else InvalidMessage."""
    w, x, y, z = q
    w, x, y, z = float(w), float(x), float(y), float(z)
    isfinite = math.isfinite
    if not (isfinite(w) and isfinite(x) and isfinite(y) and isfinite(z)):
        raise InvalidMessage(f"{what} is not finite: {(w, x, y, z)}")
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise InvalidMessage(f"{what} is not a unit quaternion (norm {norm:.6g})")
    return (w / norm, x / norm, y / norm, z / norm)


def _wrap(angle: float) -> float:
    """Angle (rad) wrapped to (-pi, pi]."""
    a = math.remainder(angle, 2.0 * math.pi)
    return math.pi if a <= -math.pi else a


def _cdeg_to_rad(cdeg: int) -> float:
    return math.radians((int(cdeg) % 36000) / 100.0)


def _deg_e7(value: int, limit: float, what: str) -> float:
    deg = int(value) * 1e-7
    if abs(deg) > limit:
        raise InvalidMessage(f"{what} out of range: {deg} deg")
    return deg


def _sigmas(covariance: Sequence[float], first: int) -> Vec3:
    """1-sigma of three consecutive diagonal entries (from ``first``) of a MAVLink covariance;
    NaN everywhere when its first element is NaN (unknown) or for a negative variance."""
    if len(covariance) < 21 or not math.isfinite(float(covariance[0])):
        return (math.nan, math.nan, math.nan)
    out = []
    for i in COVARIANCE_DIAGONAL[first : first + 3]:
        var = float(covariance[i])
        out.append(math.sqrt(var) if math.isfinite(var) and var >= 0 else math.nan)
    return (out[0], out[1], out[2])


def _block3(covariance: Sequence[float]) -> np.ndarray:
    """The upper-left 3x3 block of a MAVLink 6x6 upper-triangular covariance, symmetric."""
    c = np.empty((3, 3))
    k = 0
    for i in range(6):
        for j in range(i, 6):
            if i < 3 and j < 3:
                c[i, j] = c[j, i] = float(covariance[k])
            k += 1
    return c


# -- decoders -------------------------------------------------------------------------------


def _heartbeat(m: MAVLinkMessage, clock: SystemClock) -> Heartbeat | None:
    if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
        return None  # a ground station, companion computer, camera...: not a flight controller
    return Heartbeat(
        t_ns=clock.now(),
        vehicle_type=int(m.type),
        autopilot=int(m.autopilot),
        base_mode=int(m.base_mode),
        custom_mode=int(m.custom_mode),
        system_status=int(m.system_status),
    )


def _system_time(m: MAVLinkMessage, clock: SystemClock) -> SystemTime | None:
    t_ns = clock.boot_ms(m.time_boot_ms)
    if m.time_unix_usec == 0:
        return None  # the autopilot does not know Unix time yet
    unix_ns = int(m.time_unix_usec) * 1_000
    clock.set_unix(t_ns, unix_ns)
    return SystemTime(t_ns=t_ns, unix_ns=unix_ns)


def _attitude(m: MAVLinkMessage, clock: SystemClock) -> Attitude:
    roll, pitch, yaw = _vec((m.roll, m.pitch, m.yaw), "ATTITUDE angles", ANGLE_LIMIT_RAD)
    rates = _vec((m.rollspeed, m.pitchspeed, m.yawspeed), "ATTITUDE rates", RATE_LIMIT_RPS)
    return Attitude(clock.boot_ms(m.time_boot_ms), (roll, pitch, _wrap(yaw)), rates)


def _attitude_quaternion(m: MAVLinkMessage, clock: SystemClock) -> AttitudeQuaternion:
    q = _unit_quaternion((m.q1, m.q2, m.q3, m.q4), "ATTITUDE_QUATERNION q")
    rates = _vec(
        (m.rollspeed, m.pitchspeed, m.yawspeed), "ATTITUDE_QUATERNION rates", RATE_LIMIT_RPS
    )
    return AttitudeQuaternion(clock.boot_ms(m.time_boot_ms), q, rates)


def _local_position_ned(m: MAVLinkMessage, clock: SystemClock) -> LocalPositionNed:
    pos = _vec((m.x, m.y, m.z), "LOCAL_POSITION_NED position", POS_LIMIT_M)
    vel = _vec((m.vx, m.vy, m.vz), "LOCAL_POSITION_NED velocity", VEL_LIMIT_MPS)
    return LocalPositionNed(clock.boot_ms(m.time_boot_ms), pos, vel)


#: ODOMETRY frame_id values whose position is the local NED frame (LOCAL_FRD is the local frame
#: as the sender defines it; the twin takes it as its local frame).
ODOMETRY_POSE_FRAMES: Final = frozenset({mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD})
#: ODOMETRY child_frame_id → whether the velocity is in body axes (rotate with q) or not.
ODOMETRY_VELOCITY_FRAMES: Final[dict[int, bool]] = {
    mavlink.MAV_FRAME_LOCAL_NED: False,
    mavlink.MAV_FRAME_LOCAL_FRD: False,
    mavlink.MAV_FRAME_BODY_NED: False,  # body origin, NED axes
    mavlink.MAV_FRAME_BODY_FRD: True,
}


def _odometry(m: MAVLinkMessage, clock: SystemClock) -> Odometry:
    if m.frame_id not in ODOMETRY_POSE_FRAMES:
        raise InvalidMessage(f"ODOMETRY frame_id {m.frame_id} is not a local NED/FRD frame")
    if m.child_frame_id not in ODOMETRY_VELOCITY_FRAMES:
        raise InvalidMessage(f"ODOMETRY child_frame_id {m.child_frame_id} is not supported")
    pos = _vec((m.x, m.y, m.z), "ODOMETRY position", POS_LIMIT_M)
    q = _unit_quaternion(m.q, "ODOMETRY q")
    vel = _vec((m.vx, m.vy, m.vz), "ODOMETRY velocity", VEL_LIMIT_MPS)
    rates = _vec((m.rollspeed, m.pitchspeed, m.yawspeed), "ODOMETRY rates", RATE_LIMIT_RPS)
    vel_sigma = _sigmas(m.velocity_covariance, 0)
    if ODOMETRY_VELOCITY_FRAMES[m.child_frame_id]:
        r = quat_to_matrix(q)  # body FRD → NED
        vel = tuple(float(v) for v in r @ np.asarray(vel))  # type: ignore[assignment]
        if math.isfinite(float(m.velocity_covariance[0])):
            with np.errstate(invalid="ignore"):
                cov = r @ _block3(m.velocity_covariance) @ r.T  # C_ned = R C_body R'
            diag = np.diag(cov)
            vel_sigma = tuple(  # type: ignore[assignment]
                math.sqrt(v) if math.isfinite(v) and v >= 0 else math.nan for v in diag.tolist()
            )
    return Odometry(
        t_ns=clock.usec(m.time_usec),
        pos_ned_m=pos,
        vel_ned_mps=vel,
        q_wxyz=q,
        rates_frd_rps=rates,
        pos_sigma_m=_sigmas(m.pose_covariance, 0),
        vel_sigma_mps=vel_sigma,
        rpy_sigma_rad=_sigmas(m.pose_covariance, 3),
    )


def _highres_imu(m: MAVLinkMessage, clock: SystemClock) -> HighresImu:
    accel = _vec((m.xacc, m.yacc, m.zacc), "HIGHRES_IMU accel", ACCEL_LIMIT_MPS2)
    gyro = _vec((m.xgyro, m.ygyro, m.zgyro), "HIGHRES_IMU gyro", RATE_LIMIT_RPS)
    mag = (_optional(m.xmag), _optional(m.ymag), _optional(m.zmag))
    return HighresImu(
        t_ns=clock.usec(m.time_usec),
        accel_frd_mps2=accel,
        gyro_frd_rps=gyro,
        mag_frd_gauss=mag,
        abs_pressure_hpa=_optional(m.abs_pressure),
        pressure_alt_m=_optional(m.pressure_alt),
        temperature_c=_optional(m.temperature),
    )


def _scaled_imu_record(m: MAVLinkMessage, t_ns: int) -> HighresImu:
    """SCALED_IMU* / RAW_IMU (ArduPilot): mG, mrad/s, mgauss, cdegC (0 = not provided)."""
    mg = G0_MPS2 / 1000.0
    accel = _vec((m.xacc * mg, m.yacc * mg, m.zacc * mg), f"{m.get_type()} accel", 1e9)
    gyro = _vec((m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3), f"{m.get_type()} gyro", 1e9)
    mag = (m.xmag * 1e-3, m.ymag * 1e-3, m.zmag * 1e-3)
    temperature = getattr(m, "temperature", 0)
    return HighresImu(
        t_ns=t_ns,
        accel_frd_mps2=accel,
        gyro_frd_rps=gyro,
        mag_frd_gauss=(float(mag[0]), float(mag[1]), float(mag[2])),
        abs_pressure_hpa=math.nan,
        pressure_alt_m=math.nan,
        temperature_c=temperature / 100.0 if temperature else math.nan,
    )


def _scaled_imu(m: MAVLinkMessage, clock: SystemClock) -> HighresImu:
    return _scaled_imu_record(m, clock.boot_ms(m.time_boot_ms))


def _raw_imu(m: MAVLinkMessage, clock: SystemClock) -> HighresImu:
    return _scaled_imu_record(m, clock.usec(m.time_usec))


def _global_position_int(m: MAVLinkMessage, clock: SystemClock) -> GlobalPosition | None:
    t_ns = clock.boot_ms(m.time_boot_ms)
    if m.lat == 0 and m.lon == 0:
        return None  # no position yet
    vel = _vec((m.vx * 0.01, m.vy * 0.01, m.vz * 0.01), "GLOBAL_POSITION_INT velocity", 1e9)
    return GlobalPosition(
        t_ns=t_ns,
        lat_deg=_deg_e7(m.lat, 90.0, "GLOBAL_POSITION_INT lat"),
        lon_deg=_deg_e7(m.lon, 180.0, "GLOBAL_POSITION_INT lon"),
        alt_msl_m=m.alt * 1e-3,
        rel_alt_m=m.relative_alt * 1e-3,
        vel_ned_mps=vel,
        heading_rad=math.nan if m.hdg == UINT16_MAX else _cdeg_to_rad(m.hdg),
    )


def _gps_raw_int(m: MAVLinkMessage, clock: SystemClock) -> GlobalPosition | None:
    t_ns = clock.usec(m.time_usec)
    if m.fix_type < mavlink.GPS_FIX_TYPE_2D_FIX:
        return None  # no fix: no position
    if m.vel == UINT16_MAX or m.cog == UINT16_MAX:
        north = east = math.nan
    else:
        speed, course = m.vel * 0.01, _cdeg_to_rad(m.cog)
        north, east = speed * math.cos(course), speed * math.sin(course)
    yaw = getattr(m, "yaw", 0)
    return GlobalPosition(
        t_ns=t_ns,
        lat_deg=_deg_e7(m.lat, 90.0, "GPS_RAW_INT lat"),
        lon_deg=_deg_e7(m.lon, 180.0, "GPS_RAW_INT lon"),
        alt_msl_m=m.alt * 1e-3,
        rel_alt_m=math.nan,
        vel_ned_mps=(north, east, math.nan),
        heading_rad=math.nan if yaw == 0 else _cdeg_to_rad(yaw),
    )


def _gps_global_origin(m: MAVLinkMessage, clock: SystemClock) -> GpsGlobalOrigin:
    time_us = getattr(m, "time_usec", 0)
    return GpsGlobalOrigin(
        t_ns=clock.usec(time_us) if time_us else clock.now(),
        lat_deg=_deg_e7(m.latitude, 90.0, "GPS_GLOBAL_ORIGIN latitude"),
        lon_deg=_deg_e7(m.longitude, 180.0, "GPS_GLOBAL_ORIGIN longitude"),
        alt_msl_m=m.altitude * 1e-3,
    )


#: ``type_mask`` ignore bits of the position, velocity and acceleration components (x, y, z).
_POS_BITS: Final = (1, 2, 4)
_VEL_BITS: Final = (8, 16, 32)
_ACC_BITS: Final = (64, 128, 256)
_FORCE_BIT: Final = 512  # the acceleration fields are a force: not used
_YAW_BIT: Final = 1024
_YAW_RATE_BIT: Final = 2048
#: Frames of POSITION_TARGET_GLOBAL_INT → what the altitude is above (the plain and the _INT
#: spellings mean the same here: the message always carries degE7 integers).
GLOBAL_TARGET_FRAMES: Final = {
    mavlink.MAV_FRAME_GLOBAL: ALT_MSL,
    mavlink.MAV_FRAME_GLOBAL_INT: ALT_MSL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: ALT_RELATIVE,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: ALT_RELATIVE,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT: ALT_TERRAIN,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: ALT_TERRAIN,
}
_NAN3: Final = (math.nan, math.nan, math.nan)


def _masked(values: Sequence[float], mask: int, bits: Sequence[int], limit: float) -> Vec3:
    """The components whose ignore bit is clear and that are finite, NaN elsewhere; an absurd
    value (beyond ``limit``) is taken as absent too."""
    out = []
    for v, bit in zip(values, bits, strict=True):
        x = float(v)
        out.append(x if not mask & bit and math.isfinite(x) and abs(x) <= limit else math.nan)
    return (out[0], out[1], out[2])


def _target_parts(m: MAVLinkMessage) -> tuple[Vec3, Vec3, float, float]:
    """Velocity, acceleration, yaw and yaw rate of a position target, NaN where absent."""
    mask = int(m.type_mask)
    vel = _masked((m.vx, m.vy, m.vz), mask, _VEL_BITS, VEL_LIMIT_MPS)
    acc = _NAN3 if mask & _FORCE_BIT else _masked((m.afx, m.afy, m.afz), mask, _ACC_BITS, 1e3)
    yaw, rate = float(m.yaw), float(m.yaw_rate)
    yaw = math.nan if mask & _YAW_BIT or not math.isfinite(yaw) else _wrap(yaw)
    rate = math.nan if mask & _YAW_RATE_BIT or not math.isfinite(rate) else rate
    return vel, acc, yaw, rate


def _position_target_local_ned(m: MAVLinkMessage, clock: SystemClock) -> PositionTarget | None:
    t_ns = clock.boot_ms(m.time_boot_ms)
    if m.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
        return None  # an offset or body-frame setpoint: not supported
    pos = _masked((m.x, m.y, m.z), int(m.type_mask), _POS_BITS, POS_LIMIT_M)
    vel, acc, yaw, rate = _target_parts(m)
    if all(math.isnan(v) for v in (*pos, *vel, *acc)):
        return None  # an attitude or yaw-only target: nothing for the position
    return PositionTarget(t_ns, pos, yaw, vel, acc, rate)


def _position_target_global_int(
    m: MAVLinkMessage, clock: SystemClock
) -> GlobalPositionTarget | None:
    t_ns = clock.boot_ms(m.time_boot_ms)
    alt_frame = GLOBAL_TARGET_FRAMES.get(int(m.coordinate_frame))
    if alt_frame is None:
        return None  # not a global frame
    mask = int(m.type_mask)
    lat, lon, alt = m.lat_int * 1e-7, m.lon_int * 1e-7, float(m.alt)
    horizontal = not mask & (_POS_BITS[0] | _POS_BITS[1]) and not (m.lat_int == 0 == m.lon_int)
    if horizontal and (abs(lat) > 90.0 or abs(lon) > 180.0):
        raise InvalidMessage("POSITION_TARGET_GLOBAL_INT lat/lon out of range")
    if not horizontal:
        lat = lon = math.nan
    if mask & _POS_BITS[2] or not math.isfinite(alt) or abs(alt) > POS_LIMIT_M:
        alt = math.nan
    vel, acc, yaw, rate = _target_parts(m)
    if all(math.isnan(v) for v in (lat, alt, *vel, *acc)):
        return None
    return GlobalPositionTarget(t_ns, lat, lon, alt, alt_frame, yaw, vel, acc, rate)


#: MAVLink message name → decoder. Names not here are counted ``unknown`` by the sources.
DECODERS: dict[str, Decoder] = {
    "HEARTBEAT": _heartbeat,
    "SYSTEM_TIME": _system_time,
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "LOCAL_POSITION_NED": _local_position_ned,
    "ODOMETRY": _odometry,
    "HIGHRES_IMU": _highres_imu,
    "SCALED_IMU": _scaled_imu,
    "SCALED_IMU2": _scaled_imu,
    "SCALED_IMU3": _scaled_imu,
    "RAW_IMU": _raw_imu,
    "GLOBAL_POSITION_INT": _global_position_int,
    "GPS_RAW_INT": _gps_raw_int,
    "GPS_GLOBAL_ORIGIN": _gps_global_origin,
    "POSITION_TARGET_LOCAL_NED": _position_target_local_ned,
    "POSITION_TARGET_GLOBAL_INT": _position_target_global_int,
}


class Decoded(NamedTuple):
    """A decoded message: the record (or None) and whether its time is its own (False: it was
    given the latest boot time of its system, so it says nothing about ordering)."""

    record: StreamRecord | None
    own_time: bool


_NOTHING: Final = Decoded(None, False)


class MavlinkDecoder:
    """Applies ``DECODERS`` with one ``SystemClock`` per system id; counts ``decoded``,
    ``unknown``, ``invalid`` and ``untimed`` into ``stats`` (``by_type`` is the caller's)."""

    def __init__(self, stats: SourceStats, decoders: dict[str, Decoder] | None = None) -> None:
        self.stats = stats
        self.decoders = DECODERS if decoders is None else decoders
        self.clocks: dict[int, SystemClock] = {}
        self.last_problem: str | None = None  # why the last message gave no record, if it failed

    def decode(self, msg: MAVLinkMessage) -> Decoded:
        """The record of ``msg`` (None: unknown type, no state, invalid or untimed)."""
        decoder = self.decoders.get(msg._type)  # get_type(), without the call
        if decoder is None:
            self.stats.unknown += 1
            return _NOTHING
        sysid = msg._header.srcSystem
        clock = self.clocks.get(sysid)
        if clock is None:
            clock = self.clocks[sysid] = SystemClock()
        clock.derived = False
        try:
            record = decoder(msg, clock)
        except InvalidMessage as exc:
            self.stats.invalid += 1
            self.last_problem = str(exc)
            return _NOTHING
        except UntimedMessage as exc:
            self.stats.untimed += 1
            self.last_problem = str(exc)
            return _NOTHING
        if record is None:
            return Decoded(None, not clock.derived)
        self.stats.decoded += 1
        return Decoded(record, not clock.derived)
