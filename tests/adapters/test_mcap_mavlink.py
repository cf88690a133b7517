"""MAVLink-in-MCAP, read back with mcap's own readers (CRCs checked) and jsonschema."""

from __future__ import annotations

import base64
import json
import math
from collections import Counter

import numpy as np
import pytest
from _mcap_read import read_mcap
from mcap.writer import CompressionType

from twin.adapters.mavlink._pymavlink import mavlink, mavutil
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.framing import StreamFramer
from twin.adapters.mavlink.schema import INTEGER_RANGES, message_to_json, schema_for
from twin.adapters.mcap.mavlink_channels import (
    TRUTH_TOPIC,
    UNKNOWN_SCHEMA_NAME,
    McapMavlinkWriter,
    resolve_compression,
    truth_schema,
    unknown_schema,
)
from twin.adapters.mcap.source import McapSource
from twin.adapters.sim_output import write_mcap, write_tlog
from twin.errors import ConfigError, DataError
from twin.messages import Attitude, LocalPositionNed
from twin.state import STATE_NAMES
from twin.stream.source import SourceStats


def jsonschema_module():
    """The validator package; only the schema-validating tests need it (test extra)."""
    return pytest.importorskip("jsonschema", reason="install the test extra: `jsonschema`")


def test_topics_schemas_encodings_and_times(tmp_path, flight):
    path = tmp_path / "f.mcap"
    summary = write_mcap(flight, path)
    rows, file_summary, metadata = read_mcap(path)

    mav_rows = [r for r in rows if r[1].topic.startswith("/mavlink/")]
    delivered = list(flight.delivered())
    assert len(mav_rows) == len(delivered) == summary.total
    seqs = [i % 256 for i, e in enumerate(flight.emissions) if not e.dropped]
    by_arrival = sorted(mav_rows, key=lambda r: (r[2].log_time, r[2].sequence))
    names = Counter()
    for (schema, channel, message, data), emission, seq in zip(
        by_arrival, delivered, seqs, strict=True
    ):
        name = channel.topic.rsplit("/", 1)[1]
        names[name] += 1
        assert channel.topic == f"/mavlink/1/1/{name}"
        assert channel.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        assert schema.name == f"mavlink.{name}"
        assert json.loads(schema.data)["title"] == f"mavlink.{name}"
        assert message.log_time == emission.arrival_ns
        assert message.sequence == seq
        t_ns = emission.msg.t_ns
        if name == "HEARTBEAT":  # carries no autopilot time
            assert message.publish_time == message.log_time
        elif name == "HIGHRES_IMU":
            assert message.publish_time == data["time_usec"] * 1000 == t_ns // 1000 * 1000
        else:  # the others carry time_boot_ms (SYSTEM_TIME: its boot time, not the Unix one)
            assert message.publish_time == data["time_boot_ms"] * 1_000_000
            assert message.publish_time == t_ns // 1_000_000 * 1_000_000
        assert "mavpackettype" not in data
    assert names == Counter(summary.messages)
    assert len(names) == 8

    # one channel per (sysid, compid, type), plus the truth; schemas listed in the summary
    topics = Counter(c.topic for c in file_summary.channels.values())
    assert set(topics.values()) == {1} and len(topics) == 9
    assert {s.name for s in file_summary.schemas.values()} == {
        *(f"mavlink.{n}" for n in names),
        "twin.TruthState",
    }
    stats = file_summary.statistics
    assert stats.message_count == len(rows)
    assert file_summary.chunk_indexes  # chunked and indexed

    assert set(metadata) == {"twin.simulate", "twin.simulate.summary"}
    assert metadata["twin.simulate"]["mission"] == "hand-built"
    assert json.loads(metadata["twin.simulate"]["rates_hz"]) == {"ATTITUDE": 50}
    final = metadata["twin.simulate.summary"]
    assert json.loads(final["complete"]) is True
    assert json.loads(final["dropped"]) == summary.dropped > 0


