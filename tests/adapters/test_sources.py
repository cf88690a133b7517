"""``open_source``: a real ArduPilot log, simulated tlog/MCAP/UDP/TCP, and damaged input.

Inputs are built in tmp_path with the real simulator and writers; live links use real sockets on
127.0.0.1 with ephemeral ports.
"""

from __future__ import annotations

import _thread
import dataclasses
import json
import math
import random
import socket
import struct
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from twin.adapters._pymavlink import mavlink
from twin.adapters.mavlink_encode import MavlinkEncoder
from twin.adapters.mavlink_schema import message_to_json, schema_for
from twin.adapters.mcap_mavlink import McapMavlinkWriter
from twin.adapters.sim_output import truth_path, write_mcap, write_tlog
from twin.adapters.sources import (
    FILE_SOURCES,
    LINK_SOURCES,
    McapSource,
    TlogSource,
    convert_to_mcap,
    open_source,
)
from twin.adapters.udp import UdpSender
from twin.errors import ConfigError, DataError
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    ClockReset,
    GlobalPosition,
    HighresImu,
    LocalPositionNed,
    TruthState,
)
from twin.simulator import default_mission, fly
from twin.source import Source

REPO = Path(__file__).resolve().parents[2]
REAL_LOG = REPO.parent / "shared" / "data" / "ardupilot-sitl-vtol.tlog"
needs_real_log = pytest.mark.skipif(
    not REAL_LOG.is_file(),
    reason=f"the real ArduPilot log is not here ({REAL_LOG}); see ../shared/data/README.md",
)
MS = 1_000_000


# -- helpers ----------------------------------------------------------------------------------


def comparable(record):
    """A record as a plain tuple with NaN replaced, so == compares (NaN != NaN otherwise)."""
    if record is None:
        return None

    def value(v):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        if isinstance(v, tuple):
            return tuple(value(x) for x in v)
        return v

    fields = dataclasses.fields(record)
    return (type(record).__name__, *(value(getattr(record, f.name)) for f in fields))


def stream(source) -> list:
    """(key, record) of every item of a source, comparable."""
    with source:
        return [(item.key, comparable(item.record)) for item in source]


