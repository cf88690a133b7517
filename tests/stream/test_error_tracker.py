"""The error tracker on problems with exact answers; the summary against a hand computation."""

import json

import numpy as np
import pytest
import torch

from twin.errors import ConfigError
from twin.frames import Setpoint
from twin.messages import ClockReset, PositionTarget, TruthState
from twin.operator.bspline import BSplineBasis
from twin.operator.fast_operator import FastOperator
from twin.operator.model_file import load_model, resolve_model
from twin.simulator import fly
from twin.simulator.mission import make_mission
from twin.simulator.source import FlightSource
from twin.state import wrap_angle
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.error_tracker import ErrorSummary, ErrorTracker, Series, summarize
from twin.stream.forecaster import Forecaster
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast, ForecastError
from twin.stream.sink import Sink

MS = 1_000_000
S = 1_000_000_000
BASIS = BSplineBasis.clamped(50, 3, 2.5)
#: Greville abscissae: control points c_i = f(g_i) reproduce any straight line f exactly.
GREVILLE = np.array([BASIS.knots[i + 1 : i + 4].mean() for i in range(50)])
SP = Setpoint((0.0, 0.0, -10.0), 0.0)
P = np.eye(12)


def line(x0: np.ndarray, rate: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """x0 + rate * t (K, 12) for times t (K,) s."""
    return x0 + np.asarray(t_s)[:, None] * rate


def forecast(t0_ns: int, x0, rate, offset=None, sp: Setpoint = SP) -> Forecast:
    """A forecast whose spline is exactly the line x0 + rate * tau (plus a constant offset)."""
    ctrl = line(np.asarray(x0, float), np.asarray(rate, float), GREVILLE)
    if offset is not None:
        ctrl[1:] += offset  # the first point stays x0; from tau >= 0.5 s the offset is exact
    return Forecast(t0_ns, 2.5, 3, BASIS.knots, ctrl, np.asarray(x0, float), sp, "test")


def est(t_ns: int, x) -> Estimate:
    return Estimate(int(t_ns), np.asarray(x, dtype=float), P)


def feed(tracker: ErrorTracker, items, s=None):
    s = tracker.init() if s is None else s
    out: list[ForecastError] = []
    for item in items:
        s, errs = tracker.step(s, item)
        out += errs
    return s, out


def on_line(x0, rate, t0_ns: int, times_ns, truth: bool = False):
    """Estimates (or truth) on the line at the given times."""
    x0, rate = np.asarray(x0, float), np.asarray(rate, float)
    for t in times_ns:
        x = line(x0, rate, np.array([(t - t0_ns) / S]))[0]
        x[8] = wrap_angle(x[8])
        yield TruthState(int(t), tuple(x)) if truth else est(t, x)


X0 = np.array([1.0, 2.0, -10.0, 0.5, -0.2, 0.1, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
RATE = np.zeros(12)
RATE[0:3] = X0[3:6]  # position integrates the constant velocity: CV is exact too
RATE[8] = 0.4  # yaw turns steadily (CV holds it: its attitude error grows as 0.4 tau)
T40 = [k * 40 * MS + 7 * MS for k in range(-1, 80)]  # 25 Hz, off the forecast's grid


def test_spline_on_the_estimates_line_has_zero_error():
    tr = ErrorTracker()
    s, errs = feed(tr, [forecast(0, X0, RATE), *on_line(X0, RATE, 0, T40)])
    (e,) = errs
    assert e.horizons_s == ERROR_HORIZONS_S and e.vs_estimate.shape == (5, 4)
    np.testing.assert_allclose(e.vs_estimate, 0.0, atol=1e-12)
    np.testing.assert_allclose(e.cv_vs_estimate[:, :2], 0.0, atol=1e-12)  # position, velocity
    np.testing.assert_allclose(e.cv_vs_estimate[:, 2], 0.4 * np.array(ERROR_HORIZONS_S))
    assert e.vs_truth is None and e.cv_vs_truth is None and not e.setpoint_changed
    assert s.stats.evaluated == 1 and s.pending == ()


def test_a_known_offset_gives_its_norm():
    offset = np.zeros(12)
    offset[0:3] = (0.3, 0.0, -0.4)  # 0.5 m
    offset[3:6] = (0.0, 1.2, 0.5)  # 1.3 m/s
    offset[6:9] = (0.02, 0.0, 0.0)
    offset[9:12] = (0.0, 0.6, 0.8)  # 1.0 rad/s
    _, (e,) = feed(ErrorTracker(), [forecast(0, X0, RATE, offset), *on_line(X0, RATE, 0, T40)])
    np.testing.assert_allclose(e.vs_estimate, np.tile([0.5, 1.3, 0.02, 1.0], (5, 1)), atol=1e-12)


def test_yaw_error_across_pi_is_small():
    x0 = X0.copy()
    x0[8] = np.pi - 0.05
    rate = RATE.copy()
    rate[8] = 0.2  # crosses +pi at 0.25 s; the estimates wrap to -pi, the spline does not
    offset = np.zeros(12)
    offset[8] = 0.01
    _, (e,) = feed(ErrorTracker(), [forecast(0, x0, rate, offset), *on_line(x0, rate, 0, T40)])
    np.testing.assert_allclose(e.vs_estimate[:, 2], 0.01, atol=1e-12)
    # interpolation between samples either side of the wrap goes the short way
    a, b = np.zeros(12), np.zeros(12)
    a[8], b[8] = np.pi - 0.1, -np.pi + 0.1
    series = Series((0, 10), (a, b))
    assert abs(wrap_angle(series.at([5])[0, 8] - np.pi)) < 1e-12
    assert series.at([2])[0, 8] == pytest.approx(np.pi - 0.06)


def test_truth_present_and_absent():
    tr = ErrorTracker()
    bias = np.zeros(12)
    bias[1] = 0.25
    truth = list(on_line(X0 + bias, RATE, 0, [k * 10 * MS for k in range(-5, 300)], truth=True))
    items = sorted(
        [forecast(0, X0, RATE), *on_line(X0, RATE, 0, T40), *truth],
        key=lambda r: getattr(r, "t_ns", getattr(r, "t0_ns", 0)),
    )
    _, (e,) = feed(tr, items)
    np.testing.assert_allclose(e.vs_estimate, 0.0, atol=1e-12)
    np.testing.assert_allclose(e.vs_truth[:, 0], 0.25, atol=1e-12)
    np.testing.assert_allclose(e.cv_vs_truth[:, 0], 0.25, atol=1e-12)
    # truth that stops early: evaluated without it once truth_wait_s has passed
    short = [r for r in truth if r.t_ns <= 1 * S]
    tr = ErrorTracker(truth_wait_s=0.5)
    early = [t for t in T40 if t < 2.9 * S]
    s, errs = feed(tr, [forecast(0, X0, RATE), *short, *on_line(X0, RATE, 0, early)])
    assert errs == [] and len(s.pending) == 1  # 2.5 s passed, waiting for truth
    s, errs = feed(tr, on_line(X0, RATE, 0, [t for t in T40 if t >= 2.9 * S]), s)
    (e,) = errs
    assert e.vs_truth is None and e.vs_estimate is not None


def test_setpoint_change_flag_and_stale_setpoint():
    a = SP
    b = Setpoint((1.0, 0.0, -10.0), 0.0)
    a_again = Setpoint((0.0, 0.0, -10.0), 2 * np.pi)  # the same value (yaw modulo 2 pi)

    def flags(targets, sp=a):
        items = [PositionTarget(t, s.pos_ned_m, s.yaw_rad) for t, s in targets]
        items += [forecast(0, X0, RATE, sp=sp), *on_line(X0, RATE, 0, T40)]
        tr = ErrorTracker()
        s, errs = feed(tr, items)
        _, final = tr.finish(s)  # the targets end before the horizon: evaluated at the end
        (e,) = errs + final
        return e.setpoint_changed, e.setpoint_stale

    repeated = [(t * 200 * MS, a) for t in range(-2, 15)] + [(3 * S, a_again)]
    assert flags(repeated) == (False, False)
    assert flags([(-S, a), (S, b)]) == (True, False)
    assert flags([(-S, a), (int(2.5 * S), b)]) == (True, False)  # (t0, t0 + 2.5] is closed
    assert flags([(-S, a), (int(2.5 * S), a), (int(2.6 * S), b)]) == (False, False)
    # a value first reported after the horizon, the one before last reported within it: the
    # change came in between, maybe within the horizon
    assert flags([(-S, a), (int(2.4 * S), a), (int(2.6 * S), b)]) == (True, False)
    assert flags([(-S, b), (0, a)]) == (False, False)  # a change at t0 is known at t0
    assert flags([(-S, b)]) == (False, True)  # the forecast aimed at another setpoint
    assert flags([(S, b)]) == (False, True)  # none known at t0; the first one differs
    assert flags([(S, a)]) == (False, False)
    assert flags([]) == (False, False)


def test_clock_reset_drops_pending_and_non_finite_samples_are_skipped():
    tr = ErrorTracker()
    bad = X0.copy()
    bad[3] = np.nan
    s, _ = feed(tr, [forecast(0, X0, RATE), est(0, X0), est(40 * MS, bad)])
    assert s.stats.nonfinite == 1 and len(s.estimates.t_ns) == 1
    s, errs = tr.step(s, ClockReset(5 * MS, 40 * MS))
    assert errs == [] and s.pending == () and s.stats.dropped_reset == 1
    assert s.estimates.t_ns == () and s.stats.clock_resets == 1
    s, _ = feed(tr, [est(30 * MS, X0), est(20 * MS, X0)], s)
    assert s.stats.out_of_order == 1


def test_memory_stays_bounded_and_finish_counts_incomplete():
    tr = ErrorTracker()
    s = tr.init()
    rate = np.zeros(12)
    sizes = []
    n_err = 0
    for k in range(3000):  # 60 s at 50 Hz; a forecast every 100 ms; a target every 200 ms
        t = k * 20 * MS
        if k % 10 == 0:  # a target record may complete a forecast that waited for it
            sp = Setpoint((float(k // 500), 0.0, -10.0), 0.0)
            s, errs = tr.step(s, PositionTarget(t, sp.pos_ned_m, sp.yaw_rad))
            n_err += len(errs)
        if k % 5 == 0:
            s, _ = tr.step(s, forecast(t, X0, rate, sp=sp))
        s, errs = tr.step(s, est(t, X0))
        s, errs2 = tr.step(s, TruthState(t, tuple(X0)))
        n_err += len(errs) + len(errs2)
        sizes.append((len(s.estimates.t_ns), len(s.truth.t_ns), len(s.pending), len(s.targets)))
    sizes = np.array(sizes)
    # the horizon, plus up to one target interval (200 ms) waiting for the next target record
    assert sizes[:, 0].max() <= 2.7 * 50 + 3 and sizes[:, 1].max() <= 2.7 * 50 + 3
    assert sizes[:, 2].max() <= 28 and sizes[:, 3].max() <= 3
    s, final = tr.finish(s)
    # the last sample is at 59.98 s: forecasts after 57.48 s never completed their horizon; the
    # one at 57.4 s waited for a target record after 59.9 s (the last is at 59.8 s)
    assert [e.t0_ns for e in final] == [57_400 * MS]
    assert s.stats.incomplete == 25 and s.pending == ()
    assert s.stats.evaluated == n_err + 1 == 600 - 25
    assert s.stats.setpoint_changes == 5
    assert s.summary.count("steady", "truth") + s.summary.count("changed", "truth") == 575
    # changes reported at 10, 20, ..., 50 s, the old value last at t - 0.2 s: the change came
    # in (t - 0.2, t], so the forecasts at t - 2.7 s (horizon to t - 0.2 s) held it, those at
    # t - 2.6 s, ..., t - 0.1 s may not have
    assert s.summary.count("changed", "estimate") == 5 * 26
    c = tr.counts(s)
    assert c["incomplete"] == 25 and c["pending"] == 0


def test_memory_stays_bounded_when_the_truth_stops():
    tr = ErrorTracker(truth_wait_s=1.0)
    s = tr.init()
    rate = np.zeros(12)
    longest = 0
    n_err = 0
    for k in range(3000):  # 60 s at 50 Hz; truth for the first 30 s only
        t = k * 20 * MS
        if k % 5 == 0:
            s, _ = tr.step(s, forecast(t, X0, rate))
        s, errs = tr.step(s, est(t, X0))
        n_err += len(errs)
        if k < 1500:
            s, errs = tr.step(s, TruthState(t, tuple(X0)))
            n_err += len(errs)
        longest = max(longest, len(s.estimates.t_ns), len(s.truth.t_ns))
        assert len(s.pending) <= 36
    assert longest <= 3.5 * 50 + 3
    s, final = tr.finish(s)
    assert len(final) == 10 and all(e.vs_truth is None for e in final)  # waiting for truth
    assert s.stats.incomplete == 25 and n_err + len(final) == 600 - 25
    assert s.summary.count("steady", "truth") == sum(1 for k in range(0, 1500, 5) if k < 1375)


def test_finish_emits_forecasts_complete_but_waiting_for_truth():
    tr = ErrorTracker(truth_wait_s=1.0)
    truth = on_line(X0, RATE, 0, [k * 10 * MS for k in range(-5, 150)], truth=True)
    s, errs = feed(tr, [forecast(0, X0, RATE), forecast(S, X0, RATE), *truth])
    s, errs = feed(tr, on_line(X0, RATE, 0, T40), s)  # estimates to 3.17 s; truth to 1.49 s
    assert errs == [] and len(s.pending) == 2
    s, final = tr.finish(s)
    (e,) = final
    assert e.t0_ns == 0 and e.vs_truth is None  # the truth did not cover its horizon
    assert s.stats.incomplete == 1 and s.stats.evaluated == 1
    assert s.summary.count("steady", "estimate") == 1


def _random_error(rng, changed: bool, truth: bool) -> ForecastError:
    arr = lambda: rng.uniform(0, 1, (5, 4))  # noqa: E731
    return ForecastError(
        0, ERROR_HORIZONS_S, arr(), arr(), arr() if truth else None, arr() if truth else None,
        setpoint_changed=changed,
    )  # fmt: skip


def test_summary_rmse_equals_a_hand_computation():
    rng = np.random.default_rng(0)
    errs = [_random_error(rng, bool(k % 3 == 0), bool(k % 2 == 0)) for k in range(30)]
    summary = summarize(errs)
    for cat, changed in (("steady", False), ("changed", True)):
        sel = [e for e in errs if e.setpoint_changed == changed]
        with_truth = [e for e in sel if e.vs_truth is not None]
        hand = {
            ("estimate", "twin"): np.sqrt(np.mean([e.vs_estimate**2 for e in sel], axis=0)),
            ("estimate", "cv"): np.sqrt(np.mean([e.cv_vs_estimate**2 for e in sel], axis=0)),
            ("truth", "twin"): np.sqrt(np.mean([e.vs_truth**2 for e in with_truth], axis=0)),
            ("truth", "cv"): np.sqrt(np.mean([e.cv_vs_truth**2 for e in with_truth], axis=0)),
        }
        for (ref, pred), value in hand.items():
            np.testing.assert_allclose(summary.rmse(cat, ref, pred), value, rtol=1e-12)
        assert summary.count(cat, "estimate") == len(sel)
        assert summary.count(cat, "truth") == len(with_truth)
    assert summary.value(2.5, "rates", "changed", "truth", "cv") == pytest.approx(
        hand[("truth", "cv")][4, 3]
    )
    d = summary.as_dict()
    json.dumps(d, allow_nan=False)
    assert d["steady"]["count"] == 20 and d["steady"]["count_vs_truth"] == 10
    np.testing.assert_allclose(d["changed"]["cv_vs_truth"]["rates"], hand[("truth", "cv")][:, 3])
    table = summary.table()
    assert "steady" in table and "changed" in table and "tau=2.5s" in table
    # a summary without truth leaves the truth tables out; an empty one says so
    no_truth = summarize([_random_error(rng, False, False)])
    assert "twin_vs_truth" not in no_truth.as_dict()["steady"]
    assert np.isnan(no_truth.value(1.0))
    assert "no forecast" in ErrorSummary().table()
    assert summarize(errs[:10]).extend(errs[10:]).as_dict() == d
    merged = summarize(errs[:10]).merge(summarize(errs[10:]))
    np.testing.assert_allclose(merged.sq, summary.sq, rtol=1e-12)
    np.testing.assert_array_equal(merged.n, summary.n)


def test_horizons_are_validated():
    with pytest.raises(ConfigError, match="increasing"):
        ErrorTracker((1.0, 0.5))
    with pytest.raises(ConfigError, match="positive"):
        ErrorTracker((0.0, 1.0))
    tr = ErrorTracker((1.0, 3.0))
    with pytest.raises(ConfigError, match=r"3\.0 s"):
        tr.step(tr.init(), forecast(0, X0, RATE))


def test_real_forecasts_of_a_hover_have_small_errors():
    """The shipped model at hover: the forecast stays put, and so do the estimates."""
    torch.set_num_threads(1)
    op, info = load_model(resolve_model(None))
    fc = Forecaster(FastOperator.from_operator(op), info.model_id)
    tr = ErrorTracker()
    fs, ts = fc.init(), tr.init()
    hover = np.zeros(12)
    hover[2] = -10.0
    errs, t0s = [], []
    for k in range(200):  # 8 s at 25 Hz
        e = est(k * 40 * MS, hover)
        fs, f = fc.step(fs, e)
        if f is not None:
            t0s.append(f.t0_ns)
            ts, out = tr.step(ts, f)
            errs += out
        ts, out = tr.step(ts, e)
        errs += out
    assert len(t0s) == 80  # 10 Hz
    assert [e.t0_ns for e in errs] == [t for t in t0s if t + 2.5 * S <= 199 * 40 * MS]
    summary = ts.summary
    assert summary.value(2.5, "position", "steady", "estimate") < 0.05
    assert summary.value(2.5, "position", "steady", "estimate", "cv") == 0.0


def test_states_are_values_later_steps_never_change_an_earlier_state():
    """The series share storage with their successors (appends are O(1)), yet every state
    keeps the samples it had, whether the stream goes on from the newest state or branches
    off an older one."""
    tr = ErrorTracker()
    s0, _ = feed(tr, [forecast(0, X0, RATE), *on_line(X0, RATE, 0, T40[:20])])
    before = (s0.estimates.t_ns, s0.estimates.x, s0.pending, s0.stats)
    s1, _ = feed(tr, on_line(X0, RATE, 0, T40[20:40]), s0)  # on from s0 (in place, shared)
    assert (s0.estimates.t_ns, s0.pending, s0.stats) == before[:1] + before[2:]
    assert all(np.array_equal(a, b) for a, b in zip(s0.estimates.x, before[1], strict=True))
    assert len(s1.estimates.t_ns) > len(s0.estimates.t_ns)
    # a branch off s0 (as if another sample had come) leaves s0 and s1 alone
    other = X0 + 1.0
    s2, _ = tr.step(s0, est(T40[20], other))
    assert s0.estimates.t_ns == before[0]
    assert s1.estimates.t_ns[len(before[0])] == s2.estimates.t_ns[-1] == T40[20]
    np.testing.assert_array_equal(s2.estimates.x[-1][:8], other[:8])
    (on_s1,) = on_line(X0, RATE, 0, [T40[20]])
    np.testing.assert_array_equal(s1.estimates.x[len(before[0])], on_s1.x)
    # a sample at the latest time replaces it in the new state only
    s3, _ = tr.step(s1, est(s1.estimates.t_ns[-1], other))
    assert s1.estimates.t_ns == s3.estimates.t_ns
    assert s1.estimates.x[-1][0] != other[0] and s3.estimates.x[-1][0] == other[0]
    # and the results do not depend on which state went on: the same stream, the same errors
    _, errs_a = feed(tr, on_line(X0, RATE, 0, T40[40:]), s1)
    _, errs_b = feed(tr, on_line(X0, RATE, 0, T40[20:]), s0)
    assert [e.t0_ns for e in errs_a] == [e.t0_ns for e in errs_b] == [0]
    np.testing.assert_array_equal(errs_a[0].vs_estimate, errs_b[0].vs_estimate)


def test_series_windows_prune_and_compact_without_changing_values():
    s = Series()
    states = []
    for k in range(1000):  # pruned as it goes: most samples drop out, storage is compacted
        x = np.full(12, float(k))
        states.append(s)
        s = s.append(k * 10, x.tolist()).prune(k * 10 - 55)
    # the last sample at or before 9935 still brackets later times
    assert s.t_ns == tuple(range(9930, 10000, 10)) and len(s) == 7
    assert s.covers(9930, 9990) and not s.covers(9925, 9990)
    np.testing.assert_array_equal(s.at([9945])[0, :8], np.full(8, 994.5))
    assert states[500].t_ns == tuple(range(4930, 5000, 10))  # an old state, intact
    with pytest.raises(ValueError, match="outside"):
        s.at([9925])
    assert s.append(9980, np.zeros(12)) is None  # out of order
    assert Series((0, 10), (np.zeros(12), np.ones(12))).seen is False  # as given


def test_a_state_sample_must_be_twelve_numbers():
    tr = ErrorTracker()
    with pytest.raises(ConfigError, match=r"\(12,\)"):
        tr.step(tr.init(), est(0, np.zeros(5)))
    s, _ = tr.step(tr.init(), TruthState(0, tuple(range(12))))  # integers are fine
    assert s.truth.x[0].dtype == float and s.truth.x[0][3] == 3.0


# -- the last horizon (issue 11): what the whole stream says there, not what had come -----

B = Setpoint((1.0, 0.0, -10.0), 0.0)
T20 = [k * 20 * MS for k in range(-5, 200)]  # 50 Hz, on the grid: a sample at t0 + 2.5 s


def target(t_ns: int, sp: Setpoint) -> PositionTarget:
    return PositionTarget(int(t_ns), sp.pos_ned_m, sp.yaw_rad)


def by_time(items: list) -> list:
    """Records in time order (a target before the estimate of the same time)."""
    return sorted(items, key=lambda r: (r.t_ns, not isinstance(r, PositionTarget)))


def one_error(tracker: ErrorTracker, items: list) -> ForecastError:
    s, errs = feed(tracker, items)
    s, final = tracker.finish(s)
    (e,) = errs + final
    return e


def test_an_estimate_replaced_at_the_last_horizon_is_the_realised_one():
    """Two measurements at t0 + 2.5 s give two estimates of that time; the second (the filter
    after both) replaces the first in the series, and the error must use it."""
    wrong = X0.copy()
    wrong[9:12] = (0.0, 0.3, 0.4)  # rates 0.5 rad/s off, before the rates measurement came
    items = []
    for e in on_line(X0, RATE, 0, T20):
        if e.t_ns == int(2.5 * S):
            x = e.x.copy()
            x[9:12] += wrong[9:12]
            items.append(est(e.t_ns, x))
        items.append(e)
    e = one_error(ErrorTracker(), [forecast(0, X0, RATE), *items])
    np.testing.assert_allclose(e.vs_estimate, 0.0, atol=1e-12)


def test_a_target_that_arrives_after_the_estimates_still_flags_the_change():
    """The target record of a change at t0 + 2.5 s comes after the estimates of that time (a
    slower stream): the forecast is still one with a setpoint change."""
    targets = [target(t, SP) for t in range(-S, int(2.5 * S), 200 * MS)]
    items = by_time([*targets, *on_line(X0, RATE, 0, T20)])
    late = target(int(2.5 * S), B)
    k = next(i for i, r in enumerate(items) if r.t_ns > 2.56 * S)
    items = [forecast(0, X0, RATE), *items[:k], late, *items[k:]]
    e = one_error(ErrorTracker(), items)
    assert e.setpoint_changed and not e.setpoint_stale


@pytest.mark.parametrize(
    ("last_old_s", "new_s", "changed"),
    [
        (2.4, 2.6, True),  # the change came somewhere in (2.4, 2.6] s: maybe within the horizon
        (2.5, 2.6, False),  # the old value still held at 2.5 s
        (2.4, 2.5, True),  # reported at the end of the horizon
        (-1.0, 0.0, False),  # before t0: known when the forecast was made
    ],
)
def test_a_change_between_two_target_records_counts_from_the_earlier(
    last_old_s: float, new_s: float, changed: bool
):
    """Targets are sampled: a new value first reported at ``new_s`` took effect after the last
    record of the old one at ``last_old_s``, so a horizon ending between them may hold it."""
    old = SP if new_s > 0 else B
    items = [target(t, old) for t in range(-2 * S, round(last_old_s * S) + 1, 100 * MS)]
    items += [target(round(new_s * S), SP if new_s <= 0 else B)]
    items += [target(round(new_s * S) + k * 200 * MS, SP if new_s <= 0 else B) for k in (1, 2)]
    items = by_time([*items, *on_line(X0, RATE, 0, T20)])
    e = one_error(ErrorTracker(), [forecast(0, X0, RATE), *items])
    assert e.setpoint_changed is changed and not e.setpoint_stale


class _Errors(Sink):
    def __init__(self) -> None:
        self.errors: list[ForecastError] = []

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        self.errors.append(err)


def test_steady_forecasts_of_a_simulated_flight_had_no_setpoint_change():
    """A held-setpoint mission (a target jump every 9-12 s, reported at 5 Hz): no forecast in the
    "steady" category had a change of the mission's setpoint within its horizon."""
    flight = fly(make_mission("held", seed=0, duration_s=25.0), seed=0)
    changes = np.array([t for t, _ in flight.setpoints[1:]], dtype=np.int64)
    sink = _Errors()
    assemble(TwinConfig(), sink).run(FlightSource(flight, truth=False))
    steady = [e for e in sink.errors if not (e.setpoint_changed or e.setpoint_stale)]
    end = np.array([e.t0_ns for e in steady]) + round(2.5 * S)
    within = (changes > end[:, None] - round(2.5 * S)) & (changes <= end[:, None])
    assert len(changes) == 3 and len(steady) > 100
    assert not within.any(), [e.t0_ns for e, w in zip(steady, within.any(1), strict=True) if w]
