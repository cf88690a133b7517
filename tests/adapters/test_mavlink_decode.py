"""MAVLink → records: every encoder round-trips through a real frame; units, times, bad fields."""

from __future__ import annotations

import dataclasses
import math
import typing

import pytest

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.decode import (
    DECODERS,
    G0_MPS2,
    UNIX_USEC_MIN,
    MavlinkDecoder,
)
from twin.adapters.mavlink.encode import ENCODERS, MavlinkEncoder, to_mavlink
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
from twin.rotations import euler_to_quat
from twin.stream.source import SourceStats

T_NS = 12_345_678_000  # a whole number of µs: time_usec keeps it exactly
T_MS_NS = 12_345_000_000  # a whole number of ms: time_boot_ms keeps it exactly
BOOT_UNIX_NS = 1_700_000_000_000_000_000

#: One record of every type, with values a frame can carry. HEARTBEAT has no time of its own: it
#: gets the latest boot time seen, so a timed message at T_MS_NS goes before it.
SAMPLES: dict[type, Telemetry] = {
    Heartbeat: Heartbeat(T_MS_NS, 2, 12, 129, 4, 4),
    SystemTime: SystemTime(T_MS_NS, BOOT_UNIX_NS + T_MS_NS),
    Attitude: Attitude(T_MS_NS, (0.1, -0.2, 3.0), (1.0, 2.0, -3.0)),
    AttitudeQuaternion: AttitudeQuaternion(
        T_MS_NS, (math.cos(0.4), 0.0, 0.0, math.sin(0.4)), (0.5, 0.0, -0.5)
    ),
    LocalPositionNed: LocalPositionNed(T_MS_NS, (1.25, -2.5, -3.1), (0.1, 0.2, -0.3)),
    HighresImu: HighresImu(
        T_NS, (0.1, 0.2, -9.81), (0.01, 0.02, 0.03), (0.2, 0.0, 0.4), 1013.25, 12.5, math.nan
    ),
    GlobalPosition: GlobalPosition(
        T_MS_NS, 47.3977419, 8.5455938, 488.123, 3.25, (1.23, -4.56, 0.07), 1.5
    ),
    PositionTarget: PositionTarget(T_MS_NS, (5.0, -5.0, -2.5), 0.75),
    GlobalPositionTarget: GlobalPositionTarget(
        T_MS_NS, 47.3977419, 8.5455938, 12.5, ALT_RELATIVE, -1.0, (2.0, 0.5, -0.25)
    ),
    Odometry: Odometry(
        T_NS,
        (1.0, -2.0, -3.0),
        (0.5, 0.25, -0.125),
        tuple(euler_to_quat((0.1, -0.05, 0.6)).tolist()),
        (0.01, -0.02, 0.3),
        pos_sigma_m=(0.1, 0.2, 0.3),
        vel_sigma_mps=(0.05, 0.05, 0.1),
        rpy_sigma_rad=(0.01, 0.01, 0.02),
    ),
    GpsGlobalOrigin: GpsGlobalOrigin(T_NS, 47.3977419, 8.5455938, 488.0),
}

#: Wire precision per field name (absolute); float32 fields otherwise (relative 1e-6).
WIRE_ABS = {"lat_deg": 1e-7, "lon_deg": 1e-7, "alt_msl_m": 1e-3, "rel_alt_m": 1e-3}


def parse(frame: bytes):
    """A frame parsed by pymavlink's own parser, as a receiver gets it."""
    parser = mavlink.MAVLink(None)
    msg = parser.parse_char(bytearray(frame))
    assert msg is not None and parser.total_receive_errors == 0
    return msg


def assert_same(got, want, field: str = "") -> None:
    """Records equal within wire precision (NaN matches NaN, ints exactly)."""
    if dataclasses.is_dataclass(want):
        assert type(got) is type(want)
        for f in dataclasses.fields(want):
            assert_same(getattr(got, f.name), getattr(want, f.name), f.name)
    elif isinstance(want, tuple):
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert_same(g, w, field)
    elif isinstance(want, float):
        if math.isnan(want):
            assert math.isnan(got), field
        elif field == "vel_ned_mps" and isinstance(got, float):
            assert got == pytest.approx(want, abs=0.006), field  # cm/s where integer-coded
        elif field == "heading_rad":
            assert got == pytest.approx(want, abs=1e-4), field  # cdeg
        else:
            assert got == pytest.approx(want, rel=1e-6, abs=WIRE_ABS.get(field, 1e-6)), field
    else:
        assert got == want, field


