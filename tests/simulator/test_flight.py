"""Simulated flights: closed-loop truth, telemetry counts, link effects, determinism, speed."""

import dataclasses
import json
import time

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.frames import Setpoint, nearest_heading, to_setpoint_frame
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    GlobalPosition,
    HighresImu,
    LocalPositionNed,
    PositionTarget,
    SystemTime,
)
from twin.rotations import quat_to_euler
from twin.simulator import (
    DEFAULT_START_UNIX_NS,
    STREAMS,
    Emission,
    Mission,
    SensorModel,
    default_mission,
    fly,
    geodetic_to_ned,
    simulate_truth,
)
from twin.state import PAPER_BOX, wrap_angle
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import rk4

DURATION_S = 60.0


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop.reference()


@pytest.fixture(scope="module")
def flight(loop):
    return fly(default_mission(seed=0, duration_s=DURATION_S), loop, seed=0)


def _relative(flight):
    """Truth in the active setpoint's frame (K, 12)."""
    t_sp = np.array([t for t, _ in flight.setpoints])
    active = np.searchsorted(t_sp, flight.truth_t_ns, side="right") - 1
    e = np.empty_like(flight.truth_x)
    for k, (_, sp) in enumerate(flight.setpoints):
        sel = active == k
        e[sel] = to_setpoint_frame(flight.truth_x[sel], sp)
    return e


def _by_type(flight, cls, delivered=True):
    source = flight.delivered() if delivered else (e for e in flight.emissions)
    return [e.msg for e in source if type(e.msg) is cls]


# --- the truth ------------------------------------------------------------------------------


def test_relative_state_stays_mostly_inside_the_paper_box(flight):
    inside = np.all(np.abs(_relative(flight)) <= PAPER_BOX, axis=1)
    print(f"fraction of samples inside the paper box: {inside.mean():.3f}")
    assert inside.mean() >= 0.8
    assert not inside.all()  # the large steps leave it


def test_vehicle_converges_before_each_small_step_ends(flight):
    e = _relative(flight)
    t_sp = [t for t, _ in flight.setpoints] + [int(flight.truth_t_ns[-1]) + 1]
    kicks = [t for t, _ in flight.disturbances]
    checked = 0
    for k in range(1, len(flight.setpoints)):
        prev, sp = flight.setpoints[k - 1][1], flight.setpoints[k][1]
        step = np.subtract(sp.pos_ned_m, prev.pos_ned_m)
        dyaw = abs(wrap_angle(sp.yaw_rad - prev.yaw_rad))
        large = np.hypot(step[0], step[1]) > 1.6 or dyaw > np.pi / 6 + 1e-9
        kicked = any(t_sp[k] <= t < t_sp[k + 1] for t in kicks)
        if large or kicked or t_sp[k + 1] > flight.truth_t_ns[-1]:
            continue
        last = np.searchsorted(flight.truth_t_ns, t_sp[k + 1]) - 1
        assert np.linalg.norm(e[last, 0:3]) < 0.35, (k, e[last, 0:3])
        assert abs(e[last, 8]) < 0.02
        assert np.linalg.norm(e[last, 3:6]) < 0.15
        checked += 1
    assert checked >= 4


def test_truth_grid_clock_and_wrapping(flight):
    t = flight.truth_t_ns
    assert t.dtype == np.int64 and t[0] == round(SensorModel().boot_offset_s * 1e9)
    assert np.all(np.diff(t) == 10_000_000)
    assert len(t) == round(DURATION_S * 100) + 1
    assert flight.truth_x.shape == (len(t), 12)
    assert np.all((flight.truth_x[:, 8] > -np.pi) & (flight.truth_x[:, 8] <= np.pi))
    assert flight.boot_unix_ns + t[0] == DEFAULT_START_UNIX_NS
    assert flight.setpoints[0][0] == t[0]


def test_disturbances_jump_velocity_and_rates(flight):
    for t_ns, dx in flight.disturbances:
        k = int(np.searchsorted(flight.truth_t_ns, t_ns))
        jump = flight.truth_x[k] - flight.truth_x[k - 1]
        np.testing.assert_allclose(jump[3:6], dx[3:6], atol=0.1)  # + one sample of flight
        np.testing.assert_allclose(jump[9:12], dx[9:12], atol=0.2)
        assert np.all(np.abs(jump[0:3]) < 0.05)


