"""The forecaster: estimates in, B-spline forecasts out, at a fixed rate of autopilot time.

``Forecaster.step(state, item)`` takes the stream's records one at a time (docs/architecture.md §2):

- a ``twin.stream.outputs.Estimate``: when a forecast is due (the first finite estimate after
  ``init`` or a ``ClockReset``, then every ``1 / rate_hz`` s of autopilot time, on a fixed
  grid), the estimate is mapped relative to the active setpoint, the operator gives the control
  points, and they are mapped back into the local NED frame (docs/architecture.md §3);
- a ``twin.messages.PositionTarget``: a setpoint; the active one for an estimate at time t is
  the latest received with ``t_ns <= t``. Parts may be absent and a setpoint may move
  (``twin.stream.setpoints``): with a velocity feed-forward the operator works in the frame
  moving with the reference (relative position p - p_sp(t0), relative velocity v - v_sp) and
  the reference's line p_sp + v_sp tau is added back to the forecast; between sparse messages
  the reference is extrapolated for ``target_stale_s``. Until one arrives the vehicle is taken
  to be station-keeping at the first estimate's position and heading;
- a ``twin.messages.Heartbeat`` of a flying vehicle type: whether it is armed. A disarmed
  vehicle stands on the ground, and its forecast holds the state (``"disarmed-hold"``);
- a ``twin.messages.ClockReset``: the schedule restarts (the next finite estimate issues a
  forecast) and targets not yet active, stamped on the old clock, are dropped.

Anything else is ignored. The state is explicit and immutable (``ForecasterState``): a replay
is deterministic and a state can be kept as a snapshot.

The mapping back is exact: a B-spline is affine-invariant (its points are affine combinations
of the control points), so mapping the control points with the rigid motion of the setpoint
frame maps the whole curve. Yaw stays continuous in the forecast (not wrapped).

The model file is read with numpy alone (``twin.operator.model_file``), and the step is numpy:
torch is imported only for an old torch model file or an architecture without a numpy forward.
"""

from __future__ import annotations

import bisect
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from twin.errors import ConfigError
from twin.frames import Setpoint, from_setpoint_frame, nearest_heading, to_setpoint_frame
from twin.messages import ClockReset, Heartbeat, PositionTarget
from twin.operator.bspline import BSplineBasis
from twin.state import PAPER_BOX, STATE_DIM
from twin.stream.outputs import Estimate, Forecast
from twin.stream.setpoints import (
    DEFAULT_ACCEL_DECAY_S,
    DEFAULT_STALE_S,
    TargetValue,
    accel_shapes,
    resolve,
    target_value,
    toward_waypoint,
)
from twin.stream.vehicles import AERIAL_TYPES

if TYPE_CHECKING:
    from twin.operator.fast_operator import FastOperator

#: g (m/s^2), for the tilt an acceleration feed-forward needs.
GRAVITY_MPS2 = 9.81
#: Precisions the network may run in (``ForecasterConfig.precision``).
PRECISIONS: tuple[str, ...] = ("float32", "float64")
#: Targets received ahead of the estimates (``t_ns`` later than the latest estimate) kept at most.
MAX_QUEUED_TARGETS = 64
OPERATOR_METHOD = "operator"
FALLBACK_METHOD = "constant-velocity"
#: A disarmed vehicle stands on the ground: its forecast is the state held.
DISARMED_METHOD = "disarmed-hold"


def constant_velocity_control_points(x0: np.ndarray, greville_s: np.ndarray) -> np.ndarray:
    """Control points (l, 12) of the constant-velocity extrapolation of x0 (12,): position
    p0 + v0 t, every other component held. A clamped spline reproduces a straight line exactly
    when its control points sit on the line at the Greville abscissae ``greville_s`` (l,) (s)."""
    ctrl = np.tile(np.asarray(x0, dtype=float), (len(greville_s), 1))
    ctrl[:, 0:3] += greville_s[:, None] * ctrl[0, 3:6]
    return ctrl