def test_mcap_holds_the_wire_values_a_tlog_holds(tmp_path, flight):
    write_mcap(flight, tmp_path / "f.mcap")
    write_tlog(flight, tmp_path / "f.tlog")
    rows, _, _ = read_mcap(tmp_path / "f.mcap")
    mav = sorted(
        (r for r in rows if r[1].topic.startswith("/mavlink/")), key=lambda r: r[2].log_time
    )
    conn = mavutil.mavlink_connection(str(tmp_path / "f.tlog"))
    try:
        received = iter(lambda: conn.recv_match(blocking=False), None)
        for (_, channel, _, data), msg in zip(mav, received, strict=True):
            assert channel.topic.endswith("/" + msg.get_type())
            for name, value in msg.to_dict().items():
                if name == "mavpackettype":
                    continue
                if isinstance(value, float):  # float32 on the wire: same bits back
                    assert (data[name] is None) == math.isnan(value)
                    if data[name] is not None:
                        assert np.float32(data[name]) == np.float32(value)
                else:
                    assert data[name] == value
    finally:
        conn.close()
    # shortest float32 decimals, not 17-digit doubles
    lpn = next(d for _, c, _, d in rows if c.topic.endswith("LOCAL_POSITION_NED"))
    assert lpn["y"] == -2.0 and len(json.dumps(lpn)) < 160


def test_truth_channel(tmp_path, flight):
    path = tmp_path / "f.mcap"
    write_mcap(flight, path)
    rows, _, _ = read_mcap(path)
    truth = [r for r in rows if r[1].topic == TRUTH_TOPIC]
    assert len(truth) == len(flight.truth_t_ns)
    schema = json.loads(truth[0][0].data)
    assert schema["title"] == truth[0][0].name == "twin.TruthState"
    for (_, _, message, data), t, x in zip(truth, flight.truth_t_ns, flight.truth_x, strict=True):
        assert data["t_ns"] == t == message.publish_time
        assert message.log_time == t + flight.boot_unix_ns
        assert [data[n] for n in STATE_NAMES] == pytest.approx(x.tolist(), abs=0)
    # written in log-time order, interleaved with the MAVLink messages
    log_times = [r[2].log_time for r in rows]
    assert log_times == sorted(log_times)


def test_schemas_validate_every_message(tmp_path, flight):
    jsonschema = jsonschema_module()
    path = tmp_path / "f.mcap"
    write_mcap(flight, path)
    rows, _, _ = read_mcap(path)
    validators = {}
    nulls = 0
    for schema, _, _, data in rows:
        if schema.id not in validators:
            doc = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(doc)
            validators[schema.id] = jsonschema.Draft202012Validator(doc)
        validators[schema.id].validate(data)
        nulls += data.get("temperature", 0) is None
    assert nulls > 0  # NaN (unknown temperature) is written as null, and the schema allows it
    assert len(validators) == 9


def test_every_common_message_has_a_valid_schema():
    jsonschema = jsonschema_module()
    for cls in mavlink.mavlink_map.values():
        doc = schema_for(cls)
        jsonschema.Draft202012Validator.check_schema(doc)
        assert doc["title"] == f"mavlink.{cls.msgname}"
        assert set(doc["required"]) == set(cls.fieldnames)


def test_schema_types_follow_pymavlink():
    hb = schema_for("HEARTBEAT")["properties"]
    assert hb["custom_mode"] == {"type": "integer", "minimum": 0, "maximum": 2**32 - 1}
    q = schema_for("ATTITUDE_QUATERNION")["properties"]
    assert q["q1"]["type"] == ["number", "null"]
    assert q["repr_offset_q"]["type"] == "array" and q["repr_offset_q"]["maxItems"] == 4
    # pymavlink lists array lengths in wire order: PARAM_REQUEST_READ reorders its fields
    p = schema_for("PARAM_REQUEST_READ")["properties"]
    assert p["param_id"] == {"type": "string", "maxLength": 16}
    assert p["param_index"]["minimum"] == -(2**15)
    with pytest.raises(DataError, match="not a message"):
        schema_for("NO_SUCH_MESSAGE")


def test_message_to_json_handles_text_nan_and_arrays():
    jsonschema = jsonschema_module()
    parser = mavlink.MAVLink(None, 1, 1)
    text = mavlink.MAVLink_statustext_message(severity=6, text=b"armed", id=0, chunk_seq=0)
    decoded = parser.decode(bytearray(text.pack(parser)))
    assert message_to_json(decoded) == {"severity": 6, "text": "armed", "id": 0, "chunk_seq": 0}
    att = mavlink.MAVLink_attitude_quaternion_message(1, math.nan, 0, 0, 1, math.inf, 0, 0, [0] * 4)
    data = message_to_json(att)
    assert data["q1"] is None and data["rollspeed"] is None and data["q4"] == 1
    jsonschema.validate(data, schema_for(att))


