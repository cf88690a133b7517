"""The streaming pipeline over a real simulated flight, with the real parts and shipped model."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.messages import ClockReset
from twin.simulator import default_mission, fly
from twin.simulator.source import FlightSource
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.pipeline import PipelineConfig
from twin.stream.sink import FanOut, Sink
from twin.stream.source import Received

DURATION_S = 12.0


@pytest.fixture(scope="module")
def flight():
    return fly(default_mission(seed=3, duration_s=DURATION_S), seed=3)


class Recorder(Sink):
    """Keeps everything it is given (a real sink: the console and MCAP sinks do the same calls)."""

    def __init__(self) -> None:
        self.items: list[Received] = []
        self.estimates, self.forecasts, self.errors, self.notes, self.snapshots = [], [], [], [], []
        self.summaries: list[dict] = []

    def received(self, item):
        self.items.append(item)

    def estimate(self, est, log_ns):
        self.estimates.append((est, log_ns))

    def forecast(self, fc, log_ns):
        self.forecasts.append((fc, log_ns))

    def forecast_error(self, err, log_ns):
        self.errors.append(err)

    def note(self, t_ns, log_ns, level, text):
        self.notes.append((level, text))

    def stats(self, snapshot, log_ns):
        self.snapshots.append(snapshot)

    def finish(self, summary):
        self.summaries.append(summary)


def _run(flight, config=None, **kwargs):
    rec = Recorder()
    source = FlightSource(flight)
    summary = assemble(config or TwinConfig(), rec).run(source, **kwargs)
    return rec, summary, source


def test_a_replay_forecasts_at_the_configured_rate_and_realises_errors(flight):
    rec, summary, source = _run(flight)
    assert summary["status"] == "complete"
    assert rec.summaries == [summary]
    dropped = sum(summary["inputs"][k] for k in ("duplicated", "out_of_order", "stale"))
    assert len(rec.items) == summary["items"] == source.size_hint - dropped
    span = summary["autopilot_span_s"]
    assert span == pytest.approx(DURATION_S, abs=0.5)
    assert summary["forecasts"] == len(rec.forecasts)
    assert abs(summary["forecasts"] - 10 * span) <= 3
    # every forecast whose 2.5 s horizon ended inside the flight is realised
    assert summary["errors"] == len(rec.errors)
    assert summary["forecasts"] - 30 <= summary["errors"] <= summary["forecasts"]
    # estimates are handed over at 50 Hz of autopilot time, forecasts come from estimates
    t = np.array([e.t_ns for e, _ in rec.estimates])
    assert np.all(np.diff(t) >= 20_000_000 - 1)
    assert len(t) == pytest.approx(50 * span, rel=0.05)
    first_fc = rec.forecasts[0][0]
    assert first_fc.control_points.shape == (50, 12)
    assert summary["error_summary"]["steady"]["count"] > 0
    assert summary["inputs"]["decoded"] > 0 and summary["estimator"]


def test_forecasts_beat_constant_velocity_on_a_steady_setpoint(flight):
    _, summary, _ = _run(flight)
    steady = summary["error_summary"]["steady"]
    twin = steady["twin_vs_truth"]["position"][-1]
    cv = steady["cv_vs_truth"]["position"][-1]
    assert twin < cv / 2  # the full-size bench asks 3x over several flights


def test_replay_is_deterministic(flight):
    a, _, _ = _run(flight)
    b, _, _ = _run(flight)
    assert len(a.forecasts) == len(b.forecasts)
    for (fa, la), (fb, lb) in zip(a.forecasts, b.forecasts, strict=True):
        assert fa.t0_ns == fb.t0_ns and la == lb
        assert np.array_equal(fa.control_points, fb.control_points)


def test_stats_snapshots_come_once_per_period(flight):
    rec, summary, _ = _run(flight, TwinConfig(pipeline=PipelineConfig(stats_period_s=2.0)))
    running = [s for s in rec.snapshots if s["status"] == "running"]
    assert len(running) == pytest.approx(DURATION_S / 2.0, abs=1.5)
    assert rec.snapshots[-1] is summary  # the final summary is the last snapshot
    counts = [s["inputs"]["messages"] for s in running]
    assert counts == sorted(counts)


def test_a_stop_request_ends_the_run_cleanly(flight):
    stop = threading.Event()
    seen = []

    def on_item(item):
        seen.append(item)
        if len(seen) == 500:
            stop.set()

    rec, summary, _ = _run(flight, stop=stop, on_item=on_item)
    assert summary["status"] == "stopped"
    assert summary["items"] == 500 and len(rec.items) == 500
    assert rec.summaries == [summary]


class Exploding(Sink):
    def __init__(self, after: int, exc: BaseException) -> None:
        self.after, self.exc, self.n = after, exc, 0

    def received(self, item):
        self.n += 1
        if self.n == self.after:
            raise self.exc


@pytest.mark.parametrize(
    ("exc", "status"), [(RuntimeError("disk full"), "error"), (KeyboardInterrupt(), "interrupted")]
)
def test_every_sink_is_finished_when_a_stage_fails(flight, exc, status):
    rec = Recorder()
    pipe = assemble(TwinConfig(), FanOut([rec, Exploding(300, exc)]))
    with pytest.raises(type(exc)):
        pipe.run(FlightSource(flight))
    assert len(rec.summaries) == 1
    assert rec.summaries[0]["status"] == status


def test_a_clock_reset_restarts_without_crashing(flight):
    items = list(FlightSource(flight))
    half = len(items) // 2
    last_t = max(i.record.t_ns for i in items[:half] if i.record is not None)
    # the second half replayed again as if the autopilot rebooted: its clock starts over
    shift = items[half].record.t_ns if items[half].record is not None else 0
    reset = Received(items[half].arrival_ns, items[half].key, ClockReset(shift, last_t))

    class Spliced:
        stats = FlightSource(flight).stats
        describe = "spliced"

        def __iter__(self):
            yield from items[:half]
            yield reset
            yield from items[half:]

    rec = Recorder()
    summary = assemble(TwinConfig(), rec).run(Spliced())
    assert summary["status"] == "complete"
    assert any("clock reset" in text for _, text in rec.notes)
    assert summary["forecasts"] > 0


def test_pipeline_config_is_checked():
    with pytest.raises(ConfigError):
        PipelineConfig(estimate_rate_hz=-1)
    with pytest.raises(ConfigError):
        PipelineConfig(stats_period_s=0)


def test_every_record_reaches_its_parts_in_stream_order(flight):
    """The tracker gets every estimate (after its forecast, if one came of it), forecast,
    truth sample and setpoint target; subclasses of the record types go the same way."""
    from twin.messages import PositionTarget, TruthState
    from twin.stream.outputs import Estimate, Forecast

    class Truth2(TruthState):  # a subclass: dispatched as a TruthState
        pass

    items = list(FlightSource(flight))
    items = [
        Received(i.arrival_ns, i.key, Truth2(i.record.t_ns, i.record.x), i.raw, i.seq)
        if type(i.record) is TruthState and k % 2
        else i
        for k, i in enumerate(items)
    ]

    class Listed:
        stats = FlightSource(flight).stats
        describe = "listed"

        def __iter__(self):
            return iter(items)

    rec = Recorder()
    pipe = assemble(TwinConfig(), rec)
    seen = []
    step = pipe.tracker.step
    pipe.tracker.step = lambda state, item: (seen.append(item), step(state, item))[1]
    summary = pipe.run(Listed())
    kinds = [type(x) for x in seen]
    truths = [i.record for i in items if isinstance(i.record, TruthState)]
    assert [x for x in seen if isinstance(x, TruthState)] == truths
    assert kinds.count(Truth2) == sum(type(t) is Truth2 for t in truths) > 0
    assert kinds.count(Estimate) == summary["estimates"] > 0
    assert kinds.count(Forecast) == summary["forecasts"] == len(rec.forecasts)
    assert kinds.count(PositionTarget) == sum(isinstance(i.record, PositionTarget) for i in items)
    for k, x in enumerate(seen):  # a forecast is tracked right before the estimate it came from
        if isinstance(x, Forecast):
            assert isinstance(seen[k + 1], Estimate) and seen[k + 1].t_ns == x.t0_ns
