"""``TlogSource``: a real ArduPilot log, simulated tlogs, damaged files, the truth beside them.

Inputs are built in tmp_path with the real simulator and writers (see ``_sources_common``).
"""

from __future__ import annotations

import math
import struct
from collections import Counter

import numpy as np
import pytest
from _sources_common import (
    MS,
    REAL_LOG,
    late_messages,
    needs_real_log,
    read_real_log,
    simulated_flight,
    tlog_records,
    write_sim_logs,
)

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.sim_output import truth_path
from twin.adapters.sources import open_source
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    ClockReset,
    GlobalPosition,
    HighresImu,
    LocalPositionNed,
    TruthState,
)


@pytest.fixture(scope="module")
def flight():
    return simulated_flight()


@pytest.fixture(scope="module")
def sim_logs(flight, tmp_path_factory):
    return write_sim_logs(flight, tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="module")
def real_items():
    if not REAL_LOG.is_file():
        pytest.skip(f"the real ArduPilot log is not here ({REAL_LOG})")
    return read_real_log()


# -- the real log -----------------------------------------------------------------------------


@needs_real_log
def test_real_log_reads_fully(real_items):
    source, items = real_items
    s = source.stats
    assert s.messages == 23_894  # as the log's README says
    assert len(s.by_type) == 41
    expected = {
        "ATTITUDE": 888, "LOCAL_POSITION_NED": 807, "GLOBAL_POSITION_INT": 807,
        "GPS_RAW_INT": 799, "RAW_IMU": 795, "SCALED_IMU2": 796, "SYS_STATUS": 796,
        "HEARTBEAT": 199, "SYSTEM_TIME": 811, "PARAM_VALUE": 1147,
        # ArduPilot's own messages, outside the common dialect: SIMSTATE (164), AHRS2 (178)...
        "UNKNOWN_164": 889, "UNKNOWN_178": 889, "UNKNOWN_182": 888,
    }  # fmt: skip
    assert {name: s.by_type[name] for name in expected} == expected
    assert (s.bad_crc, s.bad_bytes, s.invalid, s.untimed) == (0, 0, 0, 0)
    assert (s.duplicated, s.out_of_order, s.stale) == (0, 0, 0)
    # 888 + 807 + 2 x 803 (GPS) + 2 x 795.5 (IMU) + 811 + 199 + 795 POSITION_TARGET_GLOBAL_INT
    assert s.decoded == 6_697
    assert s.unknown == s.messages - s.decoded
    assert s.seq_gaps == 1_200  # frames the ground station never got
    assert source.problems == []
    assert len(items) == s.messages + s.clock_resets
    assert Counter(type(i.record).__name__ for i in items if i.record is not None) == {
        "Attitude": 888, "LocalPositionNed": 807, "GlobalPosition": 807 + 799,
        "HighresImu": 795 + 796, "SystemTime": 811, "Heartbeat": 199, "ClockReset": 1,
        "GlobalPositionTarget": 795,
    }  # fmt: skip


@needs_real_log
def test_real_log_clock_reset_is_detected_once_for_all_streams(real_items):
    source, items = real_items
    assert source.stats.clock_resets == 1
    (k,) = [i for i, item in enumerate(items) if isinstance(item.record, ClockReset)]
    reset = items[k]
    assert reset.key.name == "RAW_IMU"
    assert reset.record == ClockReset(t_ns=610_541_878_000, previous_t_ns=611_541_976_000)
    assert items[k + 1].key == reset.key and items[k + 1].record.t_ns == reset.record.t_ns
    # every timed stream goes back by ~1 s, once, within a few ms of arrival of the reset
    last: dict = {}
    jumps: dict = {}
    for item in items:
        rec = item.record
        if rec is None or isinstance(rec, ClockReset) or item.key.name == "HEARTBEAT":
            continue
        if item.key in last and rec.t_ns < last[item.key]:
            jumps.setdefault(item.key.name, []).append((last[item.key] - rec.t_ns, item.arrival_ns))
        last[item.key] = rec.t_ns
    assert set(jumps) == {
        "RAW_IMU", "SCALED_IMU2", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
        "ATTITUDE", "SYSTEM_TIME", "POSITION_TARGET_GLOBAL_INT",
    }  # fmt: skip
    for name, steps in jumps.items():
        assert len(steps) == 1, name
        back_ns, arrival_ns = steps[0]
        assert 0.99e9 < back_ns < 1.45e9, name
        assert abs(arrival_ns - reset.arrival_ns) < 5 * MS, name


