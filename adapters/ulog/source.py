"""A PX4 ULog file (``.ulg``) as a source: every logged message, merged in time order.

pyulog reads the whole log at ``open()`` into numpy columns per topic instance (a 4 MB log in
about 0.1 s). The topics are merged into one stream by ``timestamp`` (boot µs; ``t_ns`` = µs *
1000; ties keep pyulog's topic order), and every message goes out as one ``Received`` whose
``raw`` is an ``OnboardMessage`` (``/ulog/<topic>``, ``/ulog/<topic>/<instance>`` for
instances above 0; schema ``ulog.<topic>``; the fields by pyulog's names, ``q[0]`` ..
``q[3]`` for arrays, plain Python values). The records (``decode``) come from instance 0 of the
topics it knows; every other message has record None and is counted ``unknown``; a known topic
whose message has nothing usable is counted ``invalid``, one without a time (``timestamp`` 0)
``untimed``. The log's text messages go out on ``/ulog/logging`` (record None).

The reference point of ``vehicle_local_position`` goes out as a ``GpsGlobalOrigin`` item
(stream ``vehicle_local_position.ref``, ``raw`` None) just before the message where it first
becomes valid, and again where it changes.

Arrival time: a ULog has no receive time. Where the log's GPS (``vehicle_gps_position``, else
``sensor_gps``) has ``time_utc_usec``, arrival is boot time plus the median of ``time_utc_usec
- timestamp`` over its fixes (Unix ns; its spread was 23 ms over the PX4 1.9 log, and
``utc_offset_ns`` says which was used); else arrival is the boot time itself. Either way it
rises with ``t_ns``.

Bad input gives one DataError line: an empty file, one that does not start with the ULog
magic, a log cut inside its definitions or with no data. A log cut inside its data section is
read up to the cut (pyulog stops there) and the cut is noted in ``problems``, as are data
pyulog found corrupt and skipped, and logger dropouts.
"""

from __future__ import annotations

import contextlib
import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final, Self

import numpy as np

from twin.adapters.onboard import OnboardMessage
from twin.adapters.source_base import FileSource, SourceOptions
from twin.adapters.ulog.decode import (
    MAX_TIMESTAMP_US,
    Columns,
    decoders_for,
    origins,
    setpoint_topic,
    t_ns_of,
)
from twin.errors import DataError, MissingExtraError
from twin.messages import GpsGlobalOrigin, StreamRecord
from twin.stream.source import Received

ULOG_MAGIC: Final = b"ULog\x01\x12\x35"
_HEADER_SIZE: Final = 16
ORIGIN_STREAM: Final = "vehicle_local_position.ref"
LOGGING_TOPIC: Final = "logging"
_CHUNK: Final = 256  # rows converted to Python values at a time, per topic
#: plausible GPS UTC times (µs): 2000-01-01 .. 2100-01-01
_UTC_RANGE_US: Final = (946_684_800 * 10**6, 4_102_444_800 * 10**6)
_GPS_TOPICS: Final = ("vehicle_gps_position", "sensor_gps")