def test_truth_matches_batched_rk4_between_events(loop):
    """The truth (DOP853 per segment) equals twin.vehicle.integrate.rk4 toward the same
    setpoints."""
    x0 = np.array([0.5, -0.3, -9.0, 1, -1, 0.5, 0.3, -0.2, 3.0, 2, -1, 1.5])
    kick = np.zeros(12)
    kick[3], kick[11] = 1.0, 2.0
    sp0, sp1 = Setpoint((0, 0, -10), 2.9), Setpoint((1, 1, -9), -2.9)
    mission = Mission(4.0, x0, ((0.0, sp0), (1.5, sp1)), ((2.5, kick),))
    for preset in ("rigid-body", "paper-plain"):
        cl = ClosedLoop.reference(preset)
        truth = simulate_truth(mission, cl, 100)
        t = np.arange(151) / 100
        a0 = nearest_heading(sp0, x0[8])
        seg0 = rk4(lambda s, cl=cl, sp=a0: cl.rhs_cf(s, sp), x0[None], t, substeps=8)[0]
        a1 = nearest_heading(sp1, seg0[-1, 8])  # -2.9 + 2 pi: the short way round from ~2.9
        assert a1.yaw_rad == pytest.approx(2 * np.pi - 2.9)
        seg1 = rk4(lambda s, cl=cl, sp=a1: cl.rhs_cf(s, sp), seg0[-1][None], t[:101], 8)[0]
        a2 = nearest_heading(sp1, seg1[-1, 8])
        x2 = (seg1[-1] + kick)[None]
        seg2 = rk4(lambda s, cl=cl, sp=a2: cl.rhs_cf(s, sp), x2, t, substeps=8)[0]
        expected = np.concatenate([seg0[:-1], seg1[:-1], seg2])
        expected[:, 8] = wrap_angle(expected[:, 8])
        np.testing.assert_allclose(truth.x, expected, rtol=0, atol=1e-7)


