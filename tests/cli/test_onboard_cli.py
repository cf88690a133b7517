"""``twin replay`` and ``twin convert`` on onboard logs (ULog, DataFlash) and on every real log."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
from _run import run_twin
from mcap.reader import make_reader

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
REAL_LOGS = sorted(p for p in DATA.glob("*") if p.suffix in (".tlog", ".bin", ".log", ".ulg"))


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"{path} is absent (see ../shared/data/README.md)")
    return path


def _topics(path: Path) -> tuple[Counter[str], dict[str, dict[str, str]]]:
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        counts = Counter(ch.topic for _, ch, _ in reader.iter_messages())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return counts, metadata


def test_replay_of_a_ulog_mission_reads_setpoints_and_forecasts(tmp_path, capsys) -> None:
    log = _need(DATA / "px4-1.9-mission-rtl.ulg")
    out = tmp_path / "out.mcap"
    code, _, err = run_twin(["replay", str(log), "-o", str(out), "--quiet"], capsys)
    assert code == 0, err
    counts, metadata = _topics(out)
    assert counts["/ulog/vehicle_local_position"] > 100
    assert counts["/ulog/trajectory_setpoint"] > 50
    assert counts["/twin/forecast"] > 300 and counts["/twin/estimate"] > 100
    summary = json.loads(metadata["twin"]["summary"])
    assert summary["forecaster"]["targets"] > 50
    assert summary["forecaster"]["fallback"] < summary["forecasts"] // 10  # the operator's


def test_convert_of_a_dataflash_log_writes_its_channels(tmp_path, capsys) -> None:
    log = _need(DATA / "arducopter-4.1-takeoff-hover.bin")
    out = tmp_path / "bin.mcap"
    code, _, err = run_twin(["convert", str(log), "-o", str(out)], capsys)
    assert code == 0, err
    counts, _ = _topics(out)
    assert counts["/dataflash/XKF1"] > 500 and counts["/dataflash/PSCN"] > 200
    assert not any(t.startswith("/twin/") for t in counts)


@pytest.mark.parametrize("suffix", [".bin", ".ulg", ".log"])
def test_bad_onboard_logs_are_one_line_errors(tmp_path, capsys, suffix) -> None:
    bad = tmp_path / f"junk{suffix}"
    bad.write_bytes(bytes(range(256)) * 8)
    code, _, err = run_twin(["replay", str(bad), "-o", str(tmp_path / "o.mcap")], capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1 and len(lines) == 1 and "junk" in lines[0] and "Traceback" not in err
    empty = tmp_path / f"empty{suffix}"
    empty.touch()
    code, _, err = run_twin(["replay", str(empty), "-o", str(tmp_path / "e.mcap")], capsys)
    assert code == 1 and "empty" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.parametrize("log", REAL_LOGS, ids=lambda p: p.name)
def test_every_real_log_replays_to_a_valid_output(tmp_path, capsys, log) -> None:
    out = tmp_path / "out.mcap"
    code, _, err = run_twin(["replay", str(log), "-o", str(out), "--quiet"], capsys)
    assert code == 0, err
    counts, metadata = _topics(out)  # CRCs validated
    assert json.loads(metadata["twin"]["summary"])["status"] == "complete"
    assert sum(counts.values()) > 1000