@needs_real_log
def test_real_log_records_are_finite_and_plausible(real_items):
    _, items = real_items
    for item in items:
        rec = item.record
        if isinstance(rec, Attitude):
            assert all(math.isfinite(v) for v in (*rec.rpy_rad, *rec.rates_frd_rps))
            assert -math.pi < rec.rpy_rad[2] <= math.pi
        elif isinstance(rec, LocalPositionNed):
            assert all(math.isfinite(v) for v in (*rec.pos_ned_m, *rec.vel_ned_mps))
            assert max(abs(v) for v in rec.pos_ned_m) < 2_000  # a few hundred m from home
    gps = [i.record for i in items if isinstance(i.record, GlobalPosition)]
    assert all(-35.37 < g.lat_deg < -35.35 and 149.16 < g.lon_deg < 149.17 for g in gps)
    imu = [i.record for i in items if isinstance(i.record, HighresImu) and i.key.name == "RAW_IMU"]
    assert np.median([r.accel_frd_mps2[2] for r in imu]) == pytest.approx(-9.8, abs=0.2)


# -- simulated logs ---------------------------------------------------------------------------


def test_sim_records_match_what_was_sent(sim_logs, flight):
    tlog, _ = sim_logs
    with open_source(tlog, truth=False) as source:
        records = [i.record for i in source if isinstance(i.record, LocalPositionNed)]
    sent = [e.msg for e in flight.delivered() if isinstance(e.msg, LocalPositionNed)]
    assert len(records) == len(sent)
    for got, want in zip(records, sent, strict=True):
        assert got.t_ns == want.t_ns // MS * MS
        assert got.pos_ned_m == pytest.approx(want.pos_ned_m, abs=1e-5)


def test_tlog_truth_is_merged_in_arrival_order(sim_logs, flight):
    tlog, _ = sim_logs
    with open_source(tlog) as source:
        items = list(source)
    truth = [i for i in items if isinstance(i.record, TruthState)]
    assert [t.record.t_ns for t in truth] == flight.truth_t_ns.tolist()
    assert np.array_equal(np.array([t.record.x for t in truth]), flight.truth_x)
    arrivals = [i.arrival_ns for i in items]
    assert arrivals == sorted(arrivals)
    assert all(t.key.name == "TRUTH" for t in truth)


def test_duplicated_and_swapped_records(tmp_path, sim_logs, flight):
    data = sim_logs[0].read_bytes()
    recs = tlog_records(data)
    chunks = [data[o : o + n] for o, n in recs]
    att = [
        k
        for k, c in enumerate(chunks)
        if c[8] == 0xFD and c[8 + 7] == mavlink.MAVLINK_MSG_ID_ATTITUDE
    ]
    a, b = att[10], att[11]
    chunks.insert(a + 1, chunks[a])  # the same frame twice
    b += 1
    chunks[b], chunks[b + 1] = chunks[b + 1], chunks[b]  # not always the same stream: just order
    c, d = att[20] + 1, att[21] + 1
    chunks[c], chunks[d] = chunks[d], chunks[c]  # two ATTITUDE messages swapped
    path = tmp_path / "d.tlog"
    path.write_bytes(b"".join(chunks))
    with open_source(path, truth=False) as source:
        kept = list(source)
    assert source.stats.duplicated == 1
    assert source.stats.out_of_order == late_messages(flight) + 1
    with open_source(path, truth=False, keep_dropped=True) as source:
        everything = list(source)
    dropped = source.stats.duplicated + source.stats.out_of_order
    assert len(everything) == len(kept) + dropped
    assert len(everything) == source.stats.messages


# -- damaged files ----------------------------------------------------------------------------


def test_flipped_crc_bytes_are_counted_and_the_rest_is_decoded(tmp_path, sim_logs):
    data = bytearray(sim_logs[0].read_bytes())
    recs = tlog_records(bytes(data))
    hit = recs[50:1000:97]
    for offset, length in hit:
        data[offset + length - 1] ^= 0x5A  # the CRC's high byte
    path = tmp_path / "crc.tlog"
    path.write_bytes(bytes(data))
    with open_source(path, truth=False) as source:
        items = list(source)
    s = source.stats
    assert s.bad_crc == len(hit)
    assert s.bad_bytes == sum(n for _, n in hit)
    assert s.messages == len(recs) - len(hit)
    assert len(items) == s.messages - s.out_of_order
    assert s.seq_gaps >= len(hit)  # the lost frames show as gaps too