def tlog_records(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of each record (8-byte time + frame) of an undamaged tlog."""
    out, pos = [], 0
    while pos < len(data):
        stx, n, flags = data[pos + 8], data[pos + 9], data[pos + 10]
        length = 8 + (12 + n + (13 if flags & 1 else 0) if stx == 0xFD else 8 + n)
        out.append((pos, length))
        pos += length
    return out


def late_messages(flight) -> int:
    """Delivered messages that arrive after a later one of their stream (latency jitter): the
    sequencer drops these as out of order. HEARTBEAT borrows its time and is never judged."""
    newest: dict = {}
    late = 0
    for e in flight.delivered():
        name = type(e.msg).__name__
        if name == "Heartbeat":
            continue
        if e.msg.t_ns < newest.get(name, -1):
            late += 1
        newest[name] = max(newest.get(name, -1), e.msg.t_ns)
    return late


def delivered_counts(flight) -> Counter:
    enc = MavlinkEncoder()
    return Counter(enc.to_mavlink(e.msg).get_type() for e in flight.delivered())


@pytest.fixture(scope="module")
def flight():
    return fly(default_mission(seed=0, duration_s=10.0), seed=0)


@pytest.fixture(scope="module")
def sim_logs(flight, tmp_path_factory):
    folder = tmp_path_factory.mktemp("sim")
    write_tlog(flight, folder / "f.tlog")
    write_mcap(flight, folder / "f.mcap")
    return folder / "f.tlog", folder / "f.mcap"


@pytest.fixture(scope="module")
def real_items():
    if not REAL_LOG.is_file():
        pytest.skip(f"the real ArduPilot log is not here ({REAL_LOG})")
    with open_source(REAL_LOG) as source:
        items = list(source)
    return source, items


# -- the real log -------------------------------------------------------------------------------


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
    assert s.decoded == 5_902  # 888 + 807 + 2 x 803 (GPS) + 2 x 795.5 (IMU) + 811 + 199
    assert s.unknown == s.messages - s.decoded
    assert s.seq_gaps == 1_200  # frames the ground station never got
    assert source.problems == []
    assert len(items) == s.messages + s.clock_resets
    assert Counter(type(i.record).__name__ for i in items if i.record is not None) == {
        "Attitude": 888, "LocalPositionNed": 807, "GlobalPosition": 807 + 799,
        "HighresImu": 795 + 796, "SystemTime": 811, "Heartbeat": 199, "ClockReset": 1,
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
        "ATTITUDE", "SYSTEM_TIME",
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


@needs_real_log
def test_real_log_converts_to_mcap_and_reads_back_the_same(tmp_path, real_items):
    source, items = real_items
    out = tmp_path / "vtol.mcap"
    summary = convert_to_mcap(REAL_LOG, out)
    assert summary.total == 23_894 and len(summary.written) == 41
    with open_source(out) as back:
        back_items = list(back)
    assert [(i.key, comparable(i.record)) for i in back_items] == [
        (i.key, comparable(i.record)) for i in items
    ]
    assert back.stats.as_dict() == source.stats.as_dict()
    # arrival: the tlog's µs are the MCAP's log_time
    assert [i.arrival_ns for i in back_items] == [i.arrival_ns for i in items]


# -- simulated logs ---------------------------------------------------------------------------


def test_sim_tlog_and_mcap_give_identical_streams(sim_logs, flight):
    tlog, mcap = sim_logs
    with open_source(tlog) as a, open_source(mcap) as b:
        got_a = [(i.key, comparable(i.record)) for i in a]
        got_b = [(i.key, comparable(i.record)) for i in b]
    assert got_a == got_b
    assert a.stats.as_dict() == b.stats.as_dict()
    s = a.stats
    assert dict(s.by_type) == dict(delivered_counts(flight))
    dropped = sum(e.dropped for e in flight.emissions)
    assert dropped > 0
    assert s.seq_gaps == dropped  # every simulated loss shows as a sequence gap
    assert (s.bad_crc, s.bad_bytes, s.invalid, s.clock_resets, s.duplicated) == (0,) * 5
    assert s.out_of_order == late_messages(flight) > 0  # the simulated link reorders a few
    assert s.decoded + s.untimed == s.messages  # only a HEARTBEAT before any time is untimed
    truth = [r for _, r in got_a if r is not None and r[0] == "TruthState"]
    assert len(truth) == len(flight.truth_t_ns)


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


def test_sources_satisfy_the_source_protocol(sim_logs):
    for path in sim_logs:
        with open_source(path) as source:
            check: Source = source
            assert isinstance(check.describe, str) and not source.live
            assert source.size_hint is not None and source.size_hint > 0
            n = sum(1 for _ in source)
            assert n == pytest.approx(source.size_hint, rel=0.01)
            assert sum(1 for _ in source) == 0  # single pass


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


def _small_chunk_mcap(path: Path, tlog: Path) -> int:
    """The tlog's messages as an MCAP with small chunks (so a cut loses only the tail)."""
    with TlogSource(tlog).open() as source, McapMavlinkWriter(path, chunk_size=4096) as out:
        n = 0
        for item in source:
            if item.raw is not None:
                out.write(item.raw, item.arrival_ns)
                n += 1
    return n


def test_truncated_mcap_reads_what_is_readable(tmp_path, sim_logs):
    full = tmp_path / "full.mcap"
    total = _small_chunk_mcap(full, sim_logs[0])
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with open_source(cut) as source:
        items = list(source)
    assert 0 < source.stats.messages < total
    assert len(items) == source.stats.messages
    assert source.stats.bad_bytes > 0
    assert len(source.problems) == 1 and "truncated" in source.problems[0]
    # cut inside the first chunk: nothing readable, one clear error
    cut.write_bytes(data[:200])
    with pytest.raises(DataError, match="no messages readable"), open_source(cut) as source:
        list(source)


def _json_mcap(path: Path, payloads: list[bytes]) -> None:
    """An MCAP with one ATTITUDE channel carrying the given JSON payloads."""
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        schema = schema_for("ATTITUDE")
        sid = w.register_schema("mavlink.ATTITUDE", "jsonschema", json.dumps(schema).encode())
        cid = w.register_channel("/mavlink/1/1/ATTITUDE", "json", sid)
        for k, data in enumerate(payloads):
            w.add_message(cid, log_time=10**18 + k, data=data, publish_time=0, sequence=k)
        w.finish()


def test_invalid_json_and_bad_fields_in_mcap_are_counted_and_skipped(tmp_path):
    good = message_to_json(mavlink.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0))
    missing = dict(good)
    del missing["roll"]
    payloads = [
        json.dumps(good).encode(),
        b"{not json",
        b"\xff\xfe",
        json.dumps([1, 2]).encode(),
        json.dumps(missing).encode(),
        json.dumps(good | {"roll": "abc"}).encode(),
        json.dumps(good | {"time_boot_ms": 1020, "roll": None}).encode(),  # NaN roll
        json.dumps(good | {"time_boot_ms": 1040}).encode(),
    ]
    path = tmp_path / "j.mcap"
    _json_mcap(path, payloads)
    with open_source(path) as source:
        records = [i.record for i in source if i.record is not None]
    assert source.stats.by_type["ATTITUDE"] == len(payloads)
    assert source.stats.invalid == 6
    assert source.stats.decoded == 2
    assert [r.t_ns for r in records] == [1000 * MS, 1040 * MS]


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


