"""Realised forecast errors (docs/architecture.md §7): each forecast against what then happened.

``ErrorTracker.step(state, item)`` takes the stream's records one at a time:

- a ``twin.stream.outputs.Forecast`` is kept pending until its horizon has passed;
- ``twin.stream.outputs.Estimate`` records form the realised estimate series and
  ``twin.messages.TruthState`` records the true one (simulated logs); either is linearly
  interpolated between consecutive samples at ``t0 + tau`` (yaw on the circle);
- ``twin.messages.PositionTarget`` records tell when the setpoint changed (a change of value;
  a repeated message is not a change), to flag forecasts the operator could not foresee. The
  records are samples: a value first reported at ``t`` took effect after the last record of the
  one before, so the change counts from then (a horizon that ends between the two records may
  hold it);
- a ``twin.messages.ClockReset`` drops the pending forecasts and the series (the old clock's
  times cannot be compared with the new one's).

Once the estimate series has gone past ``t0 + max(horizons)`` (a sample later than the first
one at or after it: the latest sample is provisional, another estimate of its time replaces it),
the truth series too when the input has truth (or ``truth_wait_s`` later at the latest), and the
setpoint records have reached it when the input has them (or ``target_wait_s`` later at the
latest), a ``ForecastError`` is emitted: per
horizon and component group, the Euclidean norm of forecast minus realised state, vs the
estimates and vs the truth, and the same for the constant-velocity baseline from the forecast's
x0. The running ``ErrorSummary`` (RMSE per horizon and group) is in the state at all times.

Memory is bounded: series samples older than the oldest pending forecast are pruned, and at
most ``max_pending`` forecasts wait.

The states are immutable values, yet a step costs O(1): a ``Series`` is a window onto
append-only sample lists that its successors share (structural sharing). Appending to the
newest series extends those lists in place, which no existing window can see; appending to an
older one (a branch) copies its window first, so every state keeps the samples it had.
"""

from __future__ import annotations

import bisect
import itertools
import math
from bisect import bisect_left, bisect_right
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from twin.errors import ConfigError
from twin.frames import Setpoint
from twin.messages import ClockReset, PositionTarget, TruthState
from twin.operator.bspline import cox_de_boor
from twin.state import GROUPS, IYAW, STATE_DIM
from twin.state import wrap_float as _wrap
from twin.stream.outputs import ERROR_GROUPS, ERROR_HORIZONS_S, Estimate, Forecast, ForecastError
from twin.stream.setpoints import TargetValue, matches, same_target, target_value

#: Two setpoints are the same value when positions agree within this (m) and yaws within
#: this (rad, modulo 2 pi).
SETPOINT_POS_TOL_M = 1e-6
SETPOINT_YAW_TOL_RAD = 1e-6

#: Summary categories: forecasts without / with a setpoint change (or a stale setpoint).
CATEGORIES: tuple[str, ...] = ("steady", "changed")
#: What the forecasts are compared with.
REFERENCES: tuple[str, ...] = ("estimate", "truth")
#: The predictors summarised: the twin's forecast and the constant-velocity baseline.
PREDICTORS: tuple[str, ...] = ("twin", "cv")

_GROUP_SLICES: tuple[slice, ...] = tuple(GROUPS[g] for g in ERROR_GROUPS)

_TWO_PI = 2.0 * math.pi


def _wrap_array(a: np.ndarray) -> np.ndarray:
    """``wrap_angle`` for a float array, without its checks."""
    return np.pi - np.mod(np.pi - a, _TWO_PI)


def same_setpoint(a: Setpoint, b: Setpoint) -> bool:
    """Whether two setpoints have the same value (position within ``SETPOINT_POS_TOL_M``,
    yaw within ``SETPOINT_YAW_TOL_RAD`` modulo 2 pi, the same velocity)."""
    dp = max(abs(u - v) for u, v in zip(a.pos_ned_m, b.pos_ned_m, strict=True))
    dv = max(abs(u - v) for u, v in zip(a.vel_ned_mps, b.vel_ned_mps, strict=True))
    dyaw = abs(_wrap(float(a.yaw_rad) - float(b.yaw_rad)))
    return dp <= SETPOINT_POS_TOL_M and dv <= SETPOINT_POS_TOL_M and dyaw <= SETPOINT_YAW_TOL_RAD


#: The groups as equal consecutive blocks covering the state, when they are (a reshape then
#: gives every group's components at once); None otherwise.
_GROUP_BLOCK: int | None = (
    STATE_DIM // len(_GROUP_SLICES)
    if [(s.start, s.stop) for s in _GROUP_SLICES]
    == [(i * 3, i * 3 + 3) for i in range(len(_GROUP_SLICES))]
    and 3 * len(_GROUP_SLICES) == STATE_DIM
    else None
)