def test_garbage_between_records_is_skipped(tmp_path, sim_logs):
    data = sim_logs[0].read_bytes()
    recs = tlog_records(data)
    cut = recs[300][0]
    garbage = bytes((7 * k + 1) % 250 for k in range(97))  # no 0xFD / 0xFE in it
    path = tmp_path / "g.tlog"
    path.write_bytes(data[:cut] + garbage + data[cut:] + garbage[:5])
    with open_source(path, truth=False) as source:
        list(source)
    assert source.stats.messages == len(recs)
    assert source.stats.bad_bytes == len(garbage) + 5
    assert source.stats.bad_crc == 0


def test_corrupt_length_byte_resyncs(tmp_path, sim_logs):
    data = bytearray(sim_logs[0].read_bytes())
    recs = tlog_records(bytes(data))
    offset, length = recs[123]
    data[offset + 9] = 255  # payload length: the frame now seems to run far past its end
    path = tmp_path / "len.tlog"
    path.write_bytes(bytes(data))
    with open_source(path, truth=False) as source:
        list(source)
    assert source.stats.messages == len(recs) - 1
    assert source.stats.bad_bytes == length


def test_truncated_tlog_reads_everything_before_the_cut(tmp_path, sim_logs):
    data = sim_logs[0].read_bytes()
    recs = tlog_records(data)
    offset, length = recs[700]
    path = tmp_path / "t.tlog"
    path.write_bytes(data[: offset + length // 2])
    with open_source(path, truth=False) as source:
        list(source)
    assert source.stats.messages == 700
    assert source.stats.bad_bytes == length // 2
    assert any("truncated" in p for p in source.problems)


def test_nan_fields_in_a_tlog_never_reach_a_record(tmp_path):
    enc = MavlinkEncoder()
    frames = []
    for k in range(10):
        roll = math.nan if k % 3 == 0 else 0.1
        frames.append(
            enc.frame(mavlink.MAVLink_attitude_message(1000 + 20 * k, roll, 0, 0, 0, 0, 0))
        )
        q = [math.nan, 0, 0, 0] if k == 4 else [1.0, 0, 0, 0]
        frames.append(
            enc.frame(
                mavlink.MAVLink_attitude_quaternion_message(1000 + 20 * k, *q, 0, 0, 0, [0] * 4)
            )
        )
    path = tmp_path / "nan.tlog"
    path.write_bytes(
        b"".join(struct.pack(">Q", 1_700_000_000_000_000 + k) + f for k, f in enumerate(frames))
    )
    with open_source(path) as source:
        records = [i.record for i in source if i.record is not None]
    assert source.stats.invalid == 4 + 1
    assert len(records) == 20 - 5
    for r in records:
        assert isinstance(r, Attitude | AttitudeQuaternion)
        values = r.rpy_rad if isinstance(r, Attitude) else r.q_wxyz
        assert all(math.isfinite(v) for v in values)


# -- the truth beside a tlog ------------------------------------------------------------------


def test_truth_file_beside_a_tlog_can_be_ignored(sim_logs):
    assert truth_path(sim_logs[0]).is_file()
    with open_source(sim_logs[0], truth=False) as source:
        assert not any(isinstance(i.record, TruthState) for i in source)


def test_a_damaged_truth_file_is_skipped_and_said(tmp_path, sim_logs):
    tlog = tmp_path / "f.tlog"
    tlog.write_bytes(sim_logs[0].read_bytes())
    truth_path(tlog).write_bytes(b"PK\x03\x04 not really a zip")
    with open_source(tlog) as source:
        items = list(source)
    assert items and not any(isinstance(i.record, TruthState) for i in items)
    assert len(source.problems) == 1 and "truth skipped" in source.problems[0]


JOINED = REAL_LOG.parent / "arducopter-4.1-sessions-joined.tlog"


@pytest.mark.skipif(not JOINED.exists(), reason=f"{JOINED} is absent")
def test_joined_sessions_are_counted_and_never_mixed():
    """Three recordings in one tlog (arrival times jump back ~520 s twice): two sessions after
    the first, each behind exactly one clock reset, and no message of a new session is judged
    against the old one's stream times (nothing dropped as stale or out of order)."""
    with open_source(JOINED) as source:
        items = list(source)
    s = source.stats
    assert s.sessions == 2 and s.clock_resets == 2
    assert s.stale == 0 and s.out_of_order == 0
    resets = [i for i in items if isinstance(i.record, ClockReset)]
    assert len(resets) == 2
    assert all(r.record.previous_t_ns > 500 * 10**9 for r in resets)
