"""The twin's channels of an output MCAP, read through its indexes.

A twin output is mostly passthrough and viewer messages; export needs only ``/twin/estimate``,
``/twin/forecast``, ``/twin/forecast/error`` and ``/twin/stats`` (and ``/twin/<sysid>/...`` of
the other vehicles). The summary's chunk indexes name the chunks that hold them and each
chunk's message index records give the offsets of their messages, so every chunk is
decompressed (on worker threads: zstd and lz4 release the GIL; the chunk CRC checked) but only
the wanted messages are cut out of it. A file without a summary or message indexes is read
record by record with the mcap package's ``StreamReader`` instead (same result, slower). Any
damage is a ``DataError`` naming the file.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, Message, Metadata
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap.summary import Summary

from twin.errors import DataError

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: the ``twin`` metadata record a twin run writes at the end (model, configuration, summary)
TWIN_METADATA = "twin"
#: /twin/<kind> of the primary vehicle, /twin/<sysid>/<kind> of the others
_TOPIC = re.compile(r"/twin(?:/(\d+))?/(estimate|forecast|forecast/error|stats)")
_KINDS = {"estimate": "estimate", "forecast": "forecast", "forecast/error": "error"}
_KINDS["stats"] = "stats"
#: chunk record head: opcode, length, start time, end time, uncompressed size, CRC, name length
_CHUNK_HEAD = struct.Struct("<BQQQQII")
_INDEX_HEAD = struct.Struct("<BQHI")  # message index: opcode, length, channel id, bytes of entries
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time
_AHEAD = 8  # chunks decompressed ahead of the one being cut up

Progress = Callable[[int, int], None]  # (bytes done, bytes in all)
Key = tuple[str, int | None]  # (kind, sysid; None for the primary vehicle's /twin/... topics)


@dataclass
class Payloads:
    """The JSON payloads of one channel in file order, with their MCAP log times (ns) and a
    file-order position (comparable across the channels of one file)."""

    data: list[bytes] = field(default_factory=list)
    log_time_ns: list[int] = field(default_factory=list)
    position: list[int] = field(default_factory=list)


@dataclass
class TwinChannels:
    """What export reads from a twin output: payloads per (kind, sysid) -- kinds ``estimate``,
    ``forecast``, ``error``, ``stats`` -- and the ``twin`` metadata record (None if absent)."""

    path: Path
    payloads: dict[Key, Payloads]
    metadata: dict[str, str] | None
    size_bytes: int


def twin_key(topic: str) -> Key | None:
    """(kind, sysid) of one of the twin's channels export reads, None for any other topic."""
    m = _TOPIC.fullmatch(topic)
    if m is None:
        return None
    return _KINDS[m.group(2)], None if m.group(1) is None else int(m.group(1))


def read_twin_channels(path: str | Path, progress: Progress | None = None) -> TwinChannels:
    """The twin's channels of the MCAP at ``path`` (CRCs validated); a ``DataError`` when it is
    missing, not an MCAP, damaged or truncated, or not a twin output."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} does not exist")
    if path.is_dir():
        raise DataError(f"{path} is a directory; give a twin output .mcap")
    size = path.stat().st_size
    with path.open("rb") as f:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise DataError(f"{path} is not an MCAP file (its first bytes are {magic[:8]!r})")
        try:
            summary = _summary(f)
            if summary is not None and _indexed(summary):
                payloads, metadata = _read_indexed(f, summary, progress)
            else:
                f.seek(0)
                payloads, metadata = _read_linear(f)
        except DataError:
            raise
        except (McapError, ValueError, KeyError, IndexError, struct.error, EOFError) as exc:
            raise DataError(f"{path} is a damaged or truncated MCAP ({_reason(exc)})") from None
    if not payloads and metadata is None:
        raise DataError(
            f"{path} holds no twin channels (/twin/estimate, /twin/forecast, ...): twin export "
            "reads what `twin replay` or `twin listen` writes, not an input log"
        )
    if progress is not None:
        progress(size, size)
    return TwinChannels(path, payloads, metadata, size)


def _reason(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _summary(f: BinaryIO) -> Summary | None:
    """The file's summary section; None when it has none or it cannot be read (a truncated
    file: the linear read then says where it breaks)."""
    try:
        f.seek(0)
        return make_reader(f).get_summary()
    except (McapError, ValueError, struct.error, EOFError, OSError):
        return None


def _indexed(summary: Summary) -> bool:
    """Whether every chunk has message indexes (what the indexed read needs)."""
    chunks = summary.chunk_indexes
    return bool(chunks) and all(ci.message_index_offsets for ci in chunks)


def _twin_metadata(record: Metadata) -> dict[str, str] | None:
    return dict(record.metadata) if record.name == TWIN_METADATA else None


def _read_indexed(
    f: BinaryIO, summary: Summary, progress: Progress | None
) -> tuple[dict[Key, Payloads], dict[str, str] | None]:
    """Payloads of the twin's channels found through the chunk and message indexes."""
    metadata = None
    f.seek(0)
    for record in make_reader(f).iter_metadata():
        metadata = _twin_metadata(record) or metadata
    wanted = {cid: key for cid, ch in summary.channels.items() if (key := _channel_key(ch))}
    payloads: dict[Key, Payloads] = {}
    chunks = sorted(
        (ci for ci in summary.chunk_indexes if wanted.keys() & ci.message_index_offsets.keys()),
        key=lambda ci: ci.chunk_start_offset,
    )
    total = sum(ci.chunk_length for ci in chunks) or 1
    done = 0
    for ordinal, (ci, raw, data) in enumerate(_decompressed(f, chunks)):
        for cid in wanted.keys() & ci.message_index_offsets.keys():
            into = payloads.setdefault(wanted[cid], Payloads())
            _cut_messages(raw, ci, cid, data, ordinal, into)
        done += ci.chunk_length
        if progress is not None:
            progress(done, total)
    return payloads, metadata


