"""A lean MCAP file writer: the records of the ``mcap`` package, with less work per message.

``McapFile`` writes what ``mcap.writer.Writer`` writes for the same calls (same records, same
bytes; a test compares them on random call sequences for every compression) with the message
records packed straight into the open chunk, and full chunks compressed on a background thread
(zstd and lz4 release the GIL), so a live run is not held up by a chunk flush. Records and their
serialisation (``mcap.records``, ``mcap.data_stream.RecordBuilder``) are the package's own.

A live recording (``sync_interval_ns``) is made crash-safe as it goes: once a message is
``sync_interval_ns`` of log time after the last sync point, the open chunk is closed and
everything written so far is flushed to the OS and fsynced (on another thread), so a kill, an
out-of-memory end or a power loss leaves a file whose complete chunks ``recover.recover_mcap``
rebuilds, losing at most about that interval of input.

Memory does not grow with the recording: what the summary section needs per chunk (its chunk
index record) is kept serialised, ~270 bytes, and beyond ``INDEX_MEMORY_BYTES`` in an unnamed
temporary file (``ChunkIndexLog``); the summary is written from it in blocks.
"""

from __future__ import annotations

import io
import os
import struct
import tempfile
import zlib
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC, CompressionType

#: A message record's fixed part: opcode, record length, channel id, sequence, log time,
#: publish time (MCAP spec, "Message").
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")
_FOOTER_CRC_HEAD = struct.Struct("<BQQQ")
#: above any uint64 time: the first message of a chunk sets its start time
_NO_TIME = 1 << 64


#: ``_MESSAGE_HEAD.pack`` and the message opcode as a plain int (the same bytes, no enum lookup)
_pack_message_head = _MESSAGE_HEAD.pack
_MESSAGE = int(Opcode.MESSAGE)

#: Serialised chunk index records kept in memory before they go to a temporary file (bytes;
#: ~270 a chunk of an 18-channel output: ~1,000 chunks, 50 min of a replay's output at 1 MiB
#: chunks, 3 min of a live one at 128 KiB).
INDEX_MEMORY_BYTES = 1 << 18
#: Bytes per read when the summary is copied from the temporary file.
_COPY_BLOCK = 1 << 16


class ChunkIndexLog:
    """A file's chunk index records, serialised as they come, in order: in memory up to
    ``memory_bytes`` (default ``INDEX_MEMORY_BYTES``), then appended to an unnamed temporary
    file (where none can be made, they stay in memory). ``count``: chunks; ``start_time`` /
    ``end_time``: the earliest message start and latest message end over them (ns), for the
    statistics."""

    def __init__(self, memory_bytes: int | None = None) -> None:
        self.memory_bytes = INDEX_MEMORY_BYTES if memory_bytes is None else memory_bytes
        self.count = 0
        self.start_time = _NO_TIME
        self.end_time = 0
        self._memory = bytearray()
        self._spill: BinaryIO | None = None
        self._spilled = 0  # bytes safely in the temporary file
        self._spill_failed = False

    def add(self, index: ChunkIndex) -> None:
        """One more chunk's index record."""
        builder = RecordBuilder()
        index.write(builder)
        data = builder.end()
        self.count += 1
        self.start_time = min(self.start_time, index.message_start_time)
        self.end_time = max(self.end_time, index.message_end_time)
        self._memory += data
        if len(self._memory) > self.memory_bytes and not self._spill_failed:
            self._write_out()

    @property
    def in_memory(self) -> int:
        """Bytes of records held in memory now."""
        return len(self._memory)

    def blocks(self) -> Iterator[bytes]:
        """Every record's bytes, in order, in blocks of at most ``_COPY_BLOCK`` (past the
        memory bound)."""
        if self._spill is not None:
            self._spill.seek(0)
            left = self._spilled
            while left > 0:
                block = self._spill.read(min(left, _COPY_BLOCK))
                if not block:
                    raise OSError("the temporary file of chunk indexes ended early")
                left -= len(block)
                yield block
        if self._memory:
            yield bytes(self._memory)

    def close(self) -> None:
        """Drops the records (and the temporary file); safe to call twice."""
        spill, self._spill = self._spill, None
        self._memory = bytearray()
        if spill is not None:
            spill.close()

    def _write_out(self) -> None:
        """Moves the records in memory to the end of the temporary file (made at the first)."""
        try:
            if self._spill is None:
                self._spill = tempfile.TemporaryFile(prefix="twin-mcap-index-")  # noqa: SIM115
            self._spill.seek(self._spilled)
            self._spill.write(self._memory)
            self._spill.flush()
        except OSError:  # no temporary file (a read-only or full disk): memory it is
            self._spill_failed = True
            return
        self._spilled += len(self._memory)
        self._memory = bytearray()


