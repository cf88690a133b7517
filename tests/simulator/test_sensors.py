"""Sensor model: settings validation and the physics of each record, on hand-made truths."""

import json
import math

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.frames import ORIGIN, Setpoint
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    GlobalPosition,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    PositionTarget,
    SystemTime,
)
from twin.rotations import quat_to_euler
from twin.simulator import (
    STREAMS,
    SensorModel,
    Truth,
    altitude_from_pressure_hpa,
    geodetic_to_ned,
    ned_to_geodetic,
    pressure_hpa_from_altitude,
)
from twin.simulator.sensors import measure

G = 9.81
NOISELESS = {
    name: 0.0
    for name in (
        "pos_sigma_m", "vel_sigma_mps", "euler_sigma_rad", "rate_sigma_rps", "gyro_sigma_rps",
        "accel_sigma_mps2", "mag_sigma_gauss", "baro_sigma_m", "temperature_sigma_c",
        "gps_horizontal_sigma_m", "gps_vertical_sigma_m", "gps_vel_sigma_mps",
    )
}  # fmt: skip


def _truth(x, accel=None, n=200, rate=100, setpoints=(ORIGIN,)):
    """A constant truth: state x (12,) held for n samples, NED acceleration ``accel``."""
    x = np.tile(np.asarray(x, dtype=float), (n, 1))
    a = np.zeros((n, 3)) if accel is None else np.tile(accel, (n, 1))
    t_ns = 5_000_000_000 + np.arange(n, dtype=np.int64) * (1_000_000_000 // rate)
    return Truth(
        t_ns=t_ns, x=x, accel_ned_mps2=a, setpoint_index=np.zeros(n, dtype=np.int64),
        setpoints=tuple(setpoints), setpoint_t_ns=(int(t_ns[0]),), disturbances=(),
        disturbance_t_ns=(), rate_hz=rate, gravity_mps2=G,
    )  # fmt: skip


def _state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    return np.array([*pos, *vel, *rpy, *rates], dtype=float)


# --- settings -------------------------------------------------------------------------------


def test_default_rates_and_truth_rate():
    m = SensorModel()
    assert m.rates_hz() == {
        "HEARTBEAT": 1, "SYSTEM_TIME": 1, "ATTITUDE": 50, "ATTITUDE_QUATERNION": 50,
        "LOCAL_POSITION_NED": 25, "HIGHRES_IMU": 100, "GLOBAL_POSITION_INT": 10,
        "POSITION_TARGET_LOCAL_NED": 5,
    }  # fmt: skip
    assert list(m.rates_hz()) == list(STREAMS)
    assert m.sample_rate_hz() == 100


def test_truth_rate_is_derived_from_the_streams():
    assert SensorModel(local_position_ned_hz=30).sample_rate_hz() == 300
    assert SensorModel(highres_imu_hz=0, attitude_hz=20).sample_rate_hz() == 100
    scaled = SensorModel(rate_scale=10)
    assert scaled.rates_hz()["HIGHRES_IMU"] == 1000
    assert scaled.rates_hz()["HEARTBEAT"] == 1  # 1 Hz streams are not scaled
    assert scaled.sample_rate_hz() == 1000


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"attitude_hz": -1}, "non-negative integer"),
        ({"attitude_hz": 12.5}, "non-negative integer"),
        ({"attitude_hz": True}, "non-negative integer"),
        ({"rate_scale": 0.0}, "rate_scale"),
        ({"rate_scale": 1.5}, "keeps every rate an integer"),
        ({"local_position_ned_hz": 30, "truth_rate_hz": 100}, "do not divide"),
        ({"truth_rate_hz": 0}, "truth_rate_hz"),
        ({"pos_sigma_m": -0.1}, ">= 0"),
        ({"accel_sigma_mps2": float("nan")}, "finite"),
        ({"drop_probability": 1.0}, r"\[0, 1\)"),
        ({"gyro_bias_rps": (0.0, 0.0)}, "three components"),
        ({"origin_lat_deg": 89.5}, "lat"),
        ({name: 0 for name in ("heartbeat_hz", "system_time_hz", "attitude_hz",
                               "attitude_quaternion_hz", "local_position_ned_hz",
                               "highres_imu_hz", "global_position_int_hz",
                               "position_target_hz")}, "switched off"),
    ],
)  # fmt: skip
def test_sensor_model_validation(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SensorModel(**kwargs)


def test_settings_are_json():
    d = json.loads(json.dumps(SensorModel().to_dict(), allow_nan=False))
    assert d["effective_truth_rate_hz"] == 100
    assert d["gyro_bias_rps"] == list(SensorModel().gyro_bias_rps)


def test_truth_rate_mismatch_is_reported():
    with pytest.raises(ConfigError, match="sensor model needs"):
        measure(_truth(_state(), rate=50), SensorModel(), seed=0, boot_unix_ns=0)


# --- records --------------------------------------------------------------------------------


def test_stream_counts_and_types():
    out = measure(_truth(_state(), n=200), SensorModel(), seed=0, boot_unix_ns=0)
    expected = {
        "HEARTBEAT": 2,
        "SYSTEM_TIME": 2,
        "ATTITUDE": 100,
        "ATTITUDE_QUATERNION": 100,
        "LOCAL_POSITION_NED": 50,
        "HIGHRES_IMU": 200,
        "GLOBAL_POSITION_INT": 20,
        "POSITION_TARGET_LOCAL_NED": 10,
    }
    assert {k: len(v) for k, v in out.items()} == expected
    for name, records in out.items():
        assert all(type(r) is STREAMS[name] for r in records)
        t = [r.t_ns for r in records]
        assert t == sorted(t) and isinstance(t[0], int)


def test_accelerometer_reads_specific_force_in_body_axes():
    model = SensorModel(**NOISELESS)
    level = measure(_truth(_state()), model, 0, 0)["HIGHRES_IMU"][0]
    np.testing.assert_allclose(level.accel_frd_mps2, (0.0, 0.0, -G), atol=1e-12)
    # pitched up by theta at rest: f = R^T (-g e3) = (g sin th, 0, -g cos th)
    th = 0.3
    pitched = measure(_truth(_state(rpy=(0.0, th, 1.0))), model, 0, 0)["HIGHRES_IMU"][0]
    np.testing.assert_allclose(
        pitched.accel_frd_mps2, (G * np.sin(th), 0.0, -G * np.cos(th)), atol=1e-12
    )
    # free fall (a = g e3) reads zero
    falling = measure(_truth(_state(rpy=(0.2, -0.1, 2.0)), accel=(0, 0, G)), model, 0, 0)
    np.testing.assert_allclose(falling["HIGHRES_IMU"][0].accel_frd_mps2, 0.0, atol=1e-12)


def test_gyro_bias_and_noise():
    model = SensorModel()
    rates = (0.1, -0.2, 0.3)
    imu = measure(_truth(_state(rates=rates), n=4000), model, 0, 0)["HIGHRES_IMU"]
    gyro = np.array([r.gyro_frd_rps for r in imu])
    np.testing.assert_allclose(gyro.mean(axis=0), np.add(rates, model.gyro_bias_rps), atol=1e-3)
    np.testing.assert_allclose(gyro.std(axis=0), model.gyro_sigma_rps, rtol=0.1)


def test_magnetometer_rotates_the_earth_field_into_the_body():
    model = SensorModel(**NOISELESS)
    fn, fe, fd = model.mag_field_ned_gauss
    level = measure(_truth(_state()), model, 0, 0)["HIGHRES_IMU"][0]
    np.testing.assert_allclose(level.mag_frd_gauss, (fn, fe, fd), atol=1e-12)
    east = measure(_truth(_state(rpy=(0.0, 0.0, np.pi / 2))), model, 0, 0)["HIGHRES_IMU"][0]
    np.testing.assert_allclose(east.mag_frd_gauss, (fe, -fn, fd), atol=1e-12)


def test_barometer_follows_the_standard_atmosphere():
    assert pressure_hpa_from_altitude(0.0) == pytest.approx(1013.25)
    assert pressure_hpa_from_altitude(1000.0) == pytest.approx(898.76, abs=0.05)
    h = np.array([-100.0, 0.0, 488.0, 3000.0])
    np.testing.assert_allclose(
        altitude_from_pressure_hpa(pressure_hpa_from_altitude(h)), h, atol=1e-9
    )
    model = SensorModel(**NOISELESS)
    imu = measure(_truth(_state(pos=(0, 0, -10.0))), model, 0, 0)["HIGHRES_IMU"][0]
    assert imu.pressure_alt_m == pytest.approx(model.origin_alt_m + 10.0)
    assert imu.temperature_c == pytest.approx(15.0 - 0.0065 * (model.origin_alt_m + 10.0))
    # 10 m of climb is about 1.1 hPa near the ground
    ground = measure(_truth(_state()), model, 0, 0)["HIGHRES_IMU"][0]
    assert ground.abs_pressure_hpa - imu.abs_pressure_hpa == pytest.approx(1.13, abs=0.03)


def test_attitude_and_quaternion_report_the_same_estimate():
    out = measure(_truth(_state(rpy=(0.2, -0.3, 3.1), rates=(1, 2, 3))), SensorModel(), 1, 0)
    for att, q in zip(out["ATTITUDE"], out["ATTITUDE_QUATERNION"], strict=True):
        assert isinstance(att, Attitude) and isinstance(q, AttitudeQuaternion)
        assert att.t_ns == q.t_ns
        assert np.linalg.norm(q.q_wxyz) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(quat_to_euler(q.q_wxyz), att.rpy_rad, atol=1e-9)
        assert att.rates_frd_rps == q.rates_frd_rps
        assert -np.pi < att.rpy_rad[2] <= np.pi


def test_global_position_converts_back_to_local():
    model = SensorModel(**NOISELESS)
    pos = (12.0, -7.5, -10.0)
    out = measure(_truth(_state(pos=pos, vel=(1, 2, 3), rpy=(0, 0, -0.5))), model, 0, 0)
    gp = out["GLOBAL_POSITION_INT"][0]
    assert isinstance(gp, GlobalPosition)
    np.testing.assert_allclose(
        geodetic_to_ned(gp.lat_deg, gp.lon_deg, gp.alt_msl_m, model.origin), pos, atol=1e-6
    )
    assert gp.rel_alt_m == pytest.approx(10.0)
    assert gp.alt_msl_m == pytest.approx(model.origin_alt_m + 10.0)
    assert gp.heading_rad == pytest.approx(2 * np.pi - 0.5)
    assert gp.vel_ned_mps == (1.0, 2.0, 3.0)


def test_flat_earth_scale_matches_the_wgs84_degree_lengths():
    """Independent series for the length of a degree (m) at latitude phi."""
    lat0 = 47.397742
    phi = math.radians(lat0)
    m_per_deg_lat = 111132.92 - 559.82 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi)
    m_per_deg_lon = 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi)
    lat, lon, alt = ned_to_geodetic(np.array([100.0, 100.0, -5.0]), (lat0, 8.5, 400.0))
    assert (lat - lat0) * m_per_deg_lat == pytest.approx(100.0, rel=1e-4)
    assert (lon - 8.5) * m_per_deg_lon == pytest.approx(100.0, rel=1e-4)
    assert alt == pytest.approx(405.0)