class _ReadTracker:
    """The file as pyulog reads it, noting the first read that came back short (where pyulog
    stops): a short read inside a message, or a message header with no payload after it, is a
    cut; a short read of the next header at the end is the end. pyulog's ``close`` is ignored
    (the source closes its file)."""

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file
        self._last = b""
        self.cut_at: int | None = None  # file offset of the cut message, if any
        self._seen_short = False

    def read(self, n: int = -1) -> bytes:
        data = self._file.read(n)
        if len(data) != n and n >= 0 and not self._seen_short:
            self._seen_short = True
            start = self._file.tell() - len(data)
            header = self._last
            payload_of_header = len(header) == 3 and struct.unpack_from("<H", header)[0] == n
            if data or (payload_of_header and n > 0):
                self.cut_at = start - 3 if payload_of_header else start
        self._last = data
        return data

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._file.seek(offset, whence)

    def tell(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        pass


@dataclass
class _Stream:
    """One topic instance (or the text messages) ready to be merged."""

    name: str  # by_type / stream key name
    topic: str  # OnboardMessage topic
    schema: str
    names: list[str]
    arrays: list[np.ndarray]  # columns, rows sorted by time
    t_ns: list[int]
    timed: list[bool]
    records: list[StreamRecord | None] | None = None
    origins: dict[int, GpsGlobalOrigin] = field(default_factory=dict)

    def rows(self) -> Iterator[dict[str, Any]]:
        """The fields of each row, built a chunk at a time from the columns."""
        names, n = self.names, len(self.t_ns)
        for start in range(0, n, _CHUNK):
            cols = [a[start : start + _CHUNK].tolist() for a in self.arrays]
            for values in zip(*cols, strict=True):
                yield dict(zip(names, values, strict=True))


class _Topics:
    """Columns by (topic, instance), for decoders that read a second topic."""

    def __init__(self) -> None:
        self.by_key: dict[tuple[str, int], Columns] = {}

    def columns(self, topic: str, instance: int = 0) -> Columns | None:
        return self.by_key.get((topic, instance))


def _sorted_columns(data: dict[str, np.ndarray]) -> Columns:
    """The topic's columns with rows in time order (already so in every log seen)."""
    ts = data["timestamp"]
    if ts.size > 1 and np.any(ts[1:] < ts[:-1]):
        order = np.argsort(ts, kind="stable")
        return {k: v[order] for k, v in data.items()}
    return data


def _plain(column: np.ndarray) -> np.ndarray:
    """A column whose ``tolist`` gives JSON-ready values (bytes as text)."""
    if column.dtype.kind == "S":
        return np.char.decode(column, "utf-8", "replace")
    return column


class UlogSource(FileSource):
    """A PX4 ULog (``.ulg``), read whole with pyulog at ``open()``, yielded in time order."""

    def __init__(self, path: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(path, options or SourceOptions(), "ulog")
        self._streams: list[_Stream] = []
        self._order: list[int] = []
        self._total = 0
        self._done = 0
        self._first_t_ns = 0
        self._loaded = False
        #: Unix ns minus boot ns used for arrival times (None: arrival is the boot time)
        self.utc_offset_ns: int | None = None
        #: the topic the setpoints are read from (None: the log has none)
        self.setpoint_topic: str | None = None
        self.software: str = ""

    @property
    def position(self) -> int:
        """Bytes of the file done, in proportion to the messages yielded."""
        if self._total == 0:
            return self.size_bytes if self._file is not None else 0
        return self.size_bytes * self._done // self._total

    @property
    def size_hint(self) -> int | None:
        """The items the source yields (messages and origins), exact once opened."""
        return self._total if self._loaded else None

    def open(self) -> Self:
        if self._file is None:
            file = self._open_file("ULog data")
            try:
                self._load(file)
            except BaseException:
                file.close()
                raise
            self._file = file
            self._loaded = True
        return self

    def close(self) -> None:
        self._streams = []  # the columns (an iteration under way keeps its own)
        super().close()

    # -- reading ------------------------------------------------------------------------------

    def _load(self, file: IO[bytes]) -> None:
        try:
            import pyulog
        except ImportError as exc:
            raise MissingExtraError("pyulog", "reading ULog (.ulg) files") from exc
        head = file.read(_HEADER_SIZE)
        file.seek(0)
        magic = head[: len(ULOG_MAGIC)]
        if len(head) < _HEADER_SIZE and ULOG_MAGIC.startswith(magic):
            raise DataError(
                f"{self.path}: only {len(head)} bytes, shorter than a ULog header "
                f"({_HEADER_SIZE}): truncated"
            )
        if magic != ULOG_MAGIC:
            raise DataError(
                f"{self.path} is not a PX4 ULog file (its first bytes are {head[:8]!r}, "
                f"a ULog starts with {ULOG_MAGIC!r})"
            )
        tracker = _ReadTracker(file)
        said = io.StringIO()  # pyulog prints its warnings
        try:
            with contextlib.redirect_stdout(said):
                log = pyulog.ULog(tracker)  # type: ignore[arg-type]
        except Exception as exc:  # pyulog raises what its parsing meets (struct.error, ...)
            raise DataError(
                f"{self.path}: a ULog header, then data pyulog cannot parse "
                f"({type(exc).__name__}: {' '.join(str(exc).split())}); damaged or not a ULog"
            ) from exc
        with contextlib.redirect_stdout(said):
            self.software = str(log.get_version_info_str() or "")
        self._build(log)
        if self._total == 0:
            raise DataError(
                f"{self.path}: no logged data after the ULog header and definitions "
                f"({self.size_bytes} bytes in all; truncated?)"
            )
        if tracker.cut_at is not None:
            self.problems.append(
                f"{self.path}: the message at byte {tracker.cut_at} of {self.size_bytes} is cut "
                "off (truncated file); read everything before it"
            )
        if log.file_corruption:
            first = next((ln for ln in said.getvalue().splitlines() if ln.strip()), "")
            self.problems.append(
                f"{self.path}: pyulog found corrupt data and skipped it"
                + (f" ({first.strip()})" if first else "")
            )
        dropouts = log.dropouts
        if dropouts:
            lost_ms = sum(int(d.duration) for d in dropouts)
            self.problems.append(
                f"{self.path}: the logger dropped data {len(dropouts)} times ({lost_ms} ms in all)"
            )

    def _build(self, log: Any) -> None:
        topics = _Topics()
        datasets = []
        for d in log.data_list:
            if "timestamp" not in d.data or len(d.data["timestamp"]) == 0:
                continue
            cols = _sorted_columns(d.data)
            topics.by_key[(d.name, d.multi_id)] = cols
            datasets.append((d.name, d.multi_id, cols))
        decoders = decoders_for([name for name, inst, _ in datasets if inst == 0])
        self.setpoint_topic = setpoint_topic(list(decoders))
        streams: list[_Stream] = []
        for name, inst, cols in datasets:
            t_ns_array = t_ns_of(cols)
            t_ns = t_ns_array.tolist()
            stream = _Stream(
                name=name,
                topic=f"/ulog/{name}" if inst == 0 else f"/ulog/{name}/{inst}",
                schema=f"ulog.{name}",
                names=list(cols),
                arrays=[_plain(c) for c in cols.values()],
                t_ns=t_ns,
                timed=(t_ns_array != 0).tolist(),
            )
            decoder = decoders.get(name) if inst == 0 else None
            if decoder is not None:
                stream.records = decoder(cols, topics)
                if name == "vehicle_local_position":
                    stream.origins = origins(cols)
            streams.append(stream)
        logging = self._logging_stream(log)
        if logging is not None:
            streams.append(logging)
        self._streams = streams
        self._total = sum(len(s.t_ns) + len(s.origins) for s in streams)
        if not streams:
            return
        timed_t = [t for s in streams for t, ok in zip(s.t_ns, s.timed, strict=True) if ok]
        self._first_t_ns = min(timed_t) if timed_t else 0
        keys = np.concatenate(
            [np.where(np.array(s.timed), np.array(s.t_ns, dtype=np.int64), 0) for s in streams]
        )
        keys = np.where(keys == 0, self._first_t_ns, keys)  # untimed: at the start
        ids = np.concatenate(
            [np.full(len(s.t_ns), i, dtype=np.int64) for i, s in enumerate(streams)]
        )
        self._order = ids[np.argsort(keys, kind="stable")].tolist()
        self.utc_offset_ns = _utc_offset_ns(topics)

    @staticmethod
    def _logging_stream(log: Any) -> _Stream | None:
        """The log's text messages (``logged_messages``), as one stream."""
        messages = sorted(
            (m for m in log.logged_messages if 0 <= int(m.timestamp) < MAX_TIMESTAMP_US),
            key=lambda m: m.timestamp,
        )
        if not messages:
            return None
        t_us = np.array([int(m.timestamp) for m in messages], dtype=np.int64)
        arrays = [
            t_us,
            np.array([int(m.log_level) for m in messages], dtype=np.int64),
            np.array([str(m.message) for m in messages], dtype=object),
        ]
        return _Stream(
            name=LOGGING_TOPIC,
            topic=f"/ulog/{LOGGING_TOPIC}",
            schema=f"ulog.{LOGGING_TOPIC}",
            names=["timestamp", "log_level", "message"],
            arrays=arrays,
            t_ns=(t_us * 1000).tolist(),
            timed=(t_us != 0).tolist(),
        )

    # -- the stream ---------------------------------------------------------------------------

    def _generate(self) -> Iterator[Received]:
        onboard = self._pipeline.onboard
        stats = self.stats
        streams = self._streams
        rows = [enumerate(s.rows()) for s in streams]
        offset = self.utc_offset_ns or 0
        first = self._first_t_ns
        for sid in self._order:
            s = streams[sid]
            i, fields = next(rows[sid])
            t = s.t_ns[i]
            timed = s.timed[i]
            arrival = (t if timed else first) + offset
            record = None
            if s.records is not None:
                record = s.records[i]
                if not timed:
                    stats.untimed += 1
                elif record is None:
                    stats.invalid += 1
                origin = s.origins.get(i) if s.origins else None
                if origin is not None:
                    yield from onboard(ORIGIN_STREAM, origin, t, None, arrival)
                    self._done += 1
            else:
                stats.unknown += 1
            raw = OnboardMessage(s.topic, s.schema, t if timed else -1, fields)
            yield from onboard(s.name, record, t if record is not None else None, raw, arrival)
            self._done += 1


def _utc_offset_ns(topics: _Topics) -> int | None:
    """Unix minus boot time (ns) from the GPS's ``time_utc_usec`` (median), or None."""
    for name in _GPS_TOPICS:
        cols = topics.columns(name)
        if cols is None or "time_utc_usec" not in cols:
            continue
        utc = cols["time_utc_usec"].astype(np.int64)
        ts = cols["timestamp"].astype(np.int64)
        ok = (utc > _UTC_RANGE_US[0]) & (utc < _UTC_RANGE_US[1]) & (ts > 0)
        if ok.any():
            return int(np.median(utc[ok] - ts[ok])) * 1000
    return None


__all__ = ["LOGGING_TOPIC", "ORIGIN_STREAM", "ULOG_MAGIC", "UlogSource"]
