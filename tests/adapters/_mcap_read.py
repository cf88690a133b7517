"""Reading an MCAP back the way a viewer would: both of mcap's readers, CRCs validated; and
rewriting one with mcap's own writer."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer


def read_mcap(path):
    """(schema, channel, message, decoded JSON) for every message, plus summary and metadata,
    read with CRC validation by both the seeking and the streaming reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        rows = [(s, c, m, json.loads(m.data)) for s, c, m in reader.iter_messages()]
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    with open(path, "rb") as f:
        streamed = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert streamed == len(rows)
    return rows, summary, metadata


def rewrite_mcap(
    src: Path,
    dst: Path,
    transform: Callable[[str, bytes], bytes] | None = None,
    metadata: bool = False,
    **writer_options: Any,
) -> int:
    """``src`` copied to ``dst`` with mcap's own writer (``writer_options`` as ``Writer``
    takes them), each message's data passed through ``transform(topic, data)``; its metadata
    records too when ``metadata``. Returns how many messages ``transform`` changed."""
    changed = 0
    with src.open("rb") as f, dst.open("wb") as g:
        reader = make_reader(f)
        writer = Writer(g, **writer_options)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            data = message.data if transform is None else transform(channel.topic, message.data)
            changed += data != message.data
            writer.add_message(
                channels[channel.id], message.log_time, data, message.publish_time, message.sequence
            )
        if metadata:
            for record in reader.iter_metadata():
                writer.add_metadata(record.name, record.metadata)
        writer.finish()
    return changed
