"""``recover_mcap`` on real files cut at many offsets and damaged in place: the rebuilt file
reads back (CRCs validated, indexed) and holds a prefix of the original's messages; and what
reading a damaged MCAP raises is what ``is_damage`` calls damage, nothing else."""

from __future__ import annotations

import io
import random
from pathlib import Path

import pytest
from _sources_common import simulated_flight, write_sim_logs
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from twin.adapters.mcap.damage import is_damage
from twin.adapters.mcap.mavlink_channels import McapMavlinkWriter
from twin.adapters.mcap.recover import recover_mcap
from twin.adapters.mcap.source import chunk_records
from twin.adapters.sources import open_source
from twin.errors import ConfigError, DataError


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A flight as small-chunk MCAPs: ours (zstd) and mcap's own writer's (lz4, none)."""
    folder = tmp_path_factory.mktemp("recover")
    tlog, _ = write_sim_logs(simulated_flight(), folder)
    ours = folder / "ours.mcap"
    with open_source(tlog) as source, McapMavlinkWriter(ours, chunk_size=4096) as out:
        for item in source:
            if item.raw is not None:
                out.write(item.raw, item.arrival_ns)
    made = {"ours": ours}
    for name, compression in (("lz4", CompressionType.LZ4), ("none", CompressionType.NONE)):
        path = folder / f"{name}.mcap"
        with ours.open("rb") as f, path.open("wb") as g:
            writer = Writer(g, chunk_size=8192, compression=compression)
            writer.start("test", "mcap writer")
            ids: dict[int, int] = {}
            for schema, channel, message in make_reader(f).iter_messages():
                if channel.id not in ids:
                    sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                    ids[channel.id] = writer.register_channel(channel.topic, "json", sid)
                writer.add_message(
                    ids[channel.id], message.log_time, message.data, message.publish_time
                )
            writer.finish()
        made[name] = path
    return made


def messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, data) of every message in file order, CRCs validated; the file must
    have a summary with its chunk indexes (an indexed file)."""
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert summary.statistics is not None
        rows = [
            (c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)
        ]
        assert summary.statistics.message_count == len(rows)
    return rows


@pytest.mark.parametrize("name", ["ours", "lz4", "none"])
def test_a_cut_anywhere_recovers_a_prefix(tmp_path, files, name):
    original = messages(files[name])
    data = files[name].read_bytes()
    cut, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    kept_before = 0
    recovered_some = 0
    for k in range(1, 41):
        offset = len(data) * k // 41 + (k * 7919) % 97  # spread, and not on round numbers
        cut.write_bytes(data[:offset])
        try:
            recovery = recover_mcap(cut, out)
        except DataError as exc:
            assert "no complete message" in str(exc)
            assert not out.exists()
            assert kept_before == 0  # only a cut before the first complete chunk
            continue
        rows = messages(out)
        assert rows == original[: len(rows)]  # a prefix, byte for byte
        assert len(rows) == recovery.messages >= kept_before
        if recovery.reason is None:  # cut in the summary, after the data end: all of them
            assert rows == original and recovery.dropped_bytes == 0
        else:
            assert recovery.kept_bytes + recovery.dropped_bytes == offset
        kept_before = len(rows)
        recovered_some += 1
    assert recovered_some >= 35
    assert 0.9 * len(original) < kept_before <= len(original)
    # the whole file: everything, nothing dropped
    recovery = recover_mcap(files[name], out)
    assert messages(out) == original
    assert recovery.reason is None and recovery.dropped_bytes == 0


