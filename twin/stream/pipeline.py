"""The streaming twin: Source -> Estimator -> Forecaster -> ErrorTracker -> Sinks
(docs/architecture.md §2), one twin per vehicle.

One loop for replay and live. Every record goes to the twin of its vehicle (its stream's system
id; ``twin.stream.vehicles`` decides in the sources which components are vehicles): each
vehicle has its own estimator, forecaster and error tracker state, opened at its first record,
and writes to its own view of the sinks (``Sink.vehicle``). The first vehicle is the primary:
its figures are the summary's top level, as in a single-vehicle run; ``summary["vehicles"]``
has every twin's. Truth (the simulator's, one vehicle) goes to the primary; the ``ClockReset``
of a new recording session (``SESSION_KEY``) to every twin. On a live link a vehicle silent
for ``vehicle_timeout_s`` is closed: its pending errors are written, its summary is kept, and
it gets a new twin if it comes back. The parts are passed in and keep explicit state
(``init()`` -> state, ``step(state, item)`` -> (state, output)), so a run is deterministic for a
given input. The loop never raises past its sinks without finishing them: ``Sink.finish`` gets
the summary whatever happens (end of input, a stop request, Ctrl-C, an error).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

from twin.errors import ConfigError
from twin.geodesy import geodetic_to_ned
from twin.messages import (
    ClockReset,
    GlobalPositionTarget,
    Heartbeat,
    PositionTarget,
    StreamRecord,
    TruthState,
)
from twin.stream.error_tracker import last_horizon_position
from twin.stream.latency import LatencyHistogram
from twin.stream.outputs import Estimate, Forecast, ForecastError
from twin.stream.sink import Sink
from twin.stream.source import SESSION_KEY, Received, Source


class EstimatorLike(Protocol):
    def init(self) -> Any: ...
    def step(self, state: Any, record: StreamRecord) -> tuple[Any, Estimate | None]: ...
    def counts(self, state: Any) -> dict[str, Any]: ...


class ForecasterLike(Protocol):
    model_id: str

    def init(self) -> Any: ...
    def step(self, state: Any, item: Any) -> tuple[Any, Forecast | None]: ...
    def counts(self, state: Any) -> dict[str, Any]: ...


class TrackerLike(Protocol):
    def init(self) -> Any: ...
    def step(self, state: Any, item: Any) -> tuple[Any, list[ForecastError]]: ...
    def finish(self, state: Any) -> tuple[Any, list[ForecastError]]: ...
    def summary(self, state: Any) -> dict[str, Any]: ...
    def counts(self, state: Any) -> dict[str, Any]: ...


@dataclass(frozen=True)
class PipelineConfig:
    """How outputs are paced.

    ``estimate_rate_hz``: estimates handed to sinks per second of autopilot time (every
    estimate still drives the forecaster and the error tracker; 0 = hand over every one);
    ``stats_period_s``: seconds of input time between ``/twin/stats`` snapshots;
    ``vehicle_timeout_s``: on a live source, a vehicle whose records stop for this long
    (arrival time) has its twin closed (checked at each snapshot).
    """

    estimate_rate_hz: float = 50.0
    stats_period_s: float = 1.0
    vehicle_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if not self.estimate_rate_hz >= 0:
            raise ConfigError(f"estimate_rate_hz must be >= 0, got {self.estimate_rate_hz}")
        if not self.stats_period_s > 0:
            raise ConfigError(f"stats_period_s must be > 0, got {self.stats_period_s}")
        if not self.vehicle_timeout_s > 0:
            raise ConfigError(f"vehicle_timeout_s must be > 0, got {self.vehicle_timeout_s}")


class Pipeline:
    """Runs parts over a source into a sink; ``run`` returns the final summary."""

    def __init__(
        self,
        estimator: EstimatorLike,
        forecaster: ForecasterLike,
        tracker: TrackerLike,
        sink: Sink,
        config: PipelineConfig | None = None,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.estimator = estimator
        self.forecaster = forecaster
        self.tracker = tracker
        self.sink = sink
        self.config = config or PipelineConfig()
        self._wall_ns = wall_clock_ns

    def run(
        self,
        source: Source,
        *,
        stop: threading.Event | None = None,
        on_item: Callable[[Received], None] | None = None,
    ) -> dict[str, Any]:
        """Runs to the end of ``source`` (or until ``stop`` is set); returns the summary.

        ``on_item`` is called after each input item (progress bars). Latency (input arrival to
        forecast written) is measured on live sources (``source.live``); processing time per
        forecast on every source.
        """
        run = _Run(self, source)
        status = "error"
        try:
            for item in source:
                run.step(item)
                if on_item is not None:
                    on_item(item)
                if stop is not None and stop.is_set():
                    status = "stopped"
                    break
            else:
                status = "stopped" if stop is not None and stop.is_set() else "complete"
            run.finish_tracker()
        except KeyboardInterrupt:
            status = "interrupted"
            raise
        finally:
            summary = run.summary(status)
            self.sink.stats(summary, run.last_log_ns)
            self.sink.finish(summary)
        return summary


_perf_ns = time.perf_counter_ns

#: What ``_Run.step`` does with a record, by type.
_MEASUREMENT, _TRUTH, _CLOCK_RESET, _TARGET, _GLOBAL_TARGET, _STATUS = range(6)


def _kind_of(record_type: type) -> int:
    """The kind of a record type (subclasses count as their base, checked in this order)."""
    if issubclass(record_type, TruthState):
        return _TRUTH
    if issubclass(record_type, ClockReset):
        return _CLOCK_RESET
    if issubclass(record_type, PositionTarget):
        return _TARGET
    if issubclass(record_type, GlobalPositionTarget):
        return _GLOBAL_TARGET
    if issubclass(record_type, Heartbeat):
        return _STATUS
    return _MEASUREMENT


_STEPS_ESTIMATOR: dict[type, bool] = {}


def steps_estimator(record_type: type) -> bool:
    """Whether the pipeline hands records of this type to the estimator (measurements and
    clock resets; not truth or setpoints): what a reader running the estimator for the
    pipeline (``adapters.process_source``) must do the same way."""
    found = _STEPS_ESTIMATOR.get(record_type)
    if found is None:
        found = _STEPS_ESTIMATOR[record_type] = _kind_of(record_type) in (
            _MEASUREMENT,
            _CLOCK_RESET,
            _STATUS,
        )
    return found


#: Truth records kept for the primary twin while none is open yet (the first of a simulated
#: log can come before the vehicle's first message).
_EARLY_TRUTH = 4096


class _Run:
    """The mutable bookkeeping of one ``Pipeline.run``: the input, the twins (one ``_Lane`` per
    vehicle), the statistics ticks."""

    def __init__(self, pipe: Pipeline, source: Source) -> None:
        self.pipe = pipe
        self.source = source
        self.live = bool(getattr(source, "live", False))
        self.items = 0
        self.last_log_ns = 0
        self.first_log_ns: int | None = None
        self.next_stats_ns: int | None = None
        self.started_wall_ns = time.perf_counter_ns()
        cfg = pipe.config
        self.stats_period_ns = int(cfg.stats_period_s * 1e9)
        self.timeout_ns = int(cfg.vehicle_timeout_s * 1e9)
        self.estimate_period_ns = int(1e9 / cfg.estimate_rate_hz) if cfg.estimate_rate_hz else 0
        #: the open twins by system id, and the closed ones (in the order they closed)
        self.lanes: dict[int, _Lane] = {}
        self.closed: list[_Lane] = []
        self.primary_sysid: int | None = None
        self._early_truth: deque[tuple[TruthState, int]] = deque(maxlen=_EARLY_TRUTH)
        self._blank: _Lane | None = None
        self._received = pipe.sink.received
        self._kinds: dict[type, int] = {}

    # -- one input item -----------------------------------------------------------------------

    def step(self, item: Received) -> None:
        t_start = _perf_ns()
        arrival = item.arrival_ns
        self.items += 1
        self.last_log_ns = arrival
        if self.first_log_ns is None:
            self.first_log_ns = arrival
            self.next_stats_ns = arrival + self.stats_period_ns
        self._received(item)
        record = item.record
        if record is not None:
            kind = self._kinds.get(type(record))
            if kind is None:
                kind = self._kinds[type(record)] = _kind_of(type(record))
            lane = self.lanes.get(item.key.sysid)
            if lane is not None:
                lane.step(record, kind, arrival, t_start)
            else:
                self._unrouted(item, record, kind, arrival, t_start)
        if self.next_stats_ns is not None and arrival >= self.next_stats_ns:
            if self.live and self.lanes:
                self._close_silent(arrival)
            if len(self.lanes) > 1:
                self._link_frames(arrival)
            self._tell_origins(arrival)
            self.pipe.sink.stats(self.summary("running"), arrival)
            self.next_stats_ns = arrival + self.stats_period_ns

    def _unrouted(
        self, item: Received, record: StreamRecord, kind: int, arrival: int, t_start: int
    ) -> None:
        """A record with no open twin: truth (to the primary), a session's clock reset (to
        every twin), or the first record of a vehicle (which gets its twin)."""
        if kind == _TRUTH:
            primary = self.lanes.get(self.primary_sysid) if self.primary_sysid is not None else None
            if primary is None:
                self._early_truth.append((record, arrival))  # type: ignore[arg-type]
            else:
                primary.step(record, kind, arrival, t_start)
            return
        if item.key == SESSION_KEY:
            for lane in list(self.lanes.values()):
                lane.step(record, kind, arrival, t_start)
            return
        if kind == _CLOCK_RESET:  # a vehicle without a twin yet: nothing to restart
            return
        sysid = item.key.sysid
        if self.primary_sysid is None:
            self.primary_sysid = sysid
        lane = self.lanes[sysid] = _Lane(self, sysid, sysid == self.primary_sysid)
        if lane.primary:
            while self._early_truth:
                truth, at = self._early_truth.popleft()
                lane.step(truth, _TRUTH, at, t_start)
        lane.step(record, kind, arrival, t_start)

    def _link_frames(self, arrival_ns: int) -> None:
        """Tells each other vehicle's sink view where its local frame lies in the primary's,
        from the geodetic origins of their filters (when the estimator knows them)."""
        origin_of = getattr(self.pipe.estimator, "origin", None)
        primary = self.lanes.get(self.primary_sysid) if self.primary_sysid is not None else None
        if origin_of is None or primary is None:
            return
        reference = origin_of(primary.est_state)
        if reference is None:
            return
        for lane in self.lanes.values():
            if lane is primary:
                continue
            origin = origin_of(lane.est_state)
            if origin is not None:
                ned = geodetic_to_ned(*origin, reference)
                offset = (float(ned[0]), float(ned[1]), float(ned[2]))
                lane.sink.frame_origin(offset, lane.last_t_ns, arrival_ns)

    def _tell_origins(self, arrival_ns: int) -> None:
        """Tells each twin's sink view the geodetic origin of its filter's local frame when
        it is first known and whenever it changes (map viewers place the vehicle with it)."""
        origin_of = getattr(self.pipe.estimator, "origin", None)
        if origin_of is None:
            return
        for lane in self.lanes.values():
            origin = origin_of(lane.est_state)
            if origin is not None and origin != lane.told_origin:
                lane.told_origin = origin
                lane.sink.geodetic_origin(origin, lane.last_t_ns, arrival_ns)

    def _close_silent(self, arrival_ns: int) -> None:
        for lane in [v for v in self.lanes.values() if arrival_ns - v.last_ns > self.timeout_ns]:
            del self.lanes[lane.sysid]
            lane.finish_tracker(arrival_ns)
            lane.status = "closed"
            self.closed.append(lane)
            silent = (arrival_ns - lane.last_ns) / 1e9
            self.pipe.sink.note(
                lane.last_t_ns,
                arrival_ns,
                "warning",
                f"vehicle {lane.sysid} silent for {silent:.1f} s: its twin is closed after "
                f"{lane.estimates:,} estimates, {lane.forecasts:,} forecasts, "
                f"{lane.errors:,} realised errors{_headline(lane)}",
            )

    # -- end ----------------------------------------------------------------------------------

    def finish_tracker(self) -> None:
        for lane in self.lanes.values():
            lane.finish_tracker(self.last_log_ns)

    def twins(self) -> list[_Lane]:
        """Every twin of the run, closed and open, in the order they were opened."""
        return sorted([*self.closed, *self.lanes.values()], key=lambda lane: lane.opened)

    def primary(self) -> _Lane:
        """The primary vehicle's twin (its latest, if it was closed and came back), or a blank
        one when no vehicle has been seen."""
        lane = self.lanes.get(self.primary_sysid) if self.primary_sysid is not None else None
        if lane is None:
            closed = [v for v in self.closed if v.sysid == self.primary_sysid]
            lane = closed[-1] if closed else None
        if lane is None:
            if self._blank is None:
                self._blank = _Lane(self, -1, True, sink=Sink())
            lane = self._blank
        return lane

    def summary(self, status: str) -> dict[str, Any]:
        pipe = self.pipe
        wall_s = (time.perf_counter_ns() - self.started_wall_ns) / 1e9
        primary = self.primary()
        span_s = primary.span_s()
        twins = self.twins()
        inputs = self.source.stats.as_dict()
        figures = primary.figures()
        return {
            "status": status,
            "source": getattr(self.source, "describe", type(self.source).__name__),
            "live": self.live,
            "model_id": pipe.forecaster.model_id,
            "items": self.items,
            "autopilot_span_s": figures.pop("autopilot_span_s"),
            "wall_s": round(wall_s, 3),
            "items_per_s": round(self.items / wall_s, 1) if wall_s > 0 else None,
            "x_realtime": round(span_s / wall_s, 2) if wall_s > 0 and span_s > 0 else None,
            "inputs": inputs,
            **figures,
            "latency": LatencyHistogram.merged([v.latency for v in twins]).as_dict(),
            "processing": LatencyHistogram.merged([v.processing for v in twins]).as_dict(),
            "config": asdict(pipe.config),
            "vehicles": [v.summary(inputs) for v in twins],
        }


def _headline(lane: _Lane) -> str:
    """'; position RMSE at the last horizon twin X m vs constant velocity Y m' when known."""
    found = last_horizon_position(lane.pipe.tracker.summary(lane.tr_state))
    if found is None:
        return ""
    reference, twin, cv = found
    return (
        f"; position RMSE at the last horizon (vs {reference}) twin {twin:.3f} m, "
        f"constant velocity {cv:.3f} m"
    )


class _Lane:
    """One vehicle's twin within a run: its parts' states, its counts, its sink view."""

    def __init__(self, run: _Run, sysid: int, primary: bool, sink: Sink | None = None) -> None:
        pipe = self.pipe = run.pipe
        self.sysid = sysid
        self.primary = primary
        self.status = "open"
        self.opened = run.items  # the input item that opened it
        self.live = run.live
        self.est_state = pipe.estimator.init()
        self.fc_state = pipe.forecaster.init()
        self.tr_state = pipe.tracker.init()
        self.latency = LatencyHistogram()
        self.processing = LatencyHistogram()
        self.records = 0
        self.estimates = 0
        self.estimates_written = 0
        self.forecasts = 0
        self.errors = 0
        self.targets_unlocalised = 0
        self.last_ns = 0  # arrival of its latest record
        self.last_t_ns = 0  # autopilot time of its latest record
        self.told_origin: tuple[float, float, float] | None = None  # (see _tell_origins)
        self.next_estimate_ns: int | None = None
        self.epoch_span_ns = 0  # autopilot time covered by finished clock epochs
        self.epoch_first_ns: int | None = None
        self.epoch_last_ns: int | None = None
        self.estimate_period_ns = run.estimate_period_ns
        view = pipe.sink.vehicle(sysid, primary) if sink is None else sink
        self.sink = view
        # the per-item path looks nothing up twice: bound methods
        self._estimate_out = view.estimate
        self._forecast_out = view.forecast
        self._error_out = view.forecast_error
        self._note = pipe.sink.note
        self._estimator_step = pipe.estimator.step
        self._forecaster_step = pipe.forecaster.step
        self._tracker_step = pipe.tracker.step
        self._wall_ns = pipe._wall_ns
        #: measurement types the forecaster also wants (the guard scores on measured positions)
        self._forecaster_measures = getattr(pipe.forecaster, "measurement_types", frozenset())

    def step(self, record: Any, kind: int, arrival: int, t_start: int) -> None:
        """One record of this vehicle (of ``kind``), arrived at ``arrival``."""
        self.records += 1
        self.last_ns = arrival
        if kind == _CLOCK_RESET:
            self._autopilot_time(record)
            self._clock_reset(record, arrival)
            return
        t = self.last_t_ns = record.t_ns  # _autopilot_time, inline: this runs per item
        if self.epoch_first_ns is None:
            self.epoch_first_ns = t
        if self.epoch_last_ns is None or t > self.epoch_last_ns:
            self.epoch_last_ns = t
        if kind == _MEASUREMENT:
            self._measure(record, arrival, t_start)
        elif kind == _STATUS:  # the estimator counts it; the forecaster reads armed
            self._measure(record, arrival, t_start)
            self.fc_state, _ = self._forecaster_step(self.fc_state, record)
        elif kind == _TRUTH:
            self._track(record, arrival)
        else:  # a position target
            if kind == _GLOBAL_TARGET:
                record = self._localise(record)
            if record is not None:
                self.fc_state, _ = self._forecaster_step(self.fc_state, record)
                self._track(record, arrival)

    def _localise(self, target: GlobalPositionTarget) -> PositionTarget | None:
        """A global target in the estimator's local frame; None (counted) before it has an
        origin, or with an estimator that cannot map one."""
        localise = getattr(self.pipe.estimator, "localise_target", None)
        local = None if localise is None else localise(self.est_state, target)
        if local is None:
            self.targets_unlocalised += 1
        return local

    def _measure(self, record: StreamRecord, arrival_ns: int, t_start: int) -> None:
        if self._forecaster_measures and type(record) in self._forecaster_measures:
            self.fc_state, _ = self._forecaster_step(self.fc_state, record)
        self.est_state, est = self._estimator_step(self.est_state, record)
        if est is None:
            return
        self.estimates += 1
        self.fc_state, fc = self._forecaster_step(self.fc_state, est)
        if fc is not None:  # the forecast goes out first: its latency is the one that counts
            self._forecast_out(fc, arrival_ns)
            self.forecasts += 1
            now = _perf_ns()
            self.processing.add(now - t_start)
            if self.live:
                self.latency.add(self._wall_ns() - arrival_ns)
        if self.next_estimate_ns is None or est.t_ns >= self.next_estimate_ns:
            self._estimate_out(est, arrival_ns)
            self.estimates_written += 1
            self.next_estimate_ns = est.t_ns + self.estimate_period_ns
        if fc is not None:
            self._track(fc, arrival_ns)
        self.tr_state, errors = self._tracker_step(self.tr_state, est)
        if errors:
            self._emit(errors, arrival_ns)

    def _track(self, item: Any, log_ns: int) -> None:
        self.tr_state, errors = self._tracker_step(self.tr_state, item)
        if errors:
            self._emit(errors, log_ns)

    def _emit(self, errors: list[ForecastError], log_ns: int) -> None:
        for err in errors:
            self._error_out(err, log_ns)
        self.errors += len(errors)

    def _clock_reset(self, record: ClockReset, log_ns: int) -> None:
        pipe = self.pipe
        self.est_state, _ = pipe.estimator.step(self.est_state, record)
        self.fc_state, _ = pipe.forecaster.step(self.fc_state, record)
        self._track(record, log_ns)
        self.next_estimate_ns = None
        who = "" if self.primary else f"vehicle {self.sysid}: "
        self._note(
            record.t_ns,
            log_ns,
            "warning",
            f"{who}autopilot clock reset: {record.previous_t_ns / 1e9:.3f} s -> "
            f"{record.t_ns / 1e9:.3f} s; filter restarted its time base",
        )

    def _autopilot_time(self, record: StreamRecord) -> None:
        t = record.t_ns
        if isinstance(record, ClockReset):
            if self.epoch_first_ns is not None and self.epoch_last_ns is not None:
                self.epoch_span_ns += self.epoch_last_ns - self.epoch_first_ns
            self.epoch_first_ns = self.epoch_last_ns = None
            return
        if self.epoch_first_ns is None:
            self.epoch_first_ns = t
        if self.epoch_last_ns is None or t > self.epoch_last_ns:
            self.epoch_last_ns = t

    def finish_tracker(self, log_ns: int) -> None:
        """The errors of the forecasts still pending, written at ``log_ns``."""
        self.tr_state, errors = self.pipe.tracker.finish(self.tr_state)
        self._emit(errors, log_ns)

    def span_s(self) -> float:
        span = self.epoch_span_ns
        if self.epoch_first_ns is not None and self.epoch_last_ns is not None:
            span += self.epoch_last_ns - self.epoch_first_ns
        return span / 1e9

    def figures(self) -> dict[str, Any]:
        """What this twin did: the summary's per-vehicle part."""
        pipe = self.pipe
        return {
            "autopilot_span_s": round(self.span_s(), 3),
            "estimates": self.estimates,
            "estimates_written": self.estimates_written,
            "estimator": pipe.estimator.counts(self.est_state),
            "forecasts": self.forecasts,
            "forecaster": pipe.forecaster.counts(self.fc_state),
            "targets_unlocalised": self.targets_unlocalised,
            "errors": self.errors,
            "tracker": pipe.tracker.counts(self.tr_state),
            "error_summary": pipe.tracker.summary(self.tr_state),
        }

    def summary(self, inputs: dict[str, Any]) -> dict[str, Any]:
        """``figures`` with who the vehicle is (``sysid``, its ``component`` and ``mav_type``
        by HEARTBEAT, its ``messages``), ``primary``, ``status`` and its latencies."""
        prefix = f"{self.sysid}:"
        types = inputs.get("vehicle_types", {})
        by_component = inputs.get("by_component", {})
        component = next((c for c in types if c.startswith(prefix)), f"{prefix}1")
        # an onboard log (DataFlash, ULog) is one vehicle: every message is its own
        messages = by_component.get(component, 0) if by_component else inputs.get("messages", 0)
        return {
            "sysid": self.sysid,
            "component": component,
            "mav_type": types.get(component),
            "primary": self.primary,
            "status": self.status,
            "messages": messages,
            "records": self.records,
            **self.figures(),
            "latency": self.latency.as_dict(),
            "processing": self.processing.as_dict(),
        }
