"""Smoothed labels for fine-tuning (``twin.datasets.smoothing``, ``windows_from_recording(...,
labels=...)``): the RTS pass is filterpy's on a linear filter, beats the filter it smooths, never
crosses a cut or an epoch, keeps yaw continuous, and leaves the windows' inputs causal."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, rts_smoother

from twin.datasets.logged import LogWindows, label_series, windows_from_recording
from twin.datasets.smoothing import (
    SmootherModel,
    _backward,
    _rotation,
    _translation,
    rts_smooth,
    segment_cuts,
)
from twin.evaluation.log_evaluation import Recording, record_run
from twin.operator.model_file import DEFAULT_MODEL, load_model
from twin.simulator import fly
from twin.simulator.mission import make_mission
from twin.simulator.source import FlightSource
from twin.state import IYAW, wrap_angle
from twin.stream.estimator import kinematics_jacobian
from twin.stream.outputs import Estimate

DT_S = 0.02
MODEL = SmootherModel((0.5, 0.5, 0.5), (0.2, 0.2, 0.2))


def _truth(n: int) -> np.ndarray:
    """(n, 12) a smooth trajectory: a sinusoid in north, constant velocity east, a steady yaw
    rate that takes yaw across +-pi (yaw continuous here), level attitude."""
    t = np.arange(n) * DT_S
    x = np.zeros((n, 12))
    x[:, 0], x[:, 3] = 2.0 * np.sin(1.5 * t), 3.0 * np.cos(1.5 * t)
    x[:, 1], x[:, 4] = 0.7 * t, 0.7
    x[:, 2] = -5.0
    x[:, IYAW], x[:, 11] = 2.8 + 0.8 * t, 0.8
    return x


def _filtered(
    truth: np.ndarray, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A linear Kalman filter (filterpy, constant-velocity halves with ``MODEL``'s noise) over
    every component of ``truth`` measured with white noise: times (n,) ns, means (n, 12) yaw
    wrapped as the twin's estimator emits it, covariances (n, 12, 12); and its filterpy RTS
    result (n, 12) yaw continuous."""
    rng = np.random.default_rng(seed)
    sigma = np.array([0.05] * 3 + [0.1] * 3 + [0.01] * 3 + [0.03] * 3)
    z = truth + sigma * rng.normal(size=truth.shape)
    n = len(truth)
    x, P, smooth = np.zeros((n, 12)), np.zeros((n, 12, 12)), np.zeros((n, 12))
    for half, psd in enumerate((MODEL.accel_psd_m2_s3, MODEL.ang_accel_psd_rad2_s3)):
        rows = slice(6 * half, 6 * half + 6)
        _, F, Q = _translation(np.zeros((1, 6)), np.array([DT_S]), np.asarray(psd))
        kf = KalmanFilter(dim_x=6, dim_z=6)
        kf.F, kf.Q, kf.H = F[0], Q[0], np.eye(6)
        kf.R = np.diag(sigma[rows] ** 2)
        kf.x, kf.P = z[0, rows].copy(), np.diag(sigma[rows] ** 2)
        means, covs = kf.batch_filter(z[:, rows])[:2]
        x[:, rows], P[:, rows, rows] = means.reshape(n, 6), covs
        smooth[:, rows] = rts_smoother(means, covs, [kf.F] * n, [kf.Q] * n)[0].reshape(n, 6)
    x[:, IYAW] = wrap_angle(x[:, IYAW])
    return (np.arange(n) * DT_S * 1e9).astype(np.int64), x, P, smooth


def _rmse(a: np.ndarray, b: np.ndarray, rows: slice) -> float:
    return float(np.sqrt(np.mean((a[:, rows] - b[:, rows]) ** 2)))


def test_smoothing_a_linear_filter_is_filterpys_rts_and_beats_the_filter() -> None:
    truth = _truth(400)
    t, x, P, reference = _filtered(truth)
    # level attitude with only a yaw rate: the Euler kinematics are near the identity, so the
    # rotation half is (almost) the linear filter's model too
    got = rts_smooth(t, x, P, np.zeros(len(t) - 1, dtype=bool), MODEL)
    np.testing.assert_allclose(got[:, 0:6], reference[:, 0:6], atol=1e-7)
    np.testing.assert_allclose(got[:, 6:12], reference[:, 6:12], atol=5e-3)
    unwrapped = x.copy()
    unwrapped[:, IYAW] = np.unwrap(x[:, IYAW])
    # about 0.7 of the filter's error (0.85 for the rates, measured directly and well)
    for rows, most in ((slice(0, 3), 0.85), (slice(3, 6), 0.85), (slice(6, 9), 0.85)):
        assert _rmse(got, truth, rows) < most * _rmse(unwrapped, truth, rows)
    assert _rmse(got, truth, slice(9, 12)) < 0.93 * _rmse(unwrapped, truth, slice(9, 12))


