"""``twin recover``: a readable, indexed MCAP rebuilt from a truncated or damaged one.

A recording cut off by a kill, an out-of-memory end or a power loss has no summary, no footer
and maybe half a chunk at its end. Its records are read from the start (``StreamReader``,
chunks whole); every complete record is kept (schemas, channels, messages, metadata; chunks
whose CRC checks), up to the first one that is damaged or cut off, or the data section's end.
What is kept is written anew with ``McapFile`` (chunked, compressed, indexed, CRCs), so the
messages of the rebuilt file are a prefix, in file order, of the damaged one's. Attachments are
not kept (the writer has none); a metadata record ``twin.recover`` says what was dropped.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader

from twin.adapters.mcap.damage import damage_reason, is_damage
from twin.adapters.mcap.file_writer import McapFile
from twin.adapters.mcap.mavlink_channels import resolve_compression
from twin.adapters.mcap.source import MCAP_MAGIC, chunk_records
from twin.errors import ConfigError, DataError

#: Log times past this are taken for Unix times (ns), and shown as dates.
_YEAR_2000_NS = 946_684_800 * 10**9
#: Chunk size of the rebuilt file (bytes before compression).
CHUNK_BYTES = 1 << 20


@dataclass
class Recovery:
    """What ``recover_mcap`` kept. ``messages`` / ``channels`` / ``chunks`` / ``metadata``:
    counts written; ``start_ns`` / ``end_ns``: the earliest and latest message log time (ns,
    None without messages); ``kept_bytes``: the input's bytes up to the end of its last record
    read whole (its data end, when the data section is whole); ``dropped_bytes``: the bytes
    after them (0 when the data section is whole: only its summary follows, rebuilt);
    ``reason``: why reading stopped (None: the data section ended cleanly); ``attachments``:
    attachments left out; ``orphans``: messages left out because their channel never came."""

    messages: int = 0
    channels: int = 0
    chunks: int = 0
    metadata: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    kept_bytes: int = 0
    dropped_bytes: int = 0
    reason: str | None = None
    attachments: int = 0
    orphans: int = 0

    def describe(self) -> str:
        """One line: what was kept, up to when, and what was dropped."""
        span = ""
        if self.start_ns is not None and self.end_ns is not None:
            span = f" up to t={(self.end_ns - self.start_ns) / 1e9:.2f} s after the first"
            if self.end_ns > _YEAR_2000_NS:  # a Unix time (a live recording's arrivals)
                when = datetime.fromtimestamp(self.end_ns / 1e9, UTC)
                span += f" ({when.isoformat(timespec='milliseconds')})"
        if self.reason is None:
            dropped = "nothing dropped (the data section was whole; its summary rebuilt)"
        elif self.dropped_bytes == 0:
            dropped = "nothing dropped (the file ends after a whole record, without a summary)"
        else:
            dropped = f"dropped the last {self.dropped_bytes} bytes ({self.reason})"
        extra = ""
        if self.attachments:
            extra += f"; left out {self.attachments} attachments"
        if self.orphans:
            extra += f"; left out {self.orphans} messages of unknown channels"
        return f"kept {self.messages} messages on {self.channels} channels{span}; {dropped}{extra}"


class _Rebuilt:
    """The output file being written: the input's schemas and channels under new ids."""

    def __init__(self, writer: McapFile, recovery: Recovery) -> None:
        self.writer = writer
        self.recovery = recovery
        self.schemas: dict[int, int] = {0: 0}  # input schema id -> output id (0: none)
        self.channels: dict[int, int] = {}  # input channel id -> output id

    def add(self, record: McapRecord) -> None:
        r = self.recovery
        if isinstance(record, Message):
            channel = self.channels.get(record.channel_id)
            if channel is None:
                r.orphans += 1
                return
            self.writer.add_message(
                channel, record.log_time, record.data, record.publish_time, record.sequence
            )
            r.messages += 1
            t = record.log_time
            r.start_ns = t if r.start_ns is None else min(r.start_ns, t)
            r.end_ns = t if r.end_ns is None else max(r.end_ns, t)
        elif isinstance(record, Schema):
            if record.id not in self.schemas:
                self.schemas[record.id] = self.writer.register_schema(
                    record.name, record.encoding, record.data
                )
        elif isinstance(record, Channel):
            if record.id not in self.channels and record.schema_id in self.schemas:
                self.channels[record.id] = self.writer.register_channel(
                    record.topic,
                    record.message_encoding,
                    self.schemas[record.schema_id],
                    record.metadata,
                )
                r.channels += 1
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, record.metadata)
            r.metadata += 1
        elif isinstance(record, Attachment):
            r.attachments += 1


