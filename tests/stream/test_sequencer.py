"""The sequencer: per-stream duplicates, reordering, clock resets with stale streams, seq gaps."""

from __future__ import annotations

import math

import pytest

from twin.errors import ConfigError
from twin.messages import Attitude, ClockReset, HighresImu, LocalPositionNed
from twin.stream.sequencer import (
    DUPLICATE,
    OUT_OF_ORDER,
    STALE,
    Sequencer,
    same_record,
)
from twin.stream.source import SourceStats, StreamKey

MS = 1_000_000
ATT = StreamKey(1, 1, "ATTITUDE")
POS = StreamKey(1, 1, "LOCAL_POSITION_NED")
GPS = StreamKey(1, 1, "GPS_RAW_INT")
OTHER_ATT = StreamKey(2, 1, "ATTITUDE")  # another vehicle: its own clock


def att(t_ns: int, roll: float = 0.0) -> Attitude:
    return Attitude(t_ns, (roll, 0.0, 0.0), (0.0, 0.0, 0.0))


def pos(t_ns: int) -> LocalPositionNed:
    return LocalPositionNed(t_ns, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))


class Feed:
    """Feeds a Sequencer and keeps what passes (with the resets emitted), arrival = index."""

    def __init__(self, **kwargs) -> None:
        self.stats = SourceStats()
        self.seq = Sequencer(self.stats, **kwargs)
        self.out: list = []
        self.arrival = 0

    def __call__(self, key, t_ns, record=None, seq=-1, arrival_ns=None):
        self.arrival = self.arrival + MS if arrival_ns is None else arrival_ns
        rec = record if record is not None else (att(t_ns) if t_ns is not None else None)
        verdict = self.seq.admit(key, t_ns, seq, rec, self.arrival)
        if verdict.reset is not None:
            self.out.append(verdict.reset)
        if verdict.keep:
            self.out.append((key.name, t_ns))
        return verdict


def test_in_order_streams_pass_and_cross_stream_order_does_not_matter():
    feed = Feed()
    # GPS lags attitude by ~120 ms in arrival: normal, not out of order
    for k in range(20):
        feed(ATT, 1000 * MS + k * 20 * MS)
        if k >= 6:
            feed(GPS, 1000 * MS + (k - 6) * 20 * MS)
    assert len(feed.out) == 20 + 14
    assert feed.stats.out_of_order == feed.stats.duplicated == feed.stats.clock_resets == 0


def test_duplicate_same_time_and_same_record_is_dropped_nan_fields_included():
    feed = Feed()
    imu = HighresImu(5 * MS, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), *[math.nan] * 3)
    key = StreamKey(1, 1, "HIGHRES_IMU")
    assert feed(key, 5 * MS, imu).keep
    twin = HighresImu(5 * MS, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), *[math.nan] * 3)
    verdict = feed(key, 5 * MS, twin)  # NaN != NaN, yet the same record
    assert not verdict.keep and verdict.reason == DUPLICATE
    assert feed.stats.duplicated == 1


def test_same_time_different_record_is_kept():
    feed = Feed()
    assert feed(ATT, 5 * MS, att(5 * MS, 0.1)).keep
    assert feed(ATT, 5 * MS, att(5 * MS, 0.2)).keep
    assert feed.stats.duplicated == 0


def test_small_backward_step_is_out_of_order():
    feed = Feed()
    feed(ATT, 1000 * MS)
    feed(ATT, 1020 * MS)
    verdict = feed(ATT, 1010 * MS)
    assert not verdict.keep and verdict.reason == OUT_OF_ORDER
    assert feed(ATT, 1040 * MS).keep
    assert feed.stats.out_of_order == 1
    assert feed.stats.clock_resets == 0


def test_clock_reset_marks_other_streams_stale_until_they_jump_back():
    feed = Feed()
    for k in range(10):  # old epoch: both streams near 611.5 s
        feed(ATT, 611_000 * MS + k * 50 * MS)
        feed(POS, 611_000 * MS + k * 50 * MS)
    # the attitude stream jumps back 1 s: a reset, emitted before the message
    verdict = feed(ATT, 610_500 * MS)
    assert verdict.keep
    assert verdict.reset == ClockReset(t_ns=610_500 * MS, previous_t_ns=611_450 * MS)
    assert feed.out[-2:] == [verdict.reset, ("ATTITUDE", 610_500 * MS)]
    # the position stream still delivers two old-epoch messages: stale, dropped
    assert feed(POS, 611_500 * MS).reason == STALE
    assert feed(POS, 611_550 * MS).reason == STALE
    feed(ATT, 610_550 * MS)
    # then it jumps back too: kept, and no second reset
    assert feed(POS, 610_540 * MS).keep
    assert feed(POS, 610_600 * MS).keep
    assert feed.stats.clock_resets == 1
    assert feed.stats.stale == 2
    assert feed.stats.out_of_order == 0
    assert sum(isinstance(x, ClockReset) for x in feed.out) == 1


