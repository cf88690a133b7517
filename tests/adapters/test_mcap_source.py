"""``McapSource``: truncated files, invalid JSON and bad fields, a file that is not an MCAP; its
quicker paths (``message_from_json``'s shortcut, ``chunk_records``) against the plain ones.

Inputs are built in tmp_path with the real simulator and writers (see ``_sources_common``).
"""

from __future__ import annotations

import json
import random
import struct
import zlib
from pathlib import Path
from typing import Any

import pytest
from _random_mavlink import ALL_CLASSES, random_message, same_message
from _sources_common import MS, simulated_flight, write_sim_logs
from mcap.opcode import Opcode
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.decode import InvalidMessage
from twin.adapters.mavlink.schema import message_to_json, schema_for
from twin.adapters.mavlink.tlog_source import TlogSource
from twin.adapters.mcap.mavlink_channels import McapMavlinkWriter
from twin.adapters.mcap.source import (
    McapSource,
    _args_by_field,
    _json_plan,
    chunk_records,
    message_from_json,
)
from twin.adapters.sources import open_source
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


# -- the quicker paths against the plain ones ---------------------------------------------------


def _outcome(call: Any) -> Any:
    """What ``call()`` gives: its value's repr (exact floats, NaN as nan), or its error."""
    try:
        value = call()
    except Exception as exc:  # the error is the outcome
        return type(exc), str(exc)
    return repr(value)


def test_json_payloads_read_as_json_loads_reads_them(tmp_path):
    source = McapSource(tmp_path / "unopened.mcap")
    payloads = [
        b'{"a": 1, "b": [1.5, null]}',
        b'{"a":1} \n',  # trailing whitespace
        b'{"a":1}x',  # extra data
        b'{"a":1}{}',
        b'{"\xed\xa0\x80":1}',  # a lone surrogate, as json.loads lets it through
        b'{"\xff":1}',  # not UTF-8
        b' {"a":1}',
        b"{",
        b"[1]",
        '{"a":1}'.encode("utf-16"),
        '{"a":1}'.encode("utf-16-le"),
    ]
    for k, raw in enumerate(payloads):
        try:
            want = json.loads(raw)
        except ValueError:
            want = None
        message = Message(channel_id=1, log_time=k, data=raw, publish_time=0, sequence=k)
        assert source._json(message) == (want if isinstance(want, dict) else None), raw
    assert source.stats.invalid == 5  # extra data twice, not UTF-8, cut off, not an object


#: JSON values a field may hold in a damaged or foreign file
_ODD_VALUES: tuple[Any, ...] = (None, 1, True, 2.5, 1e39, 2**70, "é", "\ud800", [1.0], [1], {})


@pytest.mark.parametrize("cls", ALL_CLASSES, ids=lambda c: c.msgname)
@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")  # 1e39: inf
def test_message_from_json_shortcut_gives_the_field_by_field_result(cls):
    rng = random.Random(cls.id)
    for k in range(12):
        fields = json.loads(json.dumps(message_to_json(random_message(cls, rng))))
        if k % 2:  # one field odd: missing, or of another type or size
            name = rng.choice(cls.fieldnames)
            if k % 4 == 1:
                del fields[name]
            else:
                fields[name] = rng.choice(_ODD_VALUES)
        plan_args = _json_plan(cls.msgname)[1].args(fields)
        want = _outcome(lambda f=fields: _args_by_field(cls, f))
        if plan_args is not None:
            assert repr(list(plan_args)) == want
        got = _outcome(lambda f=fields: message_from_json(cls.msgname, f, 1, 2, 3))
        if isinstance(want, tuple):  # the same error
            assert want[0] in (InvalidMessage, UnicodeEncodeError) and got == want
        else:
            msg = message_from_json(cls.msgname, fields, 1, 2, 3)
            expected = cls(*_args_by_field(cls, fields))
            expected._header = mavlink.MAVLink_header(cls.id, 0, 0, 0, 3, 1, 2)
            same_message(msg, expected)


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _message(channel_id: int, sequence: int, data: bytes) -> bytes:
    return _record(Opcode.MESSAGE, struct.pack("<HIQQ", channel_id, sequence, 10**18, 5) + data)


def _chunk(data: bytes, crc: int | None = None) -> Chunk:
    """An uncompressed chunk of ``data`` (its CRC right unless ``crc`` is given)."""
    return Chunk(
        compression="",
        data=data,
        message_end_time=0,
        message_start_time=0,
        uncompressed_crc=zlib.crc32(data) if crc is None else crc,
        uncompressed_size=len(data),
    )


def test_chunk_records_are_the_mcap_readers_own(tmp_path, sim_logs):
    path = tmp_path / "small.mcap"
    _small_chunk_mcap(path, sim_logs[0])
    with path.open("rb") as f:
        chunks = [
            r
            for r in StreamReader(f, validate_crcs=True, emit_chunks=True).records
            if isinstance(r, Chunk)
        ]
    assert len(chunks) > 3 and chunks[0].compression  # compressed ones, as written
    for chunk in chunks:
        assert chunk_records(chunk) == breakup_chunk(chunk, validate_crc=True)
    messages = _message(1, 0, b'{"a":1}') + _message(2, 7, b"") + _message(1, 8, b"x" * 300)
    channel = _record(Opcode.CHANNEL, struct.pack("<HH", 1, 1) + b"\x00" * 12)
    odd = [
        b"",
        messages,
        messages + channel,  # not a message: the library's breakup
        messages + _record(Opcode.MESSAGE, b"\x00" * 10),  # too short for a message
        messages + b"\x05\x01",  # a record start cut off
        messages[:-5],  # the last message cut off
        messages + _record(0x55, b"abc"),  # an opcode nobody knows
    ]
    for data in odd:
        for chunk in (_chunk(data), _chunk(data, crc=zlib.crc32(data) ^ 1)):
            assert _outcome(lambda c=chunk: chunk_records(c)) == _outcome(
                lambda c=chunk: breakup_chunk(c, validate_crc=True)
            )


def test_the_index_skipping_reader_gives_every_other_record(tmp_path):
    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader

    from twin.adapters.mcap.source import _IndexSkippingReader

    _, mcap_path = write_sim_logs(simulated_flight(), tmp_path)
    with mcap_path.open("rb") as f:
        everything = list(StreamReader(f, validate_crcs=True, emit_chunks=True).records)
    with mcap_path.open("rb") as f:
        skipping = list(_IndexSkippingReader(f, validate_crcs=True, emit_chunks=True).records)
    indexes = [r for r in everything if isinstance(r, MessageIndex)]
    assert indexes, "the file should have message indexes"
    assert skipping == [r for r in everything if not isinstance(r, MessageIndex)]
