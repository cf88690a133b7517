"""``twin.evaluation.log_evaluation``: forecasts scored against a log's measured positions, the
baselines, interpolation, the GPS mapping, the setpoint split, the bootstrap; end to end on a
short simulated flight."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.evaluation.log_evaluation import (
    GAP,
    OK,
    OUTSIDE,
    EvaluationConfig,
    PositionSeries,
    Recording,
    RecordingEstimator,
    Target,
    build_pairs,
    evaluate_log,
    evaluate_recording,
    format_table,
    interpolate,
    score_subset,
    setpoint_prediction,
    setpoint_split,
    target_of,
)
from twin.frames import Setpoint
from twin.geodesy import ned_to_geodetic
from twin.messages import (
    Attitude,
    GlobalPosition,
    GpsGlobalOrigin,
    LocalPositionNed,
    PositionTarget,
)
from twin.operator.bspline import clamped_uniform_knots
from twin.stream.estimator import KalmanEstimator
from twin.stream.forecaster import constant_velocity_control_points
from twin.stream.outputs import ERROR_HORIZONS_S, Forecast

S = 1_000_000_000  # ns per s
KNOTS = clamped_uniform_knots(50, 3, 2.5)
GREVILLE = np.array([KNOTS[i + 1 : i + 4].mean() for i in range(50)])
V = np.array([1.0, -2.0, 0.5])  # m/s
TAUS = np.array(ERROR_HORIZONS_S)


def line_forecast(t0_s: float, setpoint: Setpoint | None = None, method: str = "operator"):
    """A forecast at t0 of a vehicle on p = V t: x0 exact, control points on the line."""
    x0 = np.zeros(12)
    x0[0:3], x0[3:6] = V * t0_s, V
    sp = setpoint or Setpoint(tuple(float(v) for v in V * t0_s), 0.0)
    ctrl = constant_velocity_control_points(x0, GREVILLE)
    return Forecast(round(t0_s * S), 2.5, 3, KNOTS, ctrl, x0, sp, "test", method)


def line_recording(rate_hz: float, t_end_s: float, t0s: list[float]) -> Recording:
    """Local positions of p = V t at rate_hz over [0, t_end_s], forecasts at t0s."""
    rec = Recording()
    for t in np.arange(0.0, t_end_s + 1e-9, 1.0 / rate_hz):
        rec.local[0].append((round(t * S), tuple(float(v) for v in V * t)))
    rec.forecasts = [(0, line_forecast(t0)) for t0 in t0s]
    return rec


def table(ev, split="all", method="all", reference="measured"):
    return ev.scores[reference].table(split, method)


# -- constructed cases ---------------------------------------------------------------------------


def test_constant_velocity_vehicle_cv_exact_and_hold_off_by_v_tau():
    rec = line_recording(25.0, 10.0, [1.0, 2.0, 3.0, 4.0])
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    speed = float(np.linalg.norm(V))
    for h, tau in zip(table(ev), TAUS, strict=True):
        assert h.n == 4
        assert h.rmse["twin"] == pytest.approx(0.0, abs=1e-9)
        assert h.rmse["cv"] == pytest.approx(0.0, abs=1e-12)
        assert h.rmse["hold"] == pytest.approx(speed * tau, rel=1e-12)
        # the setpoint sits at p0 (a held station-keeping setpoint): as far off as hold
        assert h.rmse["setpoint"] == pytest.approx(speed * tau, rel=1e-12)
        assert h.best == "cv"
    # every forecast's t0 + tau lies inside the measurements: nothing skipped
    assert ev.scores["measured"].skips == {"no_reference": 0, "outside": 0, "gap": 0, "jump": 0}
    assert ev.counts["forecasts"] == 4 and ev.counts["operator"] == 4


def test_interpolation_of_1hz_measurements_is_exact_on_a_line():
    rec = line_recording(1.0, 10.0, [1.3, 2.7])  # t0 + tau falls between 1 Hz samples
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    for h in table(ev):
        assert h.n == 2
        assert h.rmse["cv"] == pytest.approx(0.0, abs=1e-9)


def test_interpolate_statuses_and_gap_skips():
    series = PositionSeries.of([(0, (0.0, 0, 0)), (1 * S, (1.0, 0, 0)), (3 * S, (3.0, 0, 0))])
    pos, status = interpolate(series, np.array([-1, 0, S // 2, 2 * S, 3 * S, 4 * S]), 1.5)
    assert status.tolist() == [OUTSIDE, OK, OK, GAP, OK, OUTSIDE]
    assert pos[1, 0] == 0.0 and pos[2, 0] == pytest.approx(0.5) and pos[4, 0] == 3.0
    assert np.isnan(pos[3]).all()
    # the 2 s gap is bridged when allowed
    pos, status = interpolate(series, np.array([2 * S]), 2.0)
    assert status.tolist() == [OK] and pos[0, 0] == pytest.approx(2.0)


def test_pairs_across_a_measurement_gap_are_skipped_and_counted():
    rec = line_recording(1.0, 10.0, [1.5])
    rec.local[0] = [s for s in rec.local[0] if s[0] not in (3 * S, 4 * S)]  # 2 -> 5 s: 3 s gap
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    # t0 + tau = 2.0 (exact sample), 2.5, 3.0, 3.5 (in the gap), 4.0 (in the gap)
    assert [h.n for h in table(ev)] == [1, 0, 0, 0, 0]
    assert ev.scores["measured"].skips["gap"] == 4


def test_a_jump_of_the_measured_frame_skips_the_pairs_across_it():
    rec = line_recording(25.0, 10.0, [1.0])
    # the autopilot moves its local origin by 500 m at t = 2.2 s
    rec.local[0] = [
        (t, tuple(c + (500.0 if t > 2.2 * S else 0.0) for c in p)) for t, p in rec.local[0]
    ]
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    # t0 + tau = 1.5, 2.0 before the jump; 2.5, 3.0, 3.5 after it
    assert [h.n for h in table(ev)] == [1, 1, 0, 0, 0]
    assert ev.scores["measured"].skips["jump"] == 3


def test_epochs_are_not_compared_across_a_clock_reset():
    rec = line_recording(25.0, 10.0, [1.0])
    rec.new_epoch()  # the forecast is in epoch 0; epoch 1 has no measurements
    rec.forecasts.append((1, line_forecast(1.0)))
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    assert [h.n for h in table(ev)] == [1] * 5
    assert ev.scores["measured"].skips["no_reference"] == 5


def test_gps_mapped_through_the_estimators_origin():
    origin = (47.0, 8.0, 500.0)
    ned = np.array([[0.0, 0.0, -10.0], [12.0, -7.0, -11.0], [30.0, 25.0, -9.5]])
    lat, lon, alt = ned_to_geodetic(ned, origin)
    rec = Recording()
    est = RecordingEstimator(KalmanEstimator(), rec)
    state = est.init()
    state, _ = est.step(state, GpsGlobalOrigin(0, *origin))
    for k in range(3):
        fix = GlobalPosition(
            (k + 1) * S, float(lat[k]), float(lon[k]), float(alt[k]), 0.0, (0.0, 0.0, 0.0), 0.0
        )
        state, _ = est.step(state, fix)
    assert rec.origins == [origin]
    got = np.array([p for _, p in rec.gps[0]])
    np.testing.assert_allclose(got, ned, atol=1e-6)


class _LateOriginEstimator:
    """A stub whose state gets an origin at its third record."""

    def init(self):
        return SimpleNamespace(n=0, origin=None)

    def counts(self, state):
        return {}

    def step(self, state, record):
        n = state.n + 1
        return SimpleNamespace(n=n, origin=(47.0, 8.0, 500.0) if n >= 3 else None), None


def test_gps_fix_before_the_origin_is_skipped():
    rec = Recording()
    est = RecordingEstimator(_LateOriginEstimator(), rec)
    state = est.init()
    for k in range(4):
        state, _ = est.step(state, GlobalPosition(k * S, 47.0, 8.0, 490.0, 0.0, (0, 0, 0), 0.0))
    assert rec.gps_before_origin == 2
    assert [t for t, _ in rec.gps[0]] == [2 * S, 3 * S]
    np.testing.assert_allclose(rec.gps[0][0][1], (0.0, 0.0, 10.0), atol=1e-9)


def _targets(*items: tuple[float, tuple[float, float, float], tuple[float, float, float]]):
    return [Target(round(t * S), np.array(p), np.array(v), bool(np.any(v))) for t, p, v in items]


def test_split_on_a_step_setpoint():
    a, b, zero = (0.0, 0.0, -10.0), (1.0, 0.0, -10.0), (0.0, 0.0, 0.0)
    targets = _targets((0.0, a, zero), (1.0, a, zero), (2.0, b, zero))
    t0 = round(0.5 * S)
    assert setpoint_split(targets, t0, t0 + round(0.5 * S), 0.1) == "held"  # a repeat at 1 s
    assert setpoint_split(targets, t0, t0 + round(1.5 * S), 0.1) == "changed"  # the step at 2 s
    assert setpoint_split(targets, round(2.0 * S), round(4.0 * S), 0.1) == "held"
    assert setpoint_split(targets, -1, S, 0.1) == "none"  # nothing active at t0


def test_split_on_a_moving_setpoint_follows_its_extrapolation():
    v = (1.0, 0.0, 0.0)
    targets = _targets(
        (0.0, (0.0, 0.0, 0.0), v), (1.0, (1.0, 0.0, 0.0), v), (2.0, (1.0, 0.0, 0.0), (0, 0, 0))
    )
    assert setpoint_split(targets, 0, round(1.5 * S), 0.1) == "held"
    assert setpoint_split(targets, 0, round(2.0 * S), 0.1) == "changed"  # it stopped


def test_held_changed_split_through_the_pairs():
    rec = line_recording(25.0, 10.0, [0.5])
    rec.targets[0] = _targets(
        (0.0, (0.0, 0.0, -10.0), (0, 0, 0)), (2.0, (5.0, 0.0, -10.0), (0, 0, 0))
    )
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    # t0 = 0.5: the step at 2.0 s lies beyond t0 + tau for tau <= 1.0 only
    assert [h.n for h in table(ev, "held")] == [1, 1, 0, 0, 0]
    assert [h.n for h in table(ev, "changed")] == [0, 0, 1, 1, 1]
    assert [h.n for h in table(ev, "none")] == [0] * 5


def test_setpoint_baseline_is_the_target_sent_not_the_forecasters():
    fc = line_forecast(1.0, Setpoint((3.0, 4.0, -10.0), 0.0))
    np.testing.assert_allclose(setpoint_prediction(fc, None, TAUS), np.tile([3, 4, -10], (5, 1)))
    moving = _targets((0.5, (0.0, 0.0, -10.0), (2.0, 0.0, 0.0)))[0]
    sp = Setpoint((3.0, 4.0, -10.0), 0.0, (0.0, 1.0, 0.0))  # whatever the forecaster made of it
    fc_v = Forecast(fc.t0_ns, 2.5, 3, KNOTS, fc.control_points, fc.x0, sp, "test")
    got = setpoint_prediction(fc_v, moving, TAUS)  # the target from its own time t = 0.5 s
    np.testing.assert_allclose(got[:, 0], 2.0 * (fc.t0_ns / 1e9 - 0.5 + TAUS))
    np.testing.assert_allclose(got[:, 1:], np.tile([0.0, -10.0], (5, 1)))
    partial = _targets((0.5, (math.nan, 7.0, math.nan), (0.0, 0.0, 0.0)))[0]
    got = setpoint_prediction(fc_v, partial, TAUS)  # uncontrolled axes: the vehicle's own
    np.testing.assert_allclose(got, np.tile([fc.x0[0], 7.0, fc.x0[2]], (5, 1)))


def test_target_of_position_target():
    t = target_of(PositionTarget(S, (1.0, 2.0, 3.0), 0.0, (math.nan, 1.0, math.nan)))
    assert t is not None and t.moving and t.vel_ned_mps.tolist() == [0.0, 1.0, 0.0]
    assert not target_of(PositionTarget(S, (1.0, 2.0, 3.0), 0.0)).moving
    partial = target_of(PositionTarget(S, (math.nan, 2.0, 3.0), 0.0))
    assert partial is not None and math.isnan(partial.pos_ned_m[0])
    assert target_of(PositionTarget(S, (math.nan,) * 3, 0.0)) is None


def test_methods_are_reported_apart():
    rec = line_recording(25.0, 10.0, [1.0, 2.0])
    rec.forecasts[1] = (0, line_forecast(2.0, method="constant-velocity"))
    ev = evaluate_recording(rec, EvaluationConfig(n_boot=0))
    assert [h.n for h in table(ev, method="operator")] == [1] * 5
    assert [h.n for h in table(ev, method="constant-velocity")] == [1] * 5
    assert ev.counts["operator"] == 1 and ev.counts["fallback"] == 1


def test_ratio_and_bootstrap_band():
    cfg = EvaluationConfig(n_boot=200)
    sq = np.column_stack([np.full(40, v) for v in (1.0, 4.0, 9.0, 16.0, 25.0)])
    h = score_subset(sq, np.arange(40) // 4, 1.0, cfg)
    assert h.best == "hold" and h.ratio == pytest.approx(2.0)
    assert h.ratio_low == pytest.approx(2.0) and h.ratio_high == pytest.approx(2.0)
    noisy = sq * np.linspace(0.5, 1.5, 40)[:, None] ** np.array([1, 0, 0, 0, 0])
    h = score_subset(noisy, np.arange(40) // 4, 1.0, cfg)
    assert h.ratio_low < h.ratio < h.ratio_high
    empty = score_subset(np.zeros((0, 5)), np.zeros(0, dtype=int), 1.0, cfg)
    assert empty.n == 0 and math.isnan(empty.ratio)


def test_config_is_checked():
    with pytest.raises(ConfigError):
        EvaluationConfig(max_gap_s=-1.0)
    with pytest.raises(ConfigError):
        EvaluationConfig(horizons_s=())
    rec = line_recording(25.0, 10.0, [1.0])
    with pytest.raises(ConfigError):
        build_pairs(rec, "estimate", EvaluationConfig())
    with pytest.raises(ConfigError):
        build_pairs(rec, "measured", EvaluationConfig(horizons_s=(3.0,)))


def test_records_through_the_twin():
    """A plain list of records runs through the assembled twin: counted, forecast, scored."""
    records = []
    for k in range(250):  # 10 s at 25 Hz, level, on p = V t
        t = k * S // 25
        p = tuple(float(c) for c in V * (t / S))
        records.append(LocalPositionNed(t, p, tuple(float(c) for c in V)))
        records.append(Attitude(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    ev = evaluate_log(records, config=EvaluationConfig(n_boot=0))
    assert ev.counts["messages"] == 500
    assert ev.counts["forecasts"] == 100  # 10 Hz over 10 s
    assert ev.counts["measured_source"] == "LocalPositionNed"
    rows = table(ev)
    assert rows[-1].n > 0 and rows[-1].rmse["cv"] < 1e-3 * rows[-1].rmse["hold"]
    assert "truth" not in ev.scores
    assert "tau" in format_table(rows)


# -- end to end ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def simulated():
    from twin.simulator import default_mission, fly
    from twin.simulator.source import FlightSource

    return evaluate_log(FlightSource(fly(default_mission(0, 20.0))), config=EvaluationConfig())


def test_simulated_flight_twin_beats_hold_on_held_setpoints(simulated):
    ev = simulated
    assert ev.counts["setpoints_read"] > 0 and ev.counts["forecasts"] > 150
    for reference in ("measured", "truth"):
        held = table(ev, "held", reference=reference)[-1]
        assert held.tau_s == 2.5 and held.n > 50
        assert held.rmse["twin"] < held.rmse["hold"]
        assert held.rmse["twin"] < held.rmse["cv"]
    assert ev.scores["measured"].source == "LocalPositionNed"
    assert not ev.notes
    d = ev.to_dict()
    assert set(d["scores"]) == {"measured", "truth"}
    # the flight is the reference closed loop the shipped operator imitates: its physics
    # rollout is the best baseline, and the twin matches it closely, not better
    last = d["scores"]["truth"]["tables"]["held/all"][-1]
    assert last["best_baseline"] == "physics"
    assert 0.9 < last["ratio_best_over_twin"] < 1.1
    assert ev.counts["physics_diverged"] == 0
    assert ev.counts["physics_baseline"].startswith("reference LQR closed loop")
