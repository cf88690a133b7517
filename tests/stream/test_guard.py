"""The online guard (``twin.stream.guard``) with the shipped operator on simulated flights:
where the operator wins it changes nothing; where a predictor beats it on this flight, it
gives way and says so; its scores are the realised errors of the predictions it kept."""

from __future__ import annotations

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.evaluation.log_evaluation import (
    EvaluationConfig,
    Recording,
    RecordingEstimator,
    RecordingForecaster,
    RecordingSink,
    evaluate_recording,
    record_run,
)
from twin.simulator import default_mission, fly
from twin.simulator.source import FlightSource
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.forecaster import ForecasterConfig, load_forecaster
from twin.stream.guard import GUARDED_METHOD, GuardedForecaster, GuardState
from twin.stream.outputs import ERROR_HORIZONS_S
from twin.stream.sink import Sink


def _config(guard: bool, **extra) -> TwinConfig:
    return TwinConfig(forecaster=ForecasterConfig(guard=guard, **extra))


@pytest.fixture(scope="module")
def reference_flight():
    return fly(default_mission(4, 40.0), seed=4)


def test_off_by_default_and_assembled_when_asked():
    assert ForecasterConfig().guard is False
    assert not isinstance(assemble(TwinConfig(), Sink()).forecaster, GuardedForecaster)
    guarded = assemble(_config(True, guard_window=12), Sink()).forecaster
    assert isinstance(guarded, GuardedForecaster) and guarded.window == 12
    assert guarded.min_count == 6
    for bad in ({"guard": 1}, {"guard_window": 0}, {"guard_margin": -0.1}):
        with pytest.raises(ConfigError):
            ForecasterConfig(**bad)


def test_where_the_operator_wins_the_guard_changes_nothing(reference_flight):
    plain = record_run(FlightSource(reference_flight), _config(False))
    guarded = record_run(FlightSource(reference_flight), _config(True))
    counts = guarded.summary["forecaster"]
    assert counts["guarded"] == 0 and counts["guard_scored"] > 100
    operator = counts["issued"] - counts["fallback"] - counts["disarmed"]
    assert counts["guard_operator"] == len(ERROR_HORIZONS_S) * operator  # a choice per horizon
    a = [fc.control_points for _, fc in plain.forecasts]
    b = [fc.control_points for _, fc in guarded.forecasts]
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


class _Wrong:
    """The shipped operator's forecasts, made wrong on purpose: each control point after the
    first halfway back to the start and 3 units off in every component (a model for another
    vehicle, far off on this one)."""

    def __init__(self, inner):
        self.inner = inner
        self.basis = inner.basis

    def control_points(self, e0):
        ctrl = self.inner.control_points(e0).copy()
        ctrl[1:] = np.repeat(ctrl[:1], len(ctrl) - 1, axis=0) * 0.5 + ctrl[1:] * 0.5 + 3.0
        return ctrl


def test_where_the_operator_loses_the_guard_gives_way_and_marks_it(reference_flight):
    forecaster = load_forecaster(None, ForecasterConfig())
    forecaster.operator = _Wrong(forecaster.operator)  # a wrong model, on purpose
    guard = GuardedForecaster(forecaster, window=20, min_count=10)
    evaluation = EvaluationConfig(n_boot=0)

    def run(fc_stage):
        recording = Recording()
        pipe = assemble(TwinConfig(), RecordingSink(recording))
        pipe.estimator = RecordingEstimator(pipe.estimator, recording)
        pipe.forecaster = RecordingForecaster(fc_stage, recording)
        pipe.run(FlightSource(reference_flight))
        return recording

    bad = run(forecaster)
    guarded = run(guard)
    methods = [fc.method for _, fc in guarded.forecasts]
    counts = guarded.summary["forecaster"]
    assert counts["guarded"] == methods.count(GUARDED_METHOD) > len(methods) // 2
    choices = sum(counts[f"guard_{k}"] for k in ("operator", "constant_velocity", "hold"))
    assert choices == len(ERROR_HORIZONS_S) * sum(
        m in ("operator", GUARDED_METHOD) for m in methods
    )
    worst_bad = evaluate_recording(bad, evaluation).scores["truth"].worst_vs_simple("all")
    worst = evaluate_recording(guarded, evaluation).scores["truth"].worst_vs_simple("all")
    assert worst_bad > 3.0  # the wrong model is far worse than constant velocity or hold
    assert worst < 0.5 * worst_bad  # guarded, most of that is gone
    for _, fc in guarded.forecasts:
        assert np.array_equal(fc.control_points[0], fc.x0)  # every forecast starts at x0