@pytest.mark.parametrize("suffix", sorted(FILE_SOURCES))
def test_empty_file_is_one_clear_error(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    path.touch()
    with pytest.raises(DataError, match="is empty") as err:
        open_source(path)
    assert "\n" not in str(err.value)


def test_random_bytes_are_one_clear_error(tmp_path):
    blob = random.Random(7).randbytes(50_000)
    tlog = tmp_path / "noise.tlog"
    tlog.write_bytes(blob)
    with pytest.raises(DataError, match="no MAVLink frames"), open_source(tlog) as source:
        list(source)
    assert source.stats.bad_bytes == len(blob)
    mcap = tmp_path / "noise.mcap"
    mcap.write_bytes(blob)
    with pytest.raises(DataError, match="not an MCAP file"):
        open_source(mcap)


def test_mcap_with_a_tlog_inside_is_one_clear_error(tmp_path, sim_logs):
    path = tmp_path / "wrong.mcap"
    path.write_bytes(sim_logs[0].read_bytes())
    with pytest.raises(DataError, match="not an MCAP file"):
        open_source(path)


@pytest.mark.parametrize(
    ("spec", "error", "match"),
    [
        ("nowhere/flight.tlog", DataError, "no such file"),
        ("flight.csv", ConfigError, "cannot tell what"),
        ("serial:/dev/ttyUSB0", ConfigError, "unknown link type 'serial'"),
        ("udp:notaport", ConfigError, "not a number"),
        ("udpout:14550", ConfigError, "HOST:PORT"),
        ("tcp:127.0.0.1:99999", ConfigError, "0..65535"),
    ],
)
def test_bad_specs_are_one_line_errors_listing_the_valid_forms(spec, error, match):
    with pytest.raises(error, match=match) as err:
        open_source(spec)
    assert "\n" not in str(err.value)
    if error is ConfigError and "tcp" not in spec:
        assert "udp:PORT" in str(err.value)


def test_a_directory_is_one_clear_error(tmp_path):
    folder = tmp_path / "logs.tlog"
    folder.mkdir()
    with pytest.raises(DataError, match="is a directory"):
        open_source(folder)
    with pytest.raises(DataError, match="is a directory"):
        open_source(tmp_path)


def test_unknown_option_lists_the_valid_ones(sim_logs):
    with pytest.raises(ConfigError, match=r"unknown source option.*idle_timeout_s"):
        open_source(sim_logs[0], idle_timeout=1.0)


def test_registries_cover_the_documented_forms():
    assert set(LINK_SOURCES) == {"udp", "udpin", "udpout", "tcp", "tcpin"}
    assert {".tlog": TlogSource, ".mcap": McapSource} == FILE_SOURCES


# -- live links ------------------------------------------------------------------------------


def _send_frames(target: str, frames: list[bytes]) -> threading.Thread:
    def run() -> None:
        time.sleep(0.05)
        with UdpSender(target) as udp:
            for k, frame in enumerate(frames):
                udp.send(frame)
                if k % 25 == 24:
                    time.sleep(0.002)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _flight_frames(flight) -> list[bytes]:
    enc = MavlinkEncoder(flight.sysid, flight.compid)
    frames = []
    for e in flight.emissions:
        if e.dropped:
            enc.skip()
        else:
            frames.append(enc.frame(e.msg))
    return frames


def test_udp_receives_a_simulated_flight(flight, sim_logs):
    frames = _flight_frames(flight)
    with open_source("udpin:127.0.0.1:0", idle_timeout_s=0.5) as source:
        assert source.live
        sender = _send_frames(f"127.0.0.1:{source.address[1]}", frames)
        before = time.time_ns()
        items = list(source)
        sender.join()
    assert source.stats.messages == len(frames)
    assert dict(source.stats.by_type) == dict(delivered_counts(flight))
    assert source.stats.seq_gaps == sum(e.dropped for e in flight.emissions)
    assert all(before <= i.arrival_ns <= time.time_ns() for i in items)
    with open_source(sim_logs[0], truth=False) as tlog:
        want = [(i.key, comparable(i.record)) for i in tlog]
    assert [(i.key, comparable(i.record)) for i in items] == want


def test_udp_garbage_datagrams_are_counted(flight):
    frames = _flight_frames(flight)[:20]
    noise = bytes(range(1, 60))
    with open_source("udp:0", idle_timeout_s=0.3) as source:
        sender = _send_frames(f"127.0.0.1:{source.address[1]}", [noise, *frames, frames[3][:-4]])
        list(source)
        sender.join()
    assert source.stats.messages == 20
    assert source.stats.bad_bytes == len(noise) + len(frames[3]) - 4


def test_udp_port_in_use_is_one_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        with pytest.raises(DataError, match=f"port {port} is in use") as err:
            open_source(f"udpin:127.0.0.1:{port}")
    assert str(err.value).startswith(f"udpin:127.0.0.1:{port}: ")


def test_stop_ends_a_quiet_link_promptly():
    with open_source("udpin:127.0.0.1:0", poll_s=0.05) as source:
        threading.Timer(0.2, source.stop).start()
        start = time.monotonic()
        assert list(source) == []
    assert time.monotonic() - start < 2.0


def test_ctrl_c_ends_a_quiet_link():
    with open_source("udpin:127.0.0.1:0", poll_s=0.05) as source:
        timer = threading.Timer(0.2, _thread.interrupt_main)
        timer.start()
        start = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            list(source)
        timer.join()
    assert time.monotonic() - start < 2.0


def test_udpout_announces_itself_and_reads_the_replies(flight):
    frames = _flight_frames(flight)[:50]
    got_heartbeat = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        vehicle.bind(("127.0.0.1", 0))
        vehicle.settimeout(3.0)

        def serve() -> None:
            data, addr = vehicle.recvfrom(1024)
            got_heartbeat.append(mavlink.MAVLink(None).parse_char(bytearray(data)))
            for frame in frames:
                vehicle.sendto(frame, addr)

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        with open_source(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", idle_timeout_s=0.5) as s:
            items = list(s)
        thread.join()
    assert got_heartbeat[0].get_type() == "HEARTBEAT"
    assert got_heartbeat[0].type == mavlink.MAV_TYPE_GCS
    assert len(items) == s.stats.messages == 50


def test_tcpin_reassembles_a_stream_cut_anywhere(flight):
    frames = _flight_frames(flight)[:400]
    blob = b"".join(frames)
    rng = random.Random(3)
    with open_source("tcpin:127.0.0.1:0", idle_timeout_s=0.5) as source:
        port = source.address[1]

        def client() -> None:
            with socket.create_connection(("127.0.0.1", port)) as conn:
                pos = 0
                while pos < len(blob):
                    step = rng.randint(1, 300)
                    conn.sendall(blob[pos : pos + step])
                    pos += step
                    time.sleep(0.0005)

        thread = threading.Thread(target=client, daemon=True)
        thread.start()
        items = list(source)
        thread.join()
    assert source.stats.messages == len(items) == 400
    assert source.stats.bad_bytes == source.stats.bad_crc == 0


def test_tcp_client_reads_until_the_server_closes(flight):
    frames = _flight_frames(flight)[:100]
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)

        def serve() -> None:
            conn, _ = server.accept()
            with conn:
                conn.sendall(b"\x00garbage" + b"".join(frames))

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        with open_source(f"tcp:127.0.0.1:{server.getsockname()[1]}") as source:
            items = list(source)
        thread.join()
    assert len(items) == 100
    assert source.stats.bad_bytes == len(b"\x00garbage")


def test_tcp_connection_refused_is_one_clear_error():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # nobody listens here
    with pytest.raises(DataError, match="connection refused"):
        open_source(f"tcp:127.0.0.1:{port}")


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
