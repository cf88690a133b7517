"""``DataflashSource``: an ArduPilot DataFlash log (``.bin`` binary, ``.log`` text) as a Source.

Read with pymavlink's own DataFlash reader (``DFReader_binary`` / ``DFReader_text``) with one
change: its clock is not set up. pymavlink works out a Unix time for every message from GPS week
and time of week in a pass over the whole log before the first message, and that pass raises
TypeError on old text logs whose GPS records have no ``Week`` (its interpolating GPS clock calls
``_gpsTimeToTime(None, None)``). The twin does not use that time: a message's time is its own
boot time (``TimeUS`` µs; ``TimeMS`` ms in 3.2/3.3 logs; the GPS ``T`` field, boot ms, in 3.1,
whose GPS ``TimeMS`` is GPS time of week and is not used). Whatever else pymavlink raises on a
damaged message is caught, the message skipped and counted in ``problems``; what it prints on
damaged logs is caught too (skipped bytes counted ``bad_bytes``).

Times. A message without a boot time of its own (FMT; most 3.1 messages: ATT, CTUN, NTUN,
MODE) is given one by linear interpolation, by its place in the log, between the timed messages
around it (held at the last one when none follows within ``MAX_UNTIMED`` messages; leading ones
get the first time). That time is its ``arrival_ns`` and its record's ``t_ns``; its
``OnboardMessage.t_ns`` stays -1 ("none of its own"). ``arrival_ns`` is the boot time (an
onboard log has no receive time; a GPS week/ms mapping to Unix time exists in 4.x logs but is
not used, so replays and MCAP ``log_time`` are on the boot clock like the records).

Every message read is yielded (``raw`` an ``OnboardMessage`` on ``/dataflash/<TYPE>``, fields
JSON-ready by the log's own names); records come from ``decode.DataflashDecoder``. Messages
without a record go past the sequencer unjudged (``t_ns`` None): multi-instance types (XKF2 of
two cores, IMU, BARO, ...) share one ``TimeUS`` and must not count as duplicates.
"""

from __future__ import annotations

import array
import contextlib
import ctypes
import io
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Final, Self

from twin.adapters.dataflash.decode import DataflashDecoder
from twin.adapters.mavlink import _pymavlink  # noqa: F401  (MAVLINK20 before pymavlink)
from twin.adapters.onboard import OnboardMessage
from twin.adapters.source_base import FileSource, SourceOptions, check_file
from twin.errors import DataError
from twin.stream.source import Received

from pymavlink import DFReader  # isort: skip  (after _pymavlink: MAVLINK20)

#: Binary DataFlash messages start with these two bytes.
BIN_MAGIC: Final = b"\xa3\x95"
#: Untimed messages buffered while waiting for the next timed one, at most.
MAX_UNTIMED: Final = 4096
#: Types that describe the log, not the vehicle: a log of only these has no data.
_FORMAT_TYPES: Final = frozenset({"FMT", "FMTU", "UNIT", "MULT"})
_SKIPPED: Final = re.compile(r"Skipped (\d+) bad bytes")
_GPS_TYPES: Final = frozenset({"GPS", "GPS2"})


class _NoClock:
    """pymavlink's DataFlash readers without their Unix-time clock (see the module's doc)."""

    def init_clock(self) -> None:
        self.clock = None
        self._rewind(keep_messages=True)  # type: ignore[attr-defined]


@contextlib.contextmanager
def _c_output_kept(note: Any) -> Iterator[None]:
    """Runs the block with the process's stdout and stderr file descriptors sent to a
    temporary file (pymavlink's compiled DataFlash indexer prints from C, past Python's
    ``sys.stdout``), and hands what was printed to ``note(text)``."""
    with tempfile.TemporaryFile() as captured:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(captured.fileno(), 1)
            os.dup2(captured.fileno(), 2)
            yield
        finally:
            with contextlib.suppress(Exception):
                ctypes.CDLL(None).fflush(None)  # C stdio buffers, before the descriptors return
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            captured.seek(0)
            text = captured.read().decode("utf-8", "replace")
            if text:
                note(text)


class _BinaryReader(_NoClock, DFReader.DFReader_binary):
    pass


class _TextReader(_NoClock, DFReader.DFReader_text):
    pass


def _jsonable(value: Any) -> Any:
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, array.array | list | tuple):
        return [_jsonable(v) for v in value]
    return str(value)


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) and value >= 0 else None