def decode_all(records, decoder: MavlinkDecoder | None = None):
    decoder = decoder or MavlinkDecoder(SourceStats())
    enc = MavlinkEncoder()
    return [decoder.decode(parse(enc.frame(r))).record for r in records], decoder


def test_every_telemetry_type_has_an_encoder_sample_and_a_decoder():
    assert set(SAMPLES) == set(ENCODERS) == set(typing.get_args(Telemetry))
    for record in SAMPLES.values():
        assert to_mavlink(record).get_type() in DECODERS


@pytest.mark.parametrize("record_type", list(SAMPLES), ids=lambda t: t.__name__)
def test_encoder_frame_parse_decoder_round_trip(record_type):
    record = SAMPLES[record_type]
    # a timed message first, so that HEARTBEAT has a boot time to take
    (_, got), decoder = decode_all([SAMPLES[Attitude], record])
    assert decoder.stats.invalid == decoder.stats.untimed == 0
    assert_same(got, record)


def test_round_trip_keeps_unknown_fields_unknown():
    records = [
        GlobalPosition(T_MS_NS, 47.0, 8.0, 500.0, 1.0, (0.0, 0.0, 0.0), math.nan),
        PositionTarget(T_MS_NS, (1.0, 2.0, -3.0), math.nan),
        Odometry(T_NS, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        HighresImu(T_NS, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), *[(math.nan,) * 3], *[math.nan] * 3),
    ]
    got, _ = decode_all(records)
    for g, want in zip(got, records, strict=True):
        assert_same(g, want)


def test_scaled_and_raw_imu_units():
    common = {"xacc": 100, "yacc": -50, "zacc": -1000, "xgyro": 10, "ygyro": -20}
    common |= {"zgyro": 1000, "xmag": 210, "ymag": 0, "zmag": 430}
    msgs = [
        mavlink.MAVLink_scaled_imu_message(5000, **common, temperature=2512),
        mavlink.MAVLink_scaled_imu2_message(5000, **common, temperature=0),
        mavlink.MAVLink_scaled_imu3_message(5000, **common, temperature=0),
        mavlink.MAVLink_raw_imu_message(5_000_000, **common, id=0, temperature=0),
    ]
    decoder = MavlinkDecoder(SourceStats())
    enc = MavlinkEncoder()
    for m in msgs:
        rec = decoder.decode(parse(enc.frame(m))).record
        assert isinstance(rec, HighresImu)
        assert rec.t_ns == 5_000_000_000
        assert rec.accel_frd_mps2 == pytest.approx((0.1 * G0_MPS2, -0.05 * G0_MPS2, -G0_MPS2))
        assert rec.gyro_frd_rps == pytest.approx((0.01, -0.02, 1.0))
        assert rec.mag_frd_gauss == pytest.approx((0.21, 0.0, 0.43))
        assert math.isnan(rec.abs_pressure_hpa) and math.isnan(rec.pressure_alt_m)
    assert decoder.stats.decoded == 4


def test_scaled_imu_temperature_zero_means_unknown():
    common = dict.fromkeys(("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"), 0)
    common |= dict.fromkeys(("xmag", "ymag", "zmag"), 0)
    (warm, unknown), _ = decode_all(
        [
            mavlink.MAVLink_scaled_imu_message(1, **common, temperature=2512),
            mavlink.MAVLink_scaled_imu_message(2, **common, temperature=0),
        ]
    )
    assert warm.temperature_c == pytest.approx(25.12)
    assert math.isnan(unknown.temperature_c)


