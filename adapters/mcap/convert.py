"""``convert_to_mcap``: any source (meant for a tlog) copied into MAVLink-in-MCAP, losslessly.

Every MAVLink message is kept, duplicates and reordered ones too (the source is opened with
``keep_dropped=True``), frames outside the common dialect as ``mavlink.UNKNOWN`` channels
(``McapMavlinkWriter`` keeps them whole); the truth on ``/truth/state``. ``ConversionSummary``
says what was read and written.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from twin.adapters.mcap.mavlink_channels import TRUTH_TOPIC, McapMavlinkWriter
from twin.adapters.source_base import FileSource, SourceBase
from twin.adapters.sources import open_source
from twin.errors import ConfigError, DataError
from twin.messages import TruthState
from twin.stream.source import SourceStats


@dataclasses.dataclass(frozen=True)
class ConversionSummary:
    """What ``convert_to_mcap`` read and wrote."""

    source: str
    destination: str
    stats: SourceStats
    written: dict[str, int]  # messages written by MAVLink name
    truth_samples: int
    problems: tuple[str, ...]
    seconds: float
    interrupted: bool = False

    @property
    def total(self) -> int:
        """MAVLink messages written."""
        return sum(self.written.values())


def convert_to_mcap(
    spec: str | Path | SourceBase,
    output: str | Path,
    *,
    progress: Callable[[int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    compression: str = "auto",
) -> ConversionSummary:
    """Copies every MAVLink message of ``spec`` (any source; meant for a tlog) into MAVLink-in-MCAP
    at ``output``, losslessly: duplicates and reordered messages too, frames outside the dialect
    as ``mavlink.UNKNOWN``; the truth (a tlog's ``<stem>.truth.npz``) on ``/truth/state``.

    ``spec`` may be a source already opened (by the caller, to check the input first) with
    ``keep_dropped=True``, which lossless copying needs. ``progress(bytes_read, size)`` is
    called now and then for file sources; ``should_stop()`` true ends the copy early (the output
    is still a valid MCAP)."""
    start = time.perf_counter()
    interrupted = False
    truth_samples = 0
    opened = spec if isinstance(spec, SourceBase) else open_source(spec, keep_dropped=True)
    with opened as source:
        if not source.options.keep_dropped:
            raise ConfigError("convert_to_mcap needs a source opened with keep_dropped=True")
        out = McapMavlinkWriter(
            output,
            {"source": source.describe, "generator": "twin convert"},
            metadata_name="twin.convert",
            compression=compression,
        )
        out.open()
        try:
            size = getattr(source, "size_bytes", 0)
            for n, item in enumerate(source):
                if isinstance(item.record, TruthState):
                    out.write_truth(item.record.t_ns, np.asarray(item.record.x), item.arrival_ns)
                    truth_samples += 1
                elif item.raw is not None:
                    out.write(item.raw, item.arrival_ns)
                if n % 1024 == 0:
                    if progress is not None and isinstance(source, FileSource):
                        progress(source.position, size)
                    if should_stop is not None and should_stop():
                        interrupted = True
                        break
        except DataError:
            out.close()
            if not out.counts:  # nothing readable: leave no empty output behind
                Path(output).unlink(missing_ok=True)
            raise
        with out:
            if progress is not None and isinstance(source, FileSource):
                progress(source.position, size)
            written: dict[str, int] = {}
            for topic, count in out.counts.items():
                if topic != TRUTH_TOPIC:
                    name = topic.rsplit("/", 1)[1]
                    written[name] = written.get(name, 0) + count
            out.add_metadata(
                "twin.convert.summary",
                {
                    "stats": source.stats.as_dict(),
                    "truth_samples": truth_samples,
                    "complete": not interrupted,
                    "problems": list(source.problems),
                },
            )
    return ConversionSummary(
        source=source.describe,
        destination=str(output),
        stats=source.stats,
        written=dict(sorted(written.items())),
        truth_samples=truth_samples,
        problems=tuple(source.problems),
        seconds=time.perf_counter() - start,
        interrupted=interrupted,
    )


__all__ = [
    "ConversionSummary",
    "convert_to_mcap",
]