def test_exception_mid_stream_leaves_a_readable_mcap(tmp_path, flight):
    path = tmp_path / "crash.mcap"
    seen = []

    def progress(n):
        seen.append(n)
        if sum(seen) >= 256:
            raise RuntimeError("producer crashed")

    with pytest.raises(RuntimeError, match="producer crashed"):
        write_mcap(flight, path, progress=progress)
    rows, file_summary, metadata = read_mcap(path)
    mav = [r for r in rows if r[1].topic.startswith("/mavlink/")]
    # progress reports every 256 emissions, so all before the crash were written
    delivered_first = [e for e in flight.emissions[:256] if not e.dropped]
    assert len(mav) == len(delivered_first)
    assert [r[2].log_time for r in mav] == [e.arrival_ns for e in delivered_first]
    assert file_summary.statistics.message_count == len(rows)
    final = metadata["twin.simulate.summary"]
    assert json.loads(final["complete"]) is False
    assert sum(json.loads(final["messages"]).values()) == len(mav)
    assert json.loads(final["dropped"]) is None  # unknown: the loop died


def test_keyboard_interrupt_mid_stream_still_finishes_the_file(tmp_path):
    path = tmp_path / "ctrl-c.mcap"
    encoder = MavlinkEncoder()
    with pytest.raises(KeyboardInterrupt), McapMavlinkWriter(path, {"run": "x"}) as out:
        for k in range(100):
            rec = LocalPositionNed(k * 10_000_000, (float(k), 0.0, 0.0), (0.0, 0.0, 0.0))
            out.write(encoder.pack(rec), 1_700_000_000_000_000_000 + k)
            if k == 49:
                raise KeyboardInterrupt
    rows, _, metadata = read_mcap(path)
    assert [d["x"] for *_, d in rows] == [float(k) for k in range(50)]
    assert metadata == {"twin": {"run": "x"}}


def test_stop_request_gives_a_valid_partial_file(tmp_path, flight):
    path = tmp_path / "stopped.mcap"
    done = []
    summary = write_mcap(flight, path, progress=done.append, should_stop=lambda: sum(done) > 0)
    assert summary.interrupted
    rows, _, metadata = read_mcap(path)
    assert sum(r[1].topic.startswith("/mavlink/") for r in rows) == summary.total > 0
    assert json.loads(metadata["twin.simulate.summary"]["complete"]) is False


