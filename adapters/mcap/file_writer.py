"""A lean MCAP file writer: the records of the ``mcap`` package, with less work per message.

``McapFile`` writes what ``mcap.writer.Writer`` writes for the same calls (same records, same
bytes; a test compares them on random call sequences for every compression) with the message
records packed straight into the open chunk, and full chunks compressed on a background thread
(zstd and lz4 release the GIL), so a live run is not held up by a chunk flush. Records and their
serialisation (``mcap.records``, ``mcap.data_stream.RecordBuilder``) are the package's own.
"""

from __future__ import annotations

import struct
import zlib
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
    the next one fills; it reaches the file, in order, before any later record.
    """

    def __init__(
        self,
        stream: BinaryIO,
        chunk_size: int,
        compression: CompressionType,
        *,
        background: bool = True,
    ) -> None:
        self._stream = stream
        self._background = background
        self._pool: ThreadPoolExecutor | None = None
        self._pending: tuple[Any, Future] | None = None  # a chunk being compressed
        self._chunk_size = chunk_size
        self._compression, self._compress = _compressor(compression)
        self._records = RecordBuilder()  # records outside chunks, flushed at once
        self._data_crc = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._metadata_count = 0
        self._channel_counts: dict[int, int] = {}  # messages per channel, first message first
        # the open chunk
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}  # channel id -> [log time, offset, ...]
        self._chunk_start = _NO_TIME
        self._chunk_end = 0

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

    def finish(self) -> None:
        """Writes the open chunk, the data end, the summary and the footer (not closing the
        stream)."""
        self._finish_chunk()
        self._write_pending()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        DataEnd(self._data_crc).write(self._records)
        self._flush()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Any) -> None:
            begin = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(opcode, summary_start + begin, summary.count - begin))

        chunks = self._chunk_indexes
        statistics = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=self._channel_counts,
            chunk_count=len(chunks),
            message_count=sum(self._channel_counts.values()),
            metadata_count=self._metadata_count,
            message_start_time=min((c.message_start_time for c in chunks), default=0),
            message_end_time=max((c.message_end_time for c in chunks), default=0),
            schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [statistics])
        group(Opcode.CHUNK_INDEX, chunks)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(data)
        crc = zlib.crc32(
            _FOOTER_CRC_HEAD.pack(Opcode.FOOTER, 20, summary_start if data else 0, offsets_start),
            crc,
        )
        self._stream.write(data)
        Footer(
            summary_start=summary_start if data else 0,
            summary_offset_start=offsets_start,
            summary_crc=crc,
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
        self._chunk_indexes.append(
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