def test_a_damaged_chunk_ends_the_recovery_there(tmp_path, files):
    original = messages(files["ours"])
    data = bytearray(files["ours"].read_bytes())
    with files["ours"].open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    target = chunks[len(chunks) // 2]
    data[target.chunk_start_offset + target.chunk_length - 10] ^= 0x55  # inside its data
    damaged, out = tmp_path / "damaged.mcap", tmp_path / "out.mcap"
    damaged.write_bytes(bytes(data))
    recovery = recover_mcap(damaged, out)
    rows = messages(out)
    before = sum(1 for _, t, _ in original if t <= chunks[len(chunks) // 2 - 1].message_end_time)
    assert rows == original[: len(rows)]
    assert len(rows) == before  # every chunk before the damaged one, none after
    assert recovery.kept_bytes == target.chunk_start_offset
    assert "crc" in recovery.reason.lower() or "decompress" in recovery.reason.lower()


def test_not_an_mcap_and_the_same_file_are_refused(tmp_path, files):
    tlog = tmp_path / "x.mcap"
    tlog.write_bytes(b"\x00" * 1000)
    with pytest.raises(DataError, match="is not an MCAP file"):
        recover_mcap(tlog, tmp_path / "out.mcap")
    with pytest.raises(DataError, match="does not exist"):
        recover_mcap(tmp_path / "missing.mcap", tmp_path / "out.mcap")
    with pytest.raises(ConfigError, match="is the input"):
        recover_mcap(files["ours"], files["ours"])
    assert not (tmp_path / "out.mcap").exists()


def _read_all(data: bytes) -> None:
    for record in StreamReader(io.BytesIO(data), emit_chunks=True).records:
        if isinstance(record, Chunk):
            chunk_records(record)


def test_what_a_damaged_file_raises_is_damage(files):
    """A sample of the measurement behind ``damage.DAMAGE_ERRORS``: cuts and overwritten
    bytes in zstd, lz4 and uncompressed files; every exception raised is damage."""
    rng = random.Random(1)
    raised: set[str] = set()
    for path in files.values():
        data = path.read_bytes()
        cases = [data[: rng.randrange(len(data))] for _ in range(15)]
        for _ in range(45):
            spoilt = bytearray(data)
            at = rng.randrange(8, len(data) - 8)
            spoilt[at : at + rng.choice([1, 8])] = rng.randbytes(8)[: rng.choice([1, 8])]
            cases.append(bytes(spoilt))
        for case in cases:
            try:
                _read_all(case)
            except Exception as exc:  # (the point: whatever it is)
                raised.add(type(exc).__name__)
                assert is_damage(exc), repr(exc)
    assert {"EndOfFile", "CRCValidationError"} <= raised
    # and a bug is not damage
    for bug in (RecursionError(), KeyError("x"), TypeError("x"), ValueError("x")):
        assert not is_damage(bug)


def test_a_synced_recording_is_on_disk_but_for_its_last_interval(tmp_path):
    """A live recording (``sync_interval_s``): while it is still open, the file as the OS has
    it recovers every message but those of about the last second (1 MiB chunks: unsynced,
    nothing would be there but the header); closed, it is a complete MCAP of them all."""
    path, copy, out = tmp_path / "live.mcap", tmp_path / "copy.mcap", tmp_path / "out.mcap"
    schema = {"title": "tick", "type": "object"}
    t0, step = 1_700_000_000 * 10**9, 10_000_000  # 100 Hz of log time
    with McapMavlinkWriter(path, chunk_size=1 << 20, sync_interval_s=1.0) as writer:
        for k in range(551):
            writer.write_json("/tick", schema, {"k": k}, t0 + k * step)
        copy.write_bytes(path.read_bytes())  # what a kill here would leave
        recovery = recover_mcap(copy, out)
        rows = messages(out)
        assert rows == [("/tick", t0 + k * step, b'{"k":%d}' % k) for k in range(len(rows))]
        lost_s = (t0 + 550 * step - recovery.end_ns) / 1e9
        assert 0 <= lost_s <= 1.0  # at most the last interval
        assert len(rows) >= 450 and recovery.reason is not None
    assert len(messages(path)) == 551


def test_a_clock_reset_syncs_but_jitter_does_not(tmp_path):
    """Log times a little out of order stay in the window; a jump back by more than the
    interval (a clock reset) syncs at once."""
    path = tmp_path / "live.mcap"
    schema = {"title": "tick", "type": "object"}
    t0, ms = 1_700_000_000 * 10**9, 1_000_000
    with McapMavlinkWriter(path, chunk_size=1 << 20, sync_interval_s=1.0) as writer:
        for k in range(1, 900):  # 0.9 s, each message 0.5 ms before the one it follows
            writer.write_json("/tick", schema, {"k": k}, t0 + k * ms - (k % 2) * ms // 2)
        assert writer._writer.chunk_count == 0  # no sync yet: jitter is not a reset
        writer.write_json("/tick", schema, {"k": -1}, t0 - 5000 * ms)  # back by 5 s
        assert writer._writer.chunk_count == 1  # synced
    assert len(messages(path)) == 900
