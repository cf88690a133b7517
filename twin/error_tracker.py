"""Realised forecast errors (DESIGN section 7): each forecast against what then happened.

``ErrorTracker.step(state, item)`` takes the stream's records one at a time:

- a ``twin.outputs.Forecast`` is kept pending until its horizon has passed;
- ``twin.outputs.Estimate`` records form the realised estimate series and
  ``twin.messages.TruthState`` records the true one (simulated logs); either is linearly
  interpolated between consecutive samples at ``t0 + tau`` (yaw on the circle);
- ``twin.messages.PositionTarget`` records tell when the setpoint changed (a change of value;
  a repeated message is not a change), to flag forecasts the operator could not foresee;
- a ``twin.messages.ClockReset`` drops the pending forecasts and the series (the old clock's
  times cannot be compared with the new one's).

Once the estimate series has reached ``t0 + max(horizons)`` (and the truth series too, when the
input has truth, or ``truth_wait_s`` later at the latest) a ``ForecastError`` is emitted: per
horizon and component group, the Euclidean norm of forecast minus realised state, vs the
estimates and vs the truth, and the same for the constant-velocity baseline from the forecast's
x0. The running ``ErrorSummary`` (RMSE per horizon and group) is in the state at all times.

Memory is bounded: series samples older than the oldest pending forecast are pruned, and at
most ``max_pending`` forecasts wait.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from twin.bspline import cox_de_boor
from twin.errors import ConfigError
from twin.frames import Setpoint
from twin.messages import ClockReset, PositionTarget, TruthState
from twin.outputs import ERROR_GROUPS, ERROR_HORIZONS_S, Estimate, Forecast, ForecastError
from twin.state import GROUPS, IYAW, STATE_DIM, wrap_angle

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


def _setpoint_of(msg: PositionTarget) -> Setpoint | None:
    """The target's setpoint, or None when a value is missing or not finite."""
    try:
        p = msg.pos_ned_m
        return Setpoint((float(p[0]), float(p[1]), float(p[2])), float(msg.yaw_rad))
    except (ValueError, TypeError, IndexError):
        return None


def same_setpoint(a: Setpoint, b: Setpoint) -> bool:
    """Whether two setpoints have the same value (position within ``SETPOINT_POS_TOL_M``,
    yaw within ``SETPOINT_YAW_TOL_RAD`` modulo 2 pi)."""
    dp = max(abs(u - v) for u, v in zip(a.pos_ned_m, b.pos_ned_m, strict=True))
    dyaw = abs(float(wrap_angle(a.yaw_rad - b.yaw_rad)))
    return dp <= SETPOINT_POS_TOL_M and dyaw <= SETPOINT_YAW_TOL_RAD


def group_norms(diff: np.ndarray) -> np.ndarray:
    """Per-group Euclidean norms (K, 4) of state differences (K, 12) (yaw already wrapped)."""
    return np.stack([np.linalg.norm(diff[:, s], axis=1) for s in _GROUP_SLICES], axis=1)


