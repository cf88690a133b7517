"""The streaming twin: Source -> Estimator -> Forecaster -> ErrorTracker -> Sinks
(docs/architecture.md §2).

One loop for replay and live. The parts are passed in and keep explicit state
(``init()`` -> state, ``step(state, item)`` -> (state, output)), so a run is deterministic for a
given input. The loop never raises past its sinks without finishing them: ``Sink.finish`` gets
the summary whatever happens (end of input, a stop request, Ctrl-C, an error).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

from twin.errors import ConfigError
from twin.messages import (
    ClockReset,
    GlobalPositionTarget,
    Heartbeat,
    PositionTarget,
    StreamRecord,
    TruthState,
)
from twin.stream.latency import LatencyHistogram
from twin.stream.outputs import Estimate, Forecast, ForecastError
from twin.stream.sink import Sink
from twin.stream.source import Received, Source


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
    ``stats_period_s``: seconds of input time between ``/twin/stats`` snapshots.
    """

    estimate_rate_hz: float = 50.0
    stats_period_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.estimate_rate_hz >= 0:
            raise ConfigError(f"estimate_rate_hz must be >= 0, got {self.estimate_rate_hz}")
        if not self.stats_period_s > 0:
            raise ConfigError(f"stats_period_s must be > 0, got {self.stats_period_s}")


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


class _Run:
    """The mutable bookkeeping of one ``Pipeline.run``."""

    def __init__(self, pipe: Pipeline, source: Source) -> None:
        self.pipe = pipe
        self.source = source
        self.live = bool(getattr(source, "live", False))
        self.est_state = pipe.estimator.init()
        self.fc_state = pipe.forecaster.init()
        self.tr_state = pipe.tracker.init()
        self.latency = LatencyHistogram()
        self.processing = LatencyHistogram()
        self.estimates = 0
        self.estimates_written = 0
        self.forecasts = 0
        self.errors = 0
        self.items = 0
        self.targets_unlocalised = 0
        self.last_log_ns = 0
        self.first_log_ns: int | None = None
        self.next_stats_ns: int | None = None
        self.next_estimate_ns: int | None = None
        self.epoch_span_ns = 0  # autopilot time covered by finished clock epochs
        self.epoch_first_ns: int | None = None
        self.epoch_last_ns: int | None = None
        self.started_wall_ns = time.perf_counter_ns()
        cfg = pipe.config
        self.stats_period_ns = int(cfg.stats_period_s * 1e9)
        self.estimate_period_ns = int(1e9 / cfg.estimate_rate_hz) if cfg.estimate_rate_hz else 0
        # the per-item path looks nothing up twice: bound methods and a kind per record type
        self._received = pipe.sink.received
        self._estimate_out = pipe.sink.estimate
        self._forecast_out = pipe.sink.forecast
        self._error_out = pipe.sink.forecast_error
        self._estimator_step = pipe.estimator.step
        self._forecaster_step = pipe.forecaster.step
        self._tracker_step = pipe.tracker.step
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
            if kind == _CLOCK_RESET:
                self._autopilot_time(record)
                self._clock_reset(record, arrival)
            else:
                t = record.t_ns  # _autopilot_time, inline: this runs per item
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
        if self.next_stats_ns is not None and arrival >= self.next_stats_ns:
            self.pipe.sink.stats(self.summary("running"), arrival)
            self.next_stats_ns = arrival + self.stats_period_ns

    def _localise(self, target: GlobalPositionTarget) -> PositionTarget | None:
        """A global target in the estimator's local frame; None (counted) before it has an
        origin, or with an estimator that cannot map one."""
        localise = getattr(self.pipe.estimator, "localise_target", None)
        local = None if localise is None else localise(self.est_state, target)
        if local is None:
            self.targets_unlocalised += 1
        return local

    def _measure(self, record: StreamRecord, arrival_ns: int, t_start: int) -> None:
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
                self.latency.add(self.pipe._wall_ns() - arrival_ns)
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
        pipe.sink.note(
            record.t_ns,
            log_ns,
            "warning",
            f"autopilot clock reset: {record.previous_t_ns / 1e9:.3f} s -> "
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

    # -- end ----------------------------------------------------------------------------------

    def finish_tracker(self) -> None:
        self.tr_state, errors = self.pipe.tracker.finish(self.tr_state)
        for err in errors:
            self.pipe.sink.forecast_error(err, self.last_log_ns)
        self.errors += len(errors)

    def span_s(self) -> float:
        span = self.epoch_span_ns
        if self.epoch_first_ns is not None and self.epoch_last_ns is not None:
            span += self.epoch_last_ns - self.epoch_first_ns
        return span / 1e9

    def summary(self, status: str) -> dict[str, Any]:
        pipe = self.pipe
        wall_s = (time.perf_counter_ns() - self.started_wall_ns) / 1e9
        span_s = self.span_s()
        return {
            "status": status,
            "source": getattr(self.source, "describe", type(self.source).__name__),
            "live": self.live,
            "model_id": pipe.forecaster.model_id,
            "items": self.items,
            "autopilot_span_s": round(span_s, 3),
            "wall_s": round(wall_s, 3),
            "items_per_s": round(self.items / wall_s, 1) if wall_s > 0 else None,
            "x_realtime": round(span_s / wall_s, 2) if wall_s > 0 and span_s > 0 else None,
            "inputs": self.source.stats.as_dict(),
            "estimates": self.estimates,
            "estimates_written": self.estimates_written,
            "estimator": pipe.estimator.counts(self.est_state),
            "forecasts": self.forecasts,
            "forecaster": pipe.forecaster.counts(self.fc_state),
            "targets_unlocalised": self.targets_unlocalised,
            "errors": self.errors,
            "tracker": pipe.tracker.counts(self.tr_state),
            "error_summary": pipe.tracker.summary(self.tr_state),
            "latency": self.latency.as_dict(),
            "processing": self.processing.as_dict(),
            "config": asdict(pipe.config),
        }