def test_yaw_across_pi_stays_continuous() -> None:
    truth = _truth(400)  # yaw from 2.8 rad past pi to 9.2 rad: wrapped twice in the input
    t, x, P, _ = _filtered(truth, seed=1)
    assert np.abs(np.diff(x[:, IYAW])).max() > 6.0  # the input jumps at +-pi
    got = rts_smooth(t, x, P, np.zeros(len(t) - 1, dtype=bool), MODEL)
    assert np.abs(np.diff(got[:, IYAW])).max() < 0.05
    assert np.abs(got[:, IYAW] - truth[:, IYAW]).max() < 0.05  # same turn as the truth


def test_the_smoother_never_joins_across_a_cut() -> None:
    truth = _truth(300)
    t, x, P, _ = _filtered(truth, seed=2)
    x[150:, 0:3] += 25.0  # a jump of the local frame: reinitialised at 150
    reinit = np.zeros(len(t), dtype=bool)
    reinit[150] = True
    cuts = segment_cuts(t, reinit, max_gap_s=0.2)
    assert np.flatnonzero(cuts).tolist() == [149]
    got = rts_smooth(t, x, P, cuts, MODEL)
    first = rts_smooth(t[:150], x[:150], P[:150], cuts[:149], MODEL)
    second = rts_smooth(t[150:], x[150:], P[150:], cuts[150:], MODEL)
    alone = np.concatenate([first, second])
    turns = got[:, IYAW] - alone[:, IYAW]
    alone[:, IYAW] += turns - wrap_angle(turns)  # each segment unwrapped from its own start
    np.testing.assert_allclose(got, alone, atol=1e-9)
    joined = rts_smooth(t, x, P, np.zeros(len(t) - 1, dtype=bool), MODEL)
    assert np.abs(joined[149, 0:3] - got[149, 0:3]).max() > 0.1  # the cut mattered
    # a gap longer than max_gap_s cuts too; a NaN half is left as it is, the other smoothed
    t_gap = t.copy()
    t_gap[200:] += 500_000_000
    assert np.flatnonzero(segment_cuts(t_gap, np.zeros(len(t), bool), 0.2)).tolist() == [199]
    x_nan = x.copy()
    x_nan[100, 0:6] = np.nan
    out = rts_smooth(t, x_nan, P, cuts, MODEL)
    assert np.isnan(out[100, 0:6]).all() and np.isfinite(out[100, 6:12]).all()
    assert np.isfinite(np.delete(out, 100, axis=0)).all()


def _estimates(t_ns: np.ndarray, x: np.ndarray, P: np.ndarray) -> list[Estimate]:
    return [Estimate(int(ti), xi, Pi) for ti, xi, Pi in zip(t_ns, x, P, strict=True)]


def test_label_series_smooths_each_epoch_alone() -> None:
    truth = _truth(200)
    t, x, P, _ = _filtered(truth, seed=3)
    # epoch 1: the same clock again (a reset), somewhere else
    later = x.copy()
    later[:, 0:3] += 100.0
    rec = Recording()
    rec.estimates = [(0, e) for e in _estimates(t, x, P)]
    rec.estimates += [(1, e) for e in _estimates(t, later, P)]
    series = label_series(rec, "smoothed", max_gap_s=0.2, smoother=MODEL)
    none = np.zeros(len(t) - 1, dtype=bool)
    np.testing.assert_allclose(series[0][1], rts_smooth(t, x, P, none, MODEL), atol=1e-12)
    np.testing.assert_allclose(series[1][1], rts_smooth(t, later, P, none, MODEL), atol=1e-12)
    filtered = label_series(rec, "filtered")
    np.testing.assert_array_equal(filtered[0][0], t)
    assert np.abs(np.diff(filtered[0][1][:, IYAW])).max() < 0.1  # unwrapped as before


def test_the_chunked_backward_pass_is_the_plain_recursion() -> None:
    rng = np.random.default_rng(4)
    for m in (1, 2, 3, 10, 17, 401):
        C = 0.3 * rng.normal(size=(m, 6, 6))
        C[rng.random(m) < 0.2] = 0.0
        d, last = rng.normal(size=(m, 6)), rng.normal(size=6)
        want = np.empty((m + 1, 6))
        want[-1] = last
        for k in range(m - 1, -1, -1):
            want[k] = C[k] @ want[k + 1] + d[k]
        np.testing.assert_allclose(_backward(C, d, last), want, atol=1e-10)


