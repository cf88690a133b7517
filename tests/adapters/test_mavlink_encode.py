"""Records → MAVLink 2 frames: units, field mapping, seq numbers, decoded by pymavlink itself."""

from __future__ import annotations

import math
import typing

import numpy as np
import pytest

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.encode import (
    ENCODERS,
    POSITION_SETPOINT_TYPE_MASK,
    MavlinkEncoder,
    heading_cdeg,
)
from twin.errors import ConfigError, DataError
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    GlobalPosition,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    PositionTarget,
    SystemTime,
    Telemetry,
)

T_NS = 12_345_678_901  # 12.345678901 s after boot


def decode(frame: bytes, sysid: int = 1, compid: int = 1):
    """Decodes one frame with a fresh pymavlink parser; checks it is a clean MAVLink 2 frame."""
    assert frame[0] == mavlink.PROTOCOL_MARKER_V2
    parser = mavlink.MAVLink(None)
    msg = parser.parse_char(bytearray(frame))
    assert msg is not None and msg.get_type() != "BAD_DATA"
    assert parser.total_receive_errors == 0
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (sysid, compid)
    return msg


def roundtrip(record: Telemetry):
    return decode(MavlinkEncoder().frame(record))


def test_registry_covers_every_telemetry_record():
    assert set(ENCODERS) == set(typing.get_args(Telemetry))


def test_unknown_record_type_names_the_encodable_ones():
    with pytest.raises(DataError, match="encodable records: Attitude"):
        MavlinkEncoder().frame(object())  # type: ignore[arg-type]


def test_local_position_ned():
    m = roundtrip(LocalPositionNed(T_NS, (1.25, -2.5, -3.1), (0.1, 0.2, -0.3)))
    assert m.get_type() == "LOCAL_POSITION_NED"
    assert m.time_boot_ms == 12_345
    assert (m.x, m.y, m.z) == pytest.approx((1.25, -2.5, -3.1), abs=1e-6)
    assert m.z == np.float32(-3.1)  # float32 precision, exactly
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.1, 0.2, -0.3), abs=1e-7)


def test_attitude_and_quaternion_are_w_first():
    a = roundtrip(Attitude(T_NS, (0.1, -0.2, 3.0), (1.0, 2.0, -3.0)))
    assert (a.roll, a.pitch, a.yaw) == pytest.approx((0.1, -0.2, 3.0), abs=1e-6)
    assert (a.rollspeed, a.pitchspeed, a.yawspeed) == pytest.approx((1.0, 2.0, -3.0))
    q = (math.cos(0.4), 0.1, -0.2, math.sin(0.4))
    m = roundtrip(AttitudeQuaternion(T_NS, q, (0.5, 0.0, -0.5)))
    assert (m.q1, m.q2, m.q3, m.q4) == pytest.approx(q, abs=1e-7)
    assert m.time_boot_ms == 12_345
    assert list(m.repr_offset_q) == [0.0, 0.0, 0.0, 0.0]


def test_highres_imu_time_usec_and_fields_updated():
    rec = HighresImu(
        T_NS, (0.1, 0.2, -9.81), (0.01, 0.02, 0.03), (0.2, 0.0, 0.4), 1013.25, 12.5, math.nan
    )
    m = roundtrip(rec)
    assert m.time_usec == 12_345_678  # µs since boot
    assert m.zacc == pytest.approx(-9.81, abs=1e-6)
    assert m.abs_pressure == pytest.approx(1013.25)
    assert m.pressure_alt == pytest.approx(12.5)
    updated = m.fields_updated
    for bit in ("XACC", "YACC", "ZACC", "XGYRO", "ZMAG", "ABS_PRESSURE", "PRESSURE_ALT"):
        assert updated & getattr(mavlink, f"HIGHRES_IMU_UPDATED_{bit}")
    assert not updated & mavlink.HIGHRES_IMU_UPDATED_TEMPERATURE  # NaN: not updated
    assert not updated & mavlink.HIGHRES_IMU_UPDATED_DIFF_PRESSURE  # not simulated
    assert math.isnan(m.temperature)


def test_global_position_int_units():
    rec = GlobalPosition(T_NS, 47.3977419, -8.5455938, 488.123, 10.5, (1.234, -5.678, 0.9), 1.0)
    m = roundtrip(rec)
    assert m.time_boot_ms == 12_345
    assert (m.lat, m.lon) == (473_977_419, -85_455_938)  # degE7
    assert (m.alt, m.relative_alt) == (488_123, 10_500)  # mm
    assert (m.vx, m.vy, m.vz) == (123, -568, 90)  # cm/s
    assert m.hdg == round(math.degrees(1.0) * 100)  # cdeg


