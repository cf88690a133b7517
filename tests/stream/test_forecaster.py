"""The forecaster, with the real shipped model: schedule, setpoint frame, validation, config."""

import json

import numpy as np
import pytest
import torch

from twin.errors import ConfigError, DataError
from twin.frames import Setpoint, from_setpoint_frame, nearest_heading, to_setpoint_frame
from twin.messages import ClockReset, Heartbeat, PositionTarget
from twin.operator.fast_operator import FastOperator
from twin.operator.model_file import load_model, resolve_model
from twin.state import PAPER_BOX, wrap_angle
from twin.stream.forecaster import (
    DISARMED_METHOD,
    OPERATOR_METHOD,
    Forecaster,
    ForecasterConfig,
    ForecasterState,
    load_forecaster,
)
from twin.stream.outputs import Estimate, Forecast
from twin.stream.setpoints import DEFAULT_ACCEL_DECAY_S, accel_shapes

MS = 1_000_000
P = np.eye(12)


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    return load_model(resolve_model(None))


@pytest.fixture(scope="module")
def fc(model):
    op, info = model
    return Forecaster(FastOperator.from_operator(op), info.model_id)


@pytest.fixture(scope="module")
def fc64(model):
    op, info = model
    return Forecaster(FastOperator.from_operator(op, np.float64), info.model_id)


def _held(state):
    """The forecaster's active target as a Setpoint (None before one)."""
    return None if state.setpoint is None else state.setpoint.as_setpoint()


def state(seed: int = 0, scale: float = 0.3) -> np.ndarray:
    """A state inside the paper's box (yaw wrapped)."""
    x = np.random.default_rng(seed).uniform(-scale, scale, 12) * PAPER_BOX
    x[8] = wrap_angle(x[8])
    return x


def est(t_ms: float, x: np.ndarray) -> Estimate:
    return Estimate(round(t_ms * MS), np.asarray(x, dtype=float), P)


def run(fc: Forecaster, items, s: ForecasterState | None = None):
    s = fc.init() if s is None else s
    out: list[Forecast] = []
    for item in items:
        s, f = fc.step(s, item)
        if f is not None:
            out.append(f)
    return s, out


# -- schedule -------------------------------------------------------------------------------


def test_ten_hz_gives_ten_forecasts_per_second(fc):
    x = state()
    s, out = run(fc, [est(20 * k, x) for k in range(150)])  # 50 Hz for 3 s
    assert len(out) == 30
    assert [f.t0_ns for f in out[:3]] == [0, 100 * MS, 200 * MS]
    assert s.stats.issued == 30 and s.stats.estimates == 150
    # irregular 25 Hz estimates with jitter: still ~10 per s, on the 100 ms grid on average
    rng = np.random.default_rng(1)
    times = np.cumsum(rng.uniform(30, 50, 500))  # ~20 s
    _, out = run(fc, [est(t, x) for t in times])
    expected = (times[-1] - times[0]) / 100.0
    assert abs(len(out) - expected) <= 1.5
    assert min(np.diff([f.t0_ns for f in out])) >= 50 * MS


