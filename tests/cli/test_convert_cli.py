"""``twin convert`` end to end: a simulated tlog (with its truth) and the real log, into MCAP."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
from _run import rewrite_mcap, run_twin
from mcap.reader import make_reader

from twin.adapters.sim_output import write_tlog
from twin.adapters.sources import open_source
from twin.simulator import default_mission, fly

REAL_LOG = (
    Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ardupilot-sitl-vtol.tlog"
)


def records(path: Path, **options) -> list:
    """(key, record) of every item, NaN made comparable."""
    with open_source(path, **options) as source:
        return [(i.key, repr(i.record)) for i in source]


def read_back(path: Path):
    """Messages per topic and the metadata, with CRCs validated by mcap's own reader."""
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = Counter(channel.topic for _, channel, _ in reader.iter_messages())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return topics, metadata


@pytest.fixture(scope="module")
def sim_tlog(tmp_path_factory):
    folder = tmp_path_factory.mktemp("convert")
    flight = fly(default_mission(seed=1, duration_s=10.0), seed=1)
    write_tlog(flight, folder / "flight.tlog")
    return folder / "flight.tlog", flight


def test_converts_a_simulated_tlog_with_its_truth(tmp_path, capsys, sim_tlog):
    tlog, flight = sim_tlog
    out = tmp_path / "flight.mcap"
    code, stdout, stderr = run_twin(["convert", str(tlog), "-o", str(out)], capsys)
    assert code == 0, stderr
    delivered = sum(1 for _ in flight.delivered())
    assert f"{delivered} messages of 8 types" in stdout
    assert f"{len(flight.truth_t_ns)} truth samples" in stdout
    topics, metadata = read_back(out)
    assert topics["/truth/state"] == len(flight.truth_t_ns)
    assert sum(n for t, n in topics.items() if t.startswith("/mavlink/1/1/")) == delivered
    summary = json.loads(metadata["twin.convert.summary"]["stats"])
    assert summary["messages"] == delivered
    # what the twin reads from the MCAP is what it reads from the tlog
    assert records(out) == records(tlog)


def test_converts_the_real_log_losslessly(tmp_path, capsys):
    if not REAL_LOG.is_file():
        pytest.skip(f"the real ArduPilot log is not here ({REAL_LOG})")
    out = tmp_path / "vtol.mcap"
    code, stdout, stderr = run_twin(["convert", str(REAL_LOG), "-o", str(out), "--quiet"], capsys)
    assert code == 0, stderr
    assert stdout == ""
    topics, _ = read_back(out)
    assert sum(topics.values()) == 23_894
    assert len(topics) == 41
    assert topics["/mavlink/1/1/UNKNOWN_164"] == 889  # ArduPilot's SIMSTATE, kept whole
    assert records(out) == records(REAL_LOG)


@pytest.mark.parametrize(
    ("make_input", "match"),
    [
        (lambda d: d / "missing.tlog", "no such file"),
        (lambda d: (d / "empty.tlog").touch() or d / "empty.tlog", "is empty"),
        (
            lambda d: (d / "x.csv").touch() or d / "x.csv",
            "give a file ending in .bin or .log or .mcap or .tlog or .ulg",
        ),
    ],
    ids=["missing", "empty", "suffix"],
)
def test_bad_input_is_one_line_and_exit_1(tmp_path, capsys, make_input, match):
    source = make_input(tmp_path)
    code, _, stderr = run_twin(["convert", str(source), "-o", str(tmp_path / "o.mcap")], capsys)
    assert code == 1
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and match in lines[0], stderr
    assert lines[0].startswith("twin convert: error: ")


def test_output_must_be_mcap(tmp_path, capsys, sim_tlog):
    code, _, stderr = run_twin(
        ["convert", str(sim_tlog[0]), "-o", str(tmp_path / "o.tlog")], capsys
    )
    assert code == 1 and "must be an MCAP file" in stderr


def test_damaged_input_is_converted_with_counts(tmp_path, capsys, sim_tlog):
    data = bytearray(sim_tlog[0].read_bytes())
    data[5000] ^= 0xFF  # somewhere inside a record
    damaged = tmp_path / "damaged.tlog"
    damaged.write_bytes(bytes(data[: len(data) - 7]))  # and cut off
    code, stdout, stderr = run_twin(
        ["convert", str(damaged), "-o", str(tmp_path / "d.mcap")], capsys
    )
    assert code == 0, stderr
    assert "bytes skipped: " in stdout and "bytes skipped: 0," not in stdout
    assert "truncated" in stdout


def test_a_cut_mcap_is_converted_up_to_the_damage_and_exits_1(tmp_path, capsys, sim_tlog):
    # as `twin replay`: everything before the damage is written, then one error line, exit 1
    whole = tmp_path / "whole.mcap"
    assert run_twin(["convert", str(sim_tlog[0]), "-o", str(whole), "--quiet"], capsys)[0] == 0
    chunked = tmp_path / "chunked.mcap"
    rewrite_mcap(whole, chunked, chunk_size=16 * 1024)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(chunked.read_bytes()[: chunked.stat().st_size * 3 // 5])
    out = tmp_path / "out.mcap"
    code, _, stderr = run_twin(["convert", str(cut), "-o", str(out), "--quiet"], capsys)
    assert code == 1, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"twin convert: error: {cut}: damaged or ")
    assert f"{out} holds what was read before it" in lines[0]
    topics, _ = read_back(out)  # a valid MCAP, CRCs checked, with part of the messages
    full, _ = read_back(whole)
    assert 0.2 * sum(full.values()) < sum(topics.values()) < 0.8 * sum(full.values())


def test_random_bytes_fail_in_one_line_and_leave_no_output(tmp_path, capsys):
    noise = tmp_path / "noise.tlog"
    noise.write_bytes(bytes((k * 37 + 11) % 251 for k in range(30_000)))
    out = tmp_path / "noise.mcap"
    code, _, stderr = run_twin(["convert", str(noise), "-o", str(out), "--quiet"], capsys)
    assert code == 1
    assert stderr.strip().splitlines() == [
        f"twin convert: error: {noise}: no MAVLink frames in 30000 bytes; is it a tlog "
        "(8-byte time, then a frame, repeated)?"
    ]
    assert not out.exists()