def own_time_ns(name: str, fields: Mapping[str, Any]) -> int | None:
    """A message's own boot time (ns): ``TimeUS``; else ``TimeMS`` (not in GPS, where it is GPS
    time of week); else a GPS's ``T`` (boot ms, 3.1); else None."""
    us = _number(fields.get("TimeUS"))
    if us is not None:
        return int(us) * 1_000
    ms = _number(fields.get("T" if name in _GPS_TYPES else "TimeMS"))
    return None if ms is None else int(ms) * 1_000_000


class DataflashSource(FileSource):
    """An ArduPilot DataFlash log, binary (``.bin``) or text (``.log``), read with pymavlink's
    DataFlash reader; see the module's doc."""

    def __init__(self, path: str | Path, options: SourceOptions | None = None) -> None:
        self.text = Path(path).suffix.lower() == ".log"
        kind = "DataFlash text log" if self.text else "DataFlash log"
        super().__init__(path, options or SourceOptions(), kind)
        self._reader: Any = None
        self.present: dict[str, list[str]] = {}
        self.decoder: DataflashDecoder | None = None
        self._printed: list[str] = []
        self._skipped_errors = 0
        self._size_hint: int | None = None

    # -- opening ------------------------------------------------------------------------------

    def open(self) -> Self:
        if self._reader is None:
            self._open_reader()
        return self

    def _open_reader(self) -> None:
        check_file(self.path, "DataFlash messages")
        self.size_bytes = self.path.stat().st_size
        try:
            with self.path.open("rb") as file:
                head = file.read(8000)
        except OSError as exc:
            raise DataError(f"cannot read {self.path}: {exc.strerror}") from exc
        if self.text:
            if b"FMT," not in head:
                raise DataError(
                    f"{self.path}: not a DataFlash text log (no FMT line in its first "
                    f"{len(head)} bytes); a binary DataFlash log ends in .bin"
                )
        elif not head.startswith(BIN_MAGIC):
            raise DataError(
                f"{self.path}: not a DataFlash binary log (it starts with {head[:2].hex()}, "
                f"not a395); a text DataFlash log ends in .log"
            )
        cls = _TextReader if self.text else _BinaryReader
        try:
            with _c_output_kept(self._note_printed):  # its C indexer prints on a damaged log
                reader = self._quietly(cls, str(self.path))
        except Exception as exc:  # pymavlink raises anything on a damaged log
            raise DataError(
                f"{self.path}: pymavlink cannot read this DataFlash log "
                f"({type(exc).__name__}: {exc})"
            ) from exc
        self._reader = reader
        self._size_hint = int(getattr(reader, "_count", 0)) or None
        self.present = self._present_types(reader)
        data = [name for name in self.present if name not in _FORMAT_TYPES]
        if not data:
            self.close()
            raise DataError(
                f"{self.path}: no data messages in it, only formats (a log cut off at its "
                "start, or not a DataFlash log)"
            )
        self.decoder = DataflashDecoder(self.stats, self.present)

    @staticmethod
    def _present_types(reader: Any) -> dict[str, list[str]]:
        """Type name -> columns, for the types with at least one message."""
        out: dict[str, list[str]] = {}
        counts = reader.counts
        if isinstance(counts, dict):  # text: by name
            for name, n in counts.items():
                fmt = reader.formats.get(name)
                if n and fmt is not None:
                    out[fmt.name] = list(fmt.columns)
        else:  # binary: by type id
            for type_id, fmt in reader.formats.items():
                if isinstance(type_id, int) and type_id < len(counts) and counts[type_id]:
                    out[fmt.name] = list(fmt.columns)
        return out

    def _quietly(self, call: Any, *args: Any) -> Any:
        """``call(*args)`` with pymavlink's prints kept for ``problems``."""
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                return call(*args)
        finally:
            text = buf.getvalue()
            if text:
                self._note_printed(text)

    def _note_printed(self, text: str) -> None:
        for line in text.splitlines():
            line = line.strip()
            if not line:
                continue
            match = _SKIPPED.search(line)
            if match is not None:
                self.stats.bad_bytes += int(match.group(1))
            if len(self._printed) < 1000:
                self._printed.append(line)

    def close(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:  # each on its own: a failing one must not leak the other
            for part in (getattr(reader, "data_map", None), getattr(reader, "filehandle", None)):
                if part is not None:  # (BufferError: a view of the map still lives)
                    with contextlib.suppress(BufferError, OSError, ValueError):
                        part.close()
        super().close()

    # -- progress -----------------------------------------------------------------------------

    @property
    def size_hint(self) -> int | None:
        """Messages in the log (pymavlink's index counts them on opening)."""
        return self._size_hint

    @property
    def position(self) -> int:
        if self._reader is None:
            return 0
        return max(0, min(int(self._reader.offset), self.size_bytes))

    # -- reading ------------------------------------------------------------------------------

    def _messages(self) -> Iterator[tuple[str, dict[str, Any], int | None]]:
        """(type, JSON-ready fields, own boot time or None) of every message pymavlink reads."""
        reader = self._reader
        assert reader is not None
        last_end = 0
        while True:
            before = reader.offset
            try:
                msg = self._quietly(reader.recv_msg)
            except Exception as exc:  # one damaged message: skip it
                self._skipped_errors += 1
                if self._skipped_errors <= 3:
                    self.problems.append(
                        f"{self.path}: skipped an unreadable message near byte {before} "
                        f"({type(exc).__name__}: {exc})"
                    )
                if reader.offset <= before:  # pymavlink cannot move past it
                    self.problems.append(f"{self.path}: cannot read past byte {before}; stopped")
                    break
                continue
            if msg is None:
                last_end = before
                break
            try:  # a text log's fields are parsed here, on first access
                name = msg.get_type()
                fields = {c: _jsonable(getattr(msg, c, None)) for c in msg._fieldnames}
            except (ValueError, TypeError, IndexError, UnicodeError) as exc:
                self._skipped_errors += 1
                if self._skipped_errors <= 3:
                    self.problems.append(
                        f"{self.path}: skipped a message with unreadable fields near byte "
                        f"{before} ({type(exc).__name__})"
                    )
                continue
            yield name, fields, own_time_ns(name, fields)
        if not self.text and self.size_bytes - last_end > 0:
            self.problems.append(
                f"{self.path}: the last {self.size_bytes - last_end} bytes could not be read "
                "(a message cut off: a truncated file, or padding at the end); read everything "
                "before them"
            )

    def _timed(self) -> Iterator[tuple[str, dict[str, Any], int | None, int | None]]:
        """(type, fields, own time, effective time): untimed messages interpolated between the
        timed ones around them (see the module's doc)."""
        waiting: list[tuple[str, dict[str, Any]]] = []
        anchor: int | None = None
        for name, fields, own in self._messages():
            if own is None:
                waiting.append((name, fields))
                if len(waiting) >= MAX_UNTIMED:  # none comes: hold the last time
                    for w_name, w_fields in waiting:
                        yield w_name, w_fields, None, anchor
                    waiting.clear()
                continue
            if waiting:
                n = len(waiting)
                lo = own if anchor is None else anchor
                step = max(own - lo, 0)
                for i, (w_name, w_fields) in enumerate(waiting):
                    yield w_name, w_fields, None, lo + step * (i + 1) // (n + 1)
                waiting.clear()
            anchor = own
            yield name, fields, own, own
        for w_name, w_fields in waiting:
            yield w_name, w_fields, None, anchor

    def _generate(self) -> Iterator[Received]:
        decoder = self.decoder
        assert decoder is not None
        pipeline, stats = self._pipeline, self.stats
        last_arrival = 0
        for name, fields, own, t_ns in self._timed():
            record = None
            if decoder.decodes(name):
                if t_ns is None:
                    stats.untimed += 1
                else:
                    record = decoder.decode(name, fields, t_ns)
            else:
                stats.unknown += 1
            raw = OnboardMessage(
                f"/dataflash/{name}", f"dataflash.{name}", -1 if own is None else own, fields
            )
            arrival = last_arrival if t_ns is None else t_ns
            last_arrival = arrival
            yield from pipeline.onboard(
                name, record, None if record is None else record.t_ns, raw, arrival
            )
        if self._skipped_errors > 3:
            self.problems.append(
                f"{self.path}: {self._skipped_errors} unreadable messages skipped in all"
            )
        if self._printed:
            self.problems.append(
                f"{self.path}: pymavlink reported {len(self._printed)} problem(s) reading it, "
                f"the first: {self._printed[0]}"
            )


__all__ = ["BIN_MAGIC", "DataflashSource", "own_time_ns"]
