"""``twin.adapters.export``: the tables hold what the twin output MCAP holds.

The input is a short simulated flight run through the real twin into an MCAP (module fixture);
every check reads that MCAP back independently (mcap's own reader, ``json``) and compares.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json
import pyarrow.parquet as pq
import pytest
from _mcap_read import rewrite_mcap
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer

from twin.adapters.export import columns as col
from twin.adapters.export.decode import explode, flatten
from twin.adapters.export.forecasts import realised, series_ids, tau_grid
from twin.adapters.export.mcap_read import read_twin_channels, twin_key
from twin.adapters.export.tables import build_tables, export_tables
from twin.adapters.mcap.twin_sink import McapTwinSink
from twin.errors import ConfigError, DataError
from twin.operator.bspline import BSplineBasis
from twin.simulator import default_mission, fly
from twin.simulator.source import FlightSource
from twin.state import STATE_NAMES
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig

DOCS = Path(__file__).resolve().parents[2] / "docs" / "export.md"
TAUS = np.round(np.arange(26) * 0.1, 12)


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    """A twin output of an 8 s simulated flight (truth included)."""
    path = tmp_path_factory.mktemp("export") / "out.mcap"
    flight = fly(default_mission(seed=2, duration_s=8.0), seed=2)
    with McapTwinSink(path, {"model_id": "test"}) as sink:
        assemble(TwinConfig(), sink).run(FlightSource(flight))
    return path


@pytest.fixture(scope="module")
def exported(out, tmp_path_factory) -> dict[str, Path]:
    """The output exported both ways: format -> folder."""
    base = tmp_path_factory.mktemp("tables")
    return {fmt: export_tables(out, base / fmt, fmt).directory for fmt in ("parquet", "csv")}


def messages(path: Path, topic: str) -> list[tuple[int, dict]]:
    """(log time, JSON object) of every message on ``topic``, CRCs validated."""
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        return [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages([topic])]


def table(exported: dict[str, Path], name: str) -> pa.Table:
    return pq.read_table(exported["parquet"] / f"{name}.parquet")


def nan(v: float | None) -> float:
    return math.nan if v is None else v


def same(a: float | None, b: float | None) -> bool:
    """Equal, with null / None / NaN all one value."""
    a, b = nan(a), nan(b)
    return (math.isnan(a) and math.isnan(b)) or a == b


# -- columns ----------------------------------------------------------------------------------


def documented() -> dict[str, list[str]]:
    """Per table section of docs/export.md (``## `name` ``), the backticked names in the first
    cell of its column table."""
    found: dict[str, list[str]] = {}
    section = None
    for line in DOCS.read_text().splitlines():
        head = re.fullmatch(r"## `(\w+)`.*", line)
        if head:
            section = head.group(1)
            found[section] = []
        elif section and line.startswith("| `"):
            found[section] += re.findall(r"`([^`]+)`", line.split("|")[1])
    return found


def test_the_tables_have_the_documented_columns(exported):
    docs = documented()
    assert table(exported, "estimates").column_names == docs["estimates"] == col.ESTIMATE_COLUMNS
    assert table(exported, "forecasts").column_names == docs["forecasts"] == col.FORECAST_COLUMNS
    errors = table(exported, "errors").column_names
    pattern = "{block}_{group}_{unit}_tau{h}s"
    assert docs["errors"] == [*col.ERROR_HEAD, pattern]
    keys = ["t0_5", "t1_0", "t1_5", "t2_0", "t2_5"]
    assert errors == col.ERROR_HEAD + col.error_columns(keys)
    assert (
        "vs_truth_position_m_tau2_5s" in errors and "cv_vs_estimate_rates_radps_tau0_5s" in errors
    )
    stats = table(exported, "stats").column_names
    assert docs["stats"][:3] == stats[:3] == col.STATS_HEAD


def test_parquet_loads_with_pandas_where_installed(exported):
    pd = pytest.importorskip("pandas")
    frame = pd.read_parquet(exported["parquet"] / "forecasts.parquet")
    assert list(frame.columns) == col.FORECAST_COLUMNS
    assert frame["tau_s"].max() == 2.5
    csv = pd.read_csv(exported["csv"] / "estimates.csv")
    assert list(csv.columns) == col.ESTIMATE_COLUMNS


# -- values against the MCAP ------------------------------------------------------------------


def test_an_estimate_row_is_its_message(out, exported):
    est = table(exported, "estimates").to_pylist()
    msgs = messages(out, "/twin/estimate")
    assert len(est) == len(msgs) > 100
    names = {c: n for c, n in zip(col.STATE_COLUMNS, STATE_NAMES, strict=True)}
    for row, (log_ns, m) in zip(est, msgs, strict=True):
        assert (row["sysid"], row["log_time_ns"], row["t_ns"]) == (1, log_ns, m["t_ns"])
        assert row["t_s"] == m["t_ns"] / 1e9
        for c, n in names.items():
            assert same(row[c], m[n]) and same(row[f"sigma_{c}"], m[f"sigma_{n}"]), c
        for k in ("nis", "nis_dim", "measurement", "accepted", "reinitialised"):
            assert same(row[k], m[k]) if k == "nis" else row[k] == m[k], k


def test_forecast_rows_sample_each_forecast_on_the_grid(out, exported):
    fc = table(exported, "forecasts")
    msgs = messages(out, "/twin/forecast")
    assert fc.num_rows == 26 * len(msgs) and len(msgs) > 20
    ids = fc.column("forecast_id").to_numpy()
    assert np.array_equal(ids, np.repeat(np.arange(len(msgs)), 26))
    assert np.array_equal(fc.column("tau_s").to_numpy(), np.tile(TAUS, len(msgs)))
    pred = np.column_stack([fc.column(c).to_numpy() for c in col.prefixed("pred_")])
    cv = np.column_stack(
        [fc.column(c).to_numpy() for c in col.prefixed("cv_", col.POSITION_COLUMNS)]
    )
    hold = np.column_stack(
        [fc.column(c).to_numpy() for c in col.prefixed("hold_", col.POSITION_COLUMNS)]
    )
    rows = fc.to_pylist()
    for i, (log_ns, m) in enumerate(msgs):
        at = slice(26 * i, 26 * (i + 1))
        cp = np.asarray(m["control_points"])
        x0 = cp[0]
        assert np.array_equal(pred[26 * i], x0)  # tau = 0: the initial state
        assert np.array_equal(pred[26 * i + 25], cp[-1])  # 2.5 s: the spline's end
        end = [m["end"][n] for n in STATE_NAMES]  # the same, before rounding to 1e-7
        assert np.allclose(pred[26 * i + 25], end, rtol=0, atol=1e-7)
        spline = BSplineBasis(np.asarray(m["knots"]), m["degree"]).evaluate(cp, TAUS)
        assert np.allclose(pred[at], spline, rtol=0, atol=1e-12)
        assert np.allclose(cv[at], x0[0:3] + TAUS[:, None] * x0[3:6], rtol=0, atol=1e-12)
        assert np.array_equal(hold[at], np.tile(x0[0:3], (26, 1)))
        first = rows[26 * i]
        assert (first["t0_ns"], first["log_time_ns"], first["sysid"]) == (m["t0_ns"], log_ns, 1)
        assert first["method"] == m["method"] and first["model_id"] == m["model_id"]
        assert first["setpoint_yaw_rad"] == m["setpoint"]["yaw"]
        assert rows[26 * i + 25]["t_s"] == (m["t0_ns"] + 2_500_000_000) / 1e9


def test_realised_is_the_estimates_interpolated(out, exported):
    fc = table(exported, "forecasts")
    est = messages(out, "/twin/estimate")
    t = np.array([m["t_ns"] for _, m in est])
    x = np.array([[nan(m[n]) for n in STATE_NAMES] for _, m in est])
    q = fc.column("t0_ns").to_numpy() + np.round(fc.column("tau_s").to_numpy() * 1e9).astype(int)
    covered = (q >= t[0]) & (q <= t[-1])
    assert covered.any() and not covered.all()  # the last forecasts run past the flight
    for c, n in zip(col.STATE_COLUMNS, STATE_NAMES, strict=True):
        got = fc.column(f"real_{c}").to_numpy(zero_copy_only=False)
        assert np.all(np.isnan(got[~covered])), c
        if n == "yaw":  # the short way round: compare on the circle
            want = np.interp(q[covered], t, np.unwrap(x[:, 8]))
            assert np.allclose(np.angle(np.exp(1j * (got[covered] - want))), 0, atol=1e-9)
        else:
            assert np.allclose(got[covered], np.interp(q[covered], t, x[:, STATE_NAMES.index(n)]))


def test_realised_errors_agree_with_the_twins_own(out, exported):
    """The twin scores against every estimate, the table against the written ones: at 2.5 s
    the position errors agree to well under a micrometre in the median, to 1 cm at most."""
    errors = {m["t0_ns"]: m for _, m in messages(out, "/twin/forecast/error")}
    diffs = []
    for row in table(exported, "forecasts").to_pylist():
        err = errors.get(row["t0_ns"])
        if row["tau_s"] != 2.5 or err is None:
            continue
        p = [row[f"pred_{c}"] - row[f"real_{c}"] for c in col.POSITION_COLUMNS]
        diffs.append(abs(math.hypot(*p) - err["vs_estimate"]["position"]["t2_5"]))
    assert len(diffs) > 20 and np.median(diffs) < 1e-6 and max(diffs) < 1e-2


def test_error_rows_are_the_records_flattened(out, exported):
    rows = table(exported, "errors").to_pylist()
    msgs = messages(out, "/twin/forecast/error")
    assert len(rows) == len(msgs) > 20
    for row, (log_ns, m) in zip(rows, msgs, strict=True):
        assert (row["t0_ns"], row["log_time_ns"], row["sysid"]) == (m["t0_ns"], log_ns, 1)
        assert row["setpoint_changed"] == m["setpoint_changed"]
        assert row["setpoint_stale"] == m["setpoint_stale"]
        for block in col.ERROR_BLOCKS:
            for group, per_tau in (m[block] or {}).items():
                for key, value in per_tau.items():
                    assert same(row[col.error_column(block, group, key)], value)
    assert all(row["vs_truth_position_m_tau2_5s"] is not None for row in rows)  # truth here


def test_stats_rows_are_the_snapshots_flattened(out, exported):
    rows = table(exported, "stats").to_pylist()
    msgs = messages(out, "/twin/stats")
    assert len(rows) == len(msgs) >= 2
    for row, (log_ns, m) in zip(rows, msgs, strict=True):
        assert (row["topic"], row["log_time_ns"]) == ("/twin/stats", log_ns)
        for name, value in flatten(m).items():
            assert row[name] == value, name
    assert rows[-1]["status"] == "complete" and rows[-1]["vehicles.0.sysid"] == 1


def test_csv_reads_back_the_same_numbers(exported):
    for name in ("estimates", "forecasts", "errors", "stats"):
        want = table(exported, name)
        got = pa_csv.read_csv(exported["csv"] / f"{name}.csv")
        assert got.column_names == want.column_names and got.num_rows == want.num_rows, name
        for c in want.column_names:
            a, b = want.column(c).to_pylist(), got.column(c).to_pylist()
            if pa.types.is_floating(want.schema.field(c).type):
                assert all(same(x, y) for x, y in zip(a, b, strict=True)), (name, c)
            else:
                assert a == b, (name, c)


# -- reading ----------------------------------------------------------------------------------


def test_an_output_without_indexes_reads_the_same(out, tmp_path):
    """A file written without summary indexes is read record by record: the same tables."""
    plain = tmp_path / "plain.mcap"
    rewrite_mcap(out, plain, metadata=True, index_types=IndexType.NONE, use_summary_offsets=False)
    a = build_tables(read_twin_channels(out), 0.1)
    b = build_tables(read_twin_channels(plain), 0.1)
    for name in a:
        assert a[name].equals(b[name]), name


def test_topics_of_every_vehicle_are_recognised():
    assert twin_key("/twin/estimate") == ("estimate", None)
    assert twin_key("/twin/2/forecast") == ("forecast", 2)
    assert twin_key("/twin/17/forecast/error") == ("error", 17)
    assert twin_key("/twin/stats") == ("stats", None)
    assert twin_key("/twin/forecast/bounds") is None and twin_key("/viewer/pose") is None


def test_bad_files_are_one_clear_error(out, tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        read_twin_channels(tmp_path / "none.mcap")
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap\n")
    with pytest.raises(DataError, match="not an MCAP file"):
        read_twin_channels(text)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size // 2])
    with pytest.raises(DataError, match="damaged or truncated"):
        read_twin_channels(cut)
    flipped = tmp_path / "flipped.mcap"
    data = bytearray(out.read_bytes())
    with out.open("rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF  # inside the zstd data
    flipped.write_bytes(bytes(data))
    with pytest.raises(DataError, match="damaged"):
        read_twin_channels(flipped)


def test_an_input_log_is_not_a_twin_output(tmp_path):
    from twin.adapters.sim_output import write_mcap

    log = tmp_path / "flight.mcap"
    write_mcap(fly(default_mission(seed=0, duration_s=2.0), seed=0), log)
    with pytest.raises(DataError, match="no twin channels"):
        read_twin_channels(log)


def test_the_output_folder_must_be_a_folder(out, tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="is a file"):
        export_tables(out, tmp_path / "file")
    with pytest.raises(ConfigError, match="unknown format"):
        export_tables(out, tmp_path / "t", "xlsx")


def test_a_coarser_grid(out, tmp_path):
    fc = pq.read_table(export_tables(out, tmp_path, tau_step_s=0.3).files["forecasts"])
    assert sorted(set(fc.column("tau_s").to_pylist())) == [0.0, 0.3, 0.6, 0.9, 1.2, 1.5, 1.8,
                                                          2.1, 2.4]  # fmt: skip


# -- the pieces -------------------------------------------------------------------------------


def test_tau_grid():
    assert tau_grid(0.1, 2.5).tolist() == TAUS.tolist() and tau_grid(0.1, 2.5)[-1] == 2.5
    assert tau_grid(0.5, 2.5).tolist() == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
    assert tau_grid(1.0, 2.5).tolist() == [0.0, 1.0, 2.0]
    with pytest.raises(ConfigError):
        tau_grid(0.0, 2.5)


def test_realised_interpolates_within_each_series():
    t = np.array([0, 10, 20, 30, 10, 20, 20, 40], dtype=np.int64)  # a clock reset at index 4
    x = np.zeros((8, 12))
    x[:, 0] = [0.0, 1.0, 2.0, 3.0, 10.0, 20.0, 21.0, 41.0]
    x[:, 8] = [3.0, -3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # yaw across +-pi between 0 and 10
    reinit = np.zeros(8, dtype=bool)
    reinit[7] = True  # the last estimate restarts the filter: a series of its own
    series = series_ids(t, reinit)
    assert series.tolist() == [0, 0, 0, 0, 1, 1, 1, 2]
    q = np.array([5, 10, 30, 31, 15, 20, 25, 40, 41, 5], dtype=np.int64)
    qs = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 5])
    got = realised(t, x, series, q, qs)
    expect = [0.5, 1.0, 3.0, math.nan, 15.5, 21.0, math.nan, 41.0, math.nan, math.nan]
    assert all(same(a, b) for a, b in zip(got[:, 0], expect, strict=True))  # last at 20 wins
    mid = 3.0 + 0.5 * (2 * math.pi - 6.0)  # half way the short way round, then wrapped
    assert math.isclose(got[0, 8], math.remainder(mid, 2 * math.pi), abs_tol=1e-12)
    assert abs(got[0, 8]) > 3.1


def test_flatten_and_explode_agree():
    rows = [
        {"a": {"b": 1, "c": [1.5, 2.5]}, "v": [{"s": 1}]},
        {"a": {"b": 2, "c": [3.5]}, "d": "x"},
    ]
    flat = [flatten(r) for r in rows]
    assert flat[0] == {"a.b": 1, "a.c.0": 1.5, "a.c.1": 2.5, "v.0.s": 1}
    lines = "\n".join(json.dumps(r) for r in rows).encode()
    exploded = explode(pa_json.read_json(pa.BufferReader(lines))).to_pylist()
    for f, e in zip(flat, exploded, strict=True):
        assert {k: v for k, v in e.items() if v is not None} == f


def test_two_vehicles_in_one_output(tmp_path):
    """The primary on /twin/..., vehicle 2 on /twin/2/...: one table, told apart by sysid."""
    path = tmp_path / "two.mcap"
    a = fly(default_mission(seed=0, duration_s=5.0), seed=0)
    b = fly(default_mission(seed=3, duration_s=5.0), seed=3)
    with McapTwinSink(path) as sink:
        first = sink.vehicle(1, primary=True)
        second = sink.vehicle(2, primary=False)
        for target, flight in ((first, a), (second, b)):
            assemble(TwinConfig(), target).run(FlightSource(flight))
        sink.finish({"vehicles": [{"sysid": 1, "primary": True}, {"sysid": 2}]})
    tables = build_tables(read_twin_channels(path), 0.1)
    est = tables["estimates"]
    sysids = est.column("sysid").to_pylist()
    assert sysids == sorted(sysids) and set(sysids) == {1, 2}
    for sysid, topic in ((1, "/twin/estimate"), (2, "/twin/2/estimate")):
        t = [m["t_ns"] for _, m in messages(path, topic)]
        rows = [r["t_ns"] for r in est.to_pylist() if r["sysid"] == sysid]
        assert rows == t and len(t) > 50
        n = len(messages(path, topic.replace("estimate", "forecast")))
        fc = [r for r in tables["forecasts"].column("sysid").to_pylist() if r == sysid]
        assert len(fc) == 26 * n > 0


def test_copies_of_one_output_export_identically(out, tmp_path):
    copy = tmp_path / "copy.mcap"
    shutil.copy(out, copy)
    a, b = build_tables(read_twin_channels(out), 0.1), build_tables(read_twin_channels(copy), 0.1)
    assert all(a[n].equals(b[n]) for n in a)


def test_a_long_csv_is_written_in_two_halves_to_the_same_bytes(tmp_path):
    from twin.adapters.export.tables import _write_csv

    rng = np.random.default_rng(0)
    n = 60_001
    t = pa.table({"a": rng.normal(size=n), "b": np.arange(n), "c": pa.array(["x"] * n)})
    _write_csv(t, tmp_path / "split.csv")
    pa_csv.write_csv(t, tmp_path / "whole.csv")
    assert (tmp_path / "split.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()


def one_channel_mcap(path: Path, topic: str, payloads: list[bytes]) -> Path:
    """An MCAP with one JSON channel ``topic`` holding ``payloads``."""
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        channel = writer.register_channel(topic, "json", schema)
        for i, data in enumerate(payloads):
            writer.add_message(channel, 1_000 + i, data, 1_000 + i)
        writer.finish()
    return path


@pytest.mark.parametrize(
    ("topic", "payload", "match"),
    [
        ("/twin/estimate", b"not json", "not JSON"),
        ("/twin/estimate", b'{"t_ns": 5, "x": "north"}', "not what the twin writes"),
        ("/twin/estimate", b'{"x": 1.0}', "without t_ns"),
        ("/twin/forecast", b'{"t0_ns": 5, "knots": [0, 1], "degree": 3}', "control points"),
        ("/twin/forecast/error", b"[1, 2]", "not a JSON object"),
        ("/twin/stats", b"{", "not JSON"),
    ],
)
def test_messages_not_of_the_twins_form_are_one_clear_error(tmp_path, topic, payload, match):
    path = one_channel_mcap(tmp_path / "odd.mcap", topic, [payload])
    with pytest.raises(DataError, match=match):
        build_tables(read_twin_channels(path), 0.1)


def test_forecasts_written_otherwise_read_the_same(out, tmp_path):
    """Forecast JSON in another key order and spacing (not the twin's template) takes the
    message-by-message path to the same table."""
    other = tmp_path / "other.mcap"
    with out.open("rb") as f, other.open("wb") as g:
        writer = Writer(g)
        writer.start()
        ids = {}
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic not in ("/twin/estimate", "/twin/forecast"):
                continue
            if channel.topic not in ids:
                ids[channel.topic] = writer.register_channel(channel.topic, "json", 0)
            data = message.data
            if channel.topic == "/twin/forecast":
                data = json.dumps(json.loads(data), sort_keys=True, indent=1).encode()
            writer.add_message(ids[channel.topic], message.log_time, data, message.publish_time)
        writer.finish()
    a = build_tables(read_twin_channels(out), 0.1)["forecasts"]
    b = build_tables(read_twin_channels(other), 0.1)["forecasts"]
    assert a.drop_columns(["sysid"]).equals(b.drop_columns(["sysid"]))
    assert b.column("sysid").null_count == b.num_rows  # no summary: which vehicle is not known


def test_a_forecast_with_unusable_knots_is_one_clear_error(tmp_path):
    cp = [[0.0] * 12] * 4
    bad = {"t0_ns": 5, "horizon_s": 2.5, "degree": 3, "knots": [0, 0, 0, 0, 2, 1, 1, 1]}
    payload = json.dumps({**bad, "control_points": cp, "state_names": list(STATE_NAMES)})
    path = one_channel_mcap(tmp_path / "knots.mcap", "/twin/forecast", [payload.encode()])
    with pytest.raises(DataError, match="unusable knots"):
        build_tables(read_twin_channels(path), 0.1)
