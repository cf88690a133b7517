"""``McapSource``: truncated files, invalid JSON and bad fields, a file that is not an MCAP.

Inputs are built in tmp_path with the real simulator and writers (see ``_sources_common``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _sources_common import MS, simulated_flight, write_sim_logs
from mcap.writer import Writer

from twin.adapters._pymavlink import mavlink
from twin.adapters.mavlink_schema import message_to_json, schema_for
from twin.adapters.mcap_mavlink import McapMavlinkWriter
from twin.adapters.sources import open_source
from twin.adapters.tlog_source import TlogSource
from twin.errors import DataError


@pytest.fixture(scope="module")
def flight():
    return simulated_flight()


@pytest.fixture(scope="module")
def sim_logs(flight, tmp_path_factory):
    return write_sim_logs(flight, tmp_path_factory.mktemp("sim"))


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


def test_mcap_with_a_tlog_inside_is_one_clear_error(tmp_path, sim_logs):
    path = tmp_path / "wrong.mcap"
    path.write_bytes(sim_logs[0].read_bytes())
    with pytest.raises(DataError, match="not an MCAP file"):
        open_source(path)
