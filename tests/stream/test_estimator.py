"""The Kalman estimator: exact-answer problems, gating, timing, wrapping, NaN, determinism, and a
short simulated flight."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from twin.errors import ConfigError
from twin.geodesy import geodetic_to_ned, ned_to_geodetic
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    ClockReset,
    GlobalPosition,
    GpsGlobalOrigin,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Odometry,
    PositionTarget,
    SystemTime,
    TruthState,
)
from twin.rotations import euler_to_quat
from twin.simulator import default_mission, fly
from twin.state import GROUPS, IYAW, STATE_DIM, wrap_angle
from twin.stream.estimator import (
    KERNELS,
    EstimatorConfig,
    KalmanEstimator,
    MeasurementCounts,
    kinematics,
    kinematics_jacobian,
)

NS = 1_000_000_000
T0 = 5 * NS  # boot-clock time of the first record
RPY0 = (0.05, -0.1, 0.3)
ZERO3 = (0.0, 0.0, 0.0)
NAN3 = (math.nan, math.nan, math.nan)


def _t(t_s: float) -> int:
    return T0 + round(t_s * NS)


def _lpn(t_s: float, pos, vel=ZERO3) -> LocalPositionNed:
    return LocalPositionNed(_t(t_s), tuple(pos), tuple(vel))


def _att(t_s: float, rpy=RPY0, rates=ZERO3) -> Attitude:
    return Attitude(_t(t_s), tuple(rpy), tuple(rates))


def _stream(duration_s: float, position, attitude, *, pos_hz=25, att_hz=50) -> list:
    """Noise-free records from truth functions: position(t) -> (pos, vel), attitude(t) ->
    (rpy, rates); LOCAL_POSITION_NED at pos_hz and ATTITUDE at att_hz, in time order."""
    out = []
    n = round(duration_s * att_hz)
    for k in range(n + 1):
        t = k / att_hz
        if k % (att_hz // pos_hz) == 0:
            out.append(_lpn(t, *position(t)))
        out.append(_att(t, *attitude(t)))
    return out


def _static(t):
    return (1.0, 2.0, -3.0), ZERO3


def _level(t):
    return RPY0, ZERO3


def _run(records, config=None):
    est = KalmanEstimator(config)
    state, estimates = est.run(records)
    return est, state, estimates


def _initialised(config=None):
    """An estimator and its state after 2 s of exact static measurements."""
    est, state, _ = _run(_stream(2.0, _static, _level), config)
    return est, state


# --------------------------------------------------------------------------------------------
# exact answers


def test_static_truth_converges_from_a_bad_first_fix():
    records = _stream(5.0, _static, _level)
    first = records[0]
    records[0] = dataclasses.replace(first, pos_ned_m=(1.05, 1.95, -3.04), vel_ned_mps=(0.1, 0, 0))
    _, state, estimates = _run(records)
    truth = np.array([1.0, 2.0, -3.0, 0, 0, 0, *RPY0, 0, 0, 0])
    assert state.x.shape == (12,) and state.P.shape == (12, 12)
    err0 = np.abs(estimates[0].x - truth)[0:3].max()
    err = np.abs(state.x - truth)
    assert err0 > 0.03 and err[0:3].max() < 2e-3 and err[3:6].max() < 2e-3
    assert err[6:].max() < 1e-12  # attitude measured exactly from the start
    sigma = np.sqrt(np.diag(state.P))
    assert np.all(sigma[0:3] < 0.02) and np.all(sigma[6:9] < 0.003)  # below one measurement's
    assert np.allclose(state.P, state.P.T)
    assert state.counts.rejections() == dict.fromkeys(state.counts.rejections(), 0)


def test_constant_velocity_is_tracked_from_positions_alone():
    v = np.array([1.0, -0.5, 0.2])
    w = np.array([0.0, 0.0, 0.4])  # constant yaw rate, level: yaw = yaw0 + r t

    def position(t):
        return tuple(np.array([1.0, 2.0, -3.0]) + v * t), NAN3  # velocity unknown

    def attitude(t):
        return (0.0, 0.0, wrap_angle(0.3 + 0.4 * t)), tuple(w)

    _, state, estimates = _run(_stream(8.0, position, attitude))
    assert state.counts.of("LocalPositionNed").nan_rows > 0
    t_end = 8.0
    assert np.allclose(state.x[0:3], np.array([1.0, 2.0, -3.0]) + v * t_end, atol=2e-3)
    assert np.allclose(state.x[3:6], v, atol=5e-3)
    assert abs(wrap_angle(state.x[IYAW] - (0.3 + 0.4 * t_end))) < 1e-9
    assert np.allclose(state.x[9:12], w, atol=1e-12)
    # tracked along the way, not just at the end
    late = [e for e in estimates if e.t_ns >= _t(4.0)]
    speed_err = [np.abs(e.x[3:6] - v).max() for e in late]
    assert max(speed_err) < 0.02


def test_yaw_through_pi_stays_wrapped():
    def attitude(t):
        return (0.0, 0.0, wrap_angle(math.pi - 0.2 + 0.5 * t)), (0.0, 0.0, 0.5)

    _, state, estimates = _run(_stream(1.0, _static, attitude))
    yaw = np.array([e.x[IYAW] for e in estimates])
    truth = np.array([wrap_angle(math.pi - 0.2 + 0.5 * (e.t_ns - T0) / NS) for e in estimates])
    assert np.all((yaw > -math.pi) & (yaw <= math.pi))
    assert yaw.min() < -2.9 and yaw.max() > 2.9  # it crossed
    assert np.abs(wrap_angle(yaw - truth)).max() < 1e-9
    assert state.counts.of("Attitude").rejected == 0
    assert all(e.nis < 1e-6 for e in estimates if np.isfinite(e.nis))


def test_yaw_residual_wraps():
    est, state = _initialised()
    yaw0 = math.pi - 0.01
    state, _ = est.step(state, _att(2.02, (RPY0[0], RPY0[1], yaw0)))  # 0.01 short of pi
    for k in range(10):  # re-initialised to it after repeated rejections
        state, _ = est.step(state, _att(2.04 + 0.02 * k, (RPY0[0], RPY0[1], yaw0)))
    assert abs(state.x[IYAW] - yaw0) < 1e-6
    # a measurement 0.02 rad away across the wrap: a small residual, not 2 pi - 0.02
    state, out = est.step(state, _att(2.5, (RPY0[0], RPY0[1], -math.pi + 0.01)))
    assert out.accepted and np.isfinite(out.nis)
    assert abs(wrap_angle(out.x[IYAW] - (-math.pi + 0.01))) < 0.02
    assert -math.pi < out.x[IYAW] <= math.pi
    assert abs(wrap_angle(out.x[IYAW] - math.pi)) < 0.02  # near +-pi, nowhere near 0


def test_kinematics_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(size=12)
        x[7] = rng.uniform(-1.2, 1.2)  # pitch away from +-pi/2
        A = kinematics_jacobian(x)
        h = 1e-6
        numeric = np.column_stack(
            [(kinematics(x + h * e) - kinematics(x - h * e)) / (2 * h) for e in np.eye(12)]
        )
        assert np.allclose(A, numeric, atol=1e-6)


# --------------------------------------------------------------------------------------------
# gating, NaN, initialisation


def test_nan_component_is_ignored():
    est, state = _initialised()
    z_before = state.x[2]
    state, out = est.step(state, _lpn(2.04, (1.01, 2.0, math.nan), ZERO3))
    assert out is not None and out.nis_dim == 5 and out.accepted
    assert np.all(np.isfinite(out.x)) and np.all(np.isfinite(out.P))
    assert state.x[2] == pytest.approx(z_before, abs=1e-6)
    assert state.x[0] > 1.0  # the finite rows were used
    assert state.counts.of("LocalPositionNed").nan_rows == 1
    state, out = est.step(state, _lpn(2.08, NAN3, NAN3))  # nothing usable
    assert out is None and state.counts.of("LocalPositionNed").empty == 1


def test_outlier_is_gated_and_counted():
    est, state = _initialised()
    before = state.x.copy()
    state, out = est.step(state, _lpn(2.04, (6.0, 2.0, -3.0)))  # 5 m off
    assert out is not None and not out.accepted and math.isnan(out.nis)
    assert np.abs(state.x[0:3] - before[0:3]).max() < 1e-6
    assert state.counts.of("LocalPositionNed").rejected == 1
    assert state.counts.rejections()["LocalPositionNed"] == 1
    assert state.counts.as_dict()["LocalPositionNed.rejected"] == 1
    state, out = est.step(state, _lpn(2.08, (1.0, 2.0, -3.0)))  # back to normal
    assert out.accepted and state.consecutive_rejections[0] == 0


def test_repeated_rejections_reinitialise():
    est, state = _initialised()
    n = est.config.reinit_after_rejections
    jumped = (6.0, 2.0, -3.0)
    for k in range(n - 1):
        state, out = est.step(state, _lpn(2.04 + 0.04 * k, jumped))
        assert not out.accepted and not out.reinitialised
    state, out = est.step(state, _lpn(2.04 + 0.04 * (n - 1), jumped))
    c = state.counts.of("LocalPositionNed")
    assert c.rejected == n - 1 and c.reinitialised == 1
    assert out.accepted and out.reinitialised and np.allclose(out.x[0:3], jumped)
    assert np.allclose(np.diag(out.P)[0:3], est.config.local_pos_sigma_m**2)
    state, out = est.step(state, _lpn(2.04 + 0.04 * n, jumped))
    assert out.accepted and np.isfinite(out.nis) and not out.reinitialised


def test_no_estimate_until_position_and_attitude_are_known():
    est = KalmanEstimator()
    state = est.init()
    assert not state.initialised and state.t_ns is None
    state, out = est.step(state, _att(0.0))
    assert out is None and state.attitude_known and not state.position_known
    state, out = est.step(state, _att(0.02))
    assert out is None
    state, out = est.step(state, _lpn(0.04, (1.0, 2.0, -3.0), (0.5, 0.0, 0.0)))
    assert out is not None and state.initialised
    assert np.allclose(out.x[0:6], [1.0, 2.0, -3.0, 0.5, 0.0, 0.0])
    assert state.counts.of("LocalPositionNed").initialised == 1


def test_ignored_records_give_nothing():
    est, state = _initialised()
    for rec in (
        TruthState(_t(2.1), tuple(range(12))),
        Heartbeat(_t(2.1), 2, 0, 128, 0, 4),
        SystemTime(_t(2.1), 10**18),
        PositionTarget(_t(2.1), (0.0, 0.0, -10.0), 0.0),
    ):
        new, out = est.step(state, rec)
        assert out is None and np.array_equal(new.x, state.x) and new.t_ns == state.t_ns
        state = new
    assert state.counts.ignored == 4


# --------------------------------------------------------------------------------------------
# time


def test_clock_reset_restarts_the_time_base():
    est, state = _initialised()
    x_before, P_before = state.x.copy(), state.P.copy()
    state, out = est.step(state, ClockReset(t_ns=NS, previous_t_ns=state.t_ns))
    cfg = est.config
    assert out is None and state.t_ns is None and state.counts.clock_resets == 1
    assert np.array_equal(state.x, x_before)
    added = np.diag(state.P - P_before)
    assert added[0] == pytest.approx(cfg.reset_pos_sigma_m**2)
    assert added[9] == pytest.approx(cfg.reset_rate_sigma_rps**2)
    # the new epoch's clock starts near zero: its records are neither stale nor late
    state, out = est.step(state, LocalPositionNed(NS, (1.0, 2.0, -3.0), ZERO3))
    assert out is not None and out.accepted and out.t_ns == NS
    state, out = est.step(state, Attitude(NS + NS // 50, RPY0, ZERO3))
    assert out.accepted
    assert state.counts.stale == 0 and state.counts.late == 0


def test_late_measurement_is_applied_at_the_filter_time():
    v = np.array([1.0, 0.0, 0.0])

    def position(t):
        return tuple(np.array([0.0, 0.0, -5.0]) + v * t), tuple(v)

    est, state, _ = _run(_stream(2.0, position, _level))
    state, _ = est.step(state, _att(2.1))  # filter time 2.1 s
    t_filter = state.t_ns
    # an exact position from 50 ms earlier: retrodicted, its residual is (almost) zero
    state, out = est.step(state, _lpn(2.05, (2.05, 0.0, -5.0), tuple(v)))
    assert state.counts.of("LocalPositionNed").late == 1 and state.counts.late == 1
    assert out.t_ns == t_filter and out.accepted
    assert out.nis < 1e-3
    assert state.x[0] == pytest.approx(2.1, abs=1e-6)


def test_stale_measurement_is_dropped():
    est, state = _initialised()
    state, _ = est.step(state, _att(2.5))
    state2, out = est.step(state, _lpn(2.3, (9.0, 9.0, 9.0)))  # 200 ms > late tolerance
    assert out is None
    assert state2.counts.of("LocalPositionNed").stale == 1 and state2.counts.stale == 1
    assert np.array_equal(state2.x, state.x) and state2.t_ns == state.t_ns


# --------------------------------------------------------------------------------------------
# sources


def test_attitude_quaternion_is_a_fallback_for_attitude():
    est, state = _initialised()
    q = tuple(euler_to_quat(np.array(RPY0)).tolist())
    state, out = est.step(state, AttitudeQuaternion(_t(2.02), q, ZERO3))
    assert out is None and state.counts.of("AttitudeQuaternion").superseded == 1
    t = 2.02 + est.config.fallback_window_s + 0.02  # no ATTITUDE for longer than the window
    state, out = est.step(state, AttitudeQuaternion(_t(t), q, ZERO3))
    assert out is not None and out.accepted and out.measurement == "AttitudeQuaternion"
    assert np.allclose(out.x[6:9], RPY0, atol=1e-9)


def test_gps_is_used_only_without_local_position():
    origin = (47.4, 8.5, 500.0)
    est = KalmanEstimator()
    state = est.init()
    state, _ = est.step(state, GpsGlobalOrigin(_t(0.0), *origin))
    for rec in _stream(2.0, _static, _level):
        state, _ = est.step(state, rec)

    def fix(t_s, pos):
        lat, lon, alt = ned_to_geodetic(np.array(pos), origin)
        return GlobalPosition(_t(t_s), float(lat), float(lon), float(alt), 0.0, ZERO3, math.nan)

    state, out = est.step(state, fix(2.1, (1.1, 2.0, -3.0)))
    assert out is None and state.counts.of("GlobalPosition").superseded == 1
    for k in range(20):  # LOCAL_POSITION_NED stopped at 2.0 s; ATTITUDE goes on
        state, _ = est.step(state, _att(2.2 + 0.1 * k))
        state, out = est.step(state, fix(2.2 + 0.1 * k, (1.0, 2.0, -3.0)))
    c = state.counts.of("GlobalPosition")
    # superseded up to 1 s (gps_fallback_s) after the last LOCAL_POSITION_NED (2.0 s), then used
    assert c.superseded == 10 and c.fused == 11
    assert state.origin == origin and state.origin_source == "GpsGlobalOrigin"
    assert np.allclose(state.x[0:3], (1.0, 2.0, -3.0), atol=1e-6)


def test_first_gps_fix_anchors_the_origin_to_the_estimate():
    est, state = _initialised()
    fix = GlobalPosition(_t(2.02), 47.0, 8.0, 400.0, 0.0, ZERO3, math.nan)
    state, out = est.step(state, fix)
    assert out is None and state.origin_source == "first fix, anchored"
    assert np.allclose(geodetic_to_ned(47.0, 8.0, 400.0, state.origin), (1.0, 2.0, -3.0))


def test_odometry_uses_its_sigmas():
    cfg = EstimatorConfig()
    est = KalmanEstimator(cfg)
    state = est.init()
    q = tuple(euler_to_quat(np.array(RPY0)).tolist())
    odo = Odometry(_t(0.0), (1.0, 2.0, -3.0), ZERO3, q, ZERO3, pos_sigma_m=(0.5, 0.5, math.nan))
    # at start-up it waits fallback_window_s for the dedicated messages, then is used
    for t_s in (0.0, 0.05, 0.1, 0.15):
        state, out = est.step(state, dataclasses.replace(odo, t_ns=_t(t_s)))
    assert state.counts.of("Odometry").superseded == 3
    assert out is not None and out.measurement == "Odometry"
    assert np.allclose(np.diag(out.P)[0:3], [0.25, 0.25, cfg.odometry_pos_sigma_m**2])
    assert np.allclose(out.x[6:9], RPY0)


def test_gyro_is_fused_only_when_asked():
    imu = HighresImu(_t(2.01), (0.0, 0.0, -9.81), (0.0, 0.0, 0.01), ZERO3, 1000.0, 100.0, 20.0)
    est, state = _initialised()
    state, out = est.step(state, imu)
    assert out is None and state.counts.of("HighresImu").unused == 1
    est, state = _initialised(EstimatorConfig(fuse_gyro=True))
    state, out = est.step(state, imu)
    assert out is not None and out.accepted and out.nis_dim == 3
    assert state.counts.of("HighresImu").fused == 1


def test_single_model_filter_works_too():
    cfg = EstimatorConfig(manoeuvre_accel_psd_m2_s3=None, manoeuvre_ang_accel_psd_rad2_s3=None)
    _, state, _ = _run(_stream(2.0, _static, _level), cfg)
    assert state.blocks[0].mu.shape == (1,) and state.manoeuvre_probability == (0.0, 0.0)
    assert np.allclose(state.x[0:3], (1.0, 2.0, -3.0))


# --------------------------------------------------------------------------------------------
# config


def test_config_round_trip_and_errors():
    cfg = EstimatorConfig(gate_probability=0.999, accel_psd_m2_s3=(1, 2, 3))
    assert EstimatorConfig.from_mapping(cfg.to_dict()) == cfg
    assert cfg.to_dict()["accel_psd_m2_s3"] == [1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match=r"valid keys: .*gate_probability"):
        EstimatorConfig.from_mapping({"gate_prob": 0.9})
    bad = [
        {"gate_probability": 1.0},
        {"local_pos_sigma_m": 0.0},
        {"local_pos_sigma_m": math.nan},
        {"reinit_after_rejections": 0},
        {"accel_psd_m2_s3": (1.0, 2.0)},
        {"fuse_gyro": "yes"},
        {"late_tolerance_s": -1.0},
    ]
    for kwargs in bad:
        with pytest.raises(ConfigError):
            EstimatorConfig(**kwargs)
    with pytest.raises(ConfigError):
        KalmanEstimator({"gate_probability": 0.9})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="valid ones: native, numpy, filterpy"):
        KalmanEstimator(kernels="scipy")


# --------------------------------------------------------------------------------------------
# simulated flights


@pytest.fixture(scope="module")
def short_flight():
    return fly(default_mission(seed=4, duration_s=15.0), seed=4)


def test_same_input_gives_identical_output(short_flight):
    records = [e.msg for e in short_flight.delivered()][:1500]
    _, s1, e1 = _run(records)
    _, s2, e2 = _run(records)
    assert len(e1) == len(e2) > 0
    for a, b in zip(e1, e2, strict=True):
        assert a.t_ns == b.t_ns and np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
        assert a.nis == b.nis or (math.isnan(a.nis) and math.isnan(b.nis))
    assert s1.counts == s2.counts
    # step changes the state in place; a snapshot keeps its values, and stepping it through
    # the same records gives the same state
    est = KalmanEstimator()
    state, _ = est.run(records[:700])
    saved = state.snapshot()
    x_saved, P_saved = saved.x.copy(), saved.P.copy()
    for record in records[700:720]:
        assert est.step(state, record)[0] is state
    assert saved.counts != state.counts and not np.array_equal(saved.P, state.P)
    assert np.array_equal(saved.x, x_saved) and np.array_equal(saved.P, P_saved)
    for record in records[700:720]:
        est.step(saved, record)
    assert np.array_equal(saved.x, state.x) and np.array_equal(saved.P, state.P)
    assert saved.counts == state.counts
    assert saved.blocks[1].mu.tolist() == state.blocks[1].mu.tolist()
    # an estimate handed out is not changed by later steps
    est_out = next(e for r in records[720:] if (e := est.step(state, r)[1]) is not None)
    x_out, P_out = est_out.x.copy(), est_out.P.copy()
    for record in records[720:800]:
        est.step(state, record)
    assert np.array_equal(est_out.x, x_out) and np.array_equal(est_out.P, P_out)


def test_short_simulated_flight_is_accurate_and_consistent(short_flight):
    _, _, estimates = _run(e.msg for e in short_flight.delivered())
    t = np.array([e.t_ns for e in estimates])
    x = np.array([e.x for e in estimates])
    err = x - short_flight.truth_at(t)
    err[:, IYAW] = wrap_angle(err[:, IYAW])
    rmse = {g: np.sqrt(np.mean(np.sum(err[:, s] ** 2, axis=1))) for g, s in GROUPS.items()}
    assert rmse["position"] < 0.02 and rmse["velocity"] < 0.08
    assert rmse["attitude"] < 0.005 and rmse["rates"] < 0.15
    for name in ("LocalPositionNed", "Attitude"):
        nis = np.array([e.nis for e in estimates if e.measurement == name and np.isfinite(e.nis)])
        assert nis.size > 300
        lo, hi = chi2.ppf(0.025, 6), chi2.ppf(0.975, 6)
        assert lo <= nis.mean() <= hi, (name, nis.mean())
    P = np.array([e.P for e in estimates])
    nees = np.einsum("ki,ki->k", err, np.linalg.solve(P, err[..., None])[..., 0])
    assert chi2.ppf(0.025, 12) <= nees.mean() <= chi2.ppf(0.975, 12)
    assert all(e.x.shape == (12,) and -math.pi < e.x[IYAW] <= math.pi for e in estimates)


def test_reordered_duplicated_and_corrupted_input_never_lets_nan_in(short_flight):
    rng = np.random.default_rng(7)
    records = [e.msg for e in short_flight.delivered()][:2500]
    for i in range(0, len(records) - 4, 5):  # local reordering, as a jittery link does
        j = i + int(rng.integers(4))
        records[i], records[j] = records[j], records[i]
    noisy = []
    for r in records:
        if isinstance(r, LocalPositionNed) and rng.random() < 0.1:
            r = dataclasses.replace(r, pos_ned_m=(math.nan, r.pos_ned_m[1], math.inf))
        if isinstance(r, Attitude) and rng.random() < 0.05:
            r = dataclasses.replace(r, rpy_rad=(r.rpy_rad[0] + 1.0, math.nan, r.rpy_rad[2]))
        noisy.append(r)
        if rng.random() < 0.05:
            noisy.append(r)  # duplicated
    _, state, estimates = _run(noisy, EstimatorConfig(fuse_gyro=True))
    P = np.array([e.P for e in estimates])
    assert np.all(np.isfinite([e.x for e in estimates])) and np.all(np.isfinite(P))
    assert np.linalg.eigvalsh(P).min() > 0.0
    c = state.counts
    assert c.of("LocalPositionNed").nan_rows > 0 and c.of("Attitude").rejected > 0
    assert c.late > 0 and c.stale == 0


# --------------------------------------------------------------------------------------------
# the numpy kernels against filterpy's and against stored results


def _assert_same_estimates(e1, e2, rtol=1e-9):
    """Same estimates to round-off: x and P relative to their scale (yaw difference wrapped),
    NIS relative, everything else equal."""
    assert len(e1) == len(e2) > 0
    for a, b in zip(e1, e2, strict=True):
        assert (a.t_ns, a.measurement, a.accepted, a.nis_dim) == (
            b.t_ns,
            b.measurement,
            b.accepted,
            b.nis_dim,
        )
        sigma = np.sqrt(np.diag(a.P))
        dx = b.x - a.x
        dx[IYAW] = wrap_angle(dx[IYAW])
        assert np.all(np.abs(dx) <= rtol * (np.abs(a.x) + sigma))
        assert np.all(np.abs(b.P - a.P) <= rtol * (np.abs(a.P) + np.outer(sigma, sigma)))
        if math.isnan(a.nis):
            assert math.isnan(b.nis)
        else:
            assert b.nis == pytest.approx(a.nis, rel=rtol, abs=1e-12)


def _jittered(records, seed=7):
    """Locally reordered (late records), duplicated, with NaN and outlier components."""
    rng = np.random.default_rng(seed)
    records = list(records)
    for i in range(0, len(records) - 4, 5):
        j = i + int(rng.integers(4))
        records[i], records[j] = records[j], records[i]
    out = []
    for r in records:
        if isinstance(r, LocalPositionNed) and rng.random() < 0.1:
            r = dataclasses.replace(r, pos_ned_m=(math.nan, r.pos_ned_m[1], r.pos_ned_m[2]))
        if isinstance(r, Attitude) and rng.random() < 0.05:
            r = dataclasses.replace(r, rpy_rad=(r.rpy_rad[0] + 1.0, math.nan, r.rpy_rad[2]))
        out.append(r)
        if rng.random() < 0.05:
            out.append(r)
    return out


@pytest.mark.parametrize(
    ("label", "config"),
    [
        ("default", None),
        ("gyro", EstimatorConfig(fuse_gyro=True)),
        (
            "single model",
            EstimatorConfig(manoeuvre_accel_psd_m2_s3=None, manoeuvre_ang_accel_psd_rad2_s3=None),
        ),
    ],
)
@pytest.mark.parametrize("kernels", ["native", "numpy"])
def test_written_out_kernels_match_filterpys(short_flight, label, config, kernels):
    """The equations written out on the model banks, in C and in numpy, give filterpy's
    predict / update results model by model."""
    records = [e.msg for e in short_flight.delivered()][:1200]
    if label != "default":
        records = _jittered(records)  # late (H = E (I - A lag)) and partial (H = E) updates
    s1, e1 = KalmanEstimator(config, kernels=kernels).run(records)
    s2, e2 = KalmanEstimator(config, kernels="filterpy").run(records)
    _assert_same_estimates(e2, e1)
    assert s1.counts == s2.counts
    assert s1.known == s2.known and s1.consecutive_rejections == s2.consecutive_rejections
    for b1, b2 in zip(s1.blocks, s2.blocks, strict=True):
        assert np.allclose(b1.mu, b2.mu, rtol=1e-9, atol=1e-15)


def _truth(t):
    """Exact state functions of a vehicle that starts to manoeuvre at 1 s, yaw through pi."""
    s = max(0.0, t - 1.0)
    pos = (1.0 + 0.5 * t + 0.1 * s * s, 2.0 - 0.2 * t, -3.0 + 0.05 * s * s)
    vel = (0.5 + 0.2 * s, -0.2, 0.1 * s)
    yaw = wrap_angle(math.pi - 0.3 + 0.4 * t)
    return pos, vel, (0.05 + 0.1 * s * s, -0.1 + 0.1 * s, yaw), (0.2 * s, 0.1, 0.4)


def _reference_stream():
    """3 s of exact records with gyro, superseded quaternion (one NaN rate), ignored, late, NaN
    and fallback records."""
    out = []
    for k in range(151):
        t = k / 50
        pos, vel, rpy, rates = _truth(t)
        if k % 2 == 0:
            out.append(_lpn(t, pos, vel))
        out.append(_att(t, rpy, rates))
        out.append(HighresImu(_t(t), (0.0, 0.0, -9.81), rates, ZERO3, 1e3, 0.0, 20.0))
        q = tuple(euler_to_quat(np.array(rpy)).tolist())
        out.append(AttitudeQuaternion(_t(t), q, (rates[0], math.nan, rates[2])))
        if k % 25 == 0:
            out.append(Heartbeat(_t(t), 2, 0, 128, 0, 4))
        if k == 103:  # 30 ms late
            out.append(_lpn(2.03, *_truth(2.03)[:2]))
    pos, vel, _, _ = _truth(3.04)
    out.append(_lpn(3.04, (pos[0], math.nan, pos[2]), vel))
    _, _, rpy, rates = _truth(3.2)  # ATTITUDE gone for 0.2 s: the quaternion is used
    out.append(AttitudeQuaternion(_t(3.2), tuple(euler_to_quat(np.array(rpy)).tolist()), rates))
    return out


#: The final x, its 1-sigma, the sum and count of the finite NIS of _reference_stream(), as the
#: filter computed them before its arithmetic was rewritten (filterpy model by model), the
#: vectors as text.
_STORED = {
    "default": (
        "3.07959644705731 1.3599999999999994 -2.767265837794864 0.89942872729464 "
        "-0.19999999999999998 0.18045972335941274 0.5340016798175664 "
        "0.11998880253473809 -2.1615926768920826 0.4399979730499262 "
        "0.10000907680849203 0.3999947980671436",
        "0.012795340992547703 0.012870548698945107 0.00740690901943769 "
        "0.12128034743540497 0.12128677976005296 0.05234542489011339 "
        "0.002999670931742057 0.0029996709669290085 0.002999670834190711 "
        "0.009999883605618213 0.009999883664973851 0.009999883611471501",
        2553.5695461960504,
        228,
    ),
    "gyro": (
        "3.07959644705731 1.3599999999999994 -2.767265837794864 0.89942872729464 "
        "-0.19999999999999998 0.18045972335941274 0.5340018072902345 "
        "0.11998799357551707 -2.1615926575367412 0.4399978475537418 "
        "0.10000971722483112 0.3999944065090028",
        "0.012795340992547703 0.012870548698945107 0.00740690901943769 "
        "0.12128034743540497 0.12128677976005296 0.05234542489011339 "
        "0.0029996710289206152 0.002999671079204512 0.0029996709307865735 "
        "0.009999883618671886 0.009999883689465737 0.009999883628007578",
        2533.056158257606,
        379,
    ),
}


@pytest.mark.parametrize("label", ["default", "gyro"])
def test_results_match_the_stored_reference(label):
    config = EstimatorConfig(fuse_gyro=label == "gyro")
    for kernels in KERNELS:
        state, estimates = KalmanEstimator(config, kernels=kernels).run(_reference_stream())
        x, sigma, nis_sum, nis_n = _STORED[label]
        x, sigma = ([float(v) for v in text.split()] for text in (x, sigma))
        nis = [e.nis for e in estimates if np.isfinite(e.nis)]
        assert state.x.shape == (STATE_DIM,)
        assert np.allclose(state.x, x, rtol=1e-9, atol=1e-12)
        assert np.allclose(np.sqrt(np.diag(state.P)), sigma, rtol=1e-9, atol=1e-12)
        assert len(nis) == nis_n and sum(nis) == pytest.approx(nis_sum, rel=1e-9)
        c = state.counts
        assert c.of("AttitudeQuaternion") == MeasurementCounts(
            seen=152, fused=1, superseded=151, nan_rows=151
        )
        assert c.of("LocalPositionNed") == MeasurementCounts(
            seen=78, fused=77, initialised=1, late=1, nan_rows=1
        )
        assert c.of("HighresImu").seen == 151 and c.ignored == 7
        assert c.of("HighresImu").fused == (151 if label == "gyro" else 0)


def test_a_quaternion_too_large_to_normalise_still_raises():
    est, state = _initialised()
    with pytest.raises(ConfigError):
        est.step(state, AttitudeQuaternion(_t(2.02), (1e200, 0.0, 0.0, 0.0), ZERO3))
    # an invalid one (not finite, or zero) only gives NaN angles: superseded here
    state, out = est.step(state, AttitudeQuaternion(_t(2.02), (math.nan, 0.0, 0.0, 1.0), ZERO3))
    c = state.counts.of("AttitudeQuaternion")
    assert out is None and c.superseded == 1 and c.nan_rows == 3


def test_the_compiled_kernels_are_built_and_run_by_default():
    """setup.py builds twin/stream/_kalman.c at install (a C compiler is on every machine this
    project installs on); without it the filter would silently run x9 slower."""
    from twin.stream import estimator

    assert estimator._kalman is not None, "twin.stream._kalman is not built: pip install -e ."
    assert estimator.DEFAULT_KERNELS == "native"
    assert KalmanEstimator().kernels_name == "native"


def test_the_compiled_kernels_reject_wrong_buffers():
    """Arrays of the wrong size or type raise ValueError, not a crash."""
    from twin.stream import _kalman

    x, P, mu, psd = np.zeros((2, 6)), np.zeros((2, 6, 6)), np.array([0.5, 0.5]), np.ones((2, 3))
    with pytest.raises(ValueError):
        _kalman.predict(0, x, P[:1], mu, psd, 0.1, 0.02, 1.0, 1.0)
    with pytest.raises(ValueError):
        _kalman.predict(0, x.astype(np.float32), P, mu, psd, 0.1, 0.02, 1.0, 1.0)
    with pytest.raises(ValueError):
        _kalman.update(0, x, P, mu, np.zeros(_kalman.WORKSPACE))  # no innovation kept
    with pytest.raises(TypeError):
        _kalman.combine(x, P, mu)
