"""PX4 ULog (.ulg) as a source: the three real logs of ../shared/data, and bad inputs.

Expected values are computed here from pyulog's own arrays (independently of the decoder), or
are facts of the fixed files (record counts per type). The logs are skipped with a reason where
absent.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pyulog = pytest.importorskip("pyulog", reason="pyulog is not installed: pip install pyulog")

from twin.adapters.onboard import OnboardMessage  # noqa: E402
from twin.adapters.source_base import VALID_FORMS  # noqa: E402
from twin.adapters.sources import FILE_SOURCES, open_source  # noqa: E402
from twin.adapters.ulog import UlogSource  # noqa: E402
from twin.adapters.ulog.decode import RATES_MAX_AGE_NS  # noqa: E402
from twin.adapters.ulog.source import ORIGIN_STREAM  # noqa: E402
from twin.errors import DataError  # noqa: E402
from twin.messages import (  # noqa: E402
    AttitudeQuaternion,
    GpsGlobalOrigin,
    Heartbeat,
    LocalPositionNed,
    PositionTarget,
)
from twin.stream.estimator import KalmanEstimator  # noqa: E402

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
PX4_19 = DATA / "px4-1.9-mission-rtl.ulg"
PX4_115 = DATA / "px4-1.15-sitl-takeoff-rtl.ulg"
PX4_116 = DATA / "px4-1.16-invalid-xy.ulg"
LOGS = [PX4_19, PX4_115, PX4_116]

#: records per type, facts of the fixed files (checked against pyulog's arrays below)
EXPECTED_RECORDS = {
    PX4_19.name: {
        "LocalPositionNed": 315,
        "AttitudeQuaternion": 1099,
        "PositionTarget": 101,
        "Heartbeat": 36,
        "GpsGlobalOrigin": 1,
    },
    PX4_115.name: {
        "LocalPositionNed": 308,
        "AttitudeQuaternion": 622,
        "PositionTarget": 157,
        "Heartbeat": 69,
        "GpsGlobalOrigin": 1,
    },
    PX4_116.name: {
        "LocalPositionNed": 926,
        "AttitudeQuaternion": 1851,
        "PositionTarget": 1,
        "Heartbeat": 185,
    },
}


def needs(path: Path):
    return pytest.mark.skipif(
        not path.is_file(), reason=f"the real ULog {path} is not here; see ../shared/data/README.md"
    )


def each_log():
    return [pytest.param(p, marks=needs(p), id=p.name) for p in LOGS]


@functools.cache
def _read(path: Path):
    """(items, the source after the read) of one log, read once per test session."""
    with open_source(path) as src:
        items = list(src)
    return items, src


@functools.cache
def _ulog(path: Path):
    return pyulog.ULog(str(path))


def _cols(path: Path, topic: str, instance: int = 0) -> dict[str, np.ndarray]:
    return _ulog(path).get_dataset(topic, instance).data


def _records(path: Path, kind: type) -> list:
    return [it.record for it in _read(path)[0] if type(it.record) is kind]


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


# -- dispatch, counts, order ------------------------------------------------------------------


def test_ulg_is_registered_and_named_in_valid_forms():
    assert FILE_SOURCES[".ulg"] is UlogSource
    assert ".ulg" in VALID_FORMS


@pytest.mark.parametrize("path", each_log())
def test_records_per_type(path):
    items, src = _read(path)
    got = Counter(type(it.record).__name__ for it in items if it.record is not None)
    assert dict(got) == EXPECTED_RECORDS[path.name]
    assert src.setpoint_topic == "trajectory_setpoint"
    assert src.problems == []


@pytest.mark.parametrize("path", each_log())
def test_every_message_passes_through_once(path):
    items, src = _read(path)
    log = _ulog(path)
    want = Counter()
    for d in log.data_list:
        topic = f"/ulog/{d.name}" if d.multi_id == 0 else f"/ulog/{d.name}/{d.multi_id}"
        want[topic] += len(d.data["timestamp"])
    if log.logged_messages:
        want["/ulog/logging"] = len(log.logged_messages)
    got = Counter(it.raw.topic for it in items if it.raw is not None)
    assert got == want
    assert all(type(it.raw) is OnboardMessage for it in items if it.raw is not None)
    n_origins = sum(1 for it in items if type(it.record) is GpsGlobalOrigin)
    assert sum(1 for it in items if it.raw is None) == n_origins
    assert src.size_hint == len(items)
    assert src.stats.messages == len(items)
    assert src.position == src.size_bytes


@pytest.mark.parametrize("path", each_log())
def test_times_are_monotonic(path):
    items, _ = _read(path)
    arrivals = [it.arrival_ns for it in items]
    assert arrivals == sorted(arrivals)
    timed = [it.raw.t_ns for it in items if it.raw is not None and it.raw.t_ns >= 0]
    assert timed == sorted(timed)
    last: dict[str, int] = {}
    for it in items:
        if it.record is not None:
            assert it.record.t_ns >= last.get(it.key.name, 0)
            last[it.key.name] = it.record.t_ns
            assert it.record.t_ns == it.raw.t_ns if it.raw is not None else True


@pytest.mark.parametrize("path", each_log())
def test_values_are_plausible(path):
    for r in _records(path, AttitudeQuaternion):
        assert math.isclose(math.hypot(*r.q_wxyz), 1.0, abs_tol=1e-3)
        assert all(math.isnan(w) or abs(w) < 20.0 for w in r.rates_frd_rps)
    for r in _records(path, LocalPositionNed):
        assert any(math.isfinite(v) for v in (*r.pos_ned_m, *r.vel_ned_mps))
        assert all(math.isnan(v) or abs(v) < 100.0 for v in r.pos_ned_m)
        assert all(math.isnan(v) or abs(v) < 20.0 for v in r.vel_ned_mps)
    for r in _records(path, Heartbeat):
        assert r.vehicle_type == 2 and r.autopilot == 12  # quadrotor, PX4


def test_mission_log_has_setpoints_and_positions():
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    targets = _records(PX4_19, PositionTarget)
    assert len(targets) > 0
    assert all(all(map(math.isfinite, (*t.pos_ned_m, t.yaw_rad))) for t in targets)
    moving = [t for t in targets if math.hypot(*t.vel_ned_mps[:2]) > 1.0]
    assert moving, "an AUTO mission's setpoints move (velocity feed-forward)"
    positions = _records(PX4_19, LocalPositionNed)
    spread = max(r.pos_ned_m[0] for r in positions) - min(r.pos_ned_m[0] for r in positions)
    assert 20.0 < spread < 40.0  # 28 m mission


def test_arrival_is_unix_time_from_gps_where_the_log_has_it():
    if not PX4_19.is_file() or not PX4_116.is_file():
        pytest.skip("the PX4 1.9 and 1.16 logs are needed")
    items, src = _read(PX4_19)
    gps = _cols(PX4_19, "vehicle_gps_position")
    offset_us = np.median(gps["time_utc_usec"].astype(np.int64) - gps["timestamp"].astype(np.int64))
    assert src.utc_offset_ns == int(offset_us) * 1000
    timed = [it for it in items if it.raw is not None and it.raw.t_ns >= 0]
    assert all(it.arrival_ns - it.raw.t_ns == src.utc_offset_ns for it in timed)
    assert 1_557_000_000e9 < items[0].arrival_ns < 1_558_000_000e9  # May 2019
    items, src = _read(PX4_116)  # no GPS time: arrival is boot time
    assert src.utc_offset_ns is None
    assert all(it.arrival_ns == it.raw.t_ns for it in items if it.raw and it.raw.t_ns >= 0)


# -- exact values -----------------------------------------------------------------------------


@pytest.mark.parametrize("path", each_log())
def test_local_position_honours_validity_flags(path):
    cols = _cols(path, "vehicle_local_position")
    by_t = {r.t_ns: r for r in _records(path, LocalPositionNed)}
    n = len(cols["timestamp"])
    for k in sorted({0, 1, n // 3, n // 2, n - 1} | set(range(0, n, 37))):
        t = int(cols["timestamp"][k]) * 1000
        flags = [bool(cols[f][k]) for f in ("xy_valid", "xy_valid", "z_valid")]
        vflags = [bool(cols[f][k]) for f in ("v_xy_valid", "v_xy_valid", "v_z_valid")]
        want_p = [float(cols[c][k]) if ok else math.nan for c, ok in zip("xyz", flags, strict=True)]
        want_v = [
            float(cols[c][k]) if ok else math.nan
            for c, ok in zip(("vx", "vy", "vz"), vflags, strict=True)
        ]
        if not any(flags + vflags):
            assert t not in by_t
            continue
        r = by_t[t]
        assert all(map(_same, r.pos_ned_m, want_p)), k
        assert all(map(_same, r.vel_ned_mps, want_v)), k


def test_attitude_rates_are_the_latest_angular_velocity():
    if not PX4_115.is_file():
        pytest.skip(f"{PX4_115} is not here")
    att, av = _cols(PX4_115, "vehicle_attitude"), _cols(PX4_115, "vehicle_angular_velocity")
    av_t = [int(t) * 1000 for t in av["timestamp"]]
    by_t = {r.t_ns: r for r in _records(PX4_115, AttitudeQuaternion)}
    for k in range(0, len(att["timestamp"]), 23):
        t = int(att["timestamp"][k]) * 1000
        r = by_t[t]
        assert r.q_wxyz == tuple(float(att[f"q[{i}]"][k]) for i in range(4))
        before = [j for j, ta in enumerate(av_t) if ta <= t]
        if not before or t - av_t[before[-1]] > RATES_MAX_AGE_NS:
            assert all(map(math.isnan, r.rates_frd_rps))
        else:
            j = before[-1]
            assert r.rates_frd_rps == tuple(float(av[f"xyz[{i}]"][j]) for i in range(3))


def test_old_log_rates_come_from_vehicle_attitude():
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    att = _cols(PX4_19, "vehicle_attitude")
    records = _records(PX4_19, AttitudeQuaternion)
    for k in (0, 100, len(records) - 1):
        want = tuple(float(att[f][k]) for f in ("rollspeed", "pitchspeed", "yawspeed"))
        assert records[k].rates_frd_rps == want
        assert records[k].t_ns == int(att["timestamp"][k]) * 1000


@pytest.mark.parametrize("path", each_log())
def test_setpoints_from_trajectory_setpoint(path):
    cols = _cols(path, "trajectory_setpoint")
    old = "x" in cols
    names = (
        [("x", "y", "z"), ("vx", "vy", "vz"), ("acc_x", "acc_y", "acc_z")]
        if old
        else [
            tuple(f"{v}[{i}]" for i in range(3)) for v in ("position", "velocity", "acceleration")
        ]
    )
    targets = _records(path, PositionTarget)
    assert len(targets) == len(cols["timestamp"])
    for k, r in enumerate(targets):
        assert r.t_ns == int(cols["timestamp"][k]) * 1000
        for got, fields in zip((r.pos_ned_m, r.vel_ned_mps, r.acc_ned_mps2), names, strict=True):
            assert all(_same(g, float(cols[f][k])) for g, f in zip(got, fields, strict=True))
        assert _same(r.yaw_rad, float(cols["yaw"][k]))
        assert _same(r.yaw_rate_rps, float(cols["yawspeed"][k]))


def test_heartbeat_from_vehicle_status():
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    st = _cols(PX4_19, "vehicle_status")
    beats = _records(PX4_19, Heartbeat)
    assert len(beats) == len(st["timestamp"])
    for k, hb in enumerate(beats):
        assert hb.custom_mode == int(st["nav_state"][k])
        assert hb.armed == (int(st["arming_state"][k]) == 2)
    assert {hb.custom_mode for hb in beats} == {3, 5}  # AUTO_MISSION, AUTO_RTL
    assert any(hb.armed for hb in beats)


def test_origin_where_the_reference_becomes_valid():
    if not PX4_115.is_file():
        pytest.skip(f"{PX4_115} is not here")
    cols = _cols(PX4_115, "vehicle_local_position")
    ok = (cols["xy_global"] != 0) & (cols["z_global"] != 0)
    k = int(np.flatnonzero(ok)[0])
    assert k > 0  # invalid at first in this log
    items, _ = _read(PX4_115)
    origins = [(i, it) for i, it in enumerate(items) if type(it.record) is GpsGlobalOrigin]
    assert len(origins) == 1
    i, it = origins[0]
    assert it.key.name == ORIGIN_STREAM and it.raw is None
    assert it.record == GpsGlobalOrigin(
        int(cols["timestamp"][k]) * 1000,
        float(cols["ref_lat"][k]),
        float(cols["ref_lon"][k]),
        float(cols["ref_alt"][k]),
    )
    nxt = items[i + 1]  # the vehicle_local_position message it came with
    assert nxt.raw.topic == "/ulog/vehicle_local_position" and nxt.raw.t_ns == it.record.t_ns


@pytest.mark.parametrize("path", each_log())
def test_passthrough_fields_are_the_logs_own(path):
    items, _ = _read(path)
    cols = _cols(path, "vehicle_attitude")
    msgs = [
        it.raw for it in items if it.raw is not None and it.raw.topic == "/ulog/vehicle_attitude"
    ]
    k = len(msgs) // 2
    m = msgs[k]
    assert m.schema_name == "ulog.vehicle_attitude"
    assert m.t_ns == int(cols["timestamp"][k]) * 1000
    assert set(m.fields) == set(cols)
    for name, col in cols.items():
        assert m.fields[name] == col[k].item(), name
        assert type(m.fields[name]) in (int, float, str, bool)
    for it in items[:: max(1, len(items) // 500)]:  # a sample of every topic: JSON-ready
        if it.raw is not None:
            json.dumps(it.raw.fields)


def test_other_instances_get_their_own_topic():
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    items, _ = _read(PX4_19)
    topics = Counter(it.raw.topic for it in items if it.raw is not None)
    assert topics["/ulog/actuator_outputs"] == 361
    assert topics["/ulog/actuator_outputs/1"] == 364
    assert topics["/ulog/actuator_outputs/2"] == 366
    schemas = {it.raw.schema_name for it in items if it.raw and "actuator_outputs" in it.raw.topic}
    assert schemas == {"ulog.actuator_outputs"}


def test_untimed_messages_have_no_time():
    if not PX4_115.is_file():
        pytest.skip(f"{PX4_115} is not here")
    items, _ = _read(PX4_115)
    raws = [it.raw for it in items if it.raw is not None and it.raw.topic != "/ulog/logging"]
    untimed = [m for m in raws if m.t_ns == -1]
    assert untimed == [m for m in raws if m.fields["timestamp"] == 0]
    assert Counter(m.topic for m in untimed)["/ulog/rtl_time_estimate"] == 9


# -- the invalid-xy log -----------------------------------------------------------------------


def test_invalid_xy_gives_no_horizontal_position():
    if not PX4_116.is_file():
        pytest.skip(f"{PX4_116} is not here")
    cols = _cols(PX4_116, "vehicle_local_position")
    assert not np.any(cols["xy_valid"]) and float(np.max(np.abs(cols["x"]))) > 500.0
    positions = _records(PX4_116, LocalPositionNed)
    assert len(positions) == len(cols["timestamp"])
    for r in positions:
        assert all(map(math.isnan, (*r.pos_ned_m[:2], *r.vel_ned_mps[:2])))
        assert math.isfinite(r.pos_ned_m[2]) and math.isfinite(r.vel_ned_mps[2])  # z valid
    assert _records(PX4_116, GpsGlobalOrigin) == []  # xy_global = 0


def test_invalid_xy_never_gives_the_estimator_a_position():
    if not PX4_116.is_file():
        pytest.skip(f"{PX4_116} is not here")
    est = KalmanEstimator()
    state = est.init()
    emitted = []
    for it in _read(PX4_116)[0]:
        if it.record is not None:
            state, out = est.step(state, it.record)
            if out is not None:
                emitted.append(out)
    assert state.attitude_known
    assert not state.known[0] and not state.known[1]  # never a horizontal position
    assert state.known[2]
    assert emitted  # attitude-only estimates
    for e in emitted:  # never a horizontal position: NaN, not a drifting value
        assert math.isnan(e.x[0]) and math.isnan(e.x[1])


# -- bad inputs -------------------------------------------------------------------------------


def _one_line_error(path: Path) -> str:
    with pytest.raises(DataError) as info, open_source(path) as src:
        list(src)
    text = str(info.value)
    assert "\n" not in text and str(path) in text
    return text


def test_empty_file(tmp_path):
    path = tmp_path / "empty.ulg"
    path.write_bytes(b"")
    assert "empty" in _one_line_error(path)


def test_wrong_magic(tmp_path):
    path = tmp_path / "random.ulg"
    path.write_bytes(np.random.default_rng(5).bytes(4000))
    assert "not a PX4 ULog file" in _one_line_error(path)
    tlog = tmp_path / "text.ulg"
    tlog.write_text("this is not a log\n" * 10)
    assert "not a PX4 ULog file" in _one_line_error(tlog)


def test_header_then_garbage(tmp_path):
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    path = tmp_path / "garbage.ulg"
    path.write_bytes(PX4_19.read_bytes()[:16] + np.random.default_rng(1).bytes(5000))
    _one_line_error(path)


@pytest.mark.parametrize("cut", [3, 15, 16, 200, 5000, 50_000, 200_000, 400_000, -7, -1])
def test_truncated(tmp_path, cut):
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    data = PX4_19.read_bytes()
    path = tmp_path / "cut.ulg"
    path.write_bytes(data[:cut])
    full, _ = _read(PX4_19)
    size = len(data[:cut])
    if size < 20_000:  # in the header or definitions: nothing to read
        assert "truncated" in _one_line_error(path)
        return
    with open_source(path) as src:
        items = list(src)
    assert 0 < len(items) < len(full)
    assert len(src.problems) == 1 and "truncated" in src.problems[0]
    assert "\n" not in src.problems[0]
    full_by_type, got = _read(PX4_19)[1].stats.by_type, src.stats.by_type
    assert all(got[name] <= full_by_type[name] for name in got)
    # what was read is what the whole log has, message for message, per topic
    want: dict[str, list] = {}
    for it in full:
        if it.raw is not None:
            want.setdefault(it.raw.topic, []).append(it.raw)
    seen = Counter()
    for it in items:
        if it.raw is not None:
            w = want[it.raw.topic][seen[it.raw.topic]]
            assert (it.raw.t_ns, json.dumps(it.raw.fields)) == (w.t_ns, json.dumps(w.fields))
            seen[it.raw.topic] += 1


def test_a_cut_at_a_message_boundary_reads_as_complete(tmp_path):
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    data = PX4_19.read_bytes()
    path = tmp_path / "whole.ulg"
    path.write_bytes(data)
    with open_source(path) as src:
        n = sum(1 for _ in src)
    assert n == len(_read(PX4_19)[0]) and src.problems == []


def test_size_hint_and_position_before_reading():
    if not PX4_19.is_file():
        pytest.skip(f"{PX4_19} is not here")
    src = UlogSource(PX4_19)
    assert src.size_hint is None and src.position == 0
    with src:
        src.open()
        assert src.size_hint == len(_read(PX4_19)[0])
        assert src.position == 0
        it = iter(src)
        for _ in range(100):
            next(it)
        assert 0 < src.position < src.size_bytes
    assert os.path.getsize(PX4_19) == src.size_bytes


def test_a_timestamp_no_clock_gives_is_untimed():
    """A damaged log can hold any 64-bit value as a timestamp (found by fuzzing: one
    overflowed int64); such rows are untimed (0), the others keep their time."""
    from twin.adapters.ulog.decode import MAX_TIMESTAMP_US, t_ns_of

    ts = np.array([5, 2**64 - 1, MAX_TIMESTAMP_US, 7_000_000], dtype=np.uint64)
    assert t_ns_of({"timestamp": ts}).tolist() == [5_000, 0, 0, 7_000_000_000]
