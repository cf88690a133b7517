"""DataFlash logs as a Source: the real logs in ../shared/data, tiny logs made here, bad input."""

from __future__ import annotations

import math
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from twin.adapters.dataflash.source import DataflashSource
from twin.adapters.onboard import OnboardMessage
from twin.adapters.sources import open_source
from twin.errors import DataError
from twin.messages import (
    Attitude,
    GlobalPosition,
    GpsGlobalOrigin,
    Heartbeat,
    LocalPositionNed,
    PositionTarget,
)

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
BIN_41 = DATA / "arducopter-4.1-takeoff-hover.bin"
TEXT_31 = DATA / "arducopter-3.1-crash-text.log"


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"{path.name} is not in ../shared/data (the project's real test logs)")
    return path


def _read(path: Path) -> tuple[list, DataflashSource]:
    src = DataflashSource(path).open()
    with src:
        items = list(src)
    return items, src


def _records(items: list, cls: type) -> list:
    return [it.record for it in items if isinstance(it.record, cls)]


# -- the real logs ---------------------------------------------------------------------------


def test_real_41_bin_decodes_ekf_attitude_targets_origin() -> None:
    items, src = _read(_need(BIN_41))
    assert src.problems == []
    assert len(items) == src.size_hint == src.stats.messages == 12933
    kinds = Counter(type(it.record).__name__ for it in items if it.record is not None)
    assert kinds == {
        "Attitude": 279,
        "LocalPositionNed": 279,  # XKF1 core 0 only (558 XKF1 of two cores)
        "PositionTarget": 279,
        "GpsGlobalOrigin": 1,  # ORGN Type 0; Type 1 (home) is not an origin
        "Heartbeat": 2,  # two MODE messages; never armed (PreArm: Bad GPS Position)
    }
    assert not _records(items, GlobalPosition)  # XKF1 is there: no GPS positions
    assert src.stats.invalid == 0 and src.stats.untimed == 0
    # every message passes through as an OnboardMessage on /dataflash/<TYPE>
    for it in items:
        assert isinstance(it.raw, OnboardMessage)
        assert it.raw.topic == f"/dataflash/{it.key.name}"
        assert it.raw.schema_name == f"dataflash.{it.key.name}"
    fmt = next(it.raw for it in items if it.key.name == "FMT")
    assert fmt.t_ns == -1 and {"Type", "Name", "Format", "Columns"} <= set(fmt.fields)
    # record times increase per type, and lie in the log's 27-55 s of boot time
    for cls in (Attitude, LocalPositionNed, PositionTarget):
        t = np.array([r.t_ns for r in _records(items, cls)])
        assert np.all(np.diff(t) > 0)
        assert t[0] > 27e9 and t[-1] < 56e9
    # attitudes of a vehicle on the ground: level, yaw wrapped, finite rates
    att = _records(items, Attitude)
    rpy = np.array([a.rpy_rad for a in att])
    rates = np.array([a.rates_frd_rps for a in att])
    assert np.all(np.abs(rpy[:, :2]) < 0.2)
    assert np.all((rpy[:, 2] > -math.pi) & (rpy[:, 2] <= math.pi))
    assert np.all(np.isfinite(rates)) and np.all(np.abs(rates) < 1.0)
    # XKF1 position = the position controller's actual position (same frame, NED, D down)
    pos = _records(items, LocalPositionNed)
    tx = np.array([p.t_ns for p in pos])
    psc = {ax: [it.raw for it in items if it.key.name == f"PSC{ax}"] for ax in "NED"}
    for i, ax in enumerate("NED"):
        t = np.array([m.t_ns for m in psc[ax]])
        actual = np.array([m.fields[f"P{ax}"] for m in psc[ax]])
        ekf = np.interp(t, tx, [p.pos_ned_m[i] for p in pos])
        assert np.median(np.abs(actual - ekf)) < 0.01, ax
    # targets: near the actual position, yaw from ATT DesYaw, velocity feed-forward = DV
    targets = _records(items, PositionTarget)
    tp = np.array([p.pos_ned_m for p in targets])
    assert np.all(np.isfinite(tp))
    actual = np.array([[psc[ax][k].fields[f"P{ax}"] for ax in "NED"] for k in range(len(targets))])
    assert np.percentile(np.abs(tp - actual), 95) < 0.5
    assert all(math.isfinite(p.yaw_rad) for p in targets)
    assert targets[0].vel_ned_mps == tuple(psc[ax][0].fields[f"DV{ax}"] for ax in "NED")
    origin = _records(items, GpsGlobalOrigin)[0]
    assert origin.lat_deg == pytest.approx(-15.8401143) and origin.alt_msl_m > 1000