def test_truth_at_interpolates(flight):
    t, x = flight.truth_t_ns, flight.truth_x
    np.testing.assert_allclose(flight.truth_at(int(t[123])), x[123])
    mid = flight.truth_at((t[10:20] + t[11:21]) // 2)
    assert mid.shape == (10, 12)
    np.testing.assert_allclose(mid[:, :8], 0.5 * (x[10:20, :8] + x[11:21, :8]), atol=1e-12)
    with pytest.raises(ConfigError, match="truth is known"):
        flight.truth_at(int(t[0]) - 1)


def test_truth_at_interpolates_yaw_on_the_circle():
    x0 = np.zeros(12)
    x0[8], x0[11] = 3.1, 2.0  # spinning through +-pi
    m = Mission(1.0, x0, ((0.0, Setpoint((0, 0, 0), 3.1)),))
    f = fly(m, sensors=SensorModel(drop_probability=0.0))
    yaw = f.truth_x[:, 8]
    k = int(np.argmax(np.abs(np.diff(yaw))))  # the wrap
    assert yaw[k] > 3.0 and yaw[k + 1] < -3.0
    mid = f.truth_at((f.truth_t_ns[k] + f.truth_t_ns[k + 1]) // 2)[8]
    assert abs(wrap_angle(mid - yaw[k])) < 0.02 and abs(mid) > 3.1


# --- the telemetry --------------------------------------------------------------------------


def test_counts_match_rates_and_drop_probability(flight):
    counts = flight.counts()
    rates = SensorModel().rates_hz()
    for name, cls in STREAMS.items():
        expected = int(DURATION_S * rates[name]) + 1
        key = cls.__name__
        assert counts[f"{key}.emitted"] == expected, name
        assert counts[f"{key}.delivered"] + counts[f"{key}.dropped"] == expected
    assert (
        counts["emitted"]
        == len(flight.emissions)
        == sum(counts[f"{c.__name__}.emitted"] for c in STREAMS.values())
    )
    p = SensorModel().drop_probability
    n = counts["emitted"]
    assert abs(counts["dropped"] - p * n) < 4 * np.sqrt(n * p * (1 - p))
    assert counts["delivered"] == sum(1 for _ in flight.delivered())
    print("messages/s:", {k: v / DURATION_S for k, v in counts.items() if k.endswith(".emitted")})


def test_high_drop_probability_is_realised(loop):
    m = default_mission(seed=1, duration_s=20.0)
    f = fly(m, loop, SensorModel(drop_probability=0.2), seed=3)
    c = f.counts()
    assert c["dropped"] / c["emitted"] == pytest.approx(0.2, abs=0.015)
    assert all(not e.dropped for e in f.delivered())


def test_arrival_order_and_latency(flight):
    arrival = np.array([e.arrival_ns for e in flight.emissions])
    t = np.array([e.msg.t_ns for e in flight.emissions])
    assert np.all(np.diff(arrival) >= 0)
    latency = arrival - (flight.boot_unix_ns + t)
    model = SensorModel()
    assert latency.min() >= round(model.latency_s * 1e9)
    mean_jitter = latency.mean() / 1e9 - model.latency_s
    assert mean_jitter == pytest.approx(model.latency_jitter_mean_s, rel=0.1)
    assert np.any(np.diff(t) < 0)  # mild reordering across streams
    assert all(
        isinstance(e.arrival_ns, int) and isinstance(e.msg.t_ns, int) for e in flight.emissions
    )


def test_local_position_noise_statistics(flight):
    msgs = _by_type(flight, LocalPositionNed)
    t = np.array([m.t_ns for m in msgs])
    truth = flight.truth_at(t)
    pos_err = np.array([m.pos_ned_m for m in msgs]) - truth[:, 0:3]
    vel_err = np.array([m.vel_ned_mps for m in msgs]) - truth[:, 3:6]
    model = SensorModel()
    np.testing.assert_allclose(pos_err.std(axis=0), model.pos_sigma_m, rtol=0.1)
    np.testing.assert_allclose(vel_err.std(axis=0), model.vel_sigma_mps, rtol=0.1)
    assert np.all(np.abs(pos_err.mean(axis=0)) < 4 * model.pos_sigma_m / np.sqrt(len(msgs)))


def test_attitude_noise_and_quaternion_consistency(flight):
    att = {m.t_ns: m for m in _by_type(flight, Attitude, delivered=False)}
    quats = _by_type(flight, AttitudeQuaternion, delivered=False)
    q = np.array([m.q_wxyz for m in quats])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    rpy = np.array([att[m.t_ns].rpy_rad for m in quats])
    np.testing.assert_allclose(quat_to_euler(q), rpy, atol=1e-9)
    err = rpy - flight.truth_at(np.array([m.t_ns for m in quats]))[:, 6:9]
    err[:, 2] = wrap_angle(err[:, 2])
    np.testing.assert_allclose(err.std(axis=0), SensorModel().euler_sigma_rad, rtol=0.1)


def test_accelerometer_at_hover(loop):
    hover = np.zeros(12)
    hover[2] = -10.0
    m = Mission(10.0, hover, ((0.0, Setpoint((0, 0, -10), 0.0)),))
    f = fly(m, loop, seed=2)
    imu = _by_type(f, HighresImu)
    accel = np.array([r.accel_frd_mps2 for r in imu])
    np.testing.assert_allclose(accel.mean(axis=0), (0.0, 0.0, -9.81), atol=0.01)
    np.testing.assert_allclose(accel.std(axis=0), SensorModel().accel_sigma_mps2, rtol=0.15)
    np.testing.assert_allclose(f.truth_x, np.broadcast_to(hover, f.truth_x.shape), atol=1e-12)


def test_accelerometer_reads_thrust_over_mass_in_flight(flight, loop):
    """Thrust is along body -z and there is no drag: f_frd = (0, 0, -T/m) at every sample."""
    imu = _by_type(flight, HighresImu)
    t = np.array([r.t_ns for r in imu])
    accel = np.array([r.accel_frd_mps2 for r in imu])
    t_sp = np.array([ts for ts, _ in flight.setpoints])
    active = np.searchsorted(t_sp, t, side="right") - 1
    x = flight.truth_x[np.searchsorted(flight.truth_t_ns, t)]
    thrust = np.empty(len(t))
    for k, (_, sp) in enumerate(flight.setpoints):
        sel = active == k
        thrust[sel] = loop.control(x[sel], sp)[:, 0]
    expected_z = -thrust / loop.vehicle.mass_kg
    assert np.ptp(expected_z) > 0.2  # the manoeuvres change the thrust
    sigma = SensorModel().accel_sigma_mps2
    residual = accel - np.column_stack([np.zeros((len(t), 2)), expected_z])
    np.testing.assert_allclose(residual.std(axis=0), sigma, rtol=0.1)
    assert np.all(np.abs(residual.mean(axis=0)) < 4 * sigma / np.sqrt(len(t)))


def test_global_position_converts_back_to_local(flight):
    model = SensorModel()
    msgs = _by_type(flight, GlobalPosition)
    lla = np.array([(m.lat_deg, m.lon_deg, m.alt_msl_m) for m in msgs])
    local = geodetic_to_ned(lla[:, 0], lla[:, 1], lla[:, 2], model.origin)
    err = local - flight.truth_at(np.array([m.t_ns for m in msgs]))[:, 0:3]
    np.testing.assert_allclose(err.std(axis=0), [0.3, 0.3, 0.5], rtol=0.25)
    assert np.all(np.abs(err.mean(axis=0)) < 0.15)
    rel = np.array([m.rel_alt_m for m in msgs])
    np.testing.assert_allclose(rel, -local[:, 2], atol=1e-6)
    heading = np.array([m.heading_rad for m in msgs])
    assert np.all((heading >= 0) & (heading < 2 * np.pi))


def test_position_target_is_the_active_setpoint(flight):
    for m in _by_type(flight, PositionTarget, delivered=False):
        active = [sp for t, sp in flight.setpoints if t <= m.t_ns][-1]
        assert m.pos_ned_m == tuple(active.pos_ned_m) and m.yaw_rad == active.yaw_rad


def test_system_time_maps_boot_to_unix(flight):
    for m in _by_type(flight, SystemTime):
        assert m.unix_ns == flight.boot_unix_ns + m.t_ns


# --- determinism, metadata, scale -----------------------------------------------------------


def test_same_seed_is_bit_identical_and_seeds_differ(loop):
    m = default_mission(seed=4, duration_s=10.0)
    a, b = fly(m, loop, seed=9), fly(m, loop, seed=9)
    assert a.emissions == b.emissions
    assert np.array_equal(a.truth_x, b.truth_x) and np.array_equal(a.truth_t_ns, b.truth_t_ns)
    c = fly(m, loop, seed=10)
    assert c.emissions != a.emissions
    assert np.array_equal(c.truth_x, a.truth_x)  # the seed is for sensors, not the vehicle
    d = fly(default_mission(seed=5, duration_s=10.0), loop, seed=9)
    assert not np.allclose(d.truth_x, a.truth_x)


def test_record_types_and_metadata(flight):
    e = flight.emissions[0]
    assert isinstance(e, Emission)
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.dropped = True  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        flight.truth_x[0, 0] = 1.0
    meta = json.loads(json.dumps(flight.metadata, allow_nan=False))
    assert meta["preset"] == "rigid-body" and meta["seed"] == 0
    assert meta["duration_s"] == DURATION_S and meta["truth_rate_hz"] == 100
    assert meta["sensors"]["effective_rates_hz"]["HIGHRES_IMU"] == 100
    assert len(meta["mission"]["setpoints"]) == len(flight.setpoints)
    assert (flight.sysid, flight.compid) == (1, 1)


def test_rate_scale_raises_rates_and_truth_rate(loop):
    m = default_mission(seed=0, duration_s=3.0)
    f = fly(m, loop, SensorModel(rate_scale=4, drop_probability=0.0))
    c = f.counts()
    assert c["HighresImu.emitted"] == 3 * 400 + 1
    assert c["Heartbeat.emitted"] == 3 + 1
    assert np.all(np.diff(f.truth_t_ns) == 2_500_000)
    assert f.metadata["truth_integrator"].startswith("DOP853")


def test_fly_validates_its_input(loop):
    with pytest.raises(ConfigError, match="Mission"):
        fly("mission.yaml", loop)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="non-negative integer"):
        fly(default_mission(0, 1.0), loop, seed=-1)


def test_one_minute_of_the_default_mission_has_its_events(flight):
    """What one minute shows: a setpoint every 5-8 s, one disturbance, IMU at 100 Hz."""
    assert 60 / 8 < len(flight.setpoints) <= 60 / 5 + 1 and len(flight.disturbances) == 1
    assert flight.counts()["HighresImu.emitted"] == 60 * 100 + 1


@pytest.mark.slow  # ~4-8 s
def test_ten_minute_flight_builds_quickly(loop):
    """The README's figure: a 10-minute flight built in 3.6 s (quiet machine). CPU time, not wall
    time, so that a busy machine does not need a loose bound; 2x for a shared core's caches."""
    m = default_mission(seed=0, duration_s=600.0)
    t0, c0 = time.perf_counter(), time.process_time()
    f = fly(m, loop)
    cpu_s = time.process_time() - c0
    print(f"10-minute flight: {time.perf_counter() - t0:.2f} s wall, {cpu_s:.2f} s CPU")
    assert cpu_s < 2 * 3.6
    assert 600 / 8 < len(f.setpoints) <= 600 / 5 + 1 and len(f.disturbances) == 10
    assert f.counts()["HighresImu.emitted"] == 600 * 100 + 1
