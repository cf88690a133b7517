"""``open_source``: dispatch by suffix and scheme, what every source shares, one-line errors.

Inputs are built in tmp_path with the real simulator and writers (see ``_sources_common``).
"""

from __future__ import annotations

import random

import pytest
from _sources_common import (
    comparable,
    delivered_counts,
    late_messages,
    simulated_flight,
    write_sim_logs,
)

from twin.adapters.mavlink.tlog_source import TlogSource
from twin.adapters.mcap.source import McapSource
from twin.adapters.sources import FILE_SOURCES, LINK_SOURCES, dataflash_source, open_source
from twin.adapters.ulog.source import UlogSource
from twin.cli._twin_run import LOG_SUFFIXES
from twin.errors import ConfigError, DataError
from twin.stream.source import Source


@pytest.fixture(scope="module")
def flight():
    return simulated_flight()


@pytest.fixture(scope="module")
def sim_logs(flight, tmp_path_factory):
    return write_sim_logs(flight, tmp_path_factory.mktemp("sim"))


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


def test_sources_satisfy_the_source_protocol(sim_logs):
    for path in sim_logs:
        with open_source(path) as source:
            check: Source = source
            assert isinstance(check.describe, str) and not source.live
            assert source.size_hint is not None and source.size_hint > 0
            n = sum(1 for _ in source)
            assert n == pytest.approx(source.size_hint, rel=0.01)
            assert sum(1 for _ in source) == 0  # single pass


# -- bad input --------------------------------------------------------------------------------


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
    assert {
        ".tlog": TlogSource,
        ".mcap": McapSource,
        ".bin": dataflash_source,
        ".log": dataflash_source,
        ".ulg": UlogSource,
    } == FILE_SOURCES
    assert set(FILE_SOURCES) == set(LOG_SUFFIXES)  # what the CLI names its outputs by