def test_real_31_text_log_reads_gps_and_attitude_on_the_boot_clock() -> None:
    items, src = _read(_need(TEXT_31))
    assert src.problems == []
    assert src.stats.messages == 7772
    kinds = Counter(type(it.record).__name__ for it in items if it.record is not None)
    # 3.1 NTUN has no position; Heartbeats from MODE and the EV arming events
    assert kinds == {"Attitude": 1100, "GlobalPosition": 551, "Heartbeat": 5}
    armed = [h.armed for h in _records(items, Heartbeat)]
    assert armed[0] is False and True in armed and armed[-1] is False
    gps = _records(items, GlobalPosition)
    t = np.array([g.t_ns for g in gps])
    assert np.all(np.diff(t) > 0)
    # boot time from GPS T (ms), not TimeMS (GPS time of week, ~1.1e8 ms here)
    assert t[0] == 66_937_000_000
    assert np.all(np.diff(t) < 1e9)  # 5 Hz on the boot clock; the 7 s jumps are GPS time
    assert all(abs(g.lat_deg + 39.495) < 0.01 for g in gps)
    att = _records(items, Attitude)
    ta = np.array([a.t_ns for a in att])
    assert np.all(np.diff(ta) >= 0) and ta[0] >= t[0] and ta[-1] <= t[-1] + 1e9
    assert all(math.isnan(a.rates_frd_rps[0]) for a in att)  # 3.1 has no RATE
    untimed = [it for it in items if it.key.name == "ATT"]
    assert all(it.raw.t_ns == -1 for it in untimed)  # interpolated, not the log's own


def test_real_bin_through_open_source() -> None:
    with open_source(_need(BIN_41)) as src:
        assert isinstance(src, DataflashSource)
        first = next(iter(src))
        assert first.raw.topic == "/dataflash/FMT"
        assert 0 < src.position <= src.size_bytes


# -- tiny logs written here ------------------------------------------------------------------

_FMT = "FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns\n"

TINY_4X = _FMT + (
    "FMT, 2, 0, ATT, Qffffff, TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw\n"
    "FMT, 3, 0, RATE, Qfff, TimeUS,R,P,Y\n"
    "FMT, 4, 0, XKF1, QBffffff, TimeUS,C,PN,PE,PD,VN,VE,VD\n"
    "FMT, 5, 0, PSCN, Qffff, TimeUS,TPN,PN,DVN,DAN\n"
    "FMT, 6, 0, PSCE, Qffff, TimeUS,TPE,PE,DVE,DAE\n"
    "FMT, 7, 0, PSCD, Qffff, TimeUS,TPD,PD,DVD,DAD\n"
    "FMT, 8, 0, ORGN, QBfff, TimeUS,Type,Lat,Lng,Alt\n"
    "FMT, 9, 0, MSG, QZ, TimeUS,Message\n"
    "MSG, 900000, hello\n"
    "ATT, 1000000, 0, 10, 0, -5, 350, 270\n"
    "RATE, 1000018, 90, -45, 180\n"
    "XKF1, 1000500, 0, 1.25, -2.5, -3.0, 0.5, 0.25, -0.125\n"
    "XKF1, 1000500, 1, 9, 9, 9, 9, 9, 9\n"
    "PSCN, 1001000, 1.5, 1.2, 0.5, 0.1\n"
    "PSCE, 1001013, -2, -2.5, 0, 0\n"
    "PSCD, 1001026, -3, -3, -0.25, 0\n"
    "PSCD, 1101026, -4, -3, 0, 0\n"
    "ORGN, 1200000, 0, 47.5, 8.25, 420.0\n"
    "ORGN, 1200010, 1, 47.5, 8.25, 421.0\n"
    "ATT, 1300000, 0, 0, 0, 0, 0, 180.0\n"
    "RATE, 1300020, nan, 0, 0\n"
)