def test_gps_raw_int_velocity_from_speed_and_course_and_unknowns():
    def gps(vel, cog, yaw=0, fix=3):
        return mavlink.MAVLink_gps_raw_int_message(
            time_usec=7_000_000, fix_type=fix, lat=473977419, lon=85455938, alt=488000,
            eph=100, epv=100, vel=vel, cog=cog, satellites_visible=10, yaw=yaw,
        )  # fmt: skip

    (east, unknown, nofix, headed), decoder = decode_all(
        [gps(500, 9000), gps(0xFFFF, 9000), gps(500, 9000, fix=1), gps(0, 0, yaw=36000)]
    )
    assert isinstance(east, GlobalPosition)
    assert east.t_ns == 7_000_000_000
    assert east.lat_deg == pytest.approx(47.3977419, abs=1e-7)
    assert east.alt_msl_m == pytest.approx(488.0)
    assert east.vel_ned_mps[:2] == pytest.approx((0.0, 5.0), abs=1e-12)
    assert math.isnan(east.vel_ned_mps[2]) and math.isnan(east.rel_alt_m)
    assert math.isnan(east.heading_rad)  # yaw 0: not available
    assert all(math.isnan(v) for v in unknown.vel_ned_mps)
    assert nofix is None  # no fix: no position
    assert headed.heading_rad == pytest.approx(0.0)  # 36000 = north
    assert decoder.stats.invalid == 0


def test_global_position_int_units_and_unknown_heading():
    m = mavlink.MAVLink_global_position_int_message(
        time_boot_ms=9000, lat=-353629904, lon=1491649392, alt=587850, relative_alt=6750,
        vx=-188, vy=6, vz=0, hdg=0xFFFF,
    )  # fmt: skip
    (rec, none), _ = decode_all(
        [m, mavlink.MAVLink_global_position_int_message(1, 0, 0, 0, 0, 0, 0, 0, 0)]
    )
    assert rec.lat_deg == pytest.approx(-35.3629904, abs=1e-9)
    assert rec.lon_deg == pytest.approx(149.1649392, abs=1e-9)
    assert (rec.alt_msl_m, rec.rel_alt_m) == pytest.approx((587.85, 6.75))
    assert rec.vel_ned_mps == pytest.approx((-1.88, 0.06, 0.0))
    assert math.isnan(rec.heading_rad)
    assert none is None  # lat = lon = 0: no position yet


def test_odometry_body_velocity_is_rotated_to_ned_with_its_covariance():
    half = math.pi / 4  # yaw 90 deg: body forward = east
    q = [math.cos(half), 0.0, 0.0, math.sin(half)]
    cov = [math.nan] * 21
    vel_cov = [0.0] * 21
    vel_cov[0], vel_cov[6], vel_cov[11] = 0.04, 0.01, 0.09  # body sigmas 0.2, 0.1, 0.3
    m = mavlink.MAVLink_odometry_message(
        time_usec=3_000_000, frame_id=mavlink.MAV_FRAME_LOCAL_NED,
        child_frame_id=mavlink.MAV_FRAME_BODY_FRD, x=1.0, y=2.0, z=-3.0, q=q,
        vx=1.0, vy=0.0, vz=0.5, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.1,
        pose_covariance=cov, velocity_covariance=vel_cov,
    )  # fmt: skip
    (rec,), _ = decode_all([m])
    assert isinstance(rec, Odometry)
    assert rec.vel_ned_mps == pytest.approx((0.0, 1.0, 0.5), abs=1e-6)
    assert rec.vel_sigma_mps == pytest.approx((0.1, 0.2, 0.3), abs=1e-6)  # x and y swap
    assert all(math.isnan(s) for s in (*rec.pos_sigma_m, *rec.rpy_sigma_rad))  # NaN first: unknown