def test_writer_from_decoded_messages_of_several_components(tmp_path):
    jsonschema = jsonschema_module()
    path = tmp_path / "multi.mcap"
    a, b = MavlinkEncoder(1, 1), MavlinkEncoder(2, 191)
    rec = LocalPositionNed(5_000_000, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    with McapMavlinkWriter(path) as out:
        for enc in (a, b, a):
            # decode the frame as a receiver would, then write what was received
            parser = mavlink.MAVLink(None)
            out.write(parser.decode(bytearray(enc.frame(rec))), 42)
        out.write_truth(5_000_000, np.arange(12.0), 42)
        with pytest.raises(DataError, match="shape"):
            out.write_truth(0, np.zeros(3), 0)
    rows, file_summary, _ = read_mcap(path)
    assert [(r[1].topic, r[2].sequence) for r in rows] == [
        ("/mavlink/1/1/LOCAL_POSITION_NED", 0),
        ("/mavlink/2/191/LOCAL_POSITION_NED", 0),
        ("/mavlink/1/1/LOCAL_POSITION_NED", 1),
        ("/truth/state", 0),
    ]
    assert all(r[2].publish_time == 5_000_000 for r in rows)
    assert len(file_summary.schemas) == 2  # one schema shared by both components' channels
    jsonschema.validate(rows[-1][3], truth_schema())


def test_publish_time_falls_back_to_log_time(tmp_path):
    path = tmp_path / "nt.mcap"
    parser = mavlink.MAVLink(None, 1, 1)
    text = mavlink.MAVLink_statustext_message(severity=6, text=b"hi", id=0, chunk_seq=0)
    text.pack(parser)
    with McapMavlinkWriter(path) as out:
        out.write(text, 1_234)
    (row,), _, _ = read_mcap(path)
    assert row[2].publish_time == row[2].log_time == 1_234


def test_compression_choices():
    assert resolve_compression("none") is CompressionType.NONE
    assert resolve_compression("auto") in set(CompressionType)
    with pytest.raises(ConfigError, match="choose one of: auto, zstd, lz4, none"):
        resolve_compression("gzip")


def test_writing_when_not_open_says_how(tmp_path):
    with pytest.raises(DataError, match="not open"):
        McapMavlinkWriter(tmp_path / "x.mcap").write_truth(0, np.zeros(12), 0)


def _unknown_frame(seq: int, sysid: int, compid: int, msgid: int, payload: bytes, v1=False):
    """A frame of a message outside the common dialect: its CRC cannot be checked, so any two
    bytes do."""
    if v1:
        return bytes([0xFE, len(payload), seq, sysid, compid, msgid]) + payload + b"\x12\x34"
    header = bytes([0xFD, len(payload), 0, 0, seq, sysid, compid]) + msgid.to_bytes(3, "little")
    return header + payload + b"\x12\x34"


def test_frames_outside_the_dialect_are_kept_whole_and_read_back_identical(tmp_path):
    jsonschema = jsonschema_module()
    unknown = [
        _unknown_frame(7, 1, 1, 164, bytes(range(1, 43))),  # ArduPilot's SIMSTATE
        _unknown_frame(8, 1, 1, 178, bytes(range(24))),  # AHRS2
        _unknown_frame(9, 2, 191, 42_000, b"\x00\xff" * 5),  # an id past MAVLink 1's range
        _unknown_frame(10, 1, 1, 182, bytes(40), v1=True),
        _unknown_frame(11, 1, 1, 164, bytes(range(2, 44))),  # the first channel again
    ]
    known = MavlinkEncoder(1, 1).frame(Attitude(1_000_000, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0)))
    frames = [*unknown[:2], known, *unknown[2:]]
    stats = SourceStats()
    received = StreamFramer(stats).feed(b"".join(frames))  # as a source receives them
    assert len(received) == len(frames) and stats.bad_bytes == 0
    path = tmp_path / "unknown.mcap"
    with McapMavlinkWriter(path) as out:
        for k, msg in enumerate(received):
            out.write(msg, 10**18 + k)

    rows, file_summary, _ = read_mcap(path)
    assert [r[1].topic for r in rows] == [
        "/mavlink/1/1/UNKNOWN_164",
        "/mavlink/1/1/UNKNOWN_178",
        "/mavlink/1/1/ATTITUDE",
        "/mavlink/2/191/UNKNOWN_42000",
        "/mavlink/1/1/UNKNOWN_182",
        "/mavlink/1/1/UNKNOWN_164",
    ]
    assert len(file_summary.channels) == 5 and len(file_summary.schemas) == 2
    for (schema, channel, message, data), frame in zip(rows, frames, strict=True):
        if channel.topic.endswith("ATTITUDE"):
            continue
        assert schema.name == UNKNOWN_SCHEMA_NAME and channel.message_encoding == "json"
        assert json.loads(schema.data) == unknown_schema()
        jsonschema.validate(data, unknown_schema())
        assert data["msgid"] == int(channel.topic.rsplit("_", 1)[1])
        assert data["frame"] == base64.b64encode(frame).decode("ascii")
        assert message.publish_time == message.log_time
        assert message.sequence == frame[2 if frame[0] == 0xFE else 4]

    with McapSource(path) as source:
        items = list(source)
    back = [i.raw for i in items]
    assert [bytes(m.get_msgbuf()) for m in back if m.get_type().startswith("UNKNOWN_")] == unknown
    assert message_to_json(back[2]) == message_to_json(received[2])  # known: rebuilt from JSON
    assert [i.arrival_ns for i in items] == [10**18 + k for k in range(len(frames))]
    assert [(i.key.sysid, i.key.compid, i.key.name, i.seq) for i in items] == [
        (m.get_srcSystem(), m.get_srcComponent(), m.get_type(), m.get_seq()) for m in received
    ]
    assert source.stats.unknown == len(unknown) and source.stats.decoded == 1
    assert (source.stats.invalid, source.stats.bad_bytes) == (0, 0)