def recover_mcap(source: str | Path, output: str | Path) -> Recovery:
    """Rebuilds ``source`` (a truncated or damaged MCAP) into ``output``: every record before
    the first damaged one, written as a complete, indexed MCAP; returns what was kept.
    ConfigError when ``output`` is ``source``; DataError (and no output) when ``source`` is
    not an MCAP or holds no complete message."""
    source, output = Path(source), Path(output)
    if output.exists() and source.exists() and output.samefile(source):
        raise ConfigError(f"the output {output} is the input; give another -o FILE")
    try:
        f = source.open("rb")
    except FileNotFoundError:
        raise DataError(f"{source} does not exist") from None
    except OSError as exc:
        raise DataError(f"cannot read {source}: {exc.strerror}") from None
    with f:
        size = source.stat().st_size
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise DataError(f"{source} is not an MCAP file (its first bytes are {magic!r})")
        f.seek(0)
        records = StreamReader(f, emit_chunks=True).records
        try:
            first = next(records)
        except Exception as exc:
            if not is_damage(exc):
                raise
            raise DataError(
                f"{source}: nothing to recover, its header is damaged ({damage_reason(exc)})"
            ) from None
        header = first if isinstance(first, Header) else Header("", "")
        recovery = Recovery(kept_bytes=f.tell())
        try:
            with output.open("wb") as out:
                writer = McapFile(out, CHUNK_BYTES, resolve_compression("auto"))
                writer.start(header.profile, header.library)
                rebuilt = _Rebuilt(writer, recovery)
                _copy(records, f, rebuilt, size)
                if recovery.reason is not None:  # (else only the summary follows: rebuilt)
                    recovery.dropped_bytes = size - recovery.kept_bytes
                if recovery.messages == 0:
                    why = recovery.reason or "it holds none"
                    raise DataError(f"{source}: no complete message to recover ({why})")
                writer.add_metadata(
                    "twin.recover",
                    {
                        "input": str(source),
                        "kept_bytes": str(recovery.kept_bytes),
                        "dropped_bytes": str(recovery.dropped_bytes),
                        "reason": recovery.reason or "",
                    },
                )
                writer.finish()
                recovery.chunks = writer.chunk_count
        except BaseException:
            with contextlib.suppress(OSError):
                output.unlink()
            raise
    return recovery


def _copy(records: object, f: object, rebuilt: _Rebuilt, size: int) -> None:
    """Every whole record of ``records`` (the reader of file ``f``, ``size`` bytes) into
    ``rebuilt``, up to the data section's end or the first damaged record (``recovery.reason``:
    a cut, when the reader got to the file's end, else what the reader said)."""
    recovery = rebuilt.recovery
    while True:
        try:
            record = next(records)  # type: ignore[call-overload]
            inner = chunk_records(record) if isinstance(record, Chunk) else (record,)
        except StopIteration:
            recovery.reason = "the file ends without its data end record"
            return
        except Exception as exc:
            if not is_damage(exc):
                raise  # a bug, not damage
            if f.tell() < size:  # type: ignore[attr-defined]
                recovery.reason = damage_reason(exc)
            elif recovery.kept_bytes < size:
                recovery.reason = "the file ends inside a record"
            else:
                recovery.reason = "the file ends after a whole record, without a summary"
            return
        if isinstance(record, DataEnd | Footer):
            recovery.kept_bytes = f.tell()  # type: ignore[attr-defined]
            recovery.reason = None
            return
        for one in inner:
            rebuilt.add(one)
        recovery.kept_bytes = f.tell()  # type: ignore[attr-defined]
