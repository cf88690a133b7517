"""``convert_to_mcap``: the real ArduPilot log into MCAP and back, identical (the CLI's tests
are in tests/cli/test_convert_cli.py)."""

from __future__ import annotations

import pytest
from _sources_common import REAL_LOG, comparable, needs_real_log, read_real_log

from twin.adapters.mcap.convert import convert_to_mcap
from twin.adapters.sources import open_source


@pytest.fixture(scope="module")
def real_items():
    if not REAL_LOG.is_file():
        pytest.skip(f"the real ArduPilot log is not here ({REAL_LOG})")
    return read_real_log()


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
