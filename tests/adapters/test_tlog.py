"""tlog out, read back by pymavlink: zero bad frames, counts, values, arrival times, seq gaps."""

from __future__ import annotations

import json
import struct
from collections import Counter

import numpy as np
import pytest

from twin.adapters.mavlink._pymavlink import mavutil
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.tlog import TlogWriter
from twin.adapters.sim_output import truth_path, write_tlog
from twin.errors import DataError
from twin.messages import AttitudeQuaternion, GlobalPosition, LocalPositionNed


def read_tlog(path):
    """Every message pymavlink reads from a tlog, and its parser's error count."""
    conn = mavutil.mavlink_connection(str(path))
    try:
        msgs = []
        while (msg := conn.recv_match(blocking=False)) is not None:
            msgs.append(msg)
        return msgs, conn.mav.total_receive_errors
    finally:
        conn.close()


def expected_seqs(flight):
    """The seq of each delivered emission: its index in all emissions (dropped ones count)."""
    return [i % 256 for i, e in enumerate(flight.emissions) if not e.dropped]


def test_tlog_reads_back_clean_and_complete(tmp_path, flight):
    path = tmp_path / "f.tlog"
    summary = write_tlog(flight, path)
    msgs, errors = read_tlog(path)

    assert errors == 0
    assert sum(m.get_type() == "BAD_DATA" for m in msgs) == 0
    delivered = list(flight.delivered())
    assert len(msgs) == len(delivered) == summary.total
    encoder = MavlinkEncoder()
    expected = Counter(encoder.to_mavlink(e.msg).get_type() for e in delivered)
    assert Counter(m.get_type() for m in msgs) == expected == Counter(summary.messages)
    assert summary.dropped == sum(e.dropped for e in flight.emissions) > 0
    assert summary.bytes == path.stat().st_size
    # arrival times (µs in the tlog) come back as pymavlink's _timestamp (s)
    for m, e in zip(msgs, delivered, strict=True):
        assert round(m._timestamp * 1e6) == pytest.approx(e.arrival_ns // 1000, abs=1)


def test_tlog_values_roundtrip_within_mavlink_precision(tmp_path, flight):
    path = tmp_path / "f.tlog"
    write_tlog(flight, path)
    msgs, _ = read_tlog(path)
    checked = Counter()
    for m, e in zip(msgs, flight.delivered(), strict=True):
        rec = e.msg
        if isinstance(rec, LocalPositionNed):
            assert m.x == np.float32(rec.pos_ned_m[0])
            assert m.vz == np.float32(rec.vel_ned_mps[2])
            assert m.time_boot_ms == rec.t_ns // 1_000_000
        elif isinstance(rec, GlobalPosition):
            assert abs(m.lat * 1e-7 - rec.lat_deg) <= 0.5e-7 + 1e-12
            assert abs(m.alt * 1e-3 - rec.alt_msl_m) <= 0.5e-3 + 1e-12
        elif isinstance(rec, AttitudeQuaternion):
            assert m.q1 == np.float32(rec.q_wxyz[0])
            assert m.q4 == np.float32(rec.q_wxyz[3])
        else:
            continue
        checked[type(rec).__name__] += 1
    assert set(checked) == {"LocalPositionNed", "GlobalPosition", "AttitudeQuaternion"}


def test_seq_gaps_are_exactly_the_dropped_emissions(tmp_path, make_flight):
    flight = make_flight(cycles=60, drop_every=7, sysid=42, compid=200)  # 480 > 256: seq wraps
    path = tmp_path / "f.tlog"
    write_tlog(flight, path)
    msgs, _ = read_tlog(path)
    assert [m.get_seq() for m in msgs] == expected_seqs(flight)
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(42, 200)}


def test_truth_file_beside_the_tlog(tmp_path, flight):
    path = tmp_path / "run.tlog"
    summary = write_tlog(flight, path)
    assert truth_path(path) == tmp_path / "run.truth.npz"
    assert summary.truth == str(tmp_path / "run.truth.npz")
    with np.load(truth_path(path)) as z:  # allow_pickle defaults to False
        assert z["t_ns"].dtype == np.int64
        np.testing.assert_array_equal(z["t_ns"], flight.truth_t_ns)
        np.testing.assert_array_equal(z["x"], flight.truth_x)
        assert z["setpoints"].shape == (2, 4)
        np.testing.assert_array_equal(z["setpoints"][1], [5.0, -5.0, -2.5, 0.75])
        assert z["setpoint_t_ns"].tolist() == [t for t, _ in flight.setpoints]
        assert z["disturbances"].shape == (1, 6)
        assert int(z["boot_unix_ns"]) == flight.boot_unix_ns
        meta = json.loads(str(z["metadata"]))
    assert meta["mission"] == "hand-built" and meta["sysid"] == 1


def test_tlog_record_layout(tmp_path):
    path = tmp_path / "raw.tlog"
    frame = MavlinkEncoder().frame(LocalPositionNed(0, (1.0, 2.0, 3.0), (0, 0, 0)))
    with TlogWriter(path) as log:
        log.write(frame, 1_700_000_000_123_456_789)
    data = path.read_bytes()
    assert struct.unpack(">Q", data[:8])[0] == 1_700_000_000_123_456  # µs, big-endian
    assert data[8:] == frame


def test_tlog_closes_on_exception_and_keeps_what_was_written(tmp_path):
    path = tmp_path / "broken.tlog"
    frame = MavlinkEncoder().frame(LocalPositionNed(0, (1.0, 2.0, 3.0), (0, 0, 0)))
    writer = TlogWriter(path)
    with pytest.raises(RuntimeError), writer as log:
        log.write(frame, 1_000)
        raise RuntimeError("producer failed")
    assert writer._file is None  # closed
    msgs, errors = read_tlog(path)
    assert [m.get_type() for m in msgs] == ["LOCAL_POSITION_NED"] and errors == 0
    with pytest.raises(DataError, match="not open"):
        writer.write(frame, 2_000)


def test_tlog_stop_request_ends_early_with_a_valid_file(tmp_path, flight):
    path = tmp_path / "stopped.tlog"
    done = []
    summary = write_tlog(flight, path, progress=done.append, should_stop=lambda: sum(done) >= 256)
    assert summary.interrupted
    msgs, errors = read_tlog(path)
    assert errors == 0 and len(msgs) == summary.total < len(list(flight.delivered()))


def test_cannot_create_tlog_in_missing_folder(tmp_path):
    with pytest.raises(DataError, match="cannot create tlog"), TlogWriter(tmp_path / "no" / "x"):
        pass
