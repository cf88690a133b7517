"""Reading an MCAP back the way a viewer would: both of mcap's readers, CRCs validated."""

from __future__ import annotations

import json

from mcap.reader import NonSeekingReader, make_reader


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