def state_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` for states (..., 12), with the yaw difference wrapped to (-pi, pi]."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., IYAW] = wrap_angle(d[..., IYAW])
    return d


# -- the summary -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ErrorSummary:
    """RMSE over forecasts, per horizon and component group (DESIGN section 7).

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


@dataclass(frozen=True, slots=True)
class Series:
    """A realised state series: times ``t_ns`` (ascending ints) and states ``x`` ((12,) each,
    yaw wrapped); ``seen``: whether any sample ever arrived (survives pruning)."""

    t_ns: tuple[int, ...] = ()
    x: tuple[np.ndarray, ...] = ()
    seen: bool = False

    @property
    def last_ns(self) -> int | None:
        """Time of the latest sample, None when empty."""
        return self.t_ns[-1] if self.t_ns else None

    def append(self, t_ns: int, x: np.ndarray) -> Series | None:
        """With one more sample; None when it is older than the latest (out of order). A sample
        at the latest sample's time replaces it."""
        if self.t_ns and t_ns < self.t_ns[-1]:
            return None
        if self.t_ns and t_ns == self.t_ns[-1]:
            return Series(self.t_ns, (*self.x[:-1], x), True)
        return Series((*self.t_ns, t_ns), (*self.x, x), True)

    def prune(self, keep_from_ns: int) -> Series:
        """Drop samples before the last one at or before ``keep_from_ns`` (that one still
        brackets later times)."""
        k = bisect.bisect_right(self.t_ns, keep_from_ns) - 1
        if k <= 0:
            return self
        return Series(self.t_ns[k:], self.x[k:], self.seen)

    def covers(self, t_first_ns: int, t_last_ns: int) -> bool:
        """Whether samples bracket every time in [t_first_ns, t_last_ns]."""
        return bool(self.t_ns) and self.t_ns[0] <= t_first_ns and self.t_ns[-1] >= t_last_ns

    def at(self, t_ns: Sequence[int]) -> np.ndarray:
        """States (K, 12) at times t_ns (K,) inside the series, linearly interpolated between
        the samples either side; yaw the short way round the circle, then wrapped."""
        out = np.empty((len(t_ns), STATE_DIM))
        for i, t in enumerate(t_ns):
            k = bisect.bisect_left(self.t_ns, t)
            if self.t_ns[k] == t:
                out[i] = self.x[k]
                continue
            ta, tb = self.t_ns[k - 1], self.t_ns[k]
            a, b = self.x[k - 1], self.x[k]
            w = (t - ta) / (tb - ta)
            out[i] = a + w * (b - a)
            out[i, IYAW] = a[IYAW] + w * float(wrap_angle(b[IYAW] - a[IYAW]))
        out[:, IYAW] = wrap_angle(out[:, IYAW])
        return out


# -- the tracker -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TrackerStats:
    """Counts: ``forecasts`` received, ``evaluated`` (errors emitted), ``incomplete`` (the
    stream ended before their horizon passed), ``dropped_reset`` (pending at a clock reset),
    ``dropped_overflow`` (too many pending), ``uncovered`` (the estimate series did not reach
    back to their first horizon, e.g. a forecast older than the series), ``nonfinite``
    (estimate or truth samples with NaN/inf, skipped), ``out_of_order`` (samples older than the
    series' latest, skipped), ``clock_resets``, ``setpoint_changes`` (value changes seen)."""

    forecasts: int = 0
    evaluated: int = 0
    incomplete: int = 0
    dropped_reset: int = 0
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
    the realised series (pruned); ``targets``: ``(t_ns, Setpoint)`` setpoint values in time
    order, a new entry only where the value changed (pruned like the series); ``summary``:
    the running RMSE summary of every error emitted; ``stats``: counts.
    """

    pending: tuple[Forecast, ...] = ()
    estimates: Series = field(default_factory=Series)
    truth: Series = field(default_factory=Series)
    targets: tuple[tuple[int, Setpoint], ...] = ()
    summary: ErrorSummary = field(default_factory=ErrorSummary)
    stats: TrackerStats = field(default_factory=TrackerStats)


TrackerItem = Forecast | Estimate | TruthState | PositionTarget | ClockReset


class ErrorTracker:
    """Measures each forecast against the realised estimates and truth (see the module doc).

    ``horizons_s``: the horizons tau (s, ascending, > 0, within every forecast's horizon);
    ``truth_wait_s``: how long past a forecast's last horizon (in estimate time) to wait for the
    truth series before evaluating without it; ``max_pending``: forecasts kept waiting at most
    (the oldest beyond are dropped and counted).
    """

    def __init__(
        self,
        horizons_s: Sequence[float] = ERROR_HORIZONS_S,
        truth_wait_s: float = 1.0,
        max_pending: int = 1000,
    ) -> None:
        h = tuple(float(v) for v in horizons_s)
        if not h or any(not (math.isfinite(v) and v > 0) for v in h):
            raise ConfigError(f"error horizons must be positive numbers of seconds, got {h}")
        if any(b <= a for a, b in itertools.pairwise(h)):
            raise ConfigError(f"error horizons must be strictly increasing, got {h}")
        if not (math.isfinite(truth_wait_s) and truth_wait_s >= 0):
            raise ConfigError(f"truth_wait_s must be >= 0, got {truth_wait_s}")
        if int(max_pending) != max_pending or max_pending < 1:
            raise ConfigError(f"max_pending must be a positive integer, got {max_pending}")
        self.horizons_s = h
        self._tau_ns = tuple(round(v * 1e9) for v in h)
        self._truth_wait_ns = round(truth_wait_s * 1e9)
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
        if isinstance(item, Forecast):
            return self._forecast(state, item), []
        if isinstance(item, Estimate):
            return self._sample(state, "estimates", int(item.t_ns), item.x)
        if isinstance(item, TruthState):
            return self._sample(state, "truth", int(item.t_ns), item.x)
        if isinstance(item, PositionTarget):
            return self._target(state, item), []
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

    def finish(self, state: ErrorTrackerState) -> tuple[ErrorTrackerState, list[ForecastError]]:
        """End of stream: emit the forecasts whose horizon the estimates completed (those still
        waiting for truth; vs truth where it covers them) and count the others ``incomplete``.

        Returns the final state (nothing pending; its summary includes these errors) and the
        errors.
        """
        out: list[ForecastError] = []
        summary, stats = state.summary, state.stats
        last = state.estimates.last_ns
        for f in state.pending:
            if last is not None and last >= f.t0_ns + self._tau_ns[-1]:
                err = self._evaluate(state, f)
                if err is None:
                    stats = replace(stats, uncovered=stats.uncovered + 1)
                    continue
                out.append(err)
                summary = summary.add(err)
                stats = replace(stats, evaluated=stats.evaluated + 1)
            else:
                stats = replace(stats, incomplete=stats.incomplete + 1)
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
        pending = list(state.pending)
        bisect.insort(pending, f, key=lambda p: p.t0_ns)
        stats = replace(state.stats, forecasts=state.stats.forecasts + 1)
        extra = len(pending) - self.max_pending
        if extra > 0:
            pending = pending[extra:]
            stats = replace(stats, dropped_overflow=stats.dropped_overflow + extra)
        return self._prune(replace(state, pending=tuple(pending), stats=stats))

    def _target(self, state: ErrorTrackerState, msg: PositionTarget) -> ErrorTrackerState:
        sp = _setpoint_of(msg)
        if sp is None:
            return state
        t = int(msg.t_ns)
        targets = state.targets
        k = bisect.bisect_right(targets, t, key=lambda q: q[0])
        before = targets[k - 1][1] if k else None
        if before is not None and same_setpoint(before, sp):
            return state  # a repeated value
        changes = state.stats.setpoint_changes + (before is not None)
        after = targets[k:]
        if after and same_setpoint(after[0][1], sp):
            after = after[1:]  # an out-of-order message moves the next change earlier
        targets = (*targets[:k], (t, sp), *after)
        return replace(state, targets=targets, stats=replace(state.stats, setpoint_changes=changes))

    def _sample(
        self, state: ErrorTrackerState, which: str, t_ns: int, x: Any
    ) -> tuple[ErrorTrackerState, list[ForecastError]]:
        x = np.array(x, dtype=float)
        if x.shape != (STATE_DIM,):
            raise ConfigError(f"a state sample must be ({STATE_DIM},), got {x.shape}")
        if not np.isfinite(x).all():
            return replace(
                state, stats=replace(state.stats, nonfinite=state.stats.nonfinite + 1)
            ), []
        x[IYAW] = wrap_angle(x[IYAW])
        x.flags.writeable = False
        series = getattr(state, which).append(t_ns, x)
        if series is None:
            stats = replace(state.stats, out_of_order=state.stats.out_of_order + 1)
            return replace(state, stats=stats), []
        state = replace(state, **{which: series})
        return self._drain(state)

    # -- evaluation -------------------------------------------------------------------------

    def _ready(self, state: ErrorTrackerState, f: Forecast) -> bool:
        end = f.t0_ns + self._tau_ns[-1]
        last = state.estimates.last_ns
        if last is None or last < end:
            return False
        if not state.truth.seen:
            return True
        truth_last = state.truth.last_ns
        return (truth_last is not None and truth_last >= end) or last >= end + self._truth_wait_ns

    def _drain(self, state: ErrorTrackerState) -> tuple[ErrorTrackerState, list[ForecastError]]:
        if not state.pending or not self._ready(state, state.pending[0]):
            return self._prune(state), []
        out: list[ForecastError] = []
        pending = list(state.pending)
        summary, stats = state.summary, state.stats
        while pending and self._ready(state, pending[0]):
            f = pending.pop(0)
            err = self._evaluate(state, f)
            if err is None:
                stats = replace(stats, uncovered=stats.uncovered + 1)
                continue
            out.append(err)
            summary = summary.add(err)
            stats = replace(stats, evaluated=stats.evaluated + 1)
        state = replace(state, pending=tuple(pending), summary=summary, stats=stats)
        return self._prune(state), out

    def _prune(self, state: ErrorTrackerState) -> ErrorTrackerState:
        """Keep only what the pending forecasts (or, with none, the next one, which starts at
        the latest estimate) can need: samples from the last one at or before that time."""
        if state.pending:
            keep = state.pending[0].t0_ns
        else:
            keep = state.estimates.last_ns
            if keep is None:
                keep = state.truth.last_ns
            if keep is None:
                return state
        estimates, truth = state.estimates.prune(keep), state.truth.prune(keep)
        targets = state.targets
        k = bisect.bisect_right(targets, keep, key=lambda q: q[0]) - 1
        if k > 0:
            targets = targets[k:]
        if estimates is state.estimates and truth is state.truth and targets is state.targets:
            return state
        return replace(state, estimates=estimates, truth=truth, targets=targets)

    def _setpoint_flags(self, state: ErrorTrackerState, f: Forecast) -> tuple[bool, bool]:
        """(changed: the value changed within (t0, t0 + horizon]; stale: the value in effect at
        t0, or when none was known then the first one within the horizon, is not the forecast's
        setpoint)."""
        targets = state.targets
        if not targets:
            return False, False
        end = f.t0_ns + round(f.horizon_s * 1e9)
        k = bisect.bisect_right(targets, f.t0_ns, key=lambda q: q[0])
        j = bisect.bisect_right(targets, end, key=lambda q: q[0])
        # every entry after the first marks a change of value; one before t0 is the value then
        changed = j > max(k, 1)
        if k > 0:  # the value in effect at t0
            stale = not same_setpoint(targets[k - 1][1], f.setpoint)
        else:  # none known at t0: the forecaster guessed; the first value known says if wrongly
            stale = j > 0 and not same_setpoint(targets[0][1], f.setpoint)
        return changed, stale

    def _evaluate(self, state: ErrorTrackerState, f: Forecast) -> ForecastError | None:
        times = [f.t0_ns + tau for tau in self._tau_ns]
        if not state.estimates.covers(times[0], times[-1]):
            return None
        pred = self.design(f) @ np.asarray(f.control_points, dtype=float)  # (K, 12)
        x0 = np.asarray(f.x0, dtype=float)
        cv = np.broadcast_to(x0, pred.shape).copy()
        cv[:, 0:3] += self._tau[:, None] * x0[3:6]
        est = state.estimates.at(times)
        vs_est, cv_est = (
            group_norms(state_difference(pred, est)),
            group_norms(state_difference(cv, est)),
        )
        vs_truth = cv_truth = None
        if state.truth.covers(times[0], times[-1]):
            truth = state.truth.at(times)
            vs_truth = group_norms(state_difference(pred, truth))
            cv_truth = group_norms(state_difference(cv, truth))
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
    "same_setpoint",
    "state_difference",
    "summarize",
]