def test_odometry_in_an_unsupported_frame_is_invalid():
    m = mavlink.MAVLink_odometry_message(
        3_000_000, mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_BODY_FRD, 0, 0, 0,
        [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21,
    )  # fmt: skip
    (rec,), decoder = decode_all([m])
    assert rec is None and decoder.stats.invalid == 1


def test_position_target_mask_and_frame():
    # ArduPilot GUIDED: position 3576, velocity 3527, pos+vel 3520, pos+vel+acc 3072
    position, velocity, pos_vel, pos_vel_acc = 3576, 3527, 3520, 3072

    def target(mask, frame=mavlink.MAV_FRAME_LOCAL_NED, x=1.0):
        return mavlink.MAVLink_position_target_local_ned_message(
            1000, frame, mask, x, 2.0, -3.0, 0.5, -0.5, 0.25, 0.1, 0.2, 0.3, 0.5, 0.05
        )

    got, decoder = decode_all(
        [
            target(position | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE),
            target(0xFFF & ~1024),  # a yaw-only target: nothing for the position
            target(0, mavlink.MAV_FRAME_BODY_OFFSET_NED),
            target(position),
            target(velocity),
            target(pos_vel),
            target(pos_vel_acc),
            target(pos_vel_acc | 512),  # the acceleration is a force: not used
            target(0, x=math.nan),  # NaN: not controlled
            target(0xFFF),  # everything ignored
        ]
    )
    yaw_ignored, nothing, offset, pos, vel, pv, pva, force, nan_x, none = got
    assert yaw_ignored.pos_ned_m == (1.0, 2.0, -3.0)
    assert math.isnan(yaw_ignored.yaw_rad) and math.isnan(yaw_ignored.vel_ned_mps[0])
    assert nothing is None and offset is None and none is None
    assert pos.pos_ned_m == (1.0, 2.0, -3.0) and all(map(math.isnan, pos.vel_ned_mps))
    assert math.isnan(pos.yaw_rad) and math.isnan(pos.yaw_rate_rps)  # 3576 ignores both
    assert nan_x.yaw_rad == 0.5 and nan_x.yaw_rate_rps == pytest.approx(0.05)
    assert all(map(math.isnan, vel.pos_ned_m)) and vel.vel_ned_mps == (0.5, -0.5, 0.25)
    assert pv.pos_ned_m == (1.0, 2.0, -3.0) and pv.vel_ned_mps == (0.5, -0.5, 0.25)
    assert all(map(math.isnan, pv.acc_ned_mps2))
    assert pva.acc_ned_mps2 == pytest.approx((0.1, 0.2, 0.3))
    assert all(map(math.isnan, force.acc_ned_mps2))
    assert math.isnan(nan_x.pos_ned_m[0]) and nan_x.pos_ned_m[1:] == (2.0, -3.0)
    assert decoder.stats.invalid == 0


def test_global_position_targets_as_ardupilot_sends_them():
    # ArduCopter 4.1 in AUTO (the real tlog): frame 0 (MSL), type_mask 65528 = position only
    auto = mavlink.MAVLink_position_target_global_int_message(
        71465, 0, 65528, -158402214, -479276199, 1077.93, 0, 0, 0, 0, 0, 0, 0, 0
    )
    rel = mavlink.MAVLink_position_target_global_int_message(
        1000, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 3520, 10, 20, 5.0, 1, 2, 3, 0, 0, 0, 0, 0
    )
    terrain = mavlink.MAVLink_position_target_global_int_message(
        1000, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 3576, 10, 20, 5.0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    local = mavlink.MAVLink_position_target_global_int_message(
        1000, mavlink.MAV_FRAME_LOCAL_NED, 3576, 10, 20, 5.0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    (a, r, ter, loc), decoder = decode_all([auto, rel, terrain, local])
    assert a.t_ns == 71_465_000_000 and a.alt_frame == ALT_MSL
    assert a.lat_deg == pytest.approx(-15.8402214) and a.lon_deg == pytest.approx(-47.9276199)
    assert a.alt_m == pytest.approx(1077.93, abs=1e-4)
    assert all(map(math.isnan, a.vel_ned_mps)) and math.isnan(a.yaw_rad)
    assert r.alt_frame == ALT_RELATIVE and r.vel_ned_mps == (1.0, 2.0, 3.0)
    assert ter.alt_frame == ALT_TERRAIN
    assert loc is None  # not a global frame
    assert decoder.stats.invalid == 0


def test_unix_time_usec_needs_a_system_time_first():
    unix_us = (BOOT_UNIX_NS + 20 * 10**9) // 1000
    assert unix_us > UNIX_USEC_MIN
    imu = mavlink.MAVLink_highres_imu_message(
        unix_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1000, 0, 0, 20, 0xFFFF
    )
    sys_time = mavlink.MAVLink_system_time_message(BOOT_UNIX_NS // 1000 + 10**7, 10_000)
    (before, _, after), decoder = decode_all([imu, sys_time, imu])
    assert before is None and decoder.stats.untimed == 1
    assert after.t_ns == 20 * 10**9  # Unix time mapped onto the boot clock


def test_heartbeat_takes_the_latest_boot_time_and_ground_stations_are_not_vehicles():
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 129, 4, 4, 3)
    gcs = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3
    )
    decoder = MavlinkDecoder(SourceStats())
    enc = MavlinkEncoder()
    assert decoder.decode(parse(enc.frame(hb))).record is None  # nothing timed seen yet
    assert decoder.stats.untimed == 1
    decoder.decode(parse(enc.frame(SAMPLES[Attitude])))
    got = decoder.decode(parse(enc.frame(hb)))
    assert got.record.t_ns == T_MS_NS and got.record.armed
    assert not got.own_time  # a borrowed time says nothing about ordering
    assert decoder.decode(parse(enc.frame(gcs))).record is None
    assert decoder.stats.untimed == 1 and decoder.stats.invalid == 0


@pytest.mark.parametrize(
    "msg",
    [
        mavlink.MAVLink_attitude_message(1, math.nan, 0, 0, 0, 0, 0),
        mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 500.0),  # 500 rad/s
        mavlink.MAVLink_local_position_ned_message(1, 0, math.nan, 0, 0, 0, 0),
        mavlink.MAVLink_local_position_ned_message(1, 2e6, 0, 0, 0, 0, 0),  # 2000 km
        mavlink.MAVLink_local_position_ned_message(1, 0, 0, 0, 0, 5e3, 0),  # 5 km/s
        mavlink.MAVLink_attitude_quaternion_message(1, 0.9, 0, 0, 0, 0, 0, 0, [0] * 4),
        mavlink.MAVLink_highres_imu_message(1, math.nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_position_target_global_int_message(
            1, mavlink.MAV_FRAME_GLOBAL_INT, 0, 95 * 10**7, 0, 10.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
    ],
    ids=lambda m: m.get_type(),
)
def test_nan_and_absurd_fields_are_invalid(msg):
    (rec,), decoder = decode_all([msg])
    assert rec is None
    assert decoder.stats.invalid == 1 and decoder.stats.decoded == 0


@pytest.mark.parametrize(
    ("msg", "problem"),
    [
        (
            mavlink.MAVLink_attitude_message(1, math.nan, 0, 0, 0, 0, 0),
            "ATTITUDE angles is not finite: (nan, 0.0, 0.0)",
        ),
        (
            mavlink.MAVLink_attitude_message(1, 0, -math.inf, 0, 0, 0, 0),
            "ATTITUDE angles is not finite: (0.0, -inf, 0.0)",
        ),
        (
            mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 500.0),
            "ATTITUDE rates out of range (|v| > 100): (0.0, 0.0, 500.0)",
        ),
        (
            mavlink.MAVLink_local_position_ned_message(1, 2e6, 0, 0, 0, 0, 0),
            "LOCAL_POSITION_NED position out of range (|v| > 1e+06): (2000000.0, 0.0, 0.0)",
        ),
        (
            mavlink.MAVLink_attitude_quaternion_message(1, 0.9, 0, 0, 0, 0, 0, 0, [0] * 4),
            "ATTITUDE_QUATERNION q is not a unit quaternion (norm 0.9)",
        ),
        (
            mavlink.MAVLink_attitude_quaternion_message(1, 1, math.nan, 0, 0, 0, 0, 0, [0] * 4),
            "ATTITUDE_QUATERNION q is not finite: (1.0, nan, 0.0, 0.0)",
        ),
    ],
    ids=lambda v: v.get_type() if isinstance(v, mavlink.MAVLink_message) else "",
)
def test_invalid_fields_say_what_is_wrong(msg, problem):
    decoder = MavlinkDecoder(SourceStats())
    assert decoder.decode(msg).record is None
    assert decoder.last_problem == problem


def test_types_without_decoder_are_unknown():
    (rec,), decoder = decode_all([mavlink.MAVLink_vfr_hud_message(1.0, 2.0, 90, 50, 10.0, 0.5)])
    assert rec is None and decoder.stats.unknown == 1