def _compressor(kind: CompressionType) -> tuple[str, Any]:
    if kind is CompressionType.ZSTD:
        import zstandard

        # what ``zstandard.compress`` (mcap's call) does, with one context for all the
        # chunks of a file instead of one per chunk; a file's chunks are compressed one at a
        # time, so the context is never used by two threads at once
        return "zstd", zstandard.ZstdCompressor(level=3).compress
    if kind is CompressionType.LZ4:
        import lz4.frame

        return "lz4", lz4.frame.compress
    return "", None


class McapFile:
    """A chunked, indexed MCAP writer with CRCs: what ``mcap.writer.Writer`` writes with its
    default layout and ``enable_crcs`` / ``enable_data_crcs`` on, record for record and byte
    for byte, with a cheaper message path. A message is packed with one ``struct`` call into
    the open chunk (the library builds a dataclass and five small writes per message), and a
    chunk's message indexes with one call per channel; every other record is the library's
    own (``mcap.records``), so the file reads back with ``mcap``'s readers, CRCs validated.
    With ``background`` (and compression) a full chunk is compressed on a worker thread while
    the next one fills; it reaches the file, in order, before any later record. The chunk
    indexes the summary needs are held as ``ChunkIndexLog`` holds them (at most
    ``index_memory_bytes`` in memory, default ``INDEX_MEMORY_BYTES``). With
    ``sync_interval_ns`` (a live recording), ``sync`` runs whenever a message's log time is
    that far past the last sync point (or as far before it: a clock reset): the file on disk
    then holds every message but those of the last interval.
    """

    def __init__(
        self,
        stream: BinaryIO,
        chunk_size: int,
        compression: CompressionType,
        *,
        background: bool = True,
        index_memory_bytes: int | None = None,
        sync_interval_ns: int | None = None,
    ) -> None:
        self._stream = stream
        # a message logged outside [_sync_from, _sync_due) calls _sync_point (never without
        # an interval; the first message sets the first window: an interval either side of
        # the last sync point, so that messages a little out of order do not sync)
        self._sync_interval = sync_interval_ns
        self._sync_from, self._sync_due = 0, (_NO_TIME if sync_interval_ns is None else 0)
        self._syncer: ThreadPoolExecutor | None = None
        self._fsync: Future | None = None  # the fsync in flight
        self._background = background
        self._pool: ThreadPoolExecutor | None = None
        self._pending: tuple[Any, Future] | None = None  # a chunk being compressed
        self._chunk_size = chunk_size
        self._compression, self._compress = _compressor(compression)
        self._records = RecordBuilder()  # records outside chunks, flushed at once
        self._data_crc = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes = ChunkIndexLog(index_memory_bytes)
        self._metadata_indexes: list[MetadataIndex] = []
        self._metadata_count = 0
        self._channel_counts: dict[int, int] = {}  # messages per channel, first message first
        # the open chunk
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}  # channel id -> [log time, offset, ...]
        self._chunk_start = _NO_TIME
        self._chunk_end = 0

    @property
    def chunk_count(self) -> int:
        """Chunks written so far."""
        return self._chunk_indexes.count

    # -- records -------------------------------------------------------------------------

    def start(self, profile: str, library: str) -> None:
        self._stream.write(MCAP0_MAGIC)
        self._data_crc = zlib.crc32(MCAP0_MAGIC, self._data_crc)
        Header(profile, library).write(self._records)
        self._flush()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas[schema.id] = schema
        self._add_to_chunk(schema)
        return schema.id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict | None = None
    ) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels[channel.id] = channel
        self._add_to_chunk(channel)
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, len(chunk))
        chunk += _pack_message_head(
            _MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk += data
        if log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        if not self._sync_from <= log_time < self._sync_due:
            self._sync_point(log_time)
        if len(chunk) > self._chunk_size:
            self._finish_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._flush()
        offset = self._stream.tell()
        self._metadata_count += 1
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(
            MetadataIndex(offset=offset, length=self._records.count, name=name)
        )
        self._flush()

    def sync(self) -> None:
        """Closes the open chunk and puts everything written so far into the file: written,
        flushed to the OS, and fsynced on a background thread (a sync while the previous
        fsync runs skips its own; an fsync's error is raised by the next ``sync`` or
        ``finish``). A stream without a file descriptor is only flushed."""
        self._finish_chunk()
        self._flush()
        self._stream.flush()
        fsync = self._fsync
        if fsync is not None:
            if not fsync.done():
                return
            self._fsync = None
            fsync.result()  # (an OSError of the last one: the disk is failing or full)
        try:
            fd = self._stream.fileno()
        except (AttributeError, io.UnsupportedOperation):
            return
        if self._syncer is None:
            self._syncer = ThreadPoolExecutor(1, thread_name_prefix="mcap-sync")
        self._fsync = self._syncer.submit(os.fsync, fd)

    def _sync_point(self, log_time: int) -> None:
        """A message logged at ``log_time`` left the sync window: sync (but for the first
        message) and start the next window there."""
        if self._sync_interval is None:
            return
        if self._sync_due:
            self.sync()
        interval = self._sync_interval
        self._sync_from, self._sync_due = max(0, log_time - interval), log_time + interval

    def _stop_syncing(self) -> None:
        """Waits for the fsync in flight (raising its error) and stops its thread."""
        fsync, self._fsync = self._fsync, None
        syncer, self._syncer = self._syncer, None
        try:
            if fsync is not None:
                fsync.result()
        finally:
            if syncer is not None:
                syncer.shutdown()

    def finish(self) -> None:
        """Writes the open chunk, the data end, the summary and the footer (not closing the
        stream)."""
        self._finish_chunk()
        self._write_pending()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._stop_syncing()
        DataEnd(self._data_crc).write(self._records)
        self._flush()
        try:
            self._write_summary()
        finally:
            self._chunk_indexes.close()

    def _statistics(self) -> Statistics:
        chunks = self._chunk_indexes
        return Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=self._channel_counts,
            chunk_count=chunks.count,
            message_count=sum(self._channel_counts.values()),
            metadata_count=self._metadata_count,
            message_start_time=chunks.start_time if chunks.count else 0,
            message_end_time=chunks.end_time,
            schema_count=len(self._schemas),
        )

    def _write_summary(self) -> None:
        """The summary section (schemas, channels, statistics, chunk indexes, metadata indexes,
        their offsets) and the footer, written group by group: the chunk indexes are copied
        from their log, never held whole."""
        stream = self._stream
        summary_start = stream.tell()
        written, crc = 0, 0
        offsets: list[SummaryOffset] = []

        def emit(data: bytes) -> None:
            nonlocal written, crc
            stream.write(data)
            crc = zlib.crc32(data, crc)
            written += len(data)

        def built(records: Any) -> bytes:
            builder = RecordBuilder()
            for record in records:
                record.write(builder)
            return builder.end()

        def group(opcode: Opcode, blocks: Any) -> None:
            begin = written
            for block in blocks:
                emit(block)
            offsets.append(SummaryOffset(opcode, summary_start + begin, written - begin))

        group(Opcode.SCHEMA, [built(self._schemas.values())])
        group(Opcode.CHANNEL, [built(self._channels.values())])
        group(Opcode.STATISTICS, [built([self._statistics()])])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes.blocks())
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, [built(self._metadata_indexes)])
        offsets_start = summary_start + written
        emit(built(offsets))
        # (the summary always holds the statistics record, so it is never empty)
        footer_head = _FOOTER_CRC_HEAD.pack(Opcode.FOOTER, 20, summary_start, offsets_start)
        crc = zlib.crc32(footer_head, crc)
        Footer(
            summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc
        ).write(self._records)
        self._flush()
        self._stream.write(MCAP0_MAGIC)

    # -- internals -----------------------------------------------------------------------

    def _flush(self) -> None:
        """Writes the records built so far, after the chunk being compressed, if any."""
        self._write_pending()
        self._write_records()

    def _write_records(self) -> None:
        data = self._records.end()
        self._data_crc = zlib.crc32(data, self._data_crc)
        self._stream.write(data)

    def _add_to_chunk(self, record: Schema | Channel) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._chunk += builder.end()
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        """Closes the open chunk (if it holds a message): it is compressed (in the background
        where there is compression, while the next chunk fills) and written with its message
        indexes before anything else reaches the file."""
        if not self._index:
            return
        self._write_pending()  # the previous chunk first (chunks stay in order); if this wait
        # is interrupted, the open chunk is still open and the next finish() writes it
        data = bytes(self._chunk)
        job = (data, self._chunk_start, self._chunk_end, self._index)
        self._chunk = bytearray()
        self._index = {}
        self._chunk_start, self._chunk_end = _NO_TIME, 0
        if self._compress is None or not self._background:
            self._write_chunk(job, _compress_chunk(self._compress, data))
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-chunk")
        self._pending = (job, self._pool.submit(_compress_chunk, self._compress, data))

    def _write_pending(self) -> None:
        if self._pending is not None:
            job, future = self._pending
            result = future.result()  # (an interrupted wait leaves it pending: close retries)
            self._pending = None
            self._write_chunk(job, result)

    def _write_chunk(
        self, job: tuple[bytes, int, int, dict[int, list[int]]], result: tuple[bytes, int]
    ) -> None:
        """Writes a chunk record (``result``: its compressed data and CRC) and its message
        indexes, one record per channel in first-message order."""
        data, start, end, index = job
        compressed, crc = result
        chunk = Chunk(
            compression=self._compression,
            data=compressed,
            message_start_time=start,
            message_end_time=end,
            uncompressed_crc=crc,
            uncompressed_size=len(data),
        )
        self._write_records()
        chunk_offset = self._stream.tell()
        chunk.write(self._records)
        chunk_length = self._records.count
        self._write_records()
        index_start = self._stream.tell()
        offsets: dict[int, int] = {}
        parts = []
        position = 0
        counts = self._channel_counts
        for channel_id, flat in index.items():
            offsets[channel_id] = index_start + position
            n = len(flat) // 2
            head = _MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, channel_id, 16 * n)
            parts += (head, struct.pack(f"<{2 * n}Q", *flat))
            position += len(head) + 16 * n
            counts[channel_id] = counts.get(channel_id, 0) + n
        indexes = b"".join(parts)
        self._data_crc = zlib.crc32(indexes, self._data_crc)
        self._stream.write(indexes)
        self._chunk_indexes.add(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(indexes),
                compression=chunk.compression,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )


def _compress_chunk(compress: Any, data: bytes) -> tuple[bytes, int]:
    """(the compressed chunk, the CRC of the uncompressed one); both release the GIL."""
    return (data if compress is None else compress(data)), zlib.crc32(data)
