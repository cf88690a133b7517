"""What the MCAP writer keeps for the summary section: the chunk indexes, serialised and past a
bound in a temporary file, so memory does not grow with the recording; the file is still
``mcap``'s own, byte for byte, and fully indexed. And a replay written that way reads back with
its summary's figures equal to those computed from its own records."""

from __future__ import annotations

import io
import tracemalloc

import numpy as np
import pytest
from _mcap_read import read_mcap
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer

from twin.adapters.mcap import file_writer
from twin.adapters.mcap.file_writer import ChunkIndexLog, McapFile
from twin.adapters.mcap.mavlink_channels import resolve_compression
from twin.adapters.mcap.twin_channels import horizon_key
from twin.adapters.mcap.twin_output import read_twin_output
from twin.adapters.mcap.twin_sink import McapTwinSink
from twin.errors import ConfigError
from twin.simulator import default_mission, fly
from twin.simulator.source import FlightSource
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.error_tracker import CATEGORIES, PREDICTORS, REFERENCES
from twin.stream.outputs import ERROR_GROUPS


def _write(writer, messages: int, channels: int = 3, seed: int = 0) -> None:
    """A schema, ``channels`` channels, ``messages`` random messages round-robin, a metadata
    record half-way; finished."""
    rng = np.random.default_rng(seed)
    writer.start(profile="", library="test")
    schema = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
    ids = [
        writer.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=schema)
        for k in range(channels)
    ]
    for k in range(messages):
        data = bytes(rng.integers(0, 256, int(rng.integers(1, 200))))
        log_time = int(rng.integers(0, 2**40))
        writer.add_message(
            channel_id=ids[k % channels], log_time=log_time, data=data, publish_time=k, sequence=k
        )
        if k == messages // 2:
            writer.add_metadata(name="m", data={"k": str(k)})
    writer.finish()


def _mcaps_bytes(compression: str, chunk_size: int, messages: int) -> bytes:
    out = io.BytesIO()
    kind = resolve_compression(compression)
    _write(Writer(out, chunk_size, kind, enable_crcs=True, enable_data_crcs=True), messages)
    return out.getvalue()


def _compression_or_skip(name: str):
    try:
        return resolve_compression(name)
    except ConfigError:
        pytest.skip(f"{name} is not installed")


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
@pytest.mark.parametrize("index_memory", [0, 700, file_writer.INDEX_MEMORY_BYTES])
def test_spilled_chunk_indexes_give_mcaps_own_bytes(compression, index_memory):
    kind = _compression_or_skip(compression)
    expected = _mcaps_bytes(compression, 256, 1500)
    ours = io.BytesIO()
    _write(McapFile(ours, 256, kind, index_memory_bytes=index_memory), 1500)
    assert ours.getvalue() == expected
    ours.seek(0)
    reader = make_reader(ours, validate_crcs=True)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 500
    assert sum(1 for _ in reader.iter_messages()) == 1500
    ours.seek(0)
    assert sum(1 for _ in NonSeekingReader(ours, validate_crcs=True).iter_messages()) == 1500


def test_without_a_temporary_file_the_indexes_stay_in_memory(monkeypatch):
    def no_file(*args, **kwargs):
        raise OSError("read-only file system")

    monkeypatch.setattr(file_writer.tempfile, "TemporaryFile", no_file)
    ours = io.BytesIO()
    writer = McapFile(ours, 256, resolve_compression("none"), index_memory_bytes=0)
    _write(writer, 800)
    assert ours.getvalue() == _mcaps_bytes("none", 256, 800)


def test_an_empty_log_has_no_blocks_and_statistics_of_zero():
    log = ChunkIndexLog(memory_bytes=0)
    assert list(log.blocks()) == [] and log.count == 0 and log.end_time == 0
    ours = io.BytesIO()
    writer = McapFile(ours, 256, resolve_compression("none"))
    writer.start(profile="", library="test")
    writer.finish()
    expected = io.BytesIO()
    none = resolve_compression("none")
    plain = Writer(expected, 256, none, enable_crcs=True, enable_data_crcs=True)
    plain.start(profile="", library="test")
    plain.finish()
    assert ours.getvalue() == expected.getvalue()


class _Discard:
    """A write-only stream that keeps nothing (so only the writer's own memory is traced)."""

    def __init__(self) -> None:
        self.position = 0

    def write(self, data: bytes) -> int:
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position