def test_heading_unknown_and_wrapping():
    assert heading_cdeg(math.nan) == 65535
    assert heading_cdeg(-1e-6) == 0  # rounds to 36000 → wraps to 0
    assert heading_cdeg(-math.pi / 2) == 27000
    assert heading_cdeg(math.pi) == 18000
    m = roundtrip(GlobalPosition(T_NS, 1.0, 2.0, 3.0, 4.0, (0.0, 0.0, 0.0), math.nan))
    assert m.hdg == 65535


def test_global_position_rejects_nan_position_and_saturates_velocity():
    with pytest.raises(DataError, match=r"GLOBAL_POSITION_INT\.lat is nan"):
        MavlinkEncoder().frame(GlobalPosition(T_NS, math.nan, 0.0, 0.0, 0.0, (0, 0, 0), 0.0))
    m = roundtrip(GlobalPosition(T_NS, 0.0, 0.0, 0.0, 0.0, (1e4, -1e4, 0.0), 0.0))
    assert (m.vx, m.vy) == (32767, -32768)


def test_position_target_local_ned():
    m = roundtrip(PositionTarget(T_NS, (5.0, -5.0, -2.5), 0.75))
    assert m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED == 1
    assert m.type_mask == POSITION_SETPOINT_TYPE_MASK
    ignored = ("VX", "VY", "VZ", "AX", "AY", "AZ", "YAW_RATE")
    for name in ignored:
        assert m.type_mask & getattr(mavlink, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE")
    for name in ("X", "Y", "Z", "YAW"):
        assert not m.type_mask & getattr(mavlink, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE")
    assert (m.x, m.y, m.z, m.yaw) == pytest.approx((5.0, -5.0, -2.5, 0.75))
    unknown_yaw = roundtrip(PositionTarget(T_NS, (0.0, 0.0, -1.0), math.nan))
    assert unknown_yaw.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE


def test_heartbeat_and_system_time():
    hb = roundtrip(Heartbeat(T_NS, 2, 12, 129, 4, 4))
    assert (hb.type, hb.autopilot, hb.base_mode, hb.custom_mode, hb.system_status) == (
        2,
        12,
        129,
        4,
        4,
    )
    assert hb.mavlink_version == 3
    unix_ns = 1_700_000_000_123_456_789
    st = roundtrip(SystemTime(T_NS, unix_ns))
    assert st.time_unix_usec == unix_ns // 1000
    assert st.time_boot_ms == 12_345


def test_time_boot_ms_wraps_like_a_uint32():
    m = roundtrip(LocalPositionNed((2**32 + 5) * 1_000_000, (0, 0, 0), (0, 0, 0)))
    assert m.time_boot_ms == 5


def test_seq_counts_frames_and_skips_and_wraps():
    enc = MavlinkEncoder(sysid=7, compid=190)
    rec = LocalPositionNed(T_NS, (0, 0, 0), (0, 0, 0))
    assert decode(enc.frame(rec), 7, 190).get_seq() == 0
    enc.skip()
    enc.skip()
    assert decode(enc.frame(rec), 7, 190).get_seq() == 3
    for _ in range(252):
        enc.skip()
    assert enc.seq == 0  # 256 wraps to 0
    packed = enc.pack(rec)
    assert packed.get_seq() == 0 and enc.seq == 1
    assert decode(bytes(packed.get_msgbuf()), 7, 190).get_seq() == 0


def test_to_mavlink_does_not_consume_seq():
    enc = MavlinkEncoder()
    msg = enc.to_mavlink(Attitude(T_NS, (0, 0, 0), (0, 0, 0)))
    assert msg.get_type() == "ATTITUDE" and enc.seq == 0


@pytest.mark.parametrize(("sysid", "compid"), [(0, 1), (256, 1), (1, -1), (1, 256)])
def test_ids_out_of_range(sysid, compid):
    with pytest.raises(ConfigError, match="must be in"):
        MavlinkEncoder(sysid, compid)


def test_negative_boot_time_is_rejected():
    with pytest.raises(DataError, match="must not be negative"):
        MavlinkEncoder().frame(LocalPositionNed(-1, (0, 0, 0), (0, 0, 0)))
