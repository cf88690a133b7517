"""The twin's forecasts scored on a log against the log's own measured positions (and, in
simulated logs, against the truth), beside the free baselines (docs/architecture.md §7).

Core module: no adapters, no file I/O. It takes the ``Received`` items of a source (or plain
records), runs the assembled twin over them (``twin.stream.assemble.assemble``: the Kalman
filter, the forecaster, the error tracker) into a recording sink, and scores every forecast
independently of the twin's own error tracker:

- **Pairs.** A forecast issued at ``t0`` is compared at ``t0 + tau`` for every ``tau`` in
  ``EvaluationConfig.horizons_s`` (default 0.5, 1.0, ..., 2.5 s) with the reference position
  there. Position only: (3,) m, local NED.
- **Measured reference.** ``LocalPositionNed`` positions as the log has them; in a log without
  any, ``GlobalPosition`` fixes mapped into the local frame through the geodetic origin the
  estimator keeps in its state (``EstimatorState.origin``) at the time of the fix (a fix before
  the origin exists is skipped). The reference at ``t0 + tau`` is the linear interpolation
  between the two neighbouring measurements when they are at most ``max_gap_s`` apart (an exact
  hit needs no neighbour); otherwise the pair is skipped and counted. A jump of the measured
  frame (samples further apart than ``max_jump_mps`` allows: an autopilot resetting its local
  origin) between t0 and the neighbours skips the pair too.
- **Truth reference.** ``TruthState`` records (``/truth/state`` in simulated logs), the same way.
- **Predictors**, all from the same estimate ``x0`` at ``t0`` (the forecast's ``x0``): ``twin``
  the forecast's B-spline at ``tau``; ``hold`` ``p0``; ``cv`` ``p0 + v0 tau``; ``setpoint`` the
  setpoint the forecast was made toward, ``p_sp`` (``p_sp + v_sp tau`` for a moving setpoint:
  a ``Setpoint`` carrying ``vel_ned_mps``, or else an active target record with a finite
  velocity, extrapolated from its own time); ``physics`` a closed loop rolled out from the
  forecast's own input toward its setpoint (``twin.evaluation.physics_baseline``: the model's
  reference LQR closed loop, or the linear closed loop identified for a fine-tuned vehicle).
- **Splits.** By setpoint: ``held`` (the target active at ``t0`` did not move by more than
  ``setpoint_tol_m`` before ``t0 + tau``: every target received in ``(t0, t0 + tau]`` lies within
  the tolerance of the active one's extrapolation ``p_a + v_a (t - t_a)``), ``changed``, or
  ``none`` (no target known at ``t0``: the forecaster station-keeps); ``all`` is their union. By
  method: ``Forecast.method`` (``operator`` / ``constant-velocity`` / ``disarmed-hold``), ``all``
  their union.
- **Scores**, per reference, split, method and horizon: the RMSE of the error norm of each
  predictor, ``n``, the best baseline (lowest RMSE of hold, cv, setpoint, physics) and the ratio
  ``RMSE(best) / RMSE(twin)`` (> 1: the twin is better) with a 95 % bootstrap band. The
  bootstrap resamples forecasts in blocks of ``bootstrap_block_s`` of issue time (consecutive
  forecasts at 10 Hz share most of their horizon, so single forecasts are not independent;
  ``bootstrap_block_s = 0`` resamples single forecasts).

A ``ClockReset`` starts a new epoch: forecasts, measurements, truth and targets are compared
within their epoch only (two clocks' times cannot be compared).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from twin.errors import ConfigError
from twin.evaluation.physics_baseline import PhysicsBaseline
from twin.geodesy import geodetic_to_ned
from twin.messages import (
    ClockReset,
    GlobalPosition,
    LocalPositionNed,
    PositionTarget,
    StreamRecord,
    TruthState,
)
from twin.operator.bspline import cox_de_boor
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast
from twin.stream.pipeline import EstimatorLike, ForecasterLike
from twin.stream.sink import Sink
from twin.stream.source import Received, SourceStats, StreamKey

#: What forecasts are compared with.
REFERENCES: tuple[str, ...] = ("measured", "truth")
#: The predictors, the twin first, then the baselines.
PREDICTORS: tuple[str, ...] = ("twin", "hold", "cv", "setpoint", "physics")
BASELINES: tuple[str, ...] = PREDICTORS[1:]
#: Setpoint splits of a (forecast, tau) pair; "all" is their union.
SETPOINT_SPLITS: tuple[str, ...] = ("held", "changed", "none")
SPLITS: tuple[str, ...] = ("all", *SETPOINT_SPLITS)
#: Forecast methods (``Forecast.method``); "all" is their union.
FORECAST_METHODS: tuple[str, ...] = ("operator", "constant-velocity", "disarmed-hold")
METHODS: tuple[str, ...] = ("all", *FORECAST_METHODS)
#: Why a pair was not scored.
SKIP_REASONS: tuple[str, ...] = ("no_reference", "outside", "gap", "jump")


# -- configuration -------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvaluationConfig:
    """Settings of the evaluation.

    ``horizons_s``: the taus (s), each within the forecast horizon; ``max_gap_s``: the longest
    interval (s) between two reference samples that is interpolated (1.5 s: radio logs give
    1 Hz); ``setpoint_tol_m``: how far (m) a target may move off the active one's extrapolation
    and still count as held; ``n_boot``: bootstrap resamples (0: no band); ``bootstrap_block_s``:
    the resampled block of forecast issue times (s; 0 = single forecasts); ``seed``: the
    bootstrap's random seed; ``max_jump_mps``: consecutive reference samples further apart
    than this speed (m/s) are a jump of the reference's frame (an autopilot resetting its local
    origin), and a pair whose interval from t0 to its interpolation neighbours spans one is
    skipped (counted as ``jump``).
    """

    horizons_s: tuple[float, ...] = ERROR_HORIZONS_S
    max_gap_s: float = 1.5
    setpoint_tol_m: float = 0.1
    n_boot: int = 1000
    bootstrap_block_s: float = 2.5
    seed: int = 0
    max_jump_mps: float = 100.0

    def __post_init__(self) -> None:
        taus = tuple(float(t) for t in self.horizons_s)
        if not taus or not all(math.isfinite(t) and t > 0 for t in taus):
            raise ConfigError(f"horizons_s must be positive seconds, got {self.horizons_s}")
        object.__setattr__(self, "horizons_s", taus)
        for name in ("max_gap_s", "setpoint_tol_m", "bootstrap_block_s", "max_jump_mps"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a non-negative number, got {value!r}")
        if int(self.n_boot) != self.n_boot or self.n_boot < 0:
            raise ConfigError(f"n_boot must be a non-negative integer, got {self.n_boot!r}")


# -- recording a run -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Target:
    """A setpoint target as the forecaster received it: ``t_ns`` (autopilot clock),
    ``pos_ned_m`` (3,) m and ``vel_ned_mps`` (3,) m/s (zeros where the target has none)."""

    t_ns: int
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    moving: bool
    acc_ned_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Recording:
    """What one run of the twin gave, per clock epoch (index = epoch, 0 before any reset).

    ``forecasts``: (epoch, Forecast) in issue order; ``estimates``: (epoch, Estimate) as the
    pipeline handed them to sinks; ``local`` / ``gps`` / ``truth``: per epoch, lists of
    ``(t_ns, (x, y, z) m local NED)`` (GPS through the estimator's origin at the fix);
    ``targets``: per epoch, the targets the forecaster received; ``origins``: the distinct
    origins (lat deg, lon deg, alt m MSL) the estimator used for mapped fixes;
    ``gps_before_origin``: fixes skipped for want of an origin; ``summary``: the pipeline's.
    """

    forecasts: list[tuple[int, Forecast]] = field(default_factory=list)
    estimates: list[tuple[int, Estimate]] = field(default_factory=list)
    local: list[list[tuple[int, tuple[float, float, float]]]] = field(default_factory=lambda: [[]])
    gps: list[list[tuple[int, tuple[float, float, float]]]] = field(default_factory=lambda: [[]])
    truth: list[list[tuple[int, tuple[float, float, float]]]] = field(default_factory=lambda: [[]])
    targets: list[list[Target]] = field(default_factory=lambda: [[]])
    origins: list[tuple[float, float, float]] = field(default_factory=list)
    gps_before_origin: int = 0
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def epoch(self) -> int:
        """The current epoch."""
        return len(self.local) - 1

    def new_epoch(self) -> None:
        """A clock reset: later records belong to a new epoch."""
        for series in (self.local, self.gps, self.truth, self.targets):
            series.append([])


def _finite3(v: Sequence[float]) -> tuple[float, float, float] | None:
    """v as three finite floats, or None."""
    try:
        x, y, z = (float(c) for c in v)
    except (TypeError, ValueError):
        return None
    return (x, y, z) if math.isfinite(x + y + z) else None


class RecordingSink(Sink):
    """Keeps the forecasts, estimates and truth of a run, and follows the clock epochs."""

    def __init__(self, recording: Recording) -> None:
        self.recording = recording

    def received(self, item: Received) -> None:
        record = item.record
        if isinstance(record, ClockReset):
            self.recording.new_epoch()
        elif isinstance(record, TruthState):
            pos = _finite3(record.x[0:3])
            if pos is not None:
                self.recording.truth[-1].append((int(record.t_ns), pos))

    def estimate(self, est: Estimate, log_ns: int) -> None:
        self.recording.estimates.append((self.recording.epoch, est))

    def forecast(self, fc: Forecast, log_ns: int) -> None:
        self.recording.forecasts.append((self.recording.epoch, fc))

    def finish(self, summary: dict[str, Any]) -> None:
        self.recording.summary = summary


class RecordingEstimator:
    """An estimator that records the measured positions it is given: LocalPositionNed as they
    are, GlobalPosition through the origin in the wrapped estimator's state after the step."""

    def __init__(self, inner: EstimatorLike, recording: Recording) -> None:
        self.inner = inner
        self.recording = recording

    def __getattr__(self, name: str) -> Any:
        """Everything else (``init``, ``counts``, ``localise_target``) is the wrapped one's."""
        return getattr(self.inner, name)

    def step(self, state: Any, record: StreamRecord) -> tuple[Any, Estimate | None]:
        state, est = self.inner.step(state, record)
        rec = self.recording
        if isinstance(record, LocalPositionNed):
            pos = _finite3(record.pos_ned_m)
            if pos is not None:
                rec.local[-1].append((int(record.t_ns), pos))
        elif isinstance(record, GlobalPosition):
            self._gps(state, record)
        return state, est

    def _gps(self, state: Any, record: GlobalPosition) -> None:
        rec = self.recording
        origin = getattr(state, "origin", None)
        fix = _finite3((record.lat_deg, record.lon_deg, record.alt_msl_m))
        if fix is None:
            return
        if origin is None:
            rec.gps_before_origin += 1
            return
        origin = tuple(float(v) for v in origin)
        if not rec.origins or rec.origins[-1] != origin:
            rec.origins.append(origin)  # type: ignore[arg-type]
        pos = geodetic_to_ned(*fix, origin)  # type: ignore[arg-type]
        rec.gps[-1].append((int(record.t_ns), (float(pos[0]), float(pos[1]), float(pos[2]))))


class RecordingForecaster:
    """A forecaster that records the targets (``PositionTarget``) it is given."""

    def __init__(self, inner: ForecasterLike, recording: Recording) -> None:
        self.inner = inner
        self.recording = recording
        self.model_id = inner.model_id

    def __getattr__(self, name: str) -> Any:
        """Everything else (``init``, ``counts``) is the wrapped forecaster's."""
        return getattr(self.inner, name)

    def step(self, state: Any, item: Any) -> tuple[Any, Forecast | None]:
        if isinstance(item, PositionTarget):
            target = target_of(item)
            if target is not None:
                self.recording.targets[-1].append(target)
        return self.inner.step(state, item)


def target_of(msg: PositionTarget) -> Target | None:
    """The target of a PositionTarget record, None when no position component is finite. A
    NaN position component (not controlled) stays NaN and is left out of comparisons; a NaN
    velocity or acceleration component is 0; ``moving`` when any of them is not 0."""
    try:
        pos = np.array([float(c) for c in msg.pos_ned_m], dtype=float)
    except (TypeError, ValueError):
        return None
    if pos.shape != (3,) or not np.any(np.isfinite(pos)):
        return None
    vel = np.array(getattr(msg, "vel_ned_mps", (math.nan,) * 3), dtype=float)
    vel = np.where(np.isfinite(vel), vel, 0.0)
    acc = np.array(getattr(msg, "acc_ned_mps2", (math.nan,) * 3), dtype=float)
    acc = np.where(np.isfinite(acc), acc, 0.0)
    moving = bool(np.any(vel != 0.0) or np.any(acc != 0.0))
    return Target(int(msg.t_ns), pos, vel, moving, acc)


class _ListSource:
    """A list of Received items as a Source (counts them by stream name)."""

    live = False

    def __init__(self, items: list[Received], describe: str) -> None:
        self.items = items
        self.stats = SourceStats()
        self.describe = describe

    def __iter__(self) -> Iterator[Received]:
        for item in self.items:
            self.stats.by_type[item.key.name] += 1
            self.stats.decoded += item.record is not None
            yield item

    def close(self) -> None:
        """Nothing to release."""


def _as_source(items: Any) -> Any:
    """A Source as it is; an iterable of Received items, or of plain records (as items with
    ``arrival_ns = t_ns``, one stream per record type), wrapped."""
    if hasattr(items, "stats") and hasattr(items, "__iter__"):
        return items
    items = list(items)
    if items and all(isinstance(i, Received) for i in items):
        return _ListSource(items, "received items")
    received = [Received(int(r.t_ns), StreamKey(0, 0, type(r).__name__), r) for r in items]
    return _ListSource(received, "records")


class _OneVehicle:
    """A source's items for one vehicle's twin: the records of system ``sysid`` (None: the
    first system whose record comes), and those of every vehicle (truth, a session's clock
    reset: system id 0); the others' become passthrough-only (``record=None``)."""

    def __init__(self, source: Any, sysid: int | None) -> None:
        self.source = source
        self.sysid = sysid
        self.live = bool(getattr(source, "live", False))
        self.describe = getattr(source, "describe", type(source).__name__)

    @property
    def stats(self) -> SourceStats:
        return self.source.stats

    def __iter__(self) -> Iterator[Received]:
        for item in self.source:
            sysid = item.key.sysid
            if item.record is not None and sysid != 0 and sysid != self.sysid:
                if self.sysid is None:
                    self.sysid = sysid
                else:
                    item = Received(item.arrival_ns, item.key, None, item.raw, item.seq)
            yield item

    def close(self) -> None:
        self.source.close()


def record_run(
    items: Any,
    twin_config: TwinConfig | None = None,
    model_path: str | None = None,
    sysid: int | None = None,
) -> Recording:
    """Runs the assembled twin over ``items`` (a Source, or an iterable of ``Received`` items
    or of records) and returns what it recorded, of one vehicle: system ``sysid``, or the
    first one (a log with several vehicles is scored one vehicle at a time: the measured
    positions the forecasts are scored against must be that vehicle's)."""
    recording = Recording()
    pipe = assemble(twin_config or TwinConfig(), RecordingSink(recording), model_path)
    pipe.estimator = RecordingEstimator(pipe.estimator, recording)
    pipe.forecaster = RecordingForecaster(pipe.forecaster, recording)
    pipe.run(_OneVehicle(_as_source(items), sysid))
    return recording


# -- reference series and interpolation ----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PositionSeries:
    """Reference positions of one epoch: ``t_ns`` (N,) int64 sorted, ``pos`` (N, 3) m NED."""

    t_ns: np.ndarray
    pos: np.ndarray

    @classmethod
    def of(cls, samples: Sequence[tuple[int, tuple[float, float, float]]]) -> PositionSeries:
        """From (t_ns, position) samples in any order (sorted here, stable)."""
        if not samples:
            return cls(np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
        t = np.array([s[0] for s in samples], dtype=np.int64)
        p = np.array([s[1] for s in samples], dtype=float)
        order = np.argsort(t, kind="stable")
        return cls(t[order], p[order])

    def __len__(self) -> int:
        return int(self.t_ns.size)


#: ``interpolate`` status codes: scored, or the index of the skip reason in SKIP_REASONS + 1.
OK, NO_REFERENCE, OUTSIDE, GAP, JUMP = range(5)


#: The shortest interval (s) a jump's speed is computed over.
JUMP_MIN_INTERVAL_S = 0.1


def segments(series: PositionSeries, max_jump_mps: float) -> np.ndarray:
    """Segment index (N,) per sample: it increases after each jump, two consecutive samples
    further apart than ``max_jump_mps`` times their interval (at least
    ``JUMP_MIN_INTERVAL_S``)."""
    if len(series) < 2:
        return np.zeros(len(series), dtype=np.int64)
    dt_s = np.diff(series.t_ns) / 1e9
    dist = np.linalg.norm(np.diff(series.pos, axis=0), axis=1)
    # samples close in time (old autopilots repeat a time stamp with a new fix) may differ by
    # a tenth of a second's worth of motion before it counts as a jump
    jump = dist > max_jump_mps * np.maximum(dt_s, JUMP_MIN_INTERVAL_S)
    return np.concatenate([[0], np.cumsum(jump)])


def same_segment(
    series: PositionSeries, seg: np.ndarray, t0_ns: int, t_ns: np.ndarray
) -> np.ndarray:
    """(M,) whether the samples around each time (M,) lie in the segment of the last sample at
    or before t0 (the frame the estimate at t0 was in); True where t0 precedes every sample."""
    n = len(series)
    if n == 0:
        return np.ones(t_ns.size, dtype=bool)
    k0 = int(np.searchsorted(series.t_ns, t0_ns, side="right")) - 1
    s0 = seg[max(k0, 0)]
    hi = np.minimum(np.searchsorted(series.t_ns, t_ns, side="left"), n - 1)
    lo = np.maximum(np.searchsorted(series.t_ns, t_ns, side="right") - 1, 0)
    return (seg[lo] == s0) & (seg[hi] == s0)


def interpolate(
    series: PositionSeries, t_ns: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (M, 3) at times ``t_ns`` (M,) and a status (M,) per time: ``OK``; ``NO_REFERENCE``
    (an empty series); ``OUTSIDE`` (before the first or after the last sample); ``GAP`` (the
    neighbours are more than ``max_gap_s`` apart). A time equal to a sample takes that sample;
    otherwise linear interpolation between the neighbours. Positions are NaN where not OK."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    out = np.full((t_ns.size, 3), np.nan)
    status = np.full(t_ns.size, NO_REFERENCE, dtype=np.int8)
    n = len(series)
    if n == 0:
        return out, status
    ts = series.t_ns
    hi = np.searchsorted(ts, t_ns, side="left")  # first sample >= t
    exact = (hi < n) & (ts[np.minimum(hi, n - 1)] == t_ns)
    inside = (hi > 0) & (hi < n)
    status[:] = OUTSIDE
    status[exact] = OK
    out[exact] = series.pos[hi[exact]]
    between = inside & ~exact
    lo_i, hi_i = hi[between] - 1, hi[between]
    gap_ns = ts[hi_i] - ts[lo_i]
    near = gap_ns <= round(max_gap_s * 1e9)
    idx = np.flatnonzero(between)
    status[idx[~near]] = GAP
    k, lo_k, hi_k = idx[near], lo_i[near], hi_i[near]
    w = ((t_ns[k] - ts[lo_k]) / (ts[hi_k] - ts[lo_k]).astype(float))[:, None]
    out[k] = (1.0 - w) * series.pos[lo_k] + w * series.pos[hi_k]
    status[k] = OK
    return out, status


# -- setpoints -----------------------------------------------------------------------------------


def active_target(targets: Sequence[Target], t_ns: int) -> Target | None:
    """The latest target with ``t_ns <=`` the time (targets sorted by time), or None."""
    k = _bisect_right(targets, t_ns)
    return targets[k - 1] if k > 0 else None


def _bisect_right(targets: Sequence[Target], t_ns: int) -> int:
    lo, hi = 0, len(targets)
    while lo < hi:
        mid = (lo + hi) // 2
        if targets[mid].t_ns <= t_ns:
            lo = mid + 1
        else:
            hi = mid
    return lo


def setpoint_split(targets: Sequence[Target], t0_ns: int, t_ns: int, tol_m: float) -> str:
    """``"held"``, ``"changed"`` or ``"none"`` for the interval (t0, t]: held when every target
    received in it lies within ``tol_m`` of the extrapolation ``p_a + v_a (t_k - t_a)`` of the
    target active at t0; none when no target is active at t0."""
    k0 = _bisect_right(targets, t0_ns)
    if k0 == 0:
        return "none"
    a = targets[k0 - 1]
    for k in range(k0, _bisect_right(targets, t_ns)):
        b = targets[k]
        expected = a.pos_ned_m + a.vel_ned_mps * ((b.t_ns - a.t_ns) / 1e9)
        diff = b.pos_ned_m - expected
        if np.isfinite(b.pos_ned_m).tolist() != np.isfinite(a.pos_ned_m).tolist():
            return "changed"  # a component became (or stopped being) controlled
        if float(np.linalg.norm(np.where(np.isfinite(diff), diff, 0.0))) > tol_m:
            return "changed"
    return "held"


def setpoint_prediction(fc: Forecast, active: Target | None, taus_s: np.ndarray) -> np.ndarray:
    """The already-at-the-setpoint baseline (K, 3) m at ``taus_s`` (K,): the setpoint the
    autopilot sent (``active``, the target in effect at t0) moved along its own velocity from
    its own time, ``p + v dt`` with ``dt = t0 - t_target + tau`` (its acceleration is left out:
    on real logs it is a transient of the trajectory generator, and extrapolating it for 2.5 s
    makes the baseline worse); components the target does not control are the vehicle's own at
    t0. Independent of what the forecaster made of the target (a waypoint flown as a moving
    reference, say). Before any target: the forecaster's default setpoint (station-keeping),
    ``fc.setpoint``."""
    if active is None:
        return np.tile(np.array(fc.setpoint.pos_ned_m, dtype=float), (taus_s.size, 1))
    dt = (fc.t0_ns - active.t_ns) / 1e9 + taus_s
    moved = active.pos_ned_m + dt[:, None] * active.vel_ned_mps
    x0 = np.asarray(fc.x0, dtype=float)[0:3]
    return np.where(np.isfinite(moved), moved, x0)


# -- pairs ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Pairs:
    """The scored (forecast, tau) pairs against one reference, P of them.

    ``forecast`` (P,) index into the recording's forecasts; ``tau`` (P,) index into the
    horizons; ``split`` (P,) index into ``SETPOINT_SPLITS``; ``method`` (P,) index into
    ``FORECAST_METHODS`` (-1: another method); ``block`` (P,) the bootstrap block;
    ``sq`` (P, 5) squared position error norms (m^2) per ``PREDICTORS``; ``skips``: pairs not
    scored, by ``SKIP_REASONS``.
    """

    forecast: np.ndarray
    tau: np.ndarray
    split: np.ndarray
    method: np.ndarray
    block: np.ndarray
    sq: np.ndarray
    skips: dict[str, int]

    def __len__(self) -> int:
        return int(self.forecast.size)


class _SplineCache:
    """Basis rows (K, l) at the taus, per (knots, degree) (forecasts share one basis)."""

    def __init__(self, taus_s: np.ndarray) -> None:
        self.taus_s = taus_s
        self._rows: dict[tuple[bytes, int], np.ndarray] = {}

    def positions(self, fc: Forecast) -> np.ndarray:
        """The forecast's positions (K, 3) m at the taus."""
        key = (np.asarray(fc.knots, dtype=float).tobytes(), int(fc.degree))
        rows = self._rows.get(key)
        if rows is None:
            rows = self._rows[key] = cox_de_boor(fc.knots, fc.degree, self.taus_s)
        return rows @ np.asarray(fc.control_points, dtype=float)[:, 0:3]


def predictions(
    fc: Forecast,
    active: Target | None,
    taus_s: np.ndarray,
    splines: _SplineCache,
    physics: np.ndarray,
) -> np.ndarray:
    """Every predictor's positions (5, K, 3) m at ``taus_s`` (K,), in ``PREDICTORS`` order;
    ``physics`` (K, 3): the closed-loop rollout's (``PhysicsBaseline.positions``)."""
    x0 = np.asarray(fc.x0, dtype=float)
    p0, v0 = x0[0:3], x0[3:6]
    hold = np.tile(p0, (taus_s.size, 1))
    cv = p0 + taus_s[:, None] * v0
    setpoint = setpoint_prediction(fc, active, taus_s)
    return np.stack([splines.positions(fc), hold, cv, setpoint, physics])


def reference_series(recording: Recording, reference: str) -> list[PositionSeries]:
    """Per epoch, the reference positions: ``"truth"``; ``"measured"``: LocalPositionNed, or
    the mapped GPS fixes when the log has no LocalPositionNed at all."""
    if reference == "truth":
        return [PositionSeries.of(s) for s in recording.truth]
    if reference != "measured":
        raise ConfigError(f"no reference {reference!r}; valid: {', '.join(REFERENCES)}")
    use = recording.local if any(recording.local) else recording.gps
    return [PositionSeries.of(s) for s in use]


def measured_source(recording: Recording) -> str:
    """Which measurements the ``"measured"`` reference uses: ``"LocalPositionNed"``,
    ``"GlobalPosition"`` or ``""`` (none)."""
    if any(recording.local):
        return "LocalPositionNed"
    return "GlobalPosition" if any(recording.gps) else ""


def build_pairs(
    recording: Recording,
    reference: str,
    config: EvaluationConfig,
    physics: PhysicsBaseline | np.ndarray | None = None,
) -> Pairs:
    """Every (forecast, tau) pair of the recording scored against ``reference``; ``physics``:
    the closed loop of the physics baseline (default: the reference one), or its positions
    (N, K, 3) for the recording's forecasts, already rolled out."""
    taus_s = np.array(config.horizons_s)
    if not isinstance(physics, np.ndarray):
        physics = (physics or PhysicsBaseline.reference()).positions(
            [fc for _, fc in recording.forecasts], taus_s
        )
    taus_ns = np.round(taus_s * 1e9).astype(np.int64)
    series = reference_series(recording, reference)
    seg = [segments(s, config.max_jump_mps) for s in series]
    targets = [sorted(ts, key=lambda t: t.t_ns) for ts in recording.targets]
    splines = _SplineCache(taus_s)
    block_ns = round(config.bootstrap_block_s * 1e9)
    cols: dict[str, list[Any]] = {k: [] for k in ("forecast", "tau", "split", "method", "block")}
    sq: list[np.ndarray] = []
    skips = dict.fromkeys(SKIP_REASONS, 0)
    for i, (epoch, fc) in enumerate(recording.forecasts):
        if np.any(taus_s > fc.horizon_s + 1e-9):
            raise ConfigError(f"horizons {config.horizons_s} exceed the forecast's {fc.horizon_s}")
        t_ns = fc.t0_ns + taus_ns
        ref, status = interpolate(series[epoch], t_ns, config.max_gap_s)
        jumped = (status == OK) & ~same_segment(series[epoch], seg[epoch], fc.t0_ns, t_ns)
        status[jumped] = JUMP
        for code in (NO_REFERENCE, OUTSIDE, GAP, JUMP):
            skips[SKIP_REASONS[code - 1]] += int(np.sum(status == code))
        ok = np.flatnonzero(status == OK)
        if ok.size == 0:
            continue
        tgt = targets[epoch]
        active = active_target(tgt, fc.t0_ns)
        pred = predictions(fc, active, taus_s, splines, physics[i])  # (5, K, 3)
        err = pred[:, ok] - ref[ok]  # (5, k, 3)
        sq.append(np.sum(err * err, axis=-1).T)  # (k, 5)
        method = FORECAST_METHODS.index(fc.method) if fc.method in FORECAST_METHODS else -1
        block = (epoch << 40) + (fc.t0_ns // block_ns if block_ns > 0 else i)
        for k in ok:
            split = setpoint_split(tgt, fc.t0_ns, fc.t0_ns + int(taus_ns[k]), config.setpoint_tol_m)
            cols["forecast"].append(i)
            cols["tau"].append(int(k))
            cols["split"].append(SETPOINT_SPLITS.index(split))
            cols["method"].append(method)
            cols["block"].append(block)
    arrays = {k: np.array(v, dtype=np.int64) for k, v in cols.items()}
    return Pairs(
        sq=np.concatenate(sq) if sq else np.zeros((0, len(PREDICTORS))),
        skips=skips,
        **arrays,
    )


# -- scores --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HorizonScore:
    """The scores of one horizon in one split: ``n`` pairs; ``rmse`` (m) per predictor;
    ``best``: the baseline with the lowest RMSE; ``ratio`` = RMSE(best) / RMSE(twin) (> 1: the
    twin is better) and its 95 % bootstrap band ``ratio_low`` .. ``ratio_high`` (NaN without
    pairs or resamples)."""

    tau_s: float
    n: int
    rmse: dict[str, float]
    best: str
    ratio: float
    ratio_low: float
    ratio_high: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN as None)."""
        return {
            "tau_s": self.tau_s,
            "n": self.n,
            "rmse_m": {k: _json_float(v) for k, v in self.rmse.items()},
            "best_baseline": self.best or None,
            "ratio_best_over_twin": _json_float(self.ratio),
            "ratio_ci95": [_json_float(self.ratio_low), _json_float(self.ratio_high)],
        }


def _json_float(v: float) -> float | None:
    return round(float(v), 6) if math.isfinite(v) else None


def score_subset(
    sq: np.ndarray, blocks: np.ndarray, tau_s: float, config: EvaluationConfig
) -> HorizonScore:
    """The scores of pairs with squared errors ``sq`` (n, 5) in bootstrap ``blocks`` (n,)."""
    nan = math.nan
    n = int(sq.shape[0])
    if n == 0:
        return HorizonScore(tau_s, 0, dict.fromkeys(PREDICTORS, nan), "", nan, nan, nan)
    sums = sq.sum(axis=0)
    rmse = np.sqrt(sums / n)
    b = 1 + int(np.argmin(rmse[1:]))
    ratio = _ratio(sums[b], sums[0])
    low, high = _bootstrap(sq[:, [0, b]], blocks, config)
    return HorizonScore(
        tau_s,
        n,
        {p: float(r) for p, r in zip(PREDICTORS, rmse, strict=True)},
        PREDICTORS[b],
        ratio,
        low,
        high,
    )


def _ratio(sum_best: float, sum_twin: float) -> float:
    """sqrt(sum_best / sum_twin): the RMSE ratio of equally many pairs."""
    if sum_twin > 0:
        return math.sqrt(sum_best / sum_twin)
    return math.inf if sum_best > 0 else math.nan


def _bootstrap(
    sq2: np.ndarray, blocks: np.ndarray, config: EvaluationConfig
) -> tuple[float, float]:
    """95 % percentile band of RMSE(best) / RMSE(twin) over ``n_boot`` resamples of whole
    blocks; ``sq2`` (n, 2): squared errors of twin and best."""
    if config.n_boot == 0:
        return math.nan, math.nan
    _, inverse = np.unique(blocks, return_inverse=True)
    n_blocks = int(inverse.max()) + 1
    per_block = np.zeros((n_blocks, 2))
    np.add.at(per_block, inverse, sq2)
    rng = np.random.default_rng(config.seed)
    draws = rng.integers(0, n_blocks, size=(config.n_boot, n_blocks))
    weights = np.zeros((config.n_boot, n_blocks))
    np.add.at(weights, (np.arange(config.n_boot)[:, None], draws), 1.0)
    resampled = weights @ per_block  # (n_boot, 2) sums of twin and best
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.sqrt(resampled[:, 1] / resampled[:, 0])
    ratios = ratios[np.isfinite(ratios)]
    if ratios.size == 0:
        return math.nan, math.nan
    low, high = np.percentile(ratios, [2.5, 97.5])
    return float(low), float(high)


def score_pairs(
    pairs: Pairs, config: EvaluationConfig
) -> dict[tuple[str, str], list[HorizonScore]]:
    """Scores per (split, method) in ``SPLITS`` x ``METHODS``, one per horizon."""
    out: dict[tuple[str, str], list[HorizonScore]] = {}
    for split in SPLITS:
        in_split = (
            np.ones(len(pairs), dtype=bool)
            if split == "all"
            else pairs.split == SETPOINT_SPLITS.index(split)
        )
        for method in METHODS:
            sel = (
                in_split
                if method == "all"
                else in_split & (pairs.method == FORECAST_METHODS.index(method))
            )
            rows = []
            for k, tau in enumerate(config.horizons_s):
                m = sel & (pairs.tau == k)
                rows.append(score_subset(pairs.sq[m], pairs.block[m], tau, config))
            out[(split, method)] = rows
    return out


# -- the evaluation ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceScores:
    """The scores against one reference: ``tables[(split, method)]`` a list of
    ``HorizonScore`` per horizon; ``pairs``: pairs scored; ``skips``: pairs skipped, by reason;
    ``source``: what the reference is made of."""

    reference: str
    source: str
    tables: dict[tuple[str, str], list[HorizonScore]]
    pairs: int
    skips: dict[str, int]

    def table(self, split: str = "all", method: str = "all") -> list[HorizonScore]:
        """One table (a HorizonScore per horizon)."""
        if (split, method) not in self.tables:
            raise ConfigError(
                f"no table ({split!r}, {method!r}); splits: {', '.join(SPLITS)}; "
                f"methods: {', '.join(METHODS)}"
            )
        return self.tables[(split, method)]

    def worst_vs_simple(self, split: str = "all") -> float | None:
        """The worst ratio, over the horizons, of the twin's RMSE to the better of constant
        velocity and hold (what the forecaster's guard promises to keep near 1 or below);
        None without pairs."""
        rows = [h for h in self.table(split) if h.n]
        if not rows:
            return None
        return max(h.rmse["twin"] / max(min(h.rmse["cv"], h.rmse["hold"]), 1e-12) for h in rows)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``tables`` keyed ``"<split>/<method>"``."""
        return {
            "reference": self.reference,
            "source": self.source,
            "pairs": self.pairs,
            "skips": dict(self.skips),
            "tables": {
                f"{s}/{m}": [h.to_dict() for h in rows] for (s, m), rows in self.tables.items()
            },
        }


@dataclass(frozen=True)
class LogEvaluation:
    """An evaluated log: ``counts`` (messages, setpoints read, forecasts, operator, fallback,
    epochs, measured positions, ...), ``scores`` per reference present (``"measured"``, and
    ``"truth"`` in simulated logs), ``notes``: what looked wrong (frames that disagree, ...)."""

    counts: dict[str, Any]
    scores: dict[str, ReferenceScores]
    notes: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "counts": dict(self.counts),
            "scores": {k: v.to_dict() for k, v in self.scores.items()},
            "notes": list(self.notes),
        }


def count_run(recording: Recording) -> dict[str, Any]:
    """Counts of a run: input messages, setpoints read (the forecaster's ``targets``),
    forecasts by method, epochs, reference samples."""
    summary = recording.summary
    methods = [fc.method for _, fc in recording.forecasts]
    inputs = summary.get("inputs", {})
    return {
        "messages": int(inputs.get("messages", 0)),
        "setpoints_read": int(summary.get("forecaster", {}).get("targets", 0)),
        "setpoint_targets_used": sum(len(t) for t in recording.targets),
        "forecasts": len(methods),
        "operator": methods.count("operator"),
        "fallback": methods.count("constant-velocity"),
        "disarmed": methods.count("disarmed-hold"),
        "epochs": len(recording.local),
        "local_positions": sum(len(s) for s in recording.local),
        "gps_positions": sum(len(s) for s in recording.gps),
        "gps_before_origin": recording.gps_before_origin,
        "truth_samples": sum(len(s) for s in recording.truth),
        "measured_source": measured_source(recording),
        "origins": [list(o) for o in recording.origins],
        "status": summary.get("status", ""),
    }


def gps_local_offset(recording: Recording, max_gap_s: float = 1.5) -> np.ndarray | None:
    """Median (3,) m of mapped GPS minus interpolated LocalPositionNed at the fixes' times, or
    None when a log lacks either: how far the estimator's origin puts GPS from the local
    frame the measurements use."""
    diffs = []
    for local, gps in zip(recording.local, recording.gps, strict=True):
        if not local or not gps:
            continue
        g = PositionSeries.of(gps)
        ref, status = interpolate(PositionSeries.of(local), g.t_ns, max_gap_s)
        ok = status == OK
        diffs.append(g.pos[ok] - ref[ok])
    if not diffs or sum(len(d) for d in diffs) == 0:
        return None
    return np.median(np.concatenate(diffs), axis=0)


def notes_of(recording: Recording, counts: dict[str, Any], max_gap_s: float) -> list[str]:
    """What looks wrong in a run, one line each."""
    notes = []
    offset = gps_local_offset(recording, max_gap_s)
    if offset is not None and float(np.linalg.norm(offset)) > 5.0:
        notes.append(
            "GPS through the estimator's origin is "
            f"{float(np.linalg.norm(offset)):.1f} m from LocalPositionNed (median N/E/D "
            f"{offset[0]:+.1f} {offset[1]:+.1f} {offset[2]:+.1f} m)"
        )
    if len(recording.origins) > 1:
        notes.append(f"the estimator's origin changed {len(recording.origins) - 1} time(s)")
    if counts["setpoints_read"] and not counts["setpoint_targets_used"]:
        notes.append(
            f"{counts['setpoints_read']} setpoints read but none reached the forecaster as a "
            "local PositionTarget: the held/changed split sees none"
        )
    if counts["forecasts"] and not counts["measured_source"]:
        notes.append("no measured positions: nothing to score against")
    return notes


def evaluate_recording(
    recording: Recording,
    config: EvaluationConfig | None = None,
    physics: PhysicsBaseline | None = None,
) -> LogEvaluation:
    """Scores a recorded run against its measurements and, when present, its truth;
    ``physics``: the closed loop of the physics baseline (default: the reference one)."""
    config = config or EvaluationConfig()
    counts = count_run(recording)
    physics = physics or PhysicsBaseline.reference()
    rolled = physics.positions([fc for _, fc in recording.forecasts], np.array(config.horizons_s))
    counts["physics_baseline"] = physics.name
    counts["physics_diverged"] = physics.diverged
    scores: dict[str, ReferenceScores] = {}
    for reference in REFERENCES:
        if reference == "truth" and not counts["truth_samples"]:
            continue
        pairs = build_pairs(recording, reference, config, rolled)
        source = "TruthState" if reference == "truth" else counts["measured_source"]
        scores[reference] = ReferenceScores(
            reference, source, score_pairs(pairs, config), len(pairs), pairs.skips
        )
    return LogEvaluation(counts, scores, tuple(notes_of(recording, counts, config.max_gap_s)))


def evaluate_log(
    items: Any,
    twin_config: TwinConfig | None = None,
    model_path: str | None = None,
    config: EvaluationConfig | None = None,
    sysid: int | None = None,
) -> LogEvaluation:
    """Runs the twin over ``items`` (a Source, ``Received`` items or records) and scores the
    forecasts of vehicle ``sysid`` (None: the first): ``record_run`` then
    ``evaluate_recording``, with the model's own closed loop as the physics baseline
    (``PhysicsBaseline.for_model``)."""
    recording = record_run(items, twin_config, model_path, sysid)
    return evaluate_recording(recording, config, PhysicsBaseline.for_model(model_path))


# -- text ----------------------------------------------------------------------------------------


def format_table(scores: Sequence[HorizonScore], predictors: Sequence[str] = PREDICTORS) -> str:
    """A text table: one line per horizon with n, the RMSE of each predictor, the best baseline
    and the ratio with its band."""
    head = f"{'tau':>5s} {'n':>6s} " + " ".join(f"{p:>9s}" for p in predictors)
    lines = [head + f" {'best':>9s} {'best/twin':>9s} {'95% band':>15s}"]
    for h in scores:
        vals = " ".join(f"{h.rmse[p]:9.3f}" for p in predictors)
        band = f"[{h.ratio_low:5.2f}, {h.ratio_high:5.2f}]"
        lines.append(
            f"{h.tau_s:5.1f} {h.n:6d} {vals} {h.best or '-':>9s} {h.ratio:9.2f} {band:>15s}"
        )
    return "\n".join(lines)
