"""Telemetry records → MAVLink 2 messages and frames (common dialect).

One encoder function per record type, in the registry ``ENCODERS``. Units follow the MAVLink
message definitions: ``time_boot_ms`` in ms, ``time_usec`` in µs (boot clock for HIGHRES_IMU),
latitude/longitude in degE7, altitudes in mm, GLOBAL_POSITION_INT velocities in cm/s, heading in
cdeg. Quaternions stay w-first (q1..q4 = w, x, y, z). ODOMETRY goes out in LOCAL_NED for both
pose and velocity, with diagonal covariances from the record's sigmas (a NaN first element when
the first sigma is unknown, as MAVLink says "unknown"); GPS_GLOBAL_ORIGIN carries its boot time in
``time_usec``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.errors import ConfigError, DataError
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
    SystemTime,
    Telemetry,
)

UINT16_MAX = 0xFFFF
_C_INT_RANGES = {
    "int16": (-(2**15), 2**15 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint16": (0, 2**16 - 1),
}

#: POSITION_TARGET_LOCAL_NED.type_mask: a position + yaw setpoint (velocity, acceleration and
#: yaw rate ignored).
POSITION_SETPOINT_TYPE_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)

#: HIGHRES_IMU fields (in order) and the ``fields_updated`` bit each one sets when it is known.
_HIGHRES_IMU_BITS = (
    ("xacc", mavlink.HIGHRES_IMU_UPDATED_XACC),
    ("yacc", mavlink.HIGHRES_IMU_UPDATED_YACC),
    ("zacc", mavlink.HIGHRES_IMU_UPDATED_ZACC),
    ("xgyro", mavlink.HIGHRES_IMU_UPDATED_XGYRO),
    ("ygyro", mavlink.HIGHRES_IMU_UPDATED_YGYRO),
    ("zgyro", mavlink.HIGHRES_IMU_UPDATED_ZGYRO),
    ("xmag", mavlink.HIGHRES_IMU_UPDATED_XMAG),
    ("ymag", mavlink.HIGHRES_IMU_UPDATED_YMAG),
    ("zmag", mavlink.HIGHRES_IMU_UPDATED_ZMAG),
    ("abs_pressure", mavlink.HIGHRES_IMU_UPDATED_ABS_PRESSURE),
    ("pressure_alt", mavlink.HIGHRES_IMU_UPDATED_PRESSURE_ALT),
    ("temperature", mavlink.HIGHRES_IMU_UPDATED_TEMPERATURE),
)


def time_boot_ms(t_ns: int) -> int:
    """Boot time (ns) → MAVLink ``time_boot_ms`` (uint32 ms, wrapping as the autopilot's does)."""
    if t_ns < 0:
        raise DataError(f"boot time must not be negative, got {t_ns} ns")
    return (t_ns // 1_000_000) % 2**32


def time_usec(t_ns: int) -> int:
    """Time (ns) → MAVLink ``time_usec`` (uint64 µs)."""
    if t_ns < 0:
        raise DataError(f"time must not be negative, got {t_ns} ns")
    return t_ns // 1_000


def _scaled_int(value: float, scale: float, ctype: str, field: str) -> int:
    """``round(value * scale)`` saturated to the C integer type; NaN is rejected (no sentinel)."""
    if not math.isfinite(value):
        raise DataError(
            f"{field} is {value}, but MAVLink's integer field cannot say 'unknown'; "
            "give a finite value"
        )
    lo, hi = _C_INT_RANGES[ctype]
    return min(hi, max(lo, round(value * scale)))


def heading_cdeg(heading_rad: float) -> int:
    """Heading (rad) → cdeg in [0, 35999]; NaN (unknown) → UINT16_MAX, as MAVLink specifies."""
    if not math.isfinite(heading_rad):
        return UINT16_MAX
    return round(math.degrees(heading_rad) % 360.0 * 100.0) % 36000


def _heartbeat(m: Heartbeat) -> MAVLinkMessage:
    return mavlink.MAVLink_heartbeat_message(
        type=m.vehicle_type,
        autopilot=m.autopilot,
        base_mode=m.base_mode,
        custom_mode=m.custom_mode,
        system_status=m.system_status,
        mavlink_version=3,
    )


def _system_time(m: SystemTime) -> MAVLinkMessage:
    return mavlink.MAVLink_system_time_message(
        time_unix_usec=time_usec(m.unix_ns), time_boot_ms=time_boot_ms(m.t_ns)
    )


def _attitude(m: Attitude) -> MAVLinkMessage:
    roll, pitch, yaw = m.rpy_rad
    p, q, r = m.rates_frd_rps
    return mavlink.MAVLink_attitude_message(
        time_boot_ms=time_boot_ms(m.t_ns),
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        rollspeed=p,
        pitchspeed=q,
        yawspeed=r,
    )


def _attitude_quaternion(m: AttitudeQuaternion) -> MAVLinkMessage:
    w, x, y, z = m.q_wxyz
    p, q, r = m.rates_frd_rps
    return mavlink.MAVLink_attitude_quaternion_message(
        time_boot_ms=time_boot_ms(m.t_ns),
        q1=w,
        q2=x,
        q3=y,
        q4=z,
        rollspeed=p,
        pitchspeed=q,
        yawspeed=r,
        repr_offset_q=[0.0, 0.0, 0.0, 0.0],  # "not supported", per the message definition
    )


def _local_position_ned(m: LocalPositionNed) -> MAVLinkMessage:
    x, y, z = m.pos_ned_m
    vx, vy, vz = m.vel_ned_mps
    return mavlink.MAVLink_local_position_ned_message(
        time_boot_ms=time_boot_ms(m.t_ns), x=x, y=y, z=z, vx=vx, vy=vy, vz=vz
    )


def _highres_imu(m: HighresImu) -> MAVLinkMessage:
    values = (
        *m.accel_frd_mps2,
        *m.gyro_frd_rps,
        *m.mag_frd_gauss,
        m.abs_pressure_hpa,
        m.pressure_alt_m,
        m.temperature_c,
    )
    fields: dict[str, Any] = {}
    updated = 0
    for (name, bit), value in zip(_HIGHRES_IMU_BITS, values, strict=True):
        fields[name] = float(value)
        if math.isfinite(value):
            updated |= bit
    return mavlink.MAVLink_highres_imu_message(
        time_usec=time_usec(m.t_ns),
        diff_pressure=0.0,  # not measured: its bit stays clear
        fields_updated=updated,
        id=0,
        **fields,
    )


def _global_position(m: GlobalPosition) -> MAVLinkMessage:
    vn, ve, vd = m.vel_ned_mps
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms=time_boot_ms(m.t_ns),
        lat=_scaled_int(m.lat_deg, 1e7, "int32", "GLOBAL_POSITION_INT.lat"),
        lon=_scaled_int(m.lon_deg, 1e7, "int32", "GLOBAL_POSITION_INT.lon"),
        alt=_scaled_int(m.alt_msl_m, 1e3, "int32", "GLOBAL_POSITION_INT.alt"),
        relative_alt=_scaled_int(m.rel_alt_m, 1e3, "int32", "GLOBAL_POSITION_INT.relative_alt"),
        vx=_scaled_int(vn, 100.0, "int16", "GLOBAL_POSITION_INT.vx"),
        vy=_scaled_int(ve, 100.0, "int16", "GLOBAL_POSITION_INT.vy"),
        vz=_scaled_int(vd, 100.0, "int16", "GLOBAL_POSITION_INT.vz"),
        hdg=heading_cdeg(m.heading_rad),
    )


def _masked_parts(
    values: tuple[float, ...], bits: tuple[int, ...]
) -> tuple[int, tuple[float, ...]]:
    """The ignore bits of the NaN components, and the values with NaN written as 0."""
    mask = 0
    out = []
    for v, bit in zip(values, bits, strict=True):
        if math.isfinite(v):
            out.append(float(v))
        else:
            mask |= bit
            out.append(0.0)
    return mask, tuple(out)


def _target_fields(
    m: PositionTarget | GlobalPositionTarget, pos: tuple[float, float, float]
) -> dict[str, Any]:
    """The fields and ``type_mask`` shared by the local and the global target: a NaN part of
    the record is an ignored part of the message (written as 0)."""
    pos_mask, p = _masked_parts(pos, (1, 2, 4))
    vel_mask, v = _masked_parts(m.vel_ned_mps, (8, 16, 32))
    acc_mask, a = _masked_parts(m.acc_ned_mps2, (64, 128, 256))
    yaw_mask, (yaw,) = _masked_parts((m.yaw_rad,), (1024,))
    rate_mask, (rate,) = _masked_parts((m.yaw_rate_rps,), (2048,))
    return {
        "time_boot_ms": time_boot_ms(m.t_ns),
        "type_mask": pos_mask | vel_mask | acc_mask | yaw_mask | rate_mask,
        "position": p,
        "vx": v[0],
        "vy": v[1],
        "vz": v[2],
        "afx": a[0],
        "afy": a[1],
        "afz": a[2],
        "yaw": yaw,
        "yaw_rate": rate,
    }


def _position_target(m: PositionTarget) -> MAVLinkMessage:
    f = _target_fields(m, m.pos_ned_m)
    x, y, z = f.pop("position")
    return mavlink.MAVLink_position_target_local_ned_message(
        coordinate_frame=mavlink.MAV_FRAME_LOCAL_NED, x=x, y=y, z=z, **f
    )


#: ``GlobalPositionTarget.alt_frame`` → the MAV_FRAME it is sent in.
GLOBAL_TARGET_FRAME: dict[str, int] = {
    ALT_MSL: mavlink.MAV_FRAME_GLOBAL_INT,
    ALT_RELATIVE: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    ALT_TERRAIN: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}


def _global_position_target(m: GlobalPositionTarget) -> MAVLinkMessage:
    f = _target_fields(m, (m.lat_deg, m.lon_deg, m.alt_m))
    lat, lon, alt = f.pop("position")
    try:
        frame = GLOBAL_TARGET_FRAME[m.alt_frame]
    except KeyError:
        raise ConfigError(
            f"unknown altitude frame {m.alt_frame!r}; one of {', '.join(GLOBAL_TARGET_FRAME)}"
        ) from None
    return mavlink.MAVLink_position_target_global_int_message(
        coordinate_frame=frame,
        lat_int=_scaled_int(lat, 1e7, "int32", "POSITION_TARGET_GLOBAL_INT.lat_int"),
        lon_int=_scaled_int(lon, 1e7, "int32", "POSITION_TARGET_GLOBAL_INT.lon_int"),
        alt=alt,
        **f,
    )


#: ODOMETRY covariance layout: the diagonal of a 6x6 upper triangle stored row-major (21 values).
_COVARIANCE_DIAGONAL = (0, 6, 11, 15, 18, 20)


def _covariance(sigmas: tuple[float, ...]) -> list[float]:
    """Six 1-sigma values → MAVLink's 21-element covariance, diagonal only; NaN sigma → NaN
    variance (a NaN first element marks the whole covariance unknown)."""
    cov = [0.0] * 21
    for i, sigma in zip(_COVARIANCE_DIAGONAL, sigmas, strict=True):
        cov[i] = float(sigma) ** 2 if math.isfinite(sigma) else math.nan
    return cov


def _odometry(m: Odometry) -> MAVLinkMessage:
    x, y, z = m.pos_ned_m
    vx, vy, vz = m.vel_ned_mps
    p, q, r = m.rates_frd_rps
    unknown = (math.nan, math.nan, math.nan)
    return mavlink.MAVLink_odometry_message(
        time_usec=time_usec(m.t_ns),
        frame_id=mavlink.MAV_FRAME_LOCAL_NED,
        child_frame_id=mavlink.MAV_FRAME_LOCAL_NED,  # the record's velocity is NED
        x=x,
        y=y,
        z=z,
        q=[float(v) for v in m.q_wxyz],
        vx=vx,
        vy=vy,
        vz=vz,
        rollspeed=p,
        pitchspeed=q,
        yawspeed=r,
        pose_covariance=_covariance((*m.pos_sigma_m, *m.rpy_sigma_rad)),
        velocity_covariance=_covariance((*m.vel_sigma_mps, *unknown)),
        reset_counter=0,
        estimator_type=mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN,
        quality=0,  # unknown
    )


def _gps_global_origin(m: GpsGlobalOrigin) -> MAVLinkMessage:
    return mavlink.MAVLink_gps_global_origin_message(
        latitude=_scaled_int(m.lat_deg, 1e7, "int32", "GPS_GLOBAL_ORIGIN.latitude"),
        longitude=_scaled_int(m.lon_deg, 1e7, "int32", "GPS_GLOBAL_ORIGIN.longitude"),
        altitude=_scaled_int(m.alt_msl_m, 1e3, "int32", "GPS_GLOBAL_ORIGIN.altitude"),
        time_usec=time_usec(m.t_ns),
    )


#: record type → function building the pymavlink message for it.
ENCODERS: dict[type, Callable[[Any], MAVLinkMessage]] = {
    Heartbeat: _heartbeat,
    SystemTime: _system_time,
    Attitude: _attitude,
    AttitudeQuaternion: _attitude_quaternion,
    LocalPositionNed: _local_position_ned,
    HighresImu: _highres_imu,
    GlobalPosition: _global_position,
    PositionTarget: _position_target,
    GlobalPositionTarget: _global_position_target,
    Odometry: _odometry,
    GpsGlobalOrigin: _gps_global_origin,
}


def to_mavlink(msg: Telemetry) -> MAVLinkMessage:
    """The pymavlink message (common dialect, not yet packed) that carries ``msg``."""
    try:
        encode = ENCODERS[type(msg)]
    except KeyError:
        known = ", ".join(sorted(t.__name__ for t in ENCODERS))
        raise DataError(
            f"no MAVLink encoder for {type(msg).__name__}; encodable records: {known}"
        ) from None
    return encode(msg)


class MavlinkEncoder:
    """Packs telemetry records into MAVLink 2 frames from one (sysid, compid), counting seq.

    The sequence number goes up by one (mod 256) for every frame packed and for every
    ``skip()``, so a receiver sees gaps exactly where messages were lost on the link.
    """

    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        if not 1 <= sysid <= 255:
            raise ConfigError(f"MAVLink system id must be in 1..255, got {sysid}")
        if not 0 <= compid <= 255:
            raise ConfigError(f"MAVLink component id must be in 0..255, got {compid}")
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink.MAVLink(None)  # decodes our own frames for pack_as_received
        self.sysid = sysid
        self.compid = compid

    @property
    def seq(self) -> int:
        """The sequence number the next frame gets (0..255)."""
        return self._mav.seq

    def to_mavlink(self, msg: Telemetry) -> MAVLinkMessage:
        """The unpacked pymavlink message for ``msg`` (does not consume a sequence number)."""
        return to_mavlink(msg)

    def pack(self, msg: Telemetry | MAVLinkMessage) -> MAVLinkMessage:
        """Packs a record (or a pymavlink message) and consumes a seq number.

        Returns the pymavlink message with its header set (``get_seq()``, ``get_srcSystem()``)
        and its frame in ``get_msgbuf()``.
        """
        mav_msg = msg if isinstance(msg, MAVLinkMessage) else to_mavlink(msg)
        mav_msg.pack(self._mav)
        self.skip()
        return mav_msg

    def pack_as_received(self, msg: Telemetry | MAVLinkMessage) -> MAVLinkMessage:
        """Packs ``msg`` (consuming a seq number) and decodes the frame back: the message as a
        receiver sees it (float fields at float32 precision), frame in ``get_msgbuf()``."""
        frame = self.pack(msg).get_msgbuf()
        return self._rx.decode(bytearray(frame))

    def frame(self, msg: Telemetry | MAVLinkMessage) -> bytes:
        """The MAVLink 2 frame (header, payload, CRC) for ``msg``; consumes a seq number."""
        return bytes(self.pack(msg).get_msgbuf())

    def skip(self) -> None:
        """Consumes a sequence number without a frame (a message lost on the link)."""
        self._mav.seq = (self._mav.seq + 1) % 256