def test_the_first_estimate_issues_and_a_gap_skips_missed_ticks(fc):
    x = state()
    times = [5, 45, 85, 125, 2000, 2040, 2080, 2120]
    _, out = run(fc, [est(t, x) for t in times])
    # grid 5, 105, 205, ...: 2000 >= 205 issues; then the next tick is 2005 (not 305)
    assert [f.t0_ns // MS for f in out] == [5, 125, 2000, 2040, 2120]


def test_rate_is_configurable(model):
    op, info = model
    fast = FastOperator.from_operator(op)
    f = Forecaster(fast, info.model_id, ForecasterConfig(rate_hz=2.0))
    _, out = run(f, [est(20 * k, state()) for k in range(250)])  # 5 s
    assert len(out) == 10


def test_clock_reset_restarts_the_schedule(fc):
    x = state()
    s, out = run(fc, [est(1000, x), est(1040, x)])
    assert len(out) == 1
    s, f = fc.step(s, ClockReset(t_ns=10 * MS, previous_t_ns=1040 * MS))
    assert f is None and s.next_due_ns is None and s.stats.clock_resets == 1
    s, f = fc.step(s, est(10, x))
    assert f is not None and f.t0_ns == 10 * MS
    # targets of the new epoch are taken although their times are earlier than the old ones
    sp = Setpoint((1.0, 2.0, -5.0), 0.0)
    s, _ = fc.step(s, PositionTarget(5 * MS, sp.pos_ned_m, sp.yaw_rad))
    assert _held(s) == sp and s.stats.targets_late == 0


# -- the forecast ---------------------------------------------------------------------------


def test_forecast_record(fc, model):
    _, info = model
    _, (f,) = run(fc, [est(0, state())])
    assert f.degree == 3 and f.horizon_s == 2.5 and f.model_id == info.model_id
    np.testing.assert_array_equal(f.knots, fc.operator.basis.knots)
    assert f.knots.shape == (54,) and f.control_points.shape == (50, 12)
    assert f.control_points.dtype == np.float64
    lo, hi = f.bounds()
    assert np.all(lo <= f.x0) and np.all(f.x0 <= hi)


def test_first_control_point_is_x0_in_the_local_frame(fc):
    sp = Setpoint((3.0, -4.0, -10.0), 2.5)
    x = from_setpoint_frame(state(3), sp)
    x[8] = wrap_angle(x[8])
    s, _ = fc.step(fc.init(), PositionTarget(0, sp.pos_ned_m, sp.yaw_rad))
    _, f = fc.step(s, est(10, x))
    np.testing.assert_array_equal(f.control_points[0], x)
    np.testing.assert_array_equal(f.x0, x)


def test_forecast_is_the_operator_in_the_setpoint_frame_mapped_back(fc64):
    sp = Setpoint((1.0, 2.0, -8.0), -3.0)
    x = from_setpoint_frame(state(4), sp)
    x[8] = wrap_angle(x[8])
    f, _ = fc64.forecast(x, 0, sp)
    near = nearest_heading(sp, x[8])
    assert f.setpoint == near
    rel = fc64.operator.control_points(to_setpoint_frame(x, near))
    np.testing.assert_allclose(f.control_points, from_setpoint_frame(rel, near), atol=1e-12)


@pytest.mark.parametrize("angle", [0.7, -2.9, np.pi])
def test_mapping_back_is_exact_under_rotation_and_translation(fc64, angle):
    """A state relative to a rotated/translated setpoint gives the rotated/translated forecast."""
    shift = np.array([5.0, -7.0, -3.0])
    c, s = np.cos(angle), np.sin(angle)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def move(x: np.ndarray) -> np.ndarray:
        y = np.array(x, dtype=float)
        y[..., 0:3] = x[..., 0:3] @ rz.T + shift
        y[..., 3:6] = x[..., 3:6] @ rz.T
        y[..., 8] = x[..., 8] + angle
        return y

    sp = Setpoint((0.5, -0.5, -10.0), 0.3)
    x = from_setpoint_frame(state(5), sp)
    sp_moved = Setpoint(tuple(move(np.r_[sp.pos_ned_m, np.zeros(9)])[:3]), sp.yaw_rad + angle)
    x_moved = move(x)
    x_moved[8] = wrap_angle(x_moved[8])
    f, _ = fc64.forecast(x, 0, sp)
    g, _ = fc64.forecast(x_moved, 0, sp_moved)
    expected = move(f.control_points)
    np.testing.assert_allclose(g.control_points[:, :8], expected[:, :8], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(g.control_points[:, 8] - expected[:, 8]), 0, atol=1e-9)
    np.testing.assert_allclose(g.control_points[:, 9:], expected[:, 9:], atol=1e-9)
    # the yaw curve is continuous (no 2 pi jumps) however the angles wrap
    assert np.max(np.abs(np.diff(g.control_points[:, 8]))) < 0.5


def test_yaw_error_takes_the_short_way_round(fc64):
    sp = Setpoint((0.0, 0.0, -10.0), -3.0)
    x = np.zeros(12)
    x[2], x[8] = -10.0, 3.0  # 2 pi - 6 = 0.283 rad from the setpoint the short way
    f, _ = fc64.forecast(x, 0, sp)
    assert f.setpoint.yaw_rad == pytest.approx(-3.0 + 2 * np.pi)
    rel = to_setpoint_frame(f.control_points, f.setpoint)
    assert rel[0, 8] == pytest.approx(3.0 - (2 * np.pi - 3.0))
    # toward the setpoint: the yaw error shrinks, and the curve does not spin round the circle
    assert abs(rel[-1, 8]) < abs(rel[0, 8])
    assert np.all(np.abs(rel[:, 8]) < 1.0)


def test_outside_box_is_counted(fc):
    x = np.zeros(12)
    x[0] = 10.0  # 10 m from the station-keeping setpoint, set by the first estimate
    s, _ = run(fc, [est(0, np.zeros(12))])
    s, f = fc.step(s, est(100, x))
    assert f is not None and s.stats.outside_box == 1


# -- validation and setpoints ---------------------------------------------------------------


def test_non_finite_estimates_are_skipped_and_counted(fc):
    x = state()
    bad = x.copy()
    bad[4] = np.nan
    inf = x.copy()
    inf[9] = np.inf
    s, out = run(fc, [est(0, bad), est(20, inf), est(40, x), est(60, bad), est(140, bad)])
    assert [f.t0_ns for f in out] == [40 * MS]  # the first finite one issues
    assert s.stats.nonfinite == 4 and s.stats.issued == 1
    assert s.station_keeping == Setpoint(tuple(x[:3]), x[8])  # from the first finite estimate
    s, f = fc.step(s, est(160, x))
    assert f is not None  # the slot missed at 140 ms is taken by the next finite estimate
    with pytest.raises(ConfigError, match=r"\(12,\)"):
        fc.step(s, Estimate(0, np.zeros(11), P))


def test_station_keeping_until_a_target_arrives(fc):
    x0 = state(6)
    x1 = state(7)
    s, out = run(fc, [est(0, x0), est(100, x1)])
    home = Setpoint(tuple(x0[:3]), x0[8])
    assert out[0].setpoint == nearest_heading(home, x0[8])
    assert out[1].setpoint == nearest_heading(home, x1[8])
    assert s.stats.station_keeping == 2 and _held(s) is None
    sp = Setpoint((1.0, 1.0, -1.0), 0.5)
    # a target stamped later than the latest estimate waits for an estimate at its time
    s, _ = fc.step(s, PositionTarget(250 * MS, sp.pos_ned_m, sp.yaw_rad))
    s, f = fc.step(s, est(200, x1))
    assert f.setpoint == nearest_heading(home, x1[8]) and _held(s) is None
    s, f = fc.step(s, est(300, x1))
    assert f.setpoint == nearest_heading(sp, x1[8]) and _held(s) == sp
    assert s.setpoint_t_ns == 250 * MS and s.queued == ()


def test_active_target_is_the_latest_with_time_before_the_estimate(fc):
    a, b, c = (Setpoint((float(k), 0.0, -1.0), 0.1 * k) for k in range(3))
    x = state(8)
    s, _ = run(fc, [est(0, x)])
    s, _ = fc.step(s, PositionTarget(0, a.pos_ned_m, a.yaw_rad))  # in the estimates' past
    assert _held(s) == a
    for t, sp in ((300, c), (150, b)):  # received out of order, both in the future
        s, _ = fc.step(s, PositionTarget(t * MS, sp.pos_ned_m, sp.yaw_rad))
    assert [q[0] for q in s.queued] == [150 * MS, 300 * MS]
    s, f = fc.step(s, est(160, x))
    assert _held(s) == b and f.setpoint == nearest_heading(b, x[8])
    s, _ = fc.step(s, est(320, x))
    assert _held(s) == c and s.queued == ()
    s, _ = fc.step(s, PositionTarget(100 * MS, a.pos_ned_m, a.yaw_rad))  # older than active
    assert _held(s) == c and s.stats.targets_late == 1
    s, _ = fc.step(s, PositionTarget(400 * MS, (np.inf, 0.0, 0.0), 0.0))
    assert _held(s) == c and s.stats.targets_invalid == 1
    s, _ = fc.step(s, PositionTarget(400 * MS, (np.nan, np.nan, np.nan), 0.0))  # nothing in it
    assert _held(s) == c and s.stats.targets_invalid == 2


def test_other_records_are_ignored(fc):
    s = fc.init()
    s2, f = fc.step(s, "not a record")
    assert s2 is s and f is None


# -- config and loading ---------------------------------------------------------------------


def test_config_round_trip_and_errors():
    cfg = ForecasterConfig.from_mapping({"rate_hz": 20, "precision": "float64"})
    assert cfg.rate_hz == 20.0 and cfg.period_ns == 50 * MS
    assert ForecasterConfig.from_mapping(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert ForecasterConfig().to_dict() == {
        "rate_hz": 10.0,
        "precision": "float32",
        "domain_margin": 3.0,
        "target_stale_s": 2.0,
        "guard": False,
        "guard_window": 300,
        "guard_margin": 0.05,
    }
    for bad in (-1.0, float("nan"), float("inf"), "2"):
        with pytest.raises(ConfigError, match="target_stale_s"):
            ForecasterConfig(target_stale_s=bad)
    with pytest.raises(ConfigError, match="valid keys: rate_hz, precision"):
        ForecasterConfig.from_mapping({"rate": 5})
    for bad in (0, -1.0, float("nan"), float("inf"), True, "10"):
        with pytest.raises(ConfigError, match="rate_hz"):
            ForecasterConfig(rate_hz=bad)
    with pytest.raises(ConfigError, match="float32, float64"):
        ForecasterConfig(precision="float16")
    for bad in (0, -1.0, float("nan"), "2"):
        with pytest.raises(ConfigError, match="domain_margin"):
            ForecasterConfig(domain_margin=bad)


def test_load_forecaster(tmp_path):
    f = load_forecaster(None, ForecasterConfig(precision="float64"))
    assert f.model_id and f.operator.dtype == np.float64
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    with pytest.raises(DataError, match="not a usable twin model"):
        load_forecaster(str(junk), ForecasterConfig())
    with pytest.raises(DataError, match="does not exist"):
        load_forecaster(str(tmp_path / "missing.pt"), ForecasterConfig())


def test_outside_the_operator_domain_the_forecast_is_constant_velocity():
    from twin.operator.bspline import BSplineBasis
    from twin.stream.forecaster import FALLBACK_METHOD, OPERATOR_METHOD

    f = load_forecaster(None, ForecasterConfig(precision="float64"))
    far = np.zeros(12)
    far[0], far[3], far[4], far[8] = 500.0, 20.0, -3.0, 0.4  # 500 m from the setpoint, 20 m/s
    fc, outside = f.forecast(far, 0, Setpoint((0.0, 0.0, 0.0), 0.0))
    assert outside and fc.method == FALLBACK_METHOD
    basis = BSplineBasis(fc.knots, fc.degree)
    tau = np.linspace(0.0, 2.5, 11)
    path = basis.design_matrix(tau) @ fc.control_points
    assert np.allclose(path[:, 0], 500.0 + 20.0 * tau)  # the line p0 + v0 tau, exactly
    assert np.allclose(path[:, 1], -3.0 * tau)
    assert np.allclose(path[:, 3:], far[3:])  # everything else held
    near = far.copy()
    near[0], near[3] = 1.0, 1.0
    assert f.forecast(near, 0, Setpoint((0.0, 0.0, 0.0), 0.0))[0].method == OPERATOR_METHOD
    always = load_forecaster(None, ForecasterConfig(domain_margin=float("inf")))
    assert always.forecast(far, 0, Setpoint((0.0, 0.0, 0.0), 0.0))[0].method == OPERATOR_METHOD


def test_counted_estimate_is_replace_with_one_more_estimate():
    from dataclasses import fields, replace

    from twin.stream.forecaster import ForecasterStats

    stats = ForecasterStats(*range(10, 10 + len(fields(ForecasterStats))))
    for nonfinite in (False, True):
        expected = replace(
            stats, estimates=stats.estimates + 1, nonfinite=stats.nonfinite + nonfinite
        )
        assert stats.counted_estimate(nonfinite) == expected


def test_a_model_file_is_read_once_until_it_changes(tmp_path):
    import os

    first, again = load_forecaster(None), load_forecaster(None)
    assert again.operator is first.operator  # the same read-only fast path
    copy = tmp_path / "copy.pt"
    copy.write_bytes(resolve_model(None).read_bytes())
    other = load_forecaster(copy)
    assert other.operator is not first.operator
    st = copy.stat()
    os.utime(copy, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # rewritten: read again
    assert load_forecaster(copy).operator is not other.operator
    assert load_forecaster(None, ForecasterConfig(precision="float64")).operator.dtype == np.float64


def test_a_moving_setpoint_is_followed_in_a_frame_moving_with_it(fc):
    """Galilean shift: a vehicle on a reference moving at v_sp, with the same error relative to
    it as a vehicle at a held setpoint, gets the held forecast plus the reference's line."""
    x0 = state(3)
    v = np.array([1.5, -0.5, 0.2])
    held = Setpoint((0.5, -0.3, 0.2), 0.3)
    moving = Setpoint(held.pos_ned_m, held.yaw_rad, tuple(v.tolist()))
    x_moving = x0.copy()
    x_moving[3:6] += v  # the same velocity relative to the reference
    f_held, _ = fc.forecast(x0, 0, held)
    f_moving, _ = fc.forecast(x_moving, 0, moving)
    assert f_held.method == f_moving.method == OPERATOR_METHOD
    tau = np.linspace(0.0, fc.horizon_s, 26)
    basis = fc.basis
    p_held = basis.design_matrix(tau) @ f_held.control_points
    p_moving = basis.design_matrix(tau) @ f_moving.control_points
    line = np.zeros_like(p_held)
    line[:, 0:3] = tau[:, None] * v
    line[:, 3:6] = v
    np.testing.assert_allclose(p_moving, p_held + line, atol=1e-9)
    assert f_moving.setpoint.vel_ned_mps == tuple(v.tolist())


def test_sparse_targets_are_extrapolated_until_stale():
    """A 1 Hz moving reference keeps moving between its messages for target_stale_s, then is
    held where the extrapolation stopped; absent components are the vehicle's own."""
    fc = load_forecaster(None, ForecasterConfig(target_stale_s=1.5))
    x = state(0)
    s, _ = run(fc, [est(0, x)])
    nan = float("nan")
    s, _ = fc.step(s, PositionTarget(0, (1.0, nan, -1.0), nan, (2.0, 0.0, nan)))
    s, f1 = fc.step(s, est(1000, x))
    assert f1.setpoint.pos_ned_m == pytest.approx((3.0, x[1], -1.0))
    assert f1.setpoint.vel_ned_mps == (2.0, 0.0, 0.0)
    assert f1.setpoint.yaw_rad == pytest.approx(x[8])  # no yaw: the vehicle's heading
    s, f3 = fc.step(s, est(3000, x))
    assert f3.setpoint.pos_ned_m == pytest.approx((4.0, x[1], -1.0))  # stopped at 1.5 s
    assert f3.setpoint.vel_ned_mps == (0.0, 0.0, 0.0)


def test_a_disarmed_vehicle_is_forecast_to_hold(fc):
    """A HEARTBEAT of a flying type saying disarmed: the vehicle is on the ground and the
    forecast holds x0; a gimbal's HEARTBEAT says nothing of the vehicle; arming again gives
    operator forecasts; a clock reset forgets the state."""
    x = state(1)
    disarmed = Heartbeat(0, 2, 3, 0, 0, 3)
    armed = Heartbeat(0, 2, 3, 128 | 1, 0, 4)
    gimbal = Heartbeat(0, 26, 3, 128, 0, 4)
    s, out = run(fc, [disarmed, est(0, x), gimbal, est(100, x)])
    assert [f.method for f in out] == [DISARMED_METHOD, DISARMED_METHOD]
    np.testing.assert_array_equal(out[0].control_points, np.tile(x, (len(fc.greville_s), 1)))
    assert s.stats.disarmed == 2 and s.stats.fallback == 0
    s, out = run(fc, [armed, est(200, x)], s)
    assert out[0].method == OPERATOR_METHOD and s.armed is True
    s, _ = fc.step(s, ClockReset(0, 10**9))
    assert s.armed is None


def test_a_far_held_setpoint_is_flown_as_a_waypoint(fc):
    """ArduPilot in AUTO sends the waypoint (tens of metres away): the reference starts at the
    vehicle and moves toward it at the vehicle's speed along the line, and the operator (not the
    constant-velocity fallback) forecasts the rest."""
    x = state(2, scale=0.05)
    x[3:6] = (3.0, 1.0, 0.0)  # 3 m/s north, 1 m/s east
    s, _ = run(fc, [est(0, x)])
    wp = (x[0] + 40.0, x[1], x[2])  # 40 m north
    s, _ = fc.step(s, PositionTarget(50 * MS, wp, 0.2))
    s, f = fc.step(s, est(100, x))
    assert f.method == OPERATOR_METHOD and s.stats.waypoint == 1 and s.stats.fallback == 0
    assert f.setpoint.pos_ned_m == pytest.approx(tuple(x[0:3]))
    assert f.setpoint.vel_ned_mps == pytest.approx((3.0, 0.0, 0.0))  # its speed toward the wp
    assert f.setpoint.yaw_rad == pytest.approx(0.2)
    near = (x[0] + 5.0, x[1], x[2])  # within the domain: a setpoint to hold, as before
    s, _ = fc.step(s, PositionTarget(150 * MS, near, 0.2))
    s, f = fc.step(s, est(200, x))
    assert f.setpoint.pos_ned_m == near and s.stats.waypoint == 1


def test_an_accelerating_reference_adds_its_motion_and_feed_forward_tilt(fc):
    """With acceleration feed-forward the frame moves along p + v tau plus the fading
    acceleration's share (``accel_shapes``), and the tilt that holds the acceleration is the
    frame's level: the same relative state gives the held forecast plus the reference's
    motion (to the fit's round-off)."""
    x0 = state(4)
    v = np.array([1.0, 0.5, 0.0])
    a = np.array([0.8, -0.6, 0.0])
    yaw = 0.4
    held = Setpoint((0.5, -0.3, 0.2), yaw)
    acc = Setpoint(held.pos_ned_m, yaw, tuple(v.tolist()), tuple(a.tolist()))
    c, s = np.cos(yaw), np.sin(yaw)
    forward, right = c * a[0] + s * a[1], -s * a[0] + c * a[1]
    tilt = np.array([right / 9.81, -forward / 9.81])
    x_acc = x0.copy()
    x_acc[3:6] += v
    x_acc[6:8] += tilt
    f_held, _ = fc.forecast(x0, 0, held)
    f_acc, _ = fc.forecast(x_acc, 0, acc)
    assert f_held.method == f_acc.method == OPERATOR_METHOD
    tau = np.linspace(0.0, fc.horizon_s, 26)
    design = fc.basis.design_matrix(tau)
    gp, gv, ga = np.array([accel_shapes(float(s), DEFAULT_ACCEL_DECAY_S) for s in tau]).T
    motion = np.zeros((tau.size, 12))
    motion[:, 0:3] = tau[:, None] * v + gp[:, None] * a
    motion[:, 3:6] = v + gv[:, None] * a
    motion[:, 6:8] = ga[:, None] * tilt
    np.testing.assert_allclose(
        design @ f_acc.control_points, design @ f_held.control_points + motion, atol=1e-7
    )