def test_the_writers_memory_does_not_grow_with_the_chunks():
    """18 channels (as a replay's output has), a chunk every 18 messages: after the first 1,000
    chunks, 5,000 more add (almost) nothing. Holding each chunk's index as an object costs
    ~1.4 KiB a chunk (7 MiB here)."""
    channels, per_chunk = 18, 18
    payload = b"x" * 60
    chunk_size = per_chunk * (len(payload) + 31) - 1
    writer = McapFile(_Discard(), chunk_size, resolve_compression("none"), background=False)
    writer.start(profile="", library="test")
    schema = writer.register_schema("s", "jsonschema", b"{}")
    ids = [writer.register_channel(f"/t{k}", "json", schema) for k in range(channels)]
    tracemalloc.start()
    try:
        traced = []
        for k in range(6_000 * per_chunk):
            writer.add_message(ids[k % channels], k, payload, k, k)
            if k + 1 in (1_000 * per_chunk, 6_000 * per_chunk):
                traced.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
    log = writer._chunk_indexes
    assert log.count >= 5_900
    assert log.in_memory <= file_writer.INDEX_MEMORY_BYTES + 400  # the rest is in the file
    assert traced[1] - traced[0] < 64 * 1024
    writer.finish()


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """A 40 s simulated flight replayed into an MCAP of small chunks whose indexes all went
    through the temporary file; its path and the run's summary."""
    flight = fly(default_mission(seed=4, duration_s=40.0), seed=4)
    out = tmp_path_factory.mktemp("replay") / "out.mcap"
    made = []
    temporary_file = file_writer.tempfile.TemporaryFile

    def counted(*args, **kwargs):
        made.append(1)
        return temporary_file(*args, **kwargs)

    patch = pytest.MonkeyPatch()
    patch.setattr(file_writer, "INDEX_MEMORY_BYTES", 0)
    patch.setattr(file_writer.tempfile, "TemporaryFile", counted)
    try:
        with McapTwinSink(out, chunk_size=16 * 1024) as sink:
            summary = assemble(TwinConfig(), sink).run(FlightSource(flight))
    finally:
        patch.undo()
    assert made == [1]  # the indexes went through the temporary file
    return out, summary


def test_a_replay_written_through_the_spill_is_fully_indexed(replayed):
    out, _ = replayed
    rows, index, metadata = read_mcap(out)
    assert index is not None and index.statistics is not None
    assert len(index.chunk_indexes) == index.statistics.chunk_count > 100
    assert index.statistics.message_count == len(rows)
    topics = {c.topic for _, c, _, _ in rows}
    assert {"/twin/estimate", "/twin/forecast", "/twin/forecast/error", "/twin/stats"} <= topics
    assert "twin" in metadata


def test_the_summarys_figures_equal_those_computed_from_its_records(replayed):
    """The summary is running sums (RMSE) and counts; computed again here from the records the
    file holds, independently, they agree to float rounding."""
    out, summary = replayed
    back = read_twin_output(out)
    assert back.summary["forecasts"] == summary["forecasts"] == len(back.forecast_t0_ns)
    assert back.summary["errors"] == len(back.errors) > 100
    assert back.summary["estimates_written"] == len(back.estimate_t_ns)
    assert back.summary["inputs"]["decoded"] == summary["inputs"]["decoded"] > 5000
    written = back.summary["error_summary"]
    keys = [horizon_key(t) for t in written["horizons_s"]]
    for category in CATEGORIES:
        rows = [e for e in back.errors if _category(e) == category]
        assert written[category]["count"] == len(rows)
        for reference in REFERENCES:
            for predictor in PREDICTORS:
                key = f"{'' if predictor == 'twin' else 'cv_'}vs_{reference}"
                have = [e[key] for e in rows if e.get(key)]
                if not have:
                    continue
                for group in ERROR_GROUPS:
                    values = np.array([[h[group][k] for k in keys] for h in have], float)
                    rmse = np.sqrt(np.mean(values**2, axis=0))
                    got = written[category][f"{predictor}_vs_{reference}"][group]
                    np.testing.assert_allclose(got, rmse, rtol=1e-12)


def _category(error: dict) -> str:
    return "changed" if error["setpoint_changed"] or error.get("setpoint_stale") else "steady"