def test_the_rotation_model_is_the_estimators() -> None:
    rng = np.random.default_rng(5)
    xb = np.concatenate([0.3 * rng.normal(size=(4, 3)), rng.normal(size=(4, 3))], axis=1)
    dt = np.full(4, 1e-4)
    _, F, _ = _rotation(xb, dt, np.ones(3), max_step_s=0.02)
    for i in range(4):
        state = np.concatenate([np.zeros(6), xb[i]])
        A = kinematics_jacobian(state)[6:12, 6:12]
        np.testing.assert_allclose(F[i], np.eye(6) + A * dt[i], atol=1e-12)
    # a long step is taken in substeps: it composes as the short ones do
    xp_long, F_long, Q_long = _rotation(xb, np.full(4, 0.1), np.ones(3), max_step_s=0.02)
    x_short, F_short, Q_short = xb.copy(), np.tile(np.eye(6), (4, 1, 1)), np.zeros((4, 6, 6))
    for _ in range(5):
        x_next, Fi, Qi = _rotation(x_short, np.full(4, 0.02), np.ones(3), max_step_s=0.02)
        F_short = Fi @ F_short
        Q_short = Fi @ Q_short @ Fi.transpose(0, 2, 1) + Qi
        x_short = x_next
    np.testing.assert_allclose(xp_long, x_short, atol=1e-12)
    np.testing.assert_allclose(F_long, F_short, atol=1e-12)
    np.testing.assert_allclose(Q_long, Q_short, atol=1e-12)


@pytest.fixture(scope="module")
def recorded():
    flight = fly(make_mission("held", 34, 25.0), sensors="rich", seed=34, vehicle="px4-x500")
    return flight, record_run(FlightSource(flight))


def test_smoothed_windows_keep_the_causal_inputs_and_start_at_them(recorded) -> None:
    flight, recording = recorded
    op, info = load_model(DEFAULT_MODEL)
    filtered = windows_from_recording(recording, op.basis, info.n_samples, 3, labels="filtered")
    smoothed = windows_from_recording(recording, op.basis, info.n_samples, 3, labels="smoothed")
    assert len(filtered) > 50 and filtered.counts == smoothed.counts
    np.testing.assert_array_equal(smoothed.x0, filtered.x0)  # the same causal inputs
    np.testing.assert_array_equal(smoothed.t0_ns, filtered.t0_ns)
    np.testing.assert_array_equal(smoothed.flight, filtered.flight)
    np.testing.assert_array_equal(smoothed.ctrl[:, 0], smoothed.x0)  # starts at the input
    assert not np.allclose(smoothed.ctrl[:, 1:], filtered.ctrl[:, 1:], atol=1e-4)
    # labels near each other: the same flight, and yaw on the same turn as the input
    grid = op.basis.design_matrix(np.linspace(*op.basis.domain, info.n_samples))
    diff = grid @ smoothed.ctrl - grid @ filtered.ctrl
    assert np.abs(diff[..., 0:3]).max() < 0.2 and np.abs(diff[..., IYAW]).max() < 0.2
    # the smoothed labels' speed (frame-free) is nearer the truth's; t0_ns places each window
    offsets = np.round(np.linspace(*op.basis.domain, info.n_samples) * 1e9).astype(np.int64)
    true_speed = np.linalg.norm(
        flight.truth_at(filtered.t0_ns[:, None] + offsets)[..., 3:6], axis=-1
    )
    errors = [
        np.sqrt(np.mean((np.linalg.norm((grid @ w.ctrl)[..., 3:6], axis=-1) - true_speed) ** 2))
        for w in (filtered, smoothed)
    ]
    assert errors[1] < 0.95 * errors[0]
    with pytest.raises(ValueError, match="labels"):
        windows_from_recording(recording, op.basis, info.n_samples, labels="raw")


def test_window_times_survive_subset_and_concat() -> None:
    a = LogWindows(np.zeros((2, 12)), np.zeros((2, 3, 12)), np.zeros(2, int), {}, np.array([5, 7]))
    b = a.subset(np.array([1]))
    assert b.t0_ns is not None and b.t0_ns.tolist() == [7]
    both = LogWindows.concat([a, b])
    assert both.t0_ns is not None and both.t0_ns.tolist() == [5, 7, 7]
    legacy = LogWindows(np.zeros((1, 12)), np.zeros((1, 3, 12)), np.zeros(1, int))
    assert LogWindows.concat([a, legacy]).t0_ns is None
