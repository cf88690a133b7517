"""``twin export`` end to end: a simulated flight, replayed by ``twin replay``, exported to
Parquet and CSV; bad input is one line on stderr and a non-zero exit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
import pytest
from _run import run_twin
from mcap.reader import make_reader
from mcap.writer import Writer
from test_multi_vehicle import _items, _write

from twin.adapters.export import columns as col
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mcap.twin_output import read_twin_output
from twin.cli import main
from twin.simulator import default_mission, fly

TABLES = ("estimates", "forecasts", "errors", "stats")


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """``flight.mcap`` (`twin simulate`, 8 s) and its replay ``out.mcap`` (`twin replay`)."""
    d = tmp_path_factory.mktemp("export_cli")
    flight, out = d / "flight.mcap", d / "out.mcap"
    assert main(["simulate", "-o", str(flight), "--duration", "8", "--seed", "4", "--quiet"]) == 0
    assert main(["replay", str(flight), "-o", str(out), "--single-process", "--quiet"]) == 0
    return {"flight": flight, "out": out}


def _summary(path: Path) -> dict:
    with path.open("rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "twin":
                return json.loads(record.metadata["summary"])
    raise AssertionError("no twin record")


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_exports_every_table(tmp_path, capsys, logs, fmt):
    code, out, err = run_twin(["export", str(logs["out"]), "-o", str(tmp_path / "t"),
                               "--format", fmt], capsys)  # fmt: skip
    assert code == 0, err
    summary = _summary(logs["out"])
    read = pq.read_table if fmt == "parquet" else pa_csv.read_csv
    tables = {name: read(tmp_path / "t" / f"{name}.{fmt}") for name in TABLES}
    assert tables["estimates"].num_rows == summary["estimates_written"] > 100
    assert tables["forecasts"].num_rows == 26 * summary["forecasts"]
    assert tables["errors"].num_rows == summary["errors"] > 10
    assert tables["stats"].num_rows >= 2
    assert tables["estimates"].column_names == col.ESTIMATE_COLUMNS
    assert tables["forecasts"].column_names == col.FORECAST_COLUMNS
    assert set(tables["estimates"].column("sysid").to_pylist()) == {1}
    assert f"({fmt})" in out and "forecasts" in out and "vehicles: 1" in out
    assert err.strip() == ""  # a quick export draws no progress bar


def test_a_coarser_tau_step(tmp_path, capsys, logs):
    code, _, err = run_twin(
        ["export", str(logs["out"]), "-o", str(tmp_path), "--tau-step", "0.5", "--quiet"], capsys
    )
    assert code == 0, err
    taus = pq.read_table(tmp_path / "forecasts.parquet").column("tau_s").to_numpy()
    assert sorted(set(taus.tolist())) == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]


def _truncated(logs: dict[str, Path], path: Path) -> Path:
    path.write_bytes(logs["out"].read_bytes()[:-5000])
    return path


def _corrupt(logs: dict[str, Path], path: Path) -> Path:
    data = bytearray(logs["out"].read_bytes())
    with logs["out"].open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    for chunk in chunks:
        data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x5A
    path.write_bytes(bytes(data))
    return path


def _text(logs: dict[str, Path], path: Path) -> Path:
    path.write_text("time,x\n0,1\n")
    return path


def _malformed(logs: dict[str, Path], path: Path) -> Path:
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel("/twin/estimate", "json", 0)
        writer.add_message(channel, 1, b'{"t_ns": 1, "x": "north"}', 1)
        writer.finish()
    return path


BAD = {
    "missing": (lambda logs, p: p, "does not exist"),
    "not-mcap": (_text, "not an MCAP file"),
    "truncated": (_truncated, "damaged or truncated"),
    "corrupt": (_corrupt, "damaged"),
    "input-log": (lambda logs, p: logs["flight"], "holds no twin channels"),
    "malformed": (_malformed, "not what the twin writes"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_and_exit_1(tmp_path, capsys, logs, case):
    make, match = BAD[case]
    path = make(logs, tmp_path / "in.mcap")
    code, out, err = run_twin(["export", str(path), "-o", str(tmp_path / "t")], capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1 and out == ""
    assert len(lines) == 1 and lines[0].startswith("twin export: error: "), err
    assert match in lines[0] and "Traceback" not in err


def test_usage_errors(tmp_path, capsys, logs):
    code, _, err = run_twin(["export", str(logs["out"]), "-o", str(tmp_path), "--format", "xls"],
                            capsys)  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = run_twin(["export", str(logs["out"])], capsys)
    assert code == 2 and "-o" in err
    file = tmp_path / "file"
    file.write_text("")
    code, _, err = run_twin(["export", str(logs["out"]), "-o", str(file)], capsys)
    assert code == 1 and "is a file" in err


def test_help_names_the_tables(capsys):
    code, out, _ = run_twin(["export", "--help"], capsys)
    assert code == 0
    assert all(name in out for name in TABLES) and "--tau-step" in out and "csv" in out


def test_two_vehicles_replayed_export_with_their_sysids(tmp_path, capsys):
    a = fly(default_mission(0, 6.0), seed=0)
    b = fly(default_mission(3, 6.0), seed=3)
    log = _write(
        tmp_path / "ab.tlog", [(MavlinkEncoder(1, 1), _items(a)), (MavlinkEncoder(2, 1), _items(b))]
    )
    out = tmp_path / "ab.mcap"
    code, _, err = run_twin(["replay", str(log), "-o", str(out), "--quiet"], capsys)
    assert code == 0, err
    code, _, err = run_twin(["export", str(out), "-o", str(tmp_path / "t"), "--quiet"], capsys)
    assert code == 0, err
    est = pq.read_table(tmp_path / "t" / "estimates.parquet")
    fc = pq.read_table(tmp_path / "t" / "forecasts.parquet")
    sysid = est.column("sysid").to_numpy()
    for vehicle in (1, 2):
        want = read_twin_output(out, sysid=vehicle)
        rows = sysid == vehicle
        assert np.array_equal(est.column("t_ns").to_numpy()[rows], want.estimate_t_ns)
        assert np.array_equal(est.column("x_m").to_numpy()[rows], want.estimate_x[:, 0])
        n = int((fc.column("sysid").to_numpy() == vehicle).sum())
        assert n == 26 * len(want.forecast_t0_ns) > 0