def _channel_key(channel: Channel) -> Key | None:
    return twin_key(channel.topic) if channel.message_encoding == "json" else None


def _decompressed(
    f: BinaryIO, chunks: list[ChunkIndex]
) -> Iterator[tuple[ChunkIndex, bytes, bytes]]:
    """(chunk index, the chunk's record and message index bytes, its decompressed records) in
    file order; up to ``_AHEAD`` chunks are decompressed ahead on two threads."""
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="export-read") as pool:
        pending = []
        for ci in chunks:
            f.seek(ci.chunk_start_offset)
            raw = f.read(ci.chunk_length + ci.message_index_length)
            pending.append((ci, raw, pool.submit(_chunk_data, raw)))
            if len(pending) > _AHEAD:
                c, r, fut = pending.pop(0)
                yield c, r, fut.result()
        for c, r, fut in pending:
            yield c, r, fut.result()


def _chunk_data(raw: bytes) -> bytes:
    """The decompressed records of the chunk record at the start of ``raw``, CRC checked (the
    mcap package's own decompression and check)."""
    opcode, _, start, end, usize, crc, name_len = _CHUNK_HEAD.unpack_from(raw, 0)
    if opcode != Opcode.CHUNK:
        raise McapError(f"expected a chunk record, found opcode {opcode}")
    pos = _CHUNK_HEAD.size
    compression = raw[pos : pos + name_len].decode()
    (data_len,) = struct.unpack_from("<Q", raw, pos + name_len)
    pos += name_len + 8
    if pos + data_len > len(raw):
        raise EOFError("a chunk ends past the end of the file")
    chunk = Chunk(
        compression=compression,
        data=raw[pos : pos + data_len],
        message_end_time=end,
        message_start_time=start,
        uncompressed_crc=crc,
        uncompressed_size=usize,
    )
    try:
        stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    except McapError:
        raise
    except Exception as exc:  # the decompressor's own errors (zstd, lz4), a CRC mismatch
        raise McapError(f"a damaged chunk: {_reason(exc)}") from None
    return stream.read(n)


def _cut_messages(
    raw: bytes, ci: ChunkIndex, cid: int, data: bytes, ordinal: int, into: Payloads
) -> None:
    """Appends channel ``cid``'s messages of one chunk to ``into``, in file order: its message
    index record (in ``raw``) gives their offsets into the decompressed ``data``."""
    at = ci.message_index_offsets[cid] - ci.chunk_start_offset
    opcode, _, channel, n_bytes = _INDEX_HEAD.unpack_from(raw, at)
    if opcode != Opcode.MESSAGE_INDEX or channel != cid:
        raise McapError(f"no message index for channel {cid} where the chunk index says")
    entries = np.frombuffer(raw, "<u8", n_bytes // 8, at + _INDEX_HEAD.size).reshape(-1, 2)
    head, size = _MESSAGE_HEAD.unpack_from, _MESSAGE_HEAD.size
    base = ordinal << 32
    for offset in np.sort(entries[:, 1]).tolist():  # a plain loop: cheaper than numpy here
        op, length, channel, _, log_time, _ = head(data, offset)
        end = offset + 9 + length
        if op != Opcode.MESSAGE or channel != cid or end > len(data):
            raise McapError(f"the message index of channel {cid} points at no message of it")
        into.data.append(data[offset + size : end])
        into.log_time_ns.append(log_time)
        into.position.append(base + offset)


def _read_linear(f: BinaryIO) -> tuple[dict[Key, Payloads], dict[str, str] | None]:
    """Payloads and the ``twin`` record of a file read record by record (no usable index)."""
    keys: dict[int, Key] = {}
    payloads: dict[Key, Payloads] = {}
    metadata = None
    records = enumerate(StreamReader(f, validate_crcs=True).records)
    while True:
        try:
            position, record = next(records)
        except StopIteration:
            break
        except McapError:
            raise
        except Exception as exc:  # a chunk's decompressor (zstd, lz4) on damaged data
            raise McapError(f"a damaged record: {_reason(exc)}") from None
        if isinstance(record, Message):
            key = keys.get(record.channel_id)
            if key is not None:
                into = payloads.setdefault(key, Payloads())
                into.data.append(record.data)
                into.log_time_ns.append(record.log_time)
                into.position.append(position)
        elif isinstance(record, Channel):
            key = _channel_key(record)
            if key is not None:
                keys[record.id] = key
        elif isinstance(record, Metadata):
            metadata = _twin_metadata(record) or metadata
    return payloads, metadata
