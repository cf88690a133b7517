"""Forecasts on a tau grid, beside what happened and the two free baselines.

For every forecast and every tau of the grid (0, step, ..., up to its horizon) one row: the
B-spline evaluated at tau (``twin.operator.bspline``), the realised state (the estimates written
to the output, linearly interpolated at t0 + tau as the error tracker does: yaw the short way
round, then wrapped; NaN where they do not bracket it), constant velocity ``p0 + v0 tau`` and
hold ``p0``, where ``x0`` is the forecast's first control point (the estimate it started from,
to the 1e-7 the control points are written with).

Realised values never cross a break of the estimate series: a backward jump of the autopilot
clock (a reboot) or an estimate marked ``reinitialised`` starts a new series, and a forecast is
compared only with the series it was made in (the last estimate before it in the file).
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa

from twin.adapters.export import columns as col
from twin.adapters.export.decode import ForecastArrays
from twin.errors import ConfigError, DataError
from twin.operator.bspline import BSplineBasis
from twin.state import IYAW, STATE_DIM, wrap_angle


def tau_grid(step_s: float, horizon_s: float) -> np.ndarray:
    """0, step, 2 step, ... up to ``horizon_s`` (s), ends included when the step divides it:
    (K,), each value rounded to 1e-12 s so that 25 x 0.1 is 2.5."""
    if not (math.isfinite(step_s) and step_s > 0):
        raise ConfigError(f"the tau step must be a positive number of seconds, got {step_s}")
    n = math.floor(horizon_s / step_s + 1e-9) + 1
    return np.minimum(np.round(np.arange(n) * step_s, 12), horizon_s)


def _groups(fc: ForecastArrays) -> list[np.ndarray]:
    """Forecast indices (n,) grouped by their basis, (degree, knot vector), each in forecast
    order: one group when every forecast has the same (the usual case)."""
    if len(fc) == 0:
        return []
    pairs = np.column_stack([fc.degree, fc.knot_id])
    _, group = np.unique(pairs, axis=0, return_inverse=True)
    group = group.reshape(-1)
    return [np.flatnonzero(group == g) for g in range(int(group.max()) + 1)]


def _basis(fc: ForecastArrays, i: int) -> BSplineBasis:
    """Forecast i's B-spline basis; a ``DataError`` when its knots make none."""
    try:
        return BSplineBasis(fc.knot_vectors[fc.knot_id[i]], int(fc.degree[i]))
    except ConfigError as exc:
        t0 = int(fc.t0_ns[i])
        raise DataError(f"the forecast at t0 = {t0} ns has unusable knots ({exc})") from None