class PointOperator(Protocol):
    """What the forecaster needs of an operator (``twin.operator.fast_operator.FastOperator`` has
    it)."""

    @property
    def basis(self) -> BSplineBasis:
        """The fixed B-spline basis of the control points (knots in s on [0, T])."""
        ...

    def control_points(self, x0: np.ndarray) -> np.ndarray:
        """Control points (l, 12) for an initial state x0 (12,), setpoint-relative; the first
        is x0."""
        ...


@dataclass(frozen=True)
class ForecasterConfig:
    """Settings of the forecaster.

    - ``rate_hz`` (default 10.0): forecasts per second of autopilot time. The first finite
      estimate issues one, then the next estimate at or after each tick of a grid spaced
      ``1 / rate_hz`` from it (a gap in the estimates skips the missed ticks).
    - ``precision`` (default ``"float32"``): the dtype the network runs in
      (``load_forecaster``); the control points are float64 either way and start at x0.
    - ``domain_margin`` (default 3.0): the operator is trusted while the setpoint-relative
      initial state lies within ``domain_margin`` times the paper's training box
      (``twin.state.PAPER_BOX``) in every component; beyond it the network extrapolates
      without bound (a fixed-wing log, a vehicle far from its setpoint), so the forecast is a
      constant-velocity extrapolation instead, marked ``method="constant-velocity"``.
      ``inf`` always uses the operator.
    - ``target_stale_s`` (default 2.0): a moving setpoint is extrapolated along its velocity
      for at most this long after its latest message (sparse setpoints over a radio); after
      that it is held where the extrapolation stopped (``twin.stream.setpoints``).
    - ``guard`` (default False): the operator's forecasts give way to constant velocity or hold
      while this flight's realised errors over the last ``guard_window`` (default 300)
      forecasts show the operator's position RMSE more than ``guard_margin`` (default 0.05, a
      fraction) above a baseline's at some horizon, beyond chance (``twin.stream.guard``). Off by
      default: on the real logs it narrows the twin's losses, on two foreign presets it costs
      some of the twin's gains (README, "the online guard").
    """

    rate_hz: float = 10.0
    precision: str = "float32"
    domain_margin: float = 3.0
    target_stale_s: float = DEFAULT_STALE_S
    guard: bool = False
    guard_window: int = 300
    guard_margin: float = 0.05

    def __post_init__(self) -> None:
        r = self.rate_hz
        if isinstance(r, bool) or not isinstance(r, int | float) or not math.isfinite(r) or r <= 0:
            raise ConfigError(f"rate_hz must be a positive number of forecasts per s, got {r!r}")
        if 1e9 / r < 1:
            raise ConfigError(f"rate_hz {r} is faster than the nanosecond clock")
        object.__setattr__(self, "rate_hz", float(r))
        m = self.domain_margin
        if isinstance(m, bool) or not isinstance(m, int | float) or math.isnan(m) or m <= 0:
            raise ConfigError(f"domain_margin must be a positive number (or inf), got {m!r}")
        object.__setattr__(self, "domain_margin", float(m))
        s = self.target_stale_s
        if isinstance(s, bool) or not isinstance(s, int | float) or not s >= 0 or math.isinf(s):
            raise ConfigError(f"target_stale_s must be a finite number of s >= 0, got {s!r}")
        object.__setattr__(self, "target_stale_s", float(s))
        if not isinstance(self.guard, bool):
            raise ConfigError(f"guard must be true or false, got {self.guard!r}")
        w = self.guard_window
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ConfigError(f"guard_window must be a whole number of forecasts >= 1, got {w!r}")
        g = self.guard_margin
        if isinstance(g, bool) or not isinstance(g, int | float) or not 0 <= g < math.inf:
            raise ConfigError(f"guard_margin must be a number >= 0, got {g!r}")
        object.__setattr__(self, "guard_margin", float(g))
        if self.precision not in PRECISIONS:
            raise ConfigError(
                f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}"
            )

    @property
    def period_ns(self) -> int:
        """The forecast period (ns), ``round(1e9 / rate_hz)``."""
        return max(1, round(1e9 / self.rate_hz))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ForecasterConfig:
        """A config from a mapping (e.g. parsed JSON/TOML); unknown keys raise ConfigError."""
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ConfigError(
                f"unknown forecaster setting(s) {', '.join(unknown)}; valid keys: "
                f"{', '.join(valid)}"
            )
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        """The settings as a JSON-ready dict (``from_mapping`` reads it back)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True, slots=True)
class ForecasterStats:
    """Counts of what the forecaster saw and did.

    ``estimates``: Estimate records received; ``issued``: forecasts emitted; ``nonfinite``:
    estimates skipped because their state had NaN or infinite values; ``targets``:
    PositionTarget records received; ``targets_invalid``: of those, ignored for non-finite
    values; ``targets_late``: ignored because one with a later ``t_ns`` was already active;
    ``targets_dropped``: queued targets dropped (a clock reset, or the queue full);
    ``clock_resets``: ClockReset records; ``station_keeping``: forecasts issued before any
    target was active (relative to the first estimate's position and heading);
    ``outside_box``: forecasts whose setpoint-relative initial state lay outside the paper's
    training box (``twin.state.PAPER_BOX``), where the operator extrapolates; ``fallback``:
    those beyond ``domain_margin`` times the box, forecast by constant velocity instead;
    ``disarmed``: forecasts issued while the vehicle's HEARTBEAT said it was disarmed (on the
    ground), which hold the state; ``waypoint``: forecasts toward a held setpoint beyond the
    operator's domain, flown as a waypoint (``twin.stream.setpoints.toward_waypoint``).
    """

    estimates: int = 0
    issued: int = 0
    nonfinite: int = 0
    targets: int = 0
    targets_invalid: int = 0
    targets_late: int = 0
    targets_dropped: int = 0
    clock_resets: int = 0
    station_keeping: int = 0
    outside_box: int = 0
    fallback: int = 0
    disarmed: int = 0
    waypoint: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def counted_estimate(self, nonfinite: bool) -> ForecasterStats:
        """With one more estimate that issued no forecast (``nonfinite``: skipped for NaN);
        ``replace`` written out, since this runs per estimate."""
        return ForecasterStats(
            self.estimates + 1,
            self.issued,
            self.nonfinite + nonfinite,
            self.targets,
            self.targets_invalid,
            self.targets_late,
            self.targets_dropped,
            self.clock_resets,
            self.station_keeping,
            self.outside_box,
            self.fallback,
            self.disarmed,
            self.waypoint,
        )


@dataclass(frozen=True, slots=True)
class ForecasterState:
    """The forecaster's whole state (immutable; ``step`` returns a new one).

    ``next_due_ns``: autopilot time (ns) of the next scheduled forecast, None when the next
    finite estimate issues one; ``setpoint`` / ``setpoint_t_ns``: the active target as received
    (None / -1 before the first); ``queued``: targets received with ``t_ns`` later than the
    latest estimate, sorted by time, as ``(t_ns, Setpoint)``; ``station_keeping``: the default
    setpoint (first finite estimate's position and heading); ``last_estimate_ns``: time of the
    latest estimate (None before the first); ``stats``: counts.
    """

    next_due_ns: int | None = None
    setpoint: TargetValue | None = None
    setpoint_t_ns: int = -1
    queued: tuple[tuple[int, TargetValue], ...] = ()
    station_keeping: Setpoint | None = None
    last_estimate_ns: int | None = None
    stats: ForecasterStats = field(default_factory=ForecasterStats)
    armed: bool | None = None


ForecasterItem = Estimate | PositionTarget | ClockReset | Heartbeat


class Forecaster:
    """Turns estimates into forecasts relative to the active setpoint (see the module doc).

    ``operator``: the model's fast path (``twin.operator.fast_operator.FastOperator``, or anything
    with
    ``basis`` and ``control_points``); ``model_id``: written into every forecast;
    ``config``: rate and precision.
    """

    def __init__(
        self,
        operator: FastOperator | PointOperator,
        model_id: str,
        config: ForecasterConfig | None = None,
    ) -> None:
        self.operator = operator
        self.model_id = str(model_id)
        self.config = ForecasterConfig() if config is None else config
        basis = operator.basis
        lo, hi = basis.domain
        if lo != 0.0:
            raise ConfigError(f"the operator's basis must start at t = 0 s, got {lo} s")
        self.basis = basis
        self.horizon_s = float(hi)
        self.degree = int(basis.degree)
        self.knots = basis.knots  # read-only, shared by every forecast
        d = self.degree
        self.greville_s = np.array(
            [self.knots[i + 1 : i + d + 1].mean() for i in range(len(self.knots) - d - 1)]
        )
        self._period_ns = self.config.period_ns
        self._pos_box = float(PAPER_BOX[0])  # the box's position half-width (m), every axis
        # the shapes of a fading acceleration (twin.stream.setpoints.accel_shapes) as control
        # points, by least squares on a fine grid (smooth functions: the fit is at round-off)
        ts = np.linspace(0.0, self.horizon_s, 4 * len(self.greville_s))
        decay = DEFAULT_ACCEL_DECAY_S
        shapes = np.array([accel_shapes(float(s), decay) for s in ts])  # (n, 3)
        self._accel_cp = np.linalg.lstsq(basis.design_matrix(ts), shapes, rcond=None)[0]

    def init(self) -> ForecasterState:
        """The state before any record."""
        return ForecasterState()

    def counts(self, state: ForecasterState) -> dict[str, int]:
        """The counts of ``state`` (``ForecasterStats``) by name."""
        return state.stats.as_dict()

    def step(
        self, state: ForecasterState, item: ForecasterItem | object
    ) -> tuple[ForecasterState, Forecast | None]:
        """Take one record; return the new state and a forecast when one was issued.

        Records other than Estimate, PositionTarget and ClockReset are ignored.
        """
        if isinstance(item, Estimate):
            return self._estimate(state, item)
        if isinstance(item, PositionTarget):
            return self._target(state, item), None
        if isinstance(item, Heartbeat):
            if item.vehicle_type not in AERIAL_TYPES or item.armed is state.armed:
                return state, None
            return replace(state, armed=item.armed), None
        if isinstance(item, ClockReset):
            stats = state.stats
            stats = replace(
                stats,
                clock_resets=stats.clock_resets + 1,
                targets_dropped=stats.targets_dropped + len(state.queued),
            )
            # the active setpoint stays (its value is still the best guess); its time and the
            # queued targets' times are on the old clock
            new = replace(
                state,
                next_due_ns=None,
                setpoint_t_ns=-1,
                queued=(),
                last_estimate_ns=None,
                stats=stats,
                armed=None,  # a reboot: the next HEARTBEAT says
            )
            return new, None
        return state, None

    # -- setpoints --------------------------------------------------------------------------

    def _target(self, state: ForecasterState, msg: PositionTarget) -> ForecasterState:
        stats = replace(state.stats, targets=state.stats.targets + 1)
        sp = target_value(msg)
        if sp is None:
            return replace(state, stats=replace(stats, targets_invalid=stats.targets_invalid + 1))
        t = int(msg.t_ns)
        if t < state.setpoint_t_ns:
            return replace(state, stats=replace(stats, targets_late=stats.targets_late + 1))
        if state.last_estimate_ns is not None and t <= state.last_estimate_ns:
            # already in the past of the estimates (queued ones are later): active now
            return replace(state, setpoint=sp, setpoint_t_ns=t, stats=stats)
        queued = list(state.queued)
        bisect.insort(queued, (t, sp), key=lambda q: q[0])
        dropped = max(0, len(queued) - MAX_QUEUED_TARGETS)
        if dropped:
            queued = queued[dropped:]
            stats = replace(stats, targets_dropped=stats.targets_dropped + dropped)
        return replace(state, queued=tuple(queued), stats=stats)

    @staticmethod
    def _promote(state: ForecasterState, t_ns: int) -> ForecasterState:
        """Activate the latest queued target with ``t_ns <=`` the estimate's time."""
        queued = state.queued
        if not queued or queued[0][0] > t_ns:
            return state
        k = bisect.bisect_right(queued, t_ns, key=lambda q: q[0])
        t, sp = queued[k - 1]
        return replace(state, setpoint=sp, setpoint_t_ns=t, queued=queued[k:])

    # -- estimates --------------------------------------------------------------------------

    def _estimate(
        self, state: ForecasterState, est: Estimate
    ) -> tuple[ForecasterState, Forecast | None]:
        t = int(est.t_ns)
        x = est.x
        if type(x) is not np.ndarray or x.dtype != np.float64:
            x = np.asarray(x, dtype=float)
        if x.shape != (STATE_DIM,):
            raise ConfigError(f"an estimate's state must be ({STATE_DIM},), got {x.shape}")
        stats = state.stats
        if state.queued:
            state = self._promote(state, t)
        values = x.tolist()
        # NaN and +-inf make the sum non-finite (and so may an overflow: then look closer)
        finite = math.isfinite(sum(values)) or all(map(math.isfinite, values))
        station = state.station_keeping
        if finite and station is None:
            station = Setpoint((values[0], values[1], values[2]), values[8])
        due = state.next_due_ns is None or t >= state.next_due_ns
        if not (due and finite):  # the usual case: a new state with one count more
            return ForecasterState(
                state.next_due_ns,
                state.setpoint,
                state.setpoint_t_ns,
                state.queued,
                station,
                t,
                stats.counted_estimate(not finite),
                state.armed,
            ), None

        waypoint = False
        if state.setpoint is None:
            active = station
        else:
            active = resolve(state.setpoint, t, values, self.config.target_stale_s)
            if not active.moving and self._far(active, values):
                active, waypoint = toward_waypoint(active, values, self.horizon_s), True
        assert active is not None  # a finite estimate has set the station-keeping default
        disarmed = state.armed is False
        if disarmed:
            forecast, outside = self.hold(x, t, active), False
        else:
            forecast, outside = self.forecast(x, t, active)
        period = self._period_ns
        if state.next_due_ns is None:
            next_due = t + period
        else:  # stay on the grid; skip ticks missed in a gap
            next_due = state.next_due_ns + period * ((t - state.next_due_ns) // period + 1)
        stats = replace(
            stats,
            estimates=stats.estimates + 1,
            issued=stats.issued + 1,
            station_keeping=stats.station_keeping + (state.setpoint is None),
            outside_box=stats.outside_box + outside,
            fallback=stats.fallback + (forecast.method == FALLBACK_METHOD),
            disarmed=stats.disarmed + disarmed,
            waypoint=stats.waypoint + waypoint,
        )
        new = replace(
            state,
            next_due_ns=next_due,
            station_keeping=station,
            last_estimate_ns=t,
            stats=stats,
        )
        return new, forecast

    @staticmethod
    def _feed_forward_tilt(a_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
        """``feed_forward_tilt`` (kept for callers of the method)."""
        return feed_forward_tilt(a_ned, yaw_rad)

    def _far(self, sp: Setpoint, x0: list[float]) -> bool:
        """Whether a setpoint's position lies beyond the operator's domain from x0 (in any
        axis, ``domain_margin`` times the box): a waypoint, not a position to hold."""
        limit = self.config.domain_margin * self._pos_box
        p = sp.pos_ned_m
        return abs(p[0] - x0[0]) > limit or abs(p[1] - x0[1]) > limit or abs(p[2] - x0[2]) > limit

    def hold(self, x0: np.ndarray, t0_ns: int, setpoint: Setpoint) -> Forecast:
        """The forecast of a vehicle on the ground (disarmed): x0 (12,) held over the horizon,
        marked ``method="disarmed-hold"``."""
        x0 = np.asarray(x0, dtype=float)
        return Forecast(
            t0_ns=int(t0_ns),
            horizon_s=self.horizon_s,
            degree=self.degree,
            knots=self.knots,
            control_points=np.tile(x0, (len(self.greville_s), 1)),
            x0=x0.copy(),
            setpoint=nearest_heading(setpoint, float(x0[8])),
            model_id=self.model_id,
            method=DISARMED_METHOD,
        )

    def forecast(self, x0: np.ndarray, t0_ns: int, setpoint: Setpoint) -> tuple[Forecast, bool]:
        """One forecast from x0 (12,) (local NED, yaw wrapped) at ``t0_ns`` toward
        ``setpoint``; also whether the relative initial state lay outside the training box.

        The setpoint's yaw is taken within pi of x0's (``nearest_heading``), so the relative yaw
        is the short way round; the forecast records that representative.
        """
        x0 = np.asarray(x0, dtype=float)
        sp = nearest_heading(setpoint, float(x0[8]))
        moving = sp.moving
        if moving:  # in the frame moving with the reference (see the module doc)
            v_sp = np.asarray(sp.vel_ned_mps, dtype=float)
            a_sp = np.asarray(sp.acc_ned_mps2, dtype=float)
            tilt = feed_forward_tilt(a_sp, sp.yaw_rad)  # (roll, pitch) the acceleration needs
        e0 = operator_input(x0, sp)  # (12,) setpoint-relative, yaw error in [-pi, pi]
        ratio = float(np.max(np.abs(e0) / PAPER_BOX))
        outside = ratio > 1.0
        if ratio <= self.config.domain_margin:
            ctrl_rel = self.operator.control_points(e0)  # (l, 12), first point e0
            ctrl = from_setpoint_frame(ctrl_rel, sp)  # (l, 12) local NED, yaw continuous
            if moving:  # back from the moving frame: add the reference's motion, exactly
                s = self.greville_s[:, None]
                gp, gv, ga = (self._accel_cp[:, k : k + 1] for k in range(3))
                ctrl[:, 0:3] += s * v_sp + gp * a_sp
                ctrl[:, 3:6] += v_sp + gv * a_sp
                ctrl[:, 6:8] += ga * tilt
            method = OPERATOR_METHOD
        else:  # out of the operator's domain: a line it can be trusted with
            ctrl = constant_velocity_control_points(x0, self.greville_s)
            method = FALLBACK_METHOD
        ctrl[0] = x0  # equal up to rounding; make the start exact
        forecast = Forecast(
            t0_ns=int(t0_ns),
            horizon_s=self.horizon_s,
            degree=self.degree,
            knots=self.knots,
            control_points=ctrl,
            x0=x0.copy(),
            setpoint=sp,
            model_id=self.model_id,
            method=method,
        )
        return forecast, outside


def feed_forward_tilt(a_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
    """(roll, pitch) (rad) that hold a horizontal acceleration ``a_ned`` (m/s^2) at heading
    ``yaw_rad``, to first order (the hover linearisation: dvx = -g pitch, dvy = g roll in the
    heading frame)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    forward = c * a_ned[0] + s * a_ned[1]
    right = -s * a_ned[0] + c * a_ned[1]
    return np.array([right / GRAVITY_MPS2, -forward / GRAVITY_MPS2])


def operator_input(x0: np.ndarray, sp: Setpoint) -> np.ndarray:
    """The operator's input (12,) for an estimate x0 (12,) (local NED) toward ``sp`` (its yaw
    taken as given: ``nearest_heading`` first): the state relative to the setpoint, in the
    frame moving with the reference when it moves (velocity less its feed-forward, roll and
    pitch less the tilt its acceleration needs), yaw error wrapped to (-pi, pi]."""
    x0 = np.asarray(x0, dtype=float)
    if sp.moving:
        x0 = x0.copy()
        x0[3:6] -= np.asarray(sp.vel_ned_mps, dtype=float)
        x0[6:8] -= feed_forward_tilt(np.asarray(sp.acc_ned_mps2, dtype=float), sp.yaw_rad)
    return to_setpoint_frame(x0, sp)


def reference_motion(sp: Setpoint, times_s: np.ndarray) -> np.ndarray:
    """(len(times_s), 12) what a moving reference adds, at each time (s) after t0, to a state
    in the forecaster's moving frame: position s v + p(s) a, velocity v + v(s) a, and the tilt
    its fading acceleration needs in roll and pitch (``accel_shapes``); zero elsewhere, and
    zero everywhere for a held setpoint."""
    times_s = np.asarray(times_s, dtype=float)
    out = np.zeros((len(times_s), STATE_DIM))
    if not sp.moving:
        return out
    v = np.asarray(sp.vel_ned_mps, dtype=float)
    a = np.asarray(sp.acc_ned_mps2, dtype=float)
    tilt = feed_forward_tilt(a, sp.yaw_rad)
    shapes = np.array([accel_shapes(float(t), DEFAULT_ACCEL_DECAY_S) for t in times_s])
    out[:, 0:3] = times_s[:, None] * v + shapes[:, 0:1] * a
    out[:, 3:6] = v + shapes[:, 1:2] * a
    out[:, 6:8] = shapes[:, 2:3] * tilt
    return out


def load_forecaster(
    model_path: str | os.PathLike[str] | None, config: ForecasterConfig | None = None
) -> Forecaster:
    """A forecaster running the model file at ``model_path`` (the shipped default when None).

    Raises DataError (one line) when the file is missing or not a usable twin model.
    """
    from twin.operator.model_file import resolve_model

    config = ForecasterConfig() if config is None else config
    path = resolve_model(model_path)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size, config.precision)
    except OSError:  # load_model says what is wrong with it
        key = None
    loaded = _LOADED.get(key) if key is not None else None
    if loaded is None:
        loaded = _load_fast(path, config.precision)
        if key is not None:
            _LOADED.clear()  # one model at a time: a process rarely switches
            _LOADED[key] = loaded
    fast, model_id = loaded
    return Forecaster(fast, model_id, config)


#: The fast path of the model file loaded last, by (path, mtime, size, precision): a process
#: that assembles the twin again (a benchmark, a test, several logs) reads the weights once.
#: The fast operator is read-only, so forecasters may share it.
_LOADED: dict[tuple[Any, ...], tuple[Any, str]] = {}


def _load_fast(path: Any, precision: str) -> tuple[Any, str]:
    """The model file's numpy fast path and its model id, read without torch; an architecture
    with no numpy forward runs through torch instead, with a note (``TwinWarning``)."""
    import warnings

    from twin.errors import TwinWarning
    from twin.operator.fast_operator import FastOperator, NoFastPathError, TorchPointOperator
    from twin.operator.model_file import read_model, to_torch_operator, warn_if_legacy

    model = read_model(path)
    model_id = model.info.model_id or Path(path).stem
    try:
        fast: Any = FastOperator.from_model(model, np.dtype(precision))
    except NoFastPathError as exc:
        fast = TorchPointOperator(to_torch_operator(model))
        warnings.warn(
            TwinWarning(f"{exc}: running model {model_id} through torch (slower to start)"),
            stacklevel=2,
        )
    warn_if_legacy(model)
    return fast, model_id