def _state_with(guard: GuardedForecaster, squared: np.ndarray) -> GuardState:
    """A guard state whose every horizon has scored these squared errors (n, 3)."""
    state = guard.init()
    for h in range(len(ERROR_HORIZONS_S)):
        for row in squared:
            state.scores.add(h, row)
    return state


def test_the_guard_gives_way_only_beyond_the_margin_and_chance():
    guard = GuardedForecaster(load_forecaster(None, ForecasterConfig()), window=300, min_count=30)
    rng = np.random.default_rng(0)
    n = 200
    cv = rng.chisquare(3, n)
    hold = cv * 1.5
    # the operator 3 % worse than constant velocity, with noise: within the 5 % margin
    close = _state_with(guard, np.stack([cv * 1.03 * rng.uniform(0.9, 1.1, n), cv, hold], 1))
    assert not guard._choice(close.scores).any()
    # 30 % worse, consistently: constant velocity (the better baseline) at every horizon
    worse = _state_with(guard, np.stack([cv * 1.3, cv, hold], 1))
    assert (guard._choice(worse.scores) == 1).all()
    # 30 % worse on average but from a few huge misses: not beyond chance
    spiky = cv.copy()
    spiky[:3] += 0.3 * cv.sum() / 3
    lucky = _state_with(guard, np.stack([spiky, cv, hold], 1))
    assert not guard._choice(lucky.scores).any()
    # hold better than constant velocity: hold
    still = _state_with(guard, np.stack([cv * 2.0, cv * 1.5, cv], 1))
    assert (guard._choice(still.scores) == 2).all()
    # too few scored forecasts: no judgement
    few = _state_with(guard, np.stack([cv * 3, cv, hold], 1)[:20])
    assert not guard._choice(few.scores).any()


def test_the_window_keeps_running_sums_of_its_last_rows():
    guard = GuardedForecaster(load_forecaster(None, ForecasterConfig()), window=50, min_count=30)
    rng = np.random.default_rng(3)
    rows = rng.chisquare(3, (120, 3))
    state = _state_with(guard, rows)
    last = rows[-50:]  # only the window's rows count
    d = last[:, [0]] - last[:, 1:3]
    want = np.concatenate([last.sum(0), d.sum(0), (d * d).sum(0)])
    assert len(state.scores.errors[0]) == 50 and np.allclose(state.scores.sums[0], want)


def test_a_fallback_gives_way_to_hold_in_scores_of_its_own():
    """The constant-velocity fallbacks are scored apart from the operator's forecasts; where
    hold beats them beyond the margin, they give way to hold."""
    from twin.frames import Setpoint
    from twin.stream.forecaster import FALLBACK_METHOD

    inner = load_forecaster(None, ForecasterConfig())
    guard = GuardedForecaster(inner, window=300, min_count=30)
    state = guard.init()
    rng = np.random.default_rng(5)
    hold = rng.chisquare(3, 200)
    for h in range(len(ERROR_HORIZONS_S)):
        for own, held in zip(hold * 1.6, hold, strict=True):  # own = cv for a fallback
            state.fallback.add(h, np.array([own, own, held]))
    x0 = np.zeros(12)
    x0[0:3], x0[3] = (30.0, 0.0, -5.0), 4.0  # far outside the operator's box, moving
    fc, _ = inner.forecast(x0, 0, Setpoint((0.0, 0.0, -5.0)))
    assert fc.method == FALLBACK_METHOD
    guarded = guard._guard(state, fc)
    assert guarded.method == GUARDED_METHOD
    end = inner.basis.design_matrix(np.array([2.5])) @ guarded.control_points[:, 0:3]
    assert np.allclose(end[0], x0[0:3], atol=1e-9)  # hold: it stays where it is
    assert not guard._choice(state.scores).any()  # the operator's scores are untouched
    assert state.pending[-1][4] is state.fallback  # it will be scored with the fallbacks