def test_tiny_4x_log_exact_values(tmp_path: Path) -> None:
    path = tmp_path / "tiny.log"
    path.write_text(TINY_4X)
    items, src = _read(path)
    assert src.problems == []
    by = {cls: _records(items, cls) for cls in (Attitude, LocalPositionNed, PositionTarget)}
    att = by[Attitude]
    assert len(att) == 2
    # degrees -> rad, yaw 270 -> -90 deg; the Attitude comes on the RATE with the ATT's time
    assert att[0].t_ns == 1_000_000_000
    assert att[0].rpy_rad == pytest.approx((math.radians(10), math.radians(-5), -math.pi / 2))
    assert att[0].rates_frd_rps == pytest.approx((math.pi / 2, -math.pi / 4, math.pi))
    assert att[1].rpy_rad[2] == pytest.approx(math.pi)  # 180 deg stays +pi: (-pi, pi]
    assert all(math.isnan(r) for r in att[1].rates_frd_rps)  # a NaN RATE is not used
    (pos,) = by[LocalPositionNed]  # core 1 is left out
    assert pos == LocalPositionNed(1_000_500_000, (1.25, -2.5, -3.0), (0.5, 0.25, -0.125))
    first, lone = by[PositionTarget]
    assert first.t_ns == 1_001_026_000
    assert first.pos_ned_m == (1.5, -2.0, -3.0)
    assert first.vel_ned_mps == (0.5, 0.0, -0.25)
    assert first.acc_ned_mps2 == pytest.approx((0.1, 0.0, 0.0))
    assert first.yaw_rad == pytest.approx(math.radians(-10))  # DesYaw 350
    assert math.isnan(lone.pos_ned_m[0]) and math.isnan(lone.pos_ned_m[1])
    assert lone.pos_ned_m[2] == -4.0
    (origin,) = _records(items, GpsGlobalOrigin)
    assert origin == GpsGlobalOrigin(1_200_000_000, 47.5, 8.25, 420.0)
    msg = next(it for it in items if it.key.name == "MSG")
    assert msg.raw.fields == {"TimeUS": 900000, "Message": "hello"}
    assert msg.arrival_ns == msg.raw.t_ns == 900_000_000


TINY_ARMING = _FMT + (
    "FMT, 9, 0, MSG, QZ, TimeUS,Message\n"
    "FMT, 10, 0, MODE, QMBB, TimeUS,Mode,ModeNum,Rsn\n"
    "FMT, 11, 0, EV, QB, TimeUS,Id\n"
    "FMT, 12, 0, ARM, QHIBB, TimeUS,ArmState,ArmChecks,Forced,Method\n"
    "MSG, 100000, ArduPlane V4.1.0\n"
    "MODE, 200000, 5, 5, 1\n"
    "EV, 300000, 10\n"
    "ARM, 300001, 1, 0, 0, 0\n"
    "EV, 400000, 25\n"
    "EV, 500000, 11\n"
)


def test_arming_events_give_heartbeats(tmp_path: Path) -> None:
    """ArduPilot boots disarmed; MODE gives a Heartbeat, EV 10/11 and ARM a change of the armed
    state (a repeat says nothing new); the banner names the vehicle type."""
    path = tmp_path / "arming.log"
    path.write_text(TINY_ARMING)
    items, _ = _read(path)
    beats = _records(items, Heartbeat)
    assert [(b.t_ns, b.armed, b.custom_mode) for b in beats] == [
        (200_000_000, False, 5),
        (300_000_000, True, 5),
        (500_000_000, False, 5),
    ]
    assert {b.vehicle_type for b in beats} == {1}  # ArduPlane: fixed wing


TINY_3X = _FMT + (
    "FMT, 5, 0, NTUN, Iffffffffff, TimeMS,DPosX,DPosY,PosX,PosY,DVelX,DVelY,VelX,VelY,"
    "DAccX,DAccY\n"
    "FMT, 4, 0, CTUN, Ihhhffecchh, TimeMS,ThrIn,AngBst,ThrOut,DAlt,Alt,BarAlt,DSAlt,SAlt,"
    "DCRt,CRt\n"
    "FMT, 130, 0, GPS, BIHBcLLeeEefI, Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,"
    "GCrs,VZ,T\n"
    "CTUN, 2000, 0, 0, 0, 10.0, 9.5, 9.4, 0, 0, 0, 50\n"
    "NTUN, 2010, 150, -250, 100, -200, 20, 0, 30, -40, 0, 0\n"
    "CTUN, 2100, 0, 0, 0, 11.0, 9.75, 9.4, 0, 0, 0, 50\n"
    "GPS, 3, 109206800, 1774, 9, 2.4, -39.49, 176.74, 9.5, 50.0, 0, 0, 0, 2200\n"
)


def test_tiny_3x_ntun_ctun_cm_to_m(tmp_path: Path) -> None:
    path = tmp_path / "old.log"
    path.write_text(TINY_3X)
    items, src = _read(path)
    assert src.decoder is not None and src.decoder.local_source == "NTUN"
    (pos,) = _records(items, LocalPositionNed)
    assert pos.t_ns == 2_010_000_000  # TimeMS: boot ms in 3.2+
    assert pos.pos_ned_m == pytest.approx((1.0, -2.0, -9.5))  # PosX/PosY cm, CTUN Alt m up
    assert pos.vel_ned_mps == pytest.approx((0.3, -0.4, -0.5))  # cm/s; CRt cm/s up
    first, second = _records(items, PositionTarget)
    assert math.isnan(first.pos_ned_m[0])  # no NTUN yet: only the altitude target
    assert first.pos_ned_m[2] == pytest.approx(-10.0)
    assert second.pos_ned_m == pytest.approx((1.5, -2.5, -11.0))
    assert second.vel_ned_mps[:2] == pytest.approx((0.2, 0.0))
    assert not _records(items, GlobalPosition)  # a local position: no GPS fallback
    gps = next(it for it in items if it.key.name == "GPS")
    assert gps.raw.t_ns == 2_200_000_000  # T (boot ms), not TimeMS (GPS week ms)