def predicted(fc: ForecastArrays, step_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forecast index (R,), tau s (R,), predicted state (R, 12)): each forecast on the grid up
    to its own horizon, rows in forecast order then tau. Forecasts sharing knots and degree are
    evaluated together, one design matrix for the lot."""
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    counts = np.zeros(len(fc), dtype=np.int64)
    for members in _groups(fc):
        basis = _basis(fc, int(members[0]))
        start, end = basis.domain
        taus = tau_grid(step_s, end - start)
        design = basis.design_matrix(start + taus)  # (K, l)
        rows = fc.ctrl_offsets[members][:, None] + np.arange(basis.n_ctrl)
        parts.append((members, taus, np.matmul(design, fc.control_points[rows])))  # (n, K, 12)
        counts[members] = len(taus)
    row0 = np.cumsum(counts) - counts  # each forecast's first row
    total = int(counts.sum())
    index, tau = np.empty(total, dtype=np.int64), np.empty(total)
    state = np.empty((total, STATE_DIM))
    for members, taus, values in parts:
        at = (row0[members][:, None] + np.arange(len(taus))).ravel()
        index[at] = np.repeat(members, len(taus))
        tau[at] = np.tile(taus, len(members))
        state[at] = values.reshape(-1, STATE_DIM)
    return index, tau, state


def series_ids(t_ns: np.ndarray, reinitialised: np.ndarray) -> np.ndarray:
    """Per estimate (E,) in file order, the number of the series it belongs to: a new one at
    each backward jump of ``t_ns`` and at each ``reinitialised`` estimate."""
    starts = np.zeros(len(t_ns), dtype=bool)
    if len(t_ns):
        starts[1:] = (np.diff(t_ns) < 0) | reinitialised[1:]
    return np.cumsum(starts)


def realised(
    t_ns: np.ndarray, x: np.ndarray, series: np.ndarray, q_ns: np.ndarray, q_series: np.ndarray
) -> np.ndarray:
    """The estimates ``x`` (E, 12) at ``t_ns`` (E,) interpolated at the times ``q_ns`` (R,),
    each within its series ``q_series`` (R,): linear between the samples either side, an exact
    hit the sample itself, yaw the short way round and wrapped; NaN (R, 12) where the series
    does not bracket the time. Of samples at one time in one series the last counts."""
    out = np.full((len(q_ns), STATE_DIM), np.nan)
    if len(t_ns) == 0:
        return out
    last = np.ones(len(t_ns), dtype=bool)  # the last sample of each (series, time)
    last[:-1] = (series[1:] != series[:-1]) | (t_ns[1:] != t_ns[:-1])
    t, x, s = t_ns[last], x[last], series[last]
    n_series = int(s.max()) + 1
    lo = np.full(n_series, np.iinfo(np.int64).max)
    hi = np.full(n_series, np.iinfo(np.int64).min)
    np.minimum.at(lo, s, t)
    np.maximum.at(hi, s, t)
    known = q_series < n_series
    qs = np.where(known, q_series, 0)
    covered = known & (q_ns >= lo[qs]) & (q_ns <= hi[qs])
    # one sorted key over all series: each series' times shifted past the previous ones
    span = np.where(hi >= lo, hi - lo + 1, 0)
    shift = np.concatenate([[0], np.cumsum(span)[:-1]])
    key = t - lo[s] + shift[s]
    q = q_ns[covered] - lo[qs[covered]] + shift[qs[covered]]
    k = np.searchsorted(key, q, side="left")  # the first sample at or after q
    k = np.minimum(k, len(key) - 1)
    hit = key[k] == q
    b = np.where(hit, k, np.maximum(k, 1))
    a = np.where(hit, k, b - 1)  # an exact hit: a = b, weight 0, the sample itself
    w = (q - key[a]) / np.maximum(key[b] - key[a], 1)
    xa, xb = x[a], x[b]
    values = xa + w[:, None] * (xb - xa)
    values[:, IYAW] = wrap_angle(xa[:, IYAW] + w * wrap_angle(xb[:, IYAW] - xa[:, IYAW]))
    out[covered] = values
    return out


def forecast_table(
    fc: ForecastArrays,
    sysid: int | None,
    estimates: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    step_s: float,
) -> pa.Table:
    """The ``forecasts`` table of one vehicle (columns ``columns.FORECAST_COLUMNS``).
    ``estimates``: its written estimates in file order as (t_ns (E,), x (E, 12), reinitialised
    (E,) bool, file position (E,))."""
    index, tau, pred = predicted(fc, step_s)
    t_e, x_e, reinit_e, pos_e = estimates
    series = series_ids(t_e, reinit_e)
    before = np.searchsorted(pos_e, fc.position, side="right") - 1  # the last estimate before
    fc_series = series[np.maximum(before, 0)] if len(series) else np.zeros(len(fc), np.int64)
    t0 = fc.t0_ns[index]
    q_ns = t0 + np.round(tau * 1e9).astype(np.int64)
    real = realised(t_e, x_e, series, q_ns, fc_series[index])
    x0 = fc.first_points()[index]
    hold = x0[:, 0:3]
    cv = hold + tau[:, None] * x0[:, 3:6]
    n = len(index)
    arrays: list[pa.Array] = [
        sysid_column(sysid, n),
        pa.array(index.astype(np.int32)),
        pa.array(fc.log_time_ns[index]),
        pa.array(t0),
        pa.array(t0 / 1e9),
        pa.array(tau),
        pa.array(q_ns / 1e9),
        fc.method.take(pa.array(index)),
        fc.model_id.take(pa.array(index)),
    ]
    arrays += [_floats(fc.setpoint[index, k]) for k in range(4)]
    for block in (pred, real, cv, hold):
        arrays += [_floats(block[:, k]) for k in range(block.shape[1])]
    return pa.table(arrays, names=col.FORECAST_COLUMNS)


def sysid_column(sysid: int | None, n: int) -> pa.Array:
    """``n`` times the vehicle's system id (int32), nulls when it is not known."""
    if sysid is None:
        return pa.nulls(n, pa.int32())
    return pa.array(np.full(n, sysid, dtype=np.int32))


def _floats(values: np.ndarray) -> pa.Array:
    """A float64 column, NaN as null (an empty CSV field; pandas reads NaN)."""
    return pa.array(np.ascontiguousarray(values, dtype=float), from_pandas=True)