def test_reset_of_one_vehicle_leaves_another_alone():
    feed = Feed()
    feed(ATT, 611_000 * MS)
    feed(OTHER_ATT, 611_000 * MS)
    feed(ATT, 600_000 * MS)  # vehicle 1 reboots
    assert feed(OTHER_ATT, 611_020 * MS).keep  # vehicle 2 is not stale
    assert feed.stats.stale == 0


def test_pending_streams_are_released_after_the_grace_period():
    feed = Feed(stale_grace_ns=5_000 * MS)
    feed(ATT, 611_000 * MS, arrival_ns=0)
    feed(POS, 611_000 * MS, arrival_ns=0)
    feed(ATT, 600_000 * MS, arrival_ns=1_000 * MS)  # reset
    assert feed(POS, 611_050 * MS, arrival_ns=2_000 * MS).reason == STALE
    # 5 s of arrival later the position stream, never jumped back, is judged on its own again
    assert feed(POS, 611_100 * MS, arrival_ns=6_500 * MS).keep
    assert feed.stats.stale == 1
    # and its own later jump back is then a reset of its own
    assert feed(POS, 601_000 * MS, arrival_ns=7_000 * MS).reset is not None
    assert feed.stats.clock_resets == 2


def test_messages_without_own_time_are_kept_unjudged():
    feed = Feed()
    hb = StreamKey(1, 1, "HEARTBEAT")
    assert feed(hb, None, seq=0).keep
    assert feed(hb, None, seq=1).keep
    assert feed.stats.duplicated == 0


@pytest.mark.parametrize(
    ("seqs", "lost"),
    [
        ([0, 1, 2, 3], 0),
        ([253, 254, 255, 0, 1], 0),  # wraps at 256
        ([10, 13], 2),
        ([250, 3], 8),  # 251..255 and 0..2 lost across the wrap
        ([5, 5, 6], 0),  # the same frame twice: no loss
    ],
)
def test_seq_gaps(seqs, lost):
    feed = Feed()
    for s in seqs:
        feed(ATT, None, seq=s)
    assert feed.stats.seq_gaps == lost


def test_seq_is_followed_per_component():
    feed = Feed()
    for s in range(5):
        feed(StreamKey(1, 1, "ATTITUDE"), None, seq=s)
        feed(StreamKey(1, 2, "ATTITUDE"), None, seq=100 + s)
    assert feed.stats.seq_gaps == 0


def test_same_record_treats_nan_as_equal_and_types_apart():
    a = att(1, math.nan)
    assert same_record(a, att(1, math.nan))
    assert not same_record(a, att(1, 0.0))
    assert not same_record(att(1), pos(1))
    assert same_record(None, None)


@pytest.mark.parametrize("kwargs", [{"reset_threshold_ns": 0}, {"stale_grace_ns": -1}])
def test_bad_settings_are_config_errors(kwargs):
    with pytest.raises(ConfigError):
        Sequencer(SourceStats(), **kwargs)


def test_a_new_session_starts_every_stream_afresh_behind_one_reset():
    f = Feed()
    for k in range(5):
        f(ATT, 100 * MS + k * MS, seq=k)
        f(POS, 100 * MS + k * MS, record=pos(100 * MS + k * MS), seq=k + 10)
    gaps = f.stats.seq_gaps
    reset = f.seq.new_session(20 * MS)
    assert reset == ClockReset(20 * MS, 104 * MS)
    assert f.stats.sessions == 1 and f.stats.clock_resets == 1
    # the new session's streams are judged on their own: no stale drops, no seq gap, no reset
    f(POS, 20 * MS, record=pos(20 * MS), seq=200)
    f(ATT, 21 * MS, seq=201)
    assert f.stats.stale == 0 and f.stats.seq_gaps == gaps and f.stats.clock_resets == 1
    assert f.seq.new_session(None) == ClockReset(0, 21 * MS)
    empty = Feed()
    assert empty.seq.new_session(5) is None and empty.stats.sessions == 1