GPS_NO_WEEK = _FMT + (
    "FMT, 130, 0, GPS, BIBcLLeeEe, Status,TimeMS,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs\n"
    "FMT, 1, 0, ATT, cccc, Roll,Pitch,Yaw,NavYaw\n"
    "ATT, 1.0, 2.0, 90.0, 90.0\n"
    "GPS, 3, 5000, 9, 2.4, -39.49, 176.74, 9.5, 50.0, 0, 0\n"
    "ATT, 1.5, 2.5, 91.0, 90.0\n"
    "GPS, 3, 5200, 9, 2.4, -39.49, 176.74, 9.5, 50.0, 0, 0\n"
)


def test_old_text_log_without_gps_week_is_read_around(tmp_path: Path) -> None:
    """pymavlink's own clock raises TypeError on such a log; the source does not use it."""
    from pymavlink import DFReader

    path = tmp_path / "ancient.log"
    path.write_text(GPS_NO_WEEK)
    stock = DFReader.DFReader_text.__new__(DFReader.DFReader_text)
    with pytest.raises(TypeError):
        stock.__init__(str(path))
    stock.filehandle.close()
    items, src = _read(path)
    assert src.stats.messages == 7
    assert [it.key.name for it in items][-4:] == ["ATT", "GPS", "ATT", "GPS"]
    # no boot time anywhere (GPS TimeMS is GPS time): nothing decoded, all counted untimed
    assert not any(it.record is not None for it in items)
    assert src.stats.untimed == 4


def test_convert_writes_dataflash_channels(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from twin.adapters.mcap.convert import convert_to_mcap

    path = tmp_path / "tiny.log"
    path.write_text(TINY_4X)
    out = tmp_path / "tiny.mcap"
    summary = convert_to_mcap(path, out)
    assert summary.total == 22  # 9 FMT + 13
    with out.open("rb") as file:
        topics = {c.topic for c in make_reader(file).get_summary().channels.values()}
    assert {"/dataflash/ATT", "/dataflash/PSCD", "/dataflash/FMT"} <= topics


# -- bad input -------------------------------------------------------------------------------


def _one_line_error(path: Path) -> str:
    with pytest.raises(DataError) as info:
        open_source(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    return message


def test_empty_files(tmp_path: Path) -> None:
    for name in ("empty.bin", "empty.log"):
        (tmp_path / name).write_bytes(b"")
        assert "empty" in _one_line_error(tmp_path / name)


def test_wrong_magic(tmp_path: Path) -> None:
    path = tmp_path / "random.bin"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    assert "not a DataFlash binary log" in _one_line_error(path)
    text = tmp_path / "notes.log"
    text.write_text("2024-01-01 12:00:00 INFO something else entirely\n" * 20)
    assert "not a DataFlash text log" in _one_line_error(text)
    binary_as_text = tmp_path / "binary.log"
    binary_as_text.write_bytes(os.urandom(3000))
    assert "not a DataFlash text log" in _one_line_error(binary_as_text)


def test_truncated_bin(tmp_path: Path) -> None:
    data = _need(BIN_41).read_bytes()
    # cut inside the first format records: nothing to read
    head = tmp_path / "head.bin"
    head.write_bytes(data[:200])
    assert "no data messages" in _one_line_error(head)
    # cut in the middle of a message: everything before it is read, the cut noted
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[: len(data) // 2 + 7])
    items, src = _read(cut)
    assert 5000 < len(items) < 12933
    assert any("truncated" in p for p in src.problems)
    assert _records(items, Attitude) and _records(items, LocalPositionNed)


@pytest.mark.parametrize(
    "name", ["arducopter-4.1-takeoff-hover.bin", "arducopter-3.1-crash-text.log"]
)
def test_a_damaged_log_is_read_around_silently(tmp_path: Path, capfd, name: str) -> None:
    """Zeroed and garbled stretches (found by fuzzing): the reader skips what it cannot read,
    says so in ``problems``, raises nothing and prints nothing (pymavlink's C indexer prints
    "bad header" lines from C, past ``sys.stdout``)."""
    data = bytearray(_need(DATA / name).read_bytes())
    n = len(data)
    data[n // 3 : n // 3 + 4000] = bytes(4000)
    data[n // 2 : n // 2 + 7] = b"0.5,x\x00\x01"
    path = tmp_path / name
    path.write_bytes(bytes(data))
    items, src = _read(path)
    assert len(items) > 1000 and src.problems
    out, err = capfd.readouterr()
    assert out == "" and err == ""