def _file_script(rng: np.random.Generator) -> list[tuple]:
    """A random sequence of schema, channel, metadata and message records."""
    ops: list[tuple] = [("schema", "s0", b"{}")]
    channels = 0
    for k in range(int(rng.integers(0, 1500))):
        r = rng.random()
        if r < 0.01 or channels == 0:
            if rng.random() < 0.3:
                data = bytes(rng.integers(0, 256, int(rng.integers(0, 40))))
                ops.append(("schema", f"s{k}", data))
            n_schemas = sum(op[0] == "schema" for op in ops)
            meta = {"k": "v"} if rng.random() < 0.2 else {}
            ops.append(("channel", f"/t{channels}", int(rng.integers(1, n_schemas + 1)), meta))
            channels += 1
        elif r < 0.012:
            ops.append(("metadata", f"m{k}", {"a": str(k)}))
        else:
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 300))))
            times = (int(rng.integers(0, 2**40)), int(rng.integers(0, 2**50)))
            ops.append(("message", int(rng.integers(1, channels + 1)), data, *times))
    return ops


def _play(writer, ops) -> None:
    writer.start(profile="", library="test")
    for k, op in enumerate(ops):
        if op[0] == "schema":
            writer.register_schema(name=op[1], encoding="jsonschema", data=op[2])
        elif op[0] == "channel":
            writer.register_channel(
                topic=op[1], message_encoding="json", schema_id=op[2], metadata=op[3]
            )
        elif op[0] == "metadata":
            writer.add_metadata(name=op[1], data=op[2])
        else:
            writer.add_message(
                channel_id=op[1], log_time=op[3], data=op[2], publish_time=op[4], sequence=k
            )
    writer.finish()


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_the_fast_file_writer_writes_what_mcaps_writer_writes(compression):
    """Our message path packs records itself: the file must be mcap's, byte for byte."""
    import io

    from mcap.reader import NonSeekingReader, make_reader
    from mcap.writer import Writer

    from twin.adapters.mcap.file_writer import McapFile

    try:
        kind = resolve_compression(compression)
    except ConfigError:
        pytest.skip(f"{compression} is not installed")
    rng = np.random.default_rng(7)
    for trial in range(12):
        ops = _file_script(rng)
        chunk_size = [0, 200, 4096, 1 << 20][trial % 4]
        expected = io.BytesIO()
        _play(Writer(expected, chunk_size, kind, enable_crcs=True, enable_data_crcs=True), ops)
        for background in (True, False):
            ours = io.BytesIO()
            _play(McapFile(ours, chunk_size, kind, background=background), ops)
            assert ours.getvalue() == expected.getvalue(), (trial, background)
        ours.seek(0)
        n = sum(1 for _ in make_reader(ours, validate_crcs=True).iter_messages())
        ours.seek(0)
        assert n == sum(1 for _ in NonSeekingReader(ours, validate_crcs=True).iter_messages())
        assert n == sum(op[0] == "message" for op in ops)


def _random_field(rng: np.random.Generator, ctype: str, length: int):
    """A value for a field of MAVLink type ``ctype``: odd floats included (NaN, inf, -0.0,
    integers, huge and tiny magnitudes, doubles that are not float32)."""
    if ctype == "char":
        size = int(rng.integers(0, length + 1))
        return bytes(rng.choice([0, 10, 34, 65, 92, 101, 200, 255], size))  # NUL, \n, ", \\, ...
    n = length or 1
    if ctype in ("float", "double"):
        pool = [math.nan, math.inf, -math.inf, -0.0, 0.0, 0, 1, -3, 1e-4, 9.99e-5, 1e6, 1.5e7,
                3.4e38, 1e-40, 1e-45, 0.1, 2.0**-20]  # fmt: skip
        values = [
            pool[int(rng.integers(len(pool)))]
            if rng.random() < 0.3
            else float(rng.standard_normal() * 10.0 ** rng.integers(-6, 9))
            for _ in range(n)
        ]
    else:
        lo, hi = INTEGER_RANGES[ctype]
        values = [lo + int(rng.integers(0, 2**62)) * (hi - lo) // (2**62 - 1) for _ in range(n)]
    return values if length else values[0]


def test_message_json_is_json_dumps_of_message_to_json_for_every_message():
    from twin.adapters.mavlink.schema import _converters, message_json

    rng = np.random.default_rng(11)
    checked = 0
    for cls in mavlink.mavlink_map.values():
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        for _ in range(6):
            fields = {
                n: _random_field(rng, t, lengths[n])
                for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)
            }
            msg = cls(**fields)
            # the per-field definition: every field through its converter, then json.dumps
            reference = {n: convert(getattr(msg, n)) for n, convert in _converters(cls)}
            assert message_to_json(msg) == reference
            expected = json.dumps(reference, separators=(",", ":"), allow_nan=False).encode()
            assert message_json(msg) == expected, cls.msgname
            checked += 1
    assert checked > 1000


