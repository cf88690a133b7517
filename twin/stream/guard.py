"""The online guard: the operator's forecasts give way, horizon by horizon, to the better of
constant velocity and hold where this flight shows them losing beyond chance.

``GuardedForecaster`` wraps a ``Forecaster``. For each of the operator's forecasts it keeps the
position the operator, constant velocity (p0 + v0 tau) and hold (p0) predict at each horizon
(``ERROR_HORIZONS_S``) and scores them, as time passes, against the first measured position
(LOCAL_POSITION_NED, which the pipeline hands it: ``measurement_types``) at or after t0 + tau:
the realised errors of this flight so far. Without measured positions it scores against the
estimates, which favour constant velocity at short horizons (a filter's motion model is one).

Over the last ``guard_window`` scored forecasts per horizon (judged from ``min_count`` on), the
operator gives way at a horizon where its squared error exceeds the better baseline's by more
than the margin (``(1 + guard_margin)^2``) and by more than chance (the paired differences'
mean beyond ``Z_SCORE`` standard errors: a run of bad luck, or one regime of a flight, is no
evidence). Each control point is then a convex mix of the predictors' control points, weighted
by the choices at the horizons around its Greville abscissa (linearly in between): switching
by horizon without a blend bent the curve where the choices met, and was measured worse than
either. Such a forecast is marked ``method="guarded"``; the counts say how many there were
(``guarded``) and how often each predictor was chosen per horizon.

A forecast whose setpoint changes before its horizon ends is not scored: no predictor could
know of the change. The operator's own prediction is scored whether it was issued or not, so
the guard sees when it becomes good again. The constant-velocity fallbacks (the operator's
input outside its domain) are guarded the same way, in scores of their own: there the forecast
is constant velocity, and it gives way to hold where hold is better beyond the margin and
chance (a loitering vehicle with no setpoint to forecast toward). Disarmed holds pass
unchanged and are not scored. A clock reset forgets the pending forecasts, not the scores.

The state is one mutable ``GuardState`` per vehicle (``init``), stepped in place.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from twin.messages import ClockReset, LocalPositionNed
from twin.stream.forecaster import (
    FALLBACK_METHOD,
    OPERATOR_METHOD,
    Forecaster,
    constant_velocity_control_points,
)
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast
from twin.stream.setpoints import same_target

GUARDED_METHOD = "guarded"
#: The predictors the guard compares, in this order.
PREDICTORS = ("operator", "constant-velocity", "hold")
_OP, _CV, _HOLD = range(3)
_CHANGED = object()
#: How many standard errors the operator's loss must exceed the margin by before it gives way.
Z_SCORE = 2.0  # a pending forecast's setpoint, once a change has overtaken it


@dataclass
class GuardScores:
    """Per horizon, the squared position errors of the last ``window`` scored forecasts of one
    kind (the operator's, or the fallbacks'), of each predictor, with their sums."""

    window: int
    errors: list[deque[np.ndarray]] = field(default_factory=list)
    #: per horizon, the window's sums of: the three squared errors, the forecast's own minus
    #: each baseline's (constant velocity, hold), and those differences squared (``add``)
    sums: np.ndarray = field(default_factory=lambda: np.zeros((len(ERROR_HORIZONS_S), 7)))

    def __post_init__(self) -> None:
        if not self.errors:
            self.errors = [deque() for _ in ERROR_HORIZONS_S]

    def add(self, h: int, squared: np.ndarray) -> None:
        """One scored forecast at horizon ``h``: its predictors' squared errors (3,) m^2; the
        oldest leaves the window."""
        d = squared[_OP] - squared[1:3]
        row = np.concatenate([squared, d, d * d])
        errs = self.errors[h]
        errs.append(row)
        self.sums[h] += row
        if len(errs) > self.window:
            self.sums[h] -= errs.popleft()


@dataclass
class GuardState:
    """One vehicle's guard: the wrapped forecaster's state, the forecasts not fully scored yet
    (t0 ns, next horizon index, predictions (3, H, 3) m, setpoint, their ``GuardScores``), and
    the scores of the operator's forecasts (``scores``) and of the fallbacks' (``fallback``)."""

    inner: Any
    window: int
    pending: deque[list[Any]] = field(default_factory=deque)
    scores: GuardScores = field(init=False)
    fallback: GuardScores = field(init=False)
    guarded: int = 0
    chosen: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.int64))
    scored: int = 0
    changed: int = 0
    #: the wrapped forecaster's active target, as last seen (to notice a change once)
    setpoint: Any = None
    #: measured positions have come: the estimates score nothing any more
    measured: bool = False

    def __post_init__(self) -> None:
        self.scores = GuardScores(self.window)
        self.fallback = GuardScores(self.window)


class GuardedForecaster:
    """A ``Forecaster`` whose operator forecasts are guarded (see the module doc).

    ``window``: scored forecasts per horizon it judges on; ``margin``: how much worse (a
    fraction of the best baseline's RMSE) the operator may be before it gives way;
    ``min_count``: scored forecasts needed at a horizon before it judges there.
    """

    def __init__(
        self, inner: Forecaster, window: int = 300, margin: float = 0.05, min_count: int = 30
    ) -> None:
        self.inner = inner
        self.window = int(window)
        self.margin = float(margin)
        self.min_count = int(min_count)
        self.model_id = inner.model_id
        self.config = inner.config
        self._tau_s = np.asarray(ERROR_HORIZONS_S, dtype=float)
        self._tau_ns = [round(t * 1e9) for t in ERROR_HORIZONS_S]
        self._design = inner.basis.design_matrix(self._tau_s)  # (H, l)
        greville = inner.greville_s
        #: per control point, the horizon whose choice it follows
        self._horizon_of = np.abs(greville[:, None] - self._tau_s[None, :]).argmin(axis=1)

    #: The records it wants beside those a forecaster gets: measured positions, to score on.
    measurement_types: frozenset[type] = frozenset({LocalPositionNed})

    def __getattr__(self, name: str) -> Any:
        """The rest (``basis``, ``horizon_s``, ``greville_s``...) is the wrapped one's."""
        return getattr(self.inner, name)

    def init(self) -> GuardState:
        """A vehicle's guard before any record."""
        return GuardState(self.inner.init(), self.window)

    def counts(self, state: GuardState) -> dict[str, int]:
        """The wrapped forecaster's counts, with ``guarded`` (forecasts that took a baseline at
        some horizon), ``guard_scored`` (the operator's and the fallbacks' forecasts scored)
        and the horizon choices per predictor (``guard_operator`` (the forecast's own),
        ``guard_constant_velocity``, ``guard_hold``: the choice for each guarded forecast)."""
        out = dict(self.inner.counts(state.inner))
        out["guarded"] = state.guarded
        out["guard_scored"] = state.scored
        out["guard_unscored_changed"] = state.changed
        for name, n in zip(PREDICTORS, state.chosen.tolist(), strict=True):
            out["guard_" + name.replace("-", "_")] = n
        return out

    def step(self, state: GuardState, item: Any) -> tuple[GuardState, Forecast | None]:
        """One record for the wrapped forecaster; an estimate also scores pending forecasts,
        and an operator forecast is guarded."""
        kind = type(item)
        if kind is LocalPositionNed:
            state.measured = True
            if state.pending:
                self._score(state, item.t_ns, item.pos_ned_m)
            return state, None
        if kind is Estimate and state.pending and not state.measured:
            self._score(state, item.t_ns, item.x[0:3])
        elif kind is ClockReset:
            state.pending.clear()
        state.inner, fc = self.inner.step(state.inner, item)
        setpoint = state.inner.setpoint
        if setpoint is not state.setpoint:
            self._setpoint_changed(state, setpoint)
        if fc is None or fc.method not in (OPERATOR_METHOD, FALLBACK_METHOD):
            return state, fc
        return state, self._guard(state, fc)

    def _setpoint_changed(self, state: GuardState, setpoint: Any) -> None:
        """A new active target: the pending forecasts it does not continue are not scored
        (no predictor could know of the change; judged on it, the guard would follow noise)."""
        state.setpoint = setpoint
        stale_s = self.inner.config.target_stale_s
        for entry in state.pending:
            before = entry[3]
            if before is _CHANGED:
                continue
            if before is None or setpoint is None or not same_target(before, setpoint, stale_s):
                entry[3] = _CHANGED

    # -- internals ----------------------------------------------------------------------------

    def _guard(self, state: GuardState, fc: Forecast) -> Forecast:
        x0 = fc.x0
        scores = state.scores if fc.method == OPERATOR_METHOD else state.fallback
        predictions = np.empty((3, len(self._tau_s), 3))
        predictions[_OP] = self._design @ fc.control_points[:, 0:3]
        predictions[_CV] = x0[0:3] + self._tau_s[:, None] * x0[3:6]
        predictions[_HOLD] = x0[0:3]
        state.pending.append([int(fc.t0_ns), 0, predictions, state.setpoint, scores])
        choice = self._choice(scores)  # (H,) the predictor at each horizon
        np.add.at(state.chosen, choice, 1)
        if not choice.any():
            return fc
        state.guarded += 1
        # each control point a convex mix of the predictors' by the choices of the horizons
        # around its Greville abscissa (linear in between): no kink where they meet
        onehot = np.eye(3)[choice]  # (H, 3)
        g = self.inner.greville_s
        weights = np.stack([np.interp(g, self._tau_s, onehot[:, m]) for m in range(3)], axis=1)
        cps = np.stack(
            [
                np.asarray(fc.control_points, dtype=float),
                constant_velocity_control_points(x0, g),
                np.tile(x0, (len(g), 1)),
            ]
        )  # (3, l, 12)
        ctrl = np.einsum("lm,mlk->lk", weights, cps)
        ctrl[0] = x0
        return replace(fc, control_points=ctrl, method=GUARDED_METHOD)

    def _choice(self, scores: GuardScores) -> np.ndarray:
        """Per horizon, the predictor to use: the forecast's own, unless there it is losing to
        a baseline beyond the margin and beyond chance (the paired differences of squared
        errors, ``Z_SCORE`` standard errors); then the better baseline there."""
        choice = np.zeros(len(self._tau_s), dtype=np.int64)
        allowed = (1.0 + self.margin) ** 2 - 1.0
        for h, errs in enumerate(scores.errors):
            n = len(errs)
            if n < self.min_count:
                continue
            sums = scores.sums[h] / n  # the window's means (running sums: no pass over it)
            best = _CV if sums[_CV] <= sums[_HOLD] else _HOLD
            mean, square = sums[2 + best], sums[4 + best]  # of the paired difference
            std = np.sqrt(max(square - mean * mean, 0.0))
            if mean - Z_SCORE * std / np.sqrt(n) > allowed * sums[best]:
                choice[h] = best
        return choice

    def _score(self, state: GuardState, t_ns: int, pos_ned_m: Any) -> None:
        """Scores every pending forecast's horizons that time ``t_ns`` has reached, against
        the position ``pos_ned_m`` (3,) m NED."""
        t = int(t_ns)
        pos = np.asarray(pos_ned_m, dtype=float)
        if not np.isfinite(pos).all():
            return
        tau_ns = self._tau_ns
        done = 0
        for entry in state.pending:
            t0, h, predictions, setpoint, scores = entry
            if setpoint is _CHANGED:  # not scored any further
                if h < len(tau_ns):
                    entry[1] = h = len(tau_ns)
                    state.changed += 1
                done += 1
                continue
            while h < len(tau_ns) and t >= t0 + tau_ns[h]:
                scores.add(h, ((predictions[:, h] - pos) ** 2).sum(axis=1))  # (3,)
                h += 1
            entry[1] = h
            if h == len(tau_ns):
                done += 1
        for _ in range(done):  # (forecasts finish in the order they were made)
            if state.pending and state.pending[0][1] == len(tau_ns):
                state.scored += state.pending.popleft()[3] is not _CHANGED


__all__ = ["GUARDED_METHOD", "PREDICTORS", "GuardScores", "GuardState", "GuardedForecaster"]
