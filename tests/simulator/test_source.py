"""The simulator as a Source: arrival order, truth merged in, the sequencer's counts."""

from __future__ import annotations

from twin.messages import TruthState
from twin.simulator import default_mission, fly
from twin.simulator.source import TRUTH_KEY, FlightSource


def test_items_come_in_arrival_order_with_truth_merged_in():
    flight = fly(default_mission(seed=1, duration_s=5.0), seed=1)
    source = FlightSource(flight)
    items = list(source)
    arrivals = [i.arrival_ns for i in items]
    assert arrivals == sorted(arrivals)
    truth = [i for i in items if isinstance(i.record, TruthState)]
    assert len(truth) == len(flight.truth_t_ns)
    assert all(i.key == TRUTH_KEY for i in truth)
    delivered = sum(1 for _ in flight.delivered())
    stats = source.stats
    assert stats.messages == delivered
    assert len(items) - len(truth) == delivered - stats.out_of_order - stats.duplicated
    assert stats.seq_gaps == sum(1 for e in flight.emissions if e.dropped)


def test_truth_can_be_left_out():
    flight = fly(default_mission(seed=1, duration_s=3.0), seed=1)
    assert not any(isinstance(i.record, TruthState) for i in FlightSource(flight, truth=False))