def _outcome(write, msg):
    """What ``write(msg)`` gives: its bytes, or the type of what it raised."""
    try:
        return write(msg)
    except (TypeError, ValueError) as exc:
        return type(exc)


def test_message_json_of_odd_field_values_is_what_the_per_field_path_writes():
    """Arrays shorter than declared or tuples, integers that are bools or numpy ints: the
    fast path hands them to the per-field path, which writes (or refuses) what it always did."""
    from twin.adapters.mavlink.schema import _converters, message_json

    def reference_json(msg):
        reference = {n: convert(getattr(msg, n)) for n, convert in _converters(type(msg))}
        return json.dumps(reference, separators=(",", ":"), allow_nan=False).encode()

    rng = np.random.default_rng(12)
    checked = 0
    for cls in mavlink.mavlink_map.values():
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        for k in range(4):
            fields = {
                n: _random_field(rng, t, lengths[n])
                for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)
            }
            for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True):
                if lengths[n] and t != "char":
                    fields[n] = tuple(fields[n]) if k == 1 else fields[n][: k + 1]
                elif t in INTEGER_RANGES and k == 2:
                    fields[n] = [True, np.int64(7), np.uint8(3)][int(rng.integers(3))]
            msg = cls(**fields)
            assert _outcome(message_json, msg) == _outcome(reference_json, msg), cls.msgname
            checked += 1
    assert checked > 500


def test_float32_texts_are_the_shortest_decimals_python_writes():
    from twin.adapters.mavlink.schema import _float32_texts

    rng = np.random.default_rng(5)
    bits = rng.integers(0, 2**32, 200_000, dtype=np.uint64).astype(np.uint32)
    values = bits.view(np.float32)
    values = values[np.isfinite(values)].astype(float).tolist()
    edges = [float(np.float32(v)) for v in (1e-4, 1e-5, 1e6, 1e7, 1e16, 1e-38, 1e-45, 3.4e38)]
    values += edges + [-v for v in edges] + [0.0, -0.0]
    for start in range(0, len(values), 50):
        part = values[start : start + 50]
        assert _float32_texts(part) == [repr(float(str(np.float32(v)))) for v in part]
    assert _float32_texts([1.0, math.nan]) is None
    with np.errstate(over="ignore"):  # beyond float32 (numpy warns, as np.float32(1e39) does)
        assert _float32_texts([1e39]) is None


def test_truth_from_a_tuple_and_from_an_array_write_the_same_bytes(tmp_path):
    x = (1.0, -0.0, 2.5e-7, 1e20, 3.0, 4.0, 0.1, 0.2, 0.3, math.pi, -1.0, 0.0)
    with_nan = (math.nan, *x[1:])
    path = tmp_path / "t.mcap"
    with McapMavlinkWriter(path) as out:
        for values in (x, with_nan):
            out.write_truth(1, values, 5)
            out.write_truth(1, np.array(values), 5)
            out.write_truth(1, tuple(np.array(values)), 5)  # numpy scalars
    rows, _, _ = read_mcap(path)
    datas = [r[2].data for r in rows]
    assert datas[0] == datas[1] == datas[2] and datas[3] == datas[4] == datas[5]
    assert rows[3][3]["x"] is None and rows[0][3]["y"] == 0.0
    record = {"t_ns": 1, **dict(zip(STATE_NAMES, x, strict=True))}
    assert datas[0] == json.dumps(record, separators=(",", ":")).encode()