def test_heartbeat_system_time_and_target():
    sp = Setpoint((1.0, 2.0, -3.0), 0.7)
    out = measure(_truth(_state(), setpoints=(sp,)), SensorModel(), 0, boot_unix_ns=10**18)
    hb = out["HEARTBEAT"][0]
    assert isinstance(hb, Heartbeat) and hb.armed
    assert (hb.vehicle_type, hb.autopilot, hb.system_status) == (2, 0, 4)
    assert hb.base_mode & 8 and hb.base_mode & 16 and hb.base_mode & 1
    st = out["SYSTEM_TIME"][0]
    assert isinstance(st, SystemTime) and st.unix_ns == 10**18 + st.t_ns
    pt = out["POSITION_TARGET_LOCAL_NED"][0]
    assert isinstance(pt, PositionTarget)
    assert pt.pos_ned_m == (1.0, 2.0, -3.0) and pt.yaw_rad == 0.7


def test_noise_is_seeded_per_stream():
    truth = _truth(_state(pos=(1, 2, -3)))
    a = measure(truth, SensorModel(), 5, 0)
    b = measure(truth, SensorModel(global_position_int_hz=0, highres_imu_hz=50), 5, 0)
    c = measure(truth, SensorModel(), 6, 0)
    assert a["LOCAL_POSITION_NED"] == b["LOCAL_POSITION_NED"]
    assert a["LOCAL_POSITION_NED"] != c["LOCAL_POSITION_NED"]
    assert b["GLOBAL_POSITION_INT"] == []
    lp = a["LOCAL_POSITION_NED"][0]
    assert isinstance(lp, LocalPositionNed) and all(isinstance(v, float) for v in lp.pos_ned_m)
    assert isinstance(a["HIGHRES_IMU"][0], HighresImu)
