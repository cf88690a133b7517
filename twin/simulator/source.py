"""A simulated flight as a ``twin.stream.source.Source``: the same stream a log of it would give.

Items come in arrival order: the delivered telemetry (through the same ``Sequencer`` as every
other source) with the truth merged in by its time on the ground-station clock, so tests,
benchmarks and replays run the pipeline without any file or socket.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from twin.messages import Heartbeat, TruthState
from twin.simulator.flight import SimulatedFlight
from twin.simulator.sensors import STREAMS
from twin.stream.sequencer import Sequencer
from twin.stream.source import Received, SourceStats, StreamKey

_NAMES: dict[type, str] = {record_type: name for name, record_type in STREAMS.items()}
TRUTH_KEY = StreamKey(0, 0, "TRUTH")


class FlightSource:
    """Iterates a ``SimulatedFlight`` once; ``truth=False`` leaves the truth out."""

    live = False

    def __init__(self, flight: SimulatedFlight, truth: bool = True) -> None:
        self.flight = flight
        self.truth = truth
        self.stats = SourceStats()
        self.describe = f"simulated flight ({len(flight.emissions):,} messages)"
        self.size_hint = sum(1 for _ in flight.delivered()) + (
            len(flight.truth_t_ns) if truth else 0
        )

    def _truth(self) -> Iterator[Received]:
        t = np.asarray(self.flight.truth_t_ns, dtype=np.int64)
        for k in range(len(t)):
            record = TruthState(int(t[k]), tuple(float(v) for v in self.flight.truth_x[k]))
            yield Received(int(t[k]) + self.flight.boot_unix_ns, TRUTH_KEY, record)

    def __iter__(self) -> Iterator[Received]:
        f = self.flight
        sequencer = Sequencer(self.stats)
        truth = self._truth() if self.truth else iter(())
        next_truth = next(truth, None)
        for seq, e in enumerate(f.emissions):
            if e.dropped:
                continue
            while next_truth is not None and next_truth.arrival_ns <= e.arrival_ns:
                yield next_truth
                next_truth = next(truth, None)
            key = StreamKey(f.sysid, f.compid, _NAMES[type(e.msg)])
            self.stats.by_type[key.name] += 1
            t_ns = None if isinstance(e.msg, Heartbeat) else e.msg.t_ns
            verdict = sequencer.admit(key, t_ns, seq % 256, e.msg, e.arrival_ns)
            if verdict.reset is not None:
                yield Received(e.arrival_ns, key, verdict.reset)
            if verdict.keep:
                self.stats.decoded += 1
                yield Received(e.arrival_ns, key, e.msg, None, seq % 256)
        while next_truth is not None:
            yield next_truth
            next_truth = next(truth, None)

    def close(self) -> None:
        """Nothing to release."""
