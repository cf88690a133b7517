"""A long run in bounded memory: what the twin keeps per forecast stays within a window of the
horizon however long the stream, and the whole pipeline's traced memory stops growing."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from twin.frames import Setpoint
from twin.messages import PositionTarget, TruthState
from twin.operator.bspline import BSplineBasis
from twin.simulator import default_mission, fly
from twin.simulator.source import FlightSource
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.error_tracker import ErrorTracker, ErrorTrackerState
from twin.stream.outputs import Estimate, Forecast
from twin.stream.sink import Sink

MS = 1_000_000
BASIS = BSplineBasis.clamped(50, 3, 2.5)
X0 = np.array([1.0, 2.0, -10.0, 0.5, -0.2, 0.1, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])


def _kept(state: ErrorTrackerState) -> int:
    """Items the tracker holds: pending forecasts, setpoint records, and every sample of the
    series' lists (the shared lists behind the windows, not only the windows)."""
    samples = len(state.estimates._t) + len(state.truth._t)
    return len(state.pending) + len(state.targets) + samples


def test_the_error_tracker_keeps_a_window_however_many_forecasts():
    """20 minutes at 50 Hz, a forecast every 0.1 s (12,000), a target record every 0.2 s and a
    setpoint change every 10 s: the items kept after the first minute never exceed what the
    first minute needed, and every forecast but the last horizon's is realised into the running
    summary."""
    tracker = ErrorTracker()
    state = tracker.init()
    ctrl = np.repeat(X0[None, :], 50, axis=0)
    kept: list[int] = []
    for k in range(60_000):
        t = k * 20 * MS
        if k % 10 == 0:
            sp = Setpoint((float(k // 500), 0.0, -10.0), 0.0)
            state, _ = tracker.step(state, PositionTarget(t, sp.pos_ned_m, sp.yaw_rad))
        if k % 5 == 0:
            state, _ = tracker.step(state, Forecast(t, 2.5, 3, BASIS.knots, ctrl, X0, sp, "t"))
        state, _ = tracker.step(state, Estimate(t, X0, np.eye(12)))
        state, _ = tracker.step(state, TruthState(t, tuple(X0)))
        kept.append(_kept(state))
    first_minute = max(kept[:3000])
    assert max(kept[3000:]) <= first_minute
    assert first_minute <= 2 * (2 * 2.7 * 50 + 64)  # two series (+ their compaction slack)
    stats = state.stats
    assert stats.forecasts == 12_000
    assert stats.evaluated + len(state.pending) == stats.forecasts
    assert len(state.pending) <= 28
    summed = sum(state.summary.count(c, "truth") for c in ("steady", "changed"))
    assert summed == stats.evaluated


class _Count(Sink):
    """Counts forecasts; keeps nothing."""

    def __init__(self) -> None:
        self.forecasts = 0

    def forecast(self, fc, log_ns):
        self.forecasts += 1


@pytest.mark.slow  # ~40 s: tracemalloc slows the pipeline several times
def test_the_pipelines_memory_stops_growing():
    """The real parts over a 3-minute simulated flight: traced memory sampled every 20 s of the
    log; after the first minute it grows by less than 256 KiB (per-forecast records kept for
    the whole run would grow it by ~1 KiB a forecast: over 1 MiB here)."""
    flight = fly(default_mission(seed=5, duration_s=180.0), seed=5)
    sink = _Count()
    pipeline = assemble(TwinConfig(), sink)
    start_ns = int(flight.emissions[0].arrival_ns)
    marks = iter(range(20, 200, 20))
    next_mark = next(marks)
    traced: dict[int, int] = {}

    def on_item(item) -> None:
        nonlocal next_mark
        if item.arrival_ns - start_ns >= next_mark * 1e9:
            traced[next_mark] = tracemalloc.get_traced_memory()[0]
            next_mark = next(marks, 10**9)

    tracemalloc.start()
    try:
        pipeline.run(FlightSource(flight), on_item=on_item)
    finally:
        tracemalloc.stop()
    assert sink.forecasts > 1700
    after_first_minute = [v for t, v in traced.items() if t >= 60]
    assert len(after_first_minute) >= 6
    assert max(after_first_minute) - traced[60] < 256 * 1024