def group_norms(diff: np.ndarray) -> np.ndarray:
    """Per-group Euclidean norms (..., 4) of state differences (..., 12) (yaw already
    wrapped)."""
    diff = np.asarray(diff, dtype=float)
    if _GROUP_BLOCK is not None:  # the same sums of squares as np.linalg.norm, in one pass
        sq = diff * diff
        return np.sqrt(sq.reshape(*diff.shape[:-1], len(_GROUP_SLICES), _GROUP_BLOCK).sum(-1))
    return np.stack([np.linalg.norm(diff[..., s], axis=-1) for s in _GROUP_SLICES], axis=-1)


def state_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` for states (..., 12), with the yaw difference wrapped to (-pi, pi]."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., IYAW] = _wrap_array(d[..., IYAW])
    return d


# -- the summary -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ErrorSummary:
    """RMSE over forecasts, per horizon and component group (docs/architecture.md §7).

    ``sq`` (2 categories, 2 references, 2 predictors, K horizons, 4 groups): sums of squared
    error norms; ``n`` (2 categories, 2 references): forecasts summed (a forecast without truth
    counts toward the estimate reference only). Axes follow ``CATEGORIES`` ("steady": no
    setpoint change within the horizon, "changed": one, or a stale setpoint), ``REFERENCES``
    ("estimate", "truth"), ``PREDICTORS`` ("twin", "cv") and ``ERROR_GROUPS``. Immutable:
    ``add`` returns a new summary.
    """

    horizons_s: tuple[float, ...] = ERROR_HORIZONS_S
    sq: np.ndarray = field(default=None)  # type: ignore[assignment]
    n: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        shape = (len(CATEGORIES), len(REFERENCES), len(PREDICTORS), len(self.horizons_s))
        shape += (len(ERROR_GROUPS),)
        if self.sq is None:
            object.__setattr__(self, "sq", np.zeros(shape))
        if self.n is None:
            object.__setattr__(self, "n", np.zeros(shape[:2], dtype=np.int64))
        if self.sq.shape != shape or self.n.shape != shape[:2]:
            raise ConfigError(f"summary arrays must be {shape} and {shape[:2]}")
        self.sq.flags.writeable = False
        self.n.flags.writeable = False

    def add(self, err: ForecastError) -> ErrorSummary:
        """The summary with one more forecast error."""
        if tuple(err.horizons_s) != tuple(self.horizons_s):
            raise ConfigError(
                f"an error at horizons {err.horizons_s} cannot join a summary at {self.horizons_s}"
            )
        c = int(err.setpoint_changed or err.setpoint_stale)
        sq, n = self.sq.copy(), self.n.copy()
        sq[c, 0, 0] += err.vs_estimate**2
        sq[c, 0, 1] += err.cv_vs_estimate**2
        n[c, 0] += 1
        if err.vs_truth is not None and err.cv_vs_truth is not None:
            sq[c, 1, 0] += err.vs_truth**2
            sq[c, 1, 1] += err.cv_vs_truth**2
            n[c, 1] += 1
        return ErrorSummary(self.horizons_s, sq, n)

    def extend(self, errors: Iterable[ForecastError]) -> ErrorSummary:
        """The summary with all of ``errors`` added."""
        out = self
        for e in errors:
            out = out.add(e)
        return out

    def merge(self, other: ErrorSummary) -> ErrorSummary:
        """The summary of both summaries' forecasts (e.g. over several flights)."""
        if tuple(other.horizons_s) != tuple(self.horizons_s):
            raise ConfigError(
                f"summaries at horizons {self.horizons_s} and {other.horizons_s} cannot merge"
            )
        return ErrorSummary(self.horizons_s, self.sq + other.sq, self.n + other.n)

    def count(self, category: str = "steady", reference: str = "truth") -> int:
        """Forecasts summarised in a category against a reference."""
        return int(self.n[_index(CATEGORIES, category), _index(REFERENCES, reference)])

    def rmse(
        self, category: str = "steady", reference: str = "truth", predictor: str = "twin"
    ) -> np.ndarray:
        """RMSE (K horizons, 4 groups) in the groups' units (m, m/s, rad, rad/s); NaN when no
        forecast was summarised."""
        c, r = _index(CATEGORIES, category), _index(REFERENCES, reference)
        p = _index(PREDICTORS, predictor)
        n = self.n[c, r]
        if n == 0:
            return np.full(self.sq.shape[-2:], np.nan)
        return np.sqrt(self.sq[c, r, p] / n)

    def value(
        self,
        horizon_s: float,
        group: str = "position",
        category: str = "steady",
        reference: str = "truth",
        predictor: str = "twin",
    ) -> float:
        """One RMSE: at ``horizon_s`` (one of ``horizons_s``) for ``group``."""
        k = _index(self.horizons_s, float(horizon_s))
        return float(self.rmse(category, reference, predictor)[k, _index(ERROR_GROUPS, group)])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``{"horizons_s": [...], "groups": [...], "<category>": {"count": n,
        "count_vs_truth": n, "<predictor>_vs_<reference>": {"<group>": [RMSE per horizon]}}}``
        for categories "steady" / "changed", predictors "twin" / "cv", references "estimate" /
        "truth" (a reference without forecasts is left out; missing values are None)."""
        out: dict[str, Any] = {"horizons_s": list(self.horizons_s), "groups": list(ERROR_GROUPS)}
        for cat in CATEGORIES:
            entry: dict[str, Any] = {
                "count": self.count(cat, "estimate"),
                "count_vs_truth": self.count(cat, "truth"),
            }
            for ref in REFERENCES:
                if self.count(cat, ref) == 0:
                    continue
                for pred in PREDICTORS:
                    r = self.rmse(cat, ref, pred)
                    entry[f"{pred}_vs_{ref}"] = {
                        g: [float(v) if math.isfinite(v) else None for v in r[:, j]]
                        for j, g in enumerate(ERROR_GROUPS)
                    }
            out[cat] = entry
        return out

    def table(self, groups: Sequence[str] = ERROR_GROUPS) -> str:
        """A text table: one row per category, reference and group; twin / CV RMSE per
        horizon."""
        head = "".join(f"  {f'tau={h:g}s twin/cv':>19s}" for h in self.horizons_s)
        lines = [f"{'forecasts':10s} {'vs':8s} {'n':>6s} {'group':9s}{head}"]
        for cat in CATEGORIES:
            for ref in REFERENCES:
                n = self.count(cat, ref)
                if n == 0:
                    continue
                twin, cv = self.rmse(cat, ref, "twin"), self.rmse(cat, ref, "cv")
                for g in groups:
                    j = _index(ERROR_GROUPS, g)
                    cells = "".join(
                        f"  {twin[k, j]:9.3g}/{cv[k, j]:<9.3g}" for k in range(len(self.horizons_s))
                    )
                    lines.append(f"{cat:10s} {ref:8s} {n:6d} {g:9s}{cells}")
        if len(lines) == 1:
            lines.append("(no forecast has completed its horizon yet)")
        return "\n".join(lines)


def _index(options: Sequence[Any], value: Any) -> int:
    try:
        return list(options).index(value)
    except ValueError:
        raise ConfigError(f"{value!r} is not one of {', '.join(str(o) for o in options)}") from None


def summarize(
    errors: Iterable[ForecastError], horizons_s: Sequence[float] = ERROR_HORIZONS_S
) -> ErrorSummary:
    """The RMSE summary of ``errors`` (all at ``horizons_s``)."""
    return ErrorSummary(tuple(float(h) for h in horizons_s)).extend(errors)


# -- the series --------------------------------------------------------------------------------


class Series:
    """A realised state series: times ``t_ns`` (ascending ints) and states ``x`` ((12,) each,
    yaw wrapped); ``seen``: whether any sample ever arrived (survives pruning).

    An immutable value: ``append`` and ``prune`` return new series and never change this one.
    Internally a series is the window ``[lo, hi)`` of two sample lists (times, and states as
    lists of 12 floats) that the series derived from it share; only samples past every window
    are ever added to them, so sharing is invisible (see the module doc).
    """

    __slots__ = ("_hi", "_lo", "_t", "_x", "seen")

    _t: list[int]
    _x: list[Any]
    _lo: int
    _hi: int
    seen: bool

    def __init__(self, t_ns: Sequence[int] = (), x: Sequence[Any] = (), seen: bool = False) -> None:
        if len(t_ns) != len(x):
            raise ConfigError(f"a series needs one state per time, got {len(t_ns)} and {len(x)}")
        self._t = [int(t) for t in t_ns]
        self._x = list(x)
        self._lo, self._hi = 0, len(self._t)
        self.seen = bool(seen)

    def __repr__(self) -> str:
        return f"Series({len(self)} samples, last_ns={self.last_ns}, seen={self.seen})"

    def __len__(self) -> int:
        return self._hi - self._lo

    @property
    def t_ns(self) -> tuple[int, ...]:
        """The sample times (ns), oldest first."""
        return tuple(self._t[self._lo : self._hi])

    @property
    def x(self) -> tuple[np.ndarray, ...]:
        """The states, (12,) each (read-only copies)."""
        out = []
        for v in self._x[self._lo : self._hi]:
            a = np.array(v, dtype=float)
            a.flags.writeable = False
            out.append(a)
        return tuple(out)

    @property
    def last_ns(self) -> int | None:
        """Time of the latest sample, None when empty."""
        return self._t[self._hi - 1] if self._hi > self._lo else None

    def append(self, t_ns: int, x: Any) -> Series | None:
        """With one more sample; None when it is older than the latest (out of order). A sample
        at the latest sample's time replaces it."""
        t, xs, lo, hi = self._t, self._x, self._lo, self._hi
        if hi > lo:
            last = t[hi - 1]
            if t_ns < last:
                return None
            if t_ns == last:  # a replacement: the window is copied, the old one stays as it was
                return _series(t[lo:hi], [*xs[lo : hi - 1], x], 0, hi - lo, True)
        if hi != len(t) or (lo > 64 and lo > hi - lo):
            # a branch off an older series (its successor owns the tail), or mostly dead samples
            t, xs, lo, hi = t[lo:hi], xs[lo:hi], 0, hi - lo
        t.append(t_ns)
        xs.append(x)
        return _series(t, xs, lo, hi + 1, True)

    def prune(self, keep_from_ns: int) -> Series:
        """Drop samples before the last one at or before ``keep_from_ns`` (that one still
        brackets later times)."""
        k = bisect_right(self._t, keep_from_ns, self._lo, self._hi) - 1
        if k <= self._lo:
            return self
        return _series(self._t, self._x, k, self._hi, self.seen)

    def settled(self, t_ns: int) -> bool:
        """Whether the samples that bracket ``t_ns`` are final: a sample is later than the
        first one at or after ``t_ns`` (the latest sample may still be replaced)."""
        t, lo, hi = self._t, self._lo, self._hi
        return hi - lo >= 2 and t[hi - 2] >= t_ns

    def covers(self, t_first_ns: int, t_last_ns: int) -> bool:
        """Whether samples bracket every time in [t_first_ns, t_last_ns]."""
        t, lo, hi = self._t, self._lo, self._hi
        return hi > lo and t[lo] <= t_first_ns and t[hi - 1] >= t_last_ns

    def at(self, t_ns: Sequence[int]) -> np.ndarray:
        """States (K, 12) at times t_ns (K,) inside the series, linearly interpolated between
        the samples either side; yaw the short way round the circle, then wrapped."""
        return np.array(self._rows_at(t_ns), dtype=float).reshape(len(t_ns), STATE_DIM)

    def _rows_at(self, t_ns: Sequence[int]) -> list[list[float]]:
        """``at`` as lists of floats."""
        t, xs, lo, hi = self._t, self._x, self._lo, self._hi
        if len(t_ns) and not self.covers(min(t_ns), max(t_ns)):
            raise ValueError(f"times outside the series (it spans {self.t_ns[:1]}..{self.last_ns})")
        rows = []
        for ti in t_ns:  # plain floats: a handful of samples, cheaper than numpy's overhead
            k = bisect_left(t, ti, lo, hi)
            b = xs[k]
            if t[k] == ti:
                row = [float(v) for v in b]
            else:
                ta, a = t[k - 1], xs[k - 1]
                w = (ti - ta) / (t[k] - ta)
                row = [p + w * (q - p) for p, q in zip(a, b, strict=True)]
                row[IYAW] = a[IYAW] + w * _wrap(b[IYAW] - a[IYAW])
            row[IYAW] = _wrap(row[IYAW])
            rows.append(row)
        return rows


def _series(t: list[int], x: list[Any], lo: int, hi: int, seen: bool) -> Series:
    """A series over ``[lo, hi)`` of these lists (no copy, no checks)."""
    s = object.__new__(Series)
    s._t, s._x, s._lo, s._hi, s.seen = t, x, lo, hi, seen
    return s


_STATE_SHAPE = (STATE_DIM,)


#: A setpoint entry: (t_ns first reported, value, a change of the value before, t_ns of its
#: latest record).
TargetEntry = tuple[int, TargetValue, bool, int]


def _prune_targets(targets: tuple[TargetEntry, ...], keep_from_ns: int) -> tuple[TargetEntry, ...]:
    """The setpoint values from the last one at or before ``keep_from_ns`` on (the same tuple
    when nothing goes)."""
    if len(targets) < 2 or targets[1][0] > keep_from_ns:  # the usual case: nothing to drop
        return targets
    k = bisect.bisect_right(targets, keep_from_ns, key=lambda q: q[0]) - 1
    return targets[k:] if k > 0 else targets


# -- the tracker -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TrackerStats:
    """Counts: ``forecasts`` received, ``evaluated`` (errors emitted), ``incomplete`` (the
    stream ended before their horizon passed), ``dropped_reset`` (pending at a clock reset),
    ``dropped_reinit`` (pending when the estimator restarted from a measurement),
    ``dropped_overflow`` (too many pending), ``uncovered`` (the estimate series did not reach
    back to their first horizon, e.g. a forecast older than the series), ``nonfinite``
    (estimate or truth samples with NaN/inf, skipped), ``out_of_order`` (samples older than the
    series' latest, skipped), ``clock_resets``, ``setpoint_changes`` (value changes seen)."""

    forecasts: int = 0
    evaluated: int = 0
    incomplete: int = 0
    dropped_reset: int = 0
    dropped_reinit: int = 0
    dropped_overflow: int = 0
    uncovered: int = 0
    nonfinite: int = 0
    out_of_order: int = 0
    clock_resets: int = 0
    setpoint_changes: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True, slots=True)
class ErrorTrackerState:
    """The tracker's whole state (immutable; ``step`` returns a new one).

    ``pending``: forecasts waiting for their horizon, by ``t0_ns``; ``estimates`` / ``truth``:
    the realised series (pruned); ``targets``: ``TargetEntry`` ``(t_ns, TargetValue, change,
    last_ns)`` setpoint values in time order, a new entry only where the value changed (or a
    moving reference went on), ``last_ns`` its latest record (pruned like the series);
    ``summary``: the running RMSE summary of every error emitted; ``stats``: counts.
    """

    pending: tuple[Forecast, ...] = ()
    estimates: Series = field(default_factory=Series)
    truth: Series = field(default_factory=Series)
    targets: tuple[TargetEntry, ...] = ()
    summary: ErrorSummary = field(default_factory=ErrorSummary)
    stats: TrackerStats = field(default_factory=TrackerStats)


TrackerItem = Forecast | Estimate | TruthState | PositionTarget | ClockReset


class ErrorTracker:
    """Measures each forecast against the realised estimates and truth (see the module doc).

    ``horizons_s``: the horizons tau (s, ascending, > 0, within every forecast's horizon);
    ``truth_wait_s``: how long past a forecast's last horizon (in estimate time) to wait for the
    truth series before evaluating without it; ``target_wait_s``: the same for the setpoint
    records (a slower stream than the estimates; without any, none is waited for);
    ``max_pending``: forecasts kept waiting at most (the oldest beyond are dropped and counted).
    """

    def __init__(
        self,
        horizons_s: Sequence[float] = ERROR_HORIZONS_S,
        truth_wait_s: float = 1.0,
        max_pending: int = 1000,
        target_wait_s: float = 1.0,
    ) -> None:
        h = tuple(float(v) for v in horizons_s)
        if not h or any(not (math.isfinite(v) and v > 0) for v in h):
            raise ConfigError(f"error horizons must be positive numbers of seconds, got {h}")
        if any(b <= a for a, b in itertools.pairwise(h)):
            raise ConfigError(f"error horizons must be strictly increasing, got {h}")
        if not (math.isfinite(truth_wait_s) and truth_wait_s >= 0):
            raise ConfigError(f"truth_wait_s must be >= 0, got {truth_wait_s}")
        if not (math.isfinite(target_wait_s) and target_wait_s >= 0):
            raise ConfigError(f"target_wait_s must be >= 0, got {target_wait_s}")
        if int(max_pending) != max_pending or max_pending < 1:
            raise ConfigError(f"max_pending must be a positive integer, got {max_pending}")
        self.horizons_s = h
        self._tau_ns = tuple(round(v * 1e9) for v in h)
        self._tau_last_ns = self._tau_ns[-1]
        self._truth_wait_ns = round(truth_wait_s * 1e9)
        self._target_wait_ns = round(target_wait_s * 1e9)
        self.max_pending = int(max_pending)
        self._tau = np.array(h)
        self._designs: dict[tuple[bytes, int], np.ndarray] = {}

    def init(self) -> ErrorTrackerState:
        """The state before any record."""
        return ErrorTrackerState(summary=ErrorSummary(self.horizons_s))

    def design(self, forecast: Forecast) -> np.ndarray:
        """The design matrix (K horizons, l) of a forecast's basis at the fixed horizons,
        computed once per knot vector."""
        knots = np.asarray(forecast.knots, dtype=float)
        key = (knots.tobytes(), int(forecast.degree))
        b = self._designs.get(key)
        if b is None:
            if self.horizons_s[-1] > forecast.horizon_s + 1e-12 or knots[0] != 0.0:
                raise ConfigError(
                    f"error horizons up to {self.horizons_s[-1]} s need forecasts over [0, "
                    f">= {self.horizons_s[-1]}] s, got one over [{knots[0]}, "
                    f"{forecast.horizon_s}] s"
                )
            b = cox_de_boor(knots, int(forecast.degree), self._tau)
            b.flags.writeable = False
            self._designs[key] = b
        return b

    # -- stepping ---------------------------------------------------------------------------

    def step(
        self, state: ErrorTrackerState, item: TrackerItem | object
    ) -> tuple[ErrorTrackerState, list[ForecastError]]:
        """Take one record; return the new state and the errors of forecasts completed by it.

        Records of other types are ignored.
        """
        kind = type(item)  # the common records by exact type first: this runs per sample
        if kind is Estimate or (kind is not TruthState and isinstance(item, Estimate)):
            if item.reinitialised:  # type: ignore[union-attr]
                state = self._restart_estimates(state)
            return self._sample(state, True, item.t_ns, item.x)  # type: ignore[union-attr]
        if kind is TruthState or isinstance(item, TruthState):
            return self._sample(state, False, item.t_ns, item.x)  # type: ignore[union-attr]
        if isinstance(item, Forecast):
            return self._forecast(state, item), []
        if isinstance(item, PositionTarget):  # it may be what a pending forecast waited for
            state = self._target(state, item)
            return self._drain(state) if state.pending else (state, [])
        if isinstance(item, ClockReset):
            stats = replace(
                state.stats,
                clock_resets=state.stats.clock_resets + 1,
                dropped_reset=state.stats.dropped_reset + len(state.pending),
            )
            return ErrorTrackerState(
                estimates=Series(seen=state.estimates.seen),
                truth=Series(seen=state.truth.seen),
                summary=state.summary,
                stats=stats,
            ), []
        return state, []

    def _restart_estimates(self, state: ErrorTrackerState) -> ErrorTrackerState:
        """The estimator restarted from a measurement (its estimates jump): the forecasts
        pending across the jump cannot be scored against estimates (or truth) fairly; they are
        dropped and counted ``dropped_reinit``, and the estimate series starts again."""
        stats = replace(state.stats, dropped_reinit=state.stats.dropped_reinit + len(state.pending))
        return ErrorTrackerState(
            estimates=Series(seen=state.estimates.seen),
            truth=state.truth,
            targets=state.targets,
            summary=state.summary,
            stats=stats,
        )

    def finish(self, state: ErrorTrackerState) -> tuple[ErrorTrackerState, list[ForecastError]]:
        """End of stream: emit the forecasts whose horizon the estimates completed (those still
        waiting for truth; vs truth where it covers them) and count the others ``incomplete``.

        Returns the final state (nothing pending; its summary includes these errors) and the
        errors.
        """
        out: list[ForecastError] = []
        summary, stats = state.summary, state.stats
        last = state.estimates.last_ns
        uncovered = evaluated = incomplete = 0
        for f in state.pending:
            if last is not None and last >= f.t0_ns + self._tau_last_ns:
                err = self._evaluate(state, f)
                if err is None:
                    uncovered += 1
                    continue
                out.append(err)
                summary = summary.add(err)
                evaluated += 1
            else:
                incomplete += 1
        stats = replace(
            stats,
            uncovered=stats.uncovered + uncovered,
            evaluated=stats.evaluated + evaluated,
            incomplete=stats.incomplete + incomplete,
        )
        return replace(state, pending=(), summary=summary, stats=stats), out

    def summary(self, state: ErrorTrackerState) -> dict[str, Any]:
        """The running RMSE summary, JSON-ready (``ErrorSummary.as_dict``)."""
        return state.summary.as_dict()

    def counts(self, state: ErrorTrackerState) -> dict[str, int]:
        """The counts (``TrackerStats``) plus ``pending``: forecasts waiting now."""
        return {**state.stats.as_dict(), "pending": len(state.pending)}

    # -- records ----------------------------------------------------------------------------

    def _forecast(self, state: ErrorTrackerState, f: Forecast) -> ErrorTrackerState:
        self.design(f)  # validate the basis once, before the forecast waits
        pending = state.pending
        if not pending or pending[-1].t0_ns <= f.t0_ns:  # the usual case: in time order
            pending = (*pending, f)
        else:
            as_list = list(pending)
            bisect.insort(as_list, f, key=lambda p: p.t0_ns)
            pending = tuple(as_list)
        stats = replace(state.stats, forecasts=state.stats.forecasts + 1)
        extra = len(pending) - self.max_pending
        if extra > 0:
            pending = pending[extra:]
            stats = replace(stats, dropped_overflow=stats.dropped_overflow + extra)
        return self._prune(replace(state, pending=pending, stats=stats))

    def _target(self, state: ErrorTrackerState, msg: PositionTarget) -> ErrorTrackerState:
        sp = target_value(msg)
        if sp is None:
            return state
        t = int(msg.t_ns)
        targets = state.targets
        k = bisect.bisect_right(targets, t, key=lambda q: q[0])
        entry = targets[k - 1] if k else None
        before = entry[1] if entry is not None else None
        moving = sp.moving or (before is not None and before.moving)
        if entry is not None and before is not None and same_target(before, sp):
            if not moving:  # a repeated value: it still held at t
                if t <= entry[3]:
                    return state
                targets = (*targets[: k - 1], (entry[0], before, entry[2], t), *targets[k:])
                return replace(state, targets=targets)
            # the next sample of the same moving reference: kept (it is what later samples
            # continue), not a change
            targets = (*targets[:k], (t, sp, False, t), *targets[k:])
            return replace(state, targets=targets)
        changes = state.stats.setpoint_changes + (before is not None)
        after, last = targets[k:], t
        if after and same_target(sp, after[0][1]):
            # an out-of-order message moves the next change earlier
            if moving:
                after = ((after[0][0], after[0][1], False, after[0][3]), *after[1:])
            else:
                after, last = after[1:], max(t, after[0][3])
        targets = (*targets[:k], (t, sp, before is not None, last), *after)
        return replace(state, targets=targets, stats=replace(state.stats, setpoint_changes=changes))

    def _sample(
        self, state: ErrorTrackerState, estimate: bool, t_ns: int, x: Any
    ) -> tuple[ErrorTrackerState, list[ForecastError]]:
        """One estimate (``estimate``) or truth sample. The hot path: plain floats, one new
        state, no copies of the series."""
        if type(x) is np.ndarray and x.shape == _STATE_SHAPE:
            values = x.tolist()
        else:
            arr = np.array(x, dtype=float)
            if arr.shape != _STATE_SHAPE:
                raise ConfigError(f"a state sample must be ({STATE_DIM},), got {arr.shape}")
            values = arr.tolist()
        if type(values[0]) is not float:  # an integer or boolean array
            values = [float(v) for v in values]
        if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
            stats = replace(state.stats, nonfinite=state.stats.nonfinite + 1)
            return replace(state, stats=stats), []
        values[IYAW] = _wrap(values[IYAW])
        t_ns = int(t_ns)
        est, truth = state.estimates, state.truth
        if estimate:
            est = est.append(t_ns, values)  # type: ignore[assignment]
            grown = est
        else:
            truth = truth.append(t_ns, values)  # type: ignore[assignment]
            grown = truth
        if grown is None:
            stats = replace(state.stats, out_of_order=state.stats.out_of_order + 1)
            return replace(state, stats=stats), []
        pending = state.pending
        if pending and self._ready_for(pending[0], est, truth, state.targets):
            return self._drain(
                ErrorTrackerState(pending, est, truth, state.targets, state.summary, state.stats)
            )
        return self._pruned(pending, est, truth, state.targets, state.summary, state.stats), []

    # -- evaluation -------------------------------------------------------------------------

    def _ready_for(
        self, f: Forecast, estimates: Series, truth: Series, targets: tuple[TargetEntry, ...]
    ) -> bool:
        """Whether ``f`` can be evaluated now: the estimates are final past its last horizon,
        the truth too (or ``truth_wait_s`` has passed), and the setpoint records have reached
        it (or ``target_wait_s`` has passed): a change they report later may lie within."""
        end = f.t0_ns + self._tau_last_ns
        last = estimates.last_ns
        if last is None or not estimates.settled(end):
            return False
        if truth.seen and not truth.settled(end) and last < end + self._truth_wait_ns:
            return False
        return not targets or targets[-1][3] >= end or last >= end + self._target_wait_ns

    def _ready(self, state: ErrorTrackerState, f: Forecast) -> bool:
        return self._ready_for(f, state.estimates, state.truth, state.targets)

    def _drain(self, state: ErrorTrackerState) -> tuple[ErrorTrackerState, list[ForecastError]]:
        if not state.pending or not self._ready(state, state.pending[0]):
            return self._prune(state), []
        out: list[ForecastError] = []
        pending = list(state.pending)
        summary = state.summary
        uncovered = evaluated = 0
        while pending and self._ready(state, pending[0]):
            f = pending.pop(0)
            err = self._evaluate(state, f)
            if err is None:
                uncovered += 1
                continue
            out.append(err)
            summary = summary.add(err)
            evaluated += 1
        stats = replace(
            state.stats,
            uncovered=state.stats.uncovered + uncovered,
            evaluated=state.stats.evaluated + evaluated,
        )
        return self._pruned(
            tuple(pending), state.estimates, state.truth, state.targets, summary, stats
        ), out

    def _prune(self, state: ErrorTrackerState) -> ErrorTrackerState:
        """Keep only what the pending forecasts (or, with none, the next one, which starts at
        the latest estimate) can need: samples from the last one at or before that time."""
        new = self._pruned(
            state.pending, state.estimates, state.truth, state.targets, state.summary, state.stats
        )
        if (
            new.estimates is state.estimates
            and new.truth is state.truth
            and new.targets is state.targets
        ):
            return state
        return new

    @staticmethod
    def _pruned(
        pending: tuple[Forecast, ...],
        estimates: Series,
        truth: Series,
        targets: tuple[TargetEntry, ...],
        summary: ErrorSummary,
        stats: TrackerStats,
    ) -> ErrorTrackerState:
        """The state of these parts, pruned as ``_prune`` says."""
        if pending:
            keep = pending[0].t0_ns
        else:
            keep = estimates.last_ns
            if keep is None:
                keep = truth.last_ns
        if keep is not None:
            estimates, truth = estimates.prune(keep), truth.prune(keep)
            targets = _prune_targets(targets, keep)
        return ErrorTrackerState(pending, estimates, truth, targets, summary, stats)

    def _setpoint_flags(self, state: ErrorTrackerState, f: Forecast) -> tuple[bool, bool]:
        """(changed: the value changed within (t0, t0 + horizon], or may have: a change first
        reported later took effect after the last record of the value before, which came
        before t0 + horizon; stale: the value in effect at t0, or when none was known then the
        first one within the horizon, is not the forecast's setpoint)."""
        targets = state.targets
        if not targets:
            return False, False
        end = f.t0_ns + round(f.horizon_s * 1e9)
        k = bisect.bisect_right(targets, f.t0_ns, key=lambda q: q[0])
        j = bisect.bisect_right(targets, end, key=lambda q: q[0])
        # entries flagged True mark a change of the reference; one before t0 is the value then.
        # A change reported after the end counts when the value before was last seen before it
        # (those times only grow along the entries).
        changed = any(targets[i][2] for i in range(k, j))
        i = max(j, 1)
        while not changed and i < len(targets) and targets[i - 1][3] < end:
            changed = targets[i][2]
            i += 1
        if k > 0:  # the value in effect at t0
            stale = not matches(targets[k - 1][1], f.setpoint, f.t0_ns)
        else:  # none known at t0: the forecaster guessed; the first value known says if wrongly
            stale = j > 0 and not matches(targets[0][1], f.setpoint, f.t0_ns)
        return changed, stale

    def _evaluate(self, state: ErrorTrackerState, f: Forecast) -> ForecastError | None:
        times = [f.t0_ns + tau for tau in self._tau_ns]
        if not state.estimates.covers(times[0], times[-1]):
            return None
        k = len(times)
        predicted = np.empty((2, k, STATE_DIM))  # the forecast and the constant-velocity one
        predicted[0] = self.design(f) @ np.asarray(f.control_points, dtype=float)
        x0 = np.asarray(f.x0, dtype=float)
        predicted[1] = x0
        predicted[1, :, 0:3] += self._tau[:, None] * x0[3:6]
        # (reference, predictor, K, 12) differences, normed in one pass
        with_truth = state.truth.covers(times[0], times[-1])
        rows = state.estimates._rows_at(times)
        if with_truth:
            rows += state.truth._rows_at(times)
        refs = np.array(rows, dtype=float).reshape(-1, 1, k, STATE_DIM)
        norms = group_norms(state_difference(predicted, refs))
        vs_est, cv_est = norms[0]
        vs_truth, cv_truth = norms[1] if with_truth else (None, None)
        changed, stale = self._setpoint_flags(state, f)
        return ForecastError(
            t0_ns=int(f.t0_ns),
            horizons_s=self.horizons_s,
            vs_estimate=vs_est,
            cv_vs_estimate=cv_est,
            vs_truth=vs_truth,
            cv_vs_truth=cv_truth,
            setpoint_changed=changed,
            setpoint_stale=stale,
        )


def last_horizon_position(
    summary: dict[str, Any], subset: str = "steady"
) -> tuple[str, float, float] | None:
    """From an error summary (``ErrorSummary.as_dict()``): (reference, twin RMSE m, constant
    velocity RMSE m) of the position at the last horizon for ``subset`` (``steady`` /
    ``changed``), against the truth where there is one, else the estimates; None without."""
    block = (summary or {}).get(subset) or {}
    reference = "truth" if block.get("twin_vs_truth") else "estimate"
    try:
        twin = block[f"twin_vs_{reference}"]["position"][-1]
        cv = block[f"cv_vs_{reference}"]["position"][-1]
    except (KeyError, IndexError, TypeError):
        return None
    if not (isinstance(twin, float) and isinstance(cv, float)):
        return None
    return reference, twin, cv


__all__ = [
    "CATEGORIES",
    "PREDICTORS",
    "REFERENCES",
    "ErrorSummary",
    "ErrorTracker",
    "ErrorTrackerState",
    "Series",
    "TrackerStats",
    "group_norms",
    "last_horizon_position",
    "same_setpoint",
    "state_difference",
    "summarize",
]
