"""Helpers shared by the source tests (``test_sources``, ``test_tlog_source``, ``test_mcap_source``,
``test_link_source``, ``test_mcap_convert``): the real ArduPilot log, the simulated flight, and
ways of comparing what sources yield.

Inputs are built in tmp_path with the real simulator and writers; live links use real sockets on
127.0.0.1 with ephemeral ports.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import Counter
from pathlib import Path

import pytest

from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.sim_output import write_mcap, write_tlog
from twin.adapters.sources import open_source
from twin.simulator import default_mission, fly

REPO = Path(__file__).resolve().parents[2]
REAL_LOG = REPO.parent / "shared" / "data" / "ardupilot-sitl-vtol.tlog"
needs_real_log = pytest.mark.skipif(
    not REAL_LOG.is_file(),
    reason=f"the real ArduPilot log is not here ({REAL_LOG}); see ../shared/data/README.md",
)
MS = 1_000_000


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


@functools.cache
def simulated_flight():
    """The 10 s default mission, flown once per test session (read only: do not modify it)."""
    return fly(default_mission(seed=0, duration_s=10.0), seed=0)


def write_sim_logs(flight, folder: Path) -> tuple[Path, Path]:
    """``flight`` written as ``folder/f.tlog`` (with its truth beside it) and ``folder/f.mcap``."""
    write_tlog(flight, folder / "f.tlog")
    write_mcap(flight, folder / "f.mcap")
    return folder / "f.tlog", folder / "f.mcap"


def read_real_log():
    """(the source, every item) of the real log, read whole."""
    with open_source(REAL_LOG) as source:
        items = list(source)
    return source, items
