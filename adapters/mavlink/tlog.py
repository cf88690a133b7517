"""Telemetry logs (``.tlog``): each MAVLink frame preceded by its receive time.

The format ground stations write: an 8-byte big-endian unsigned integer, the Unix time in µs at
which the frame arrived, then the frame's bytes; repeated to the end of the file. pymavlink reads
it with ``mavutil.mavlink_connection(path)``.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO, Self

from twin.adapters._resource import Resource
from twin.errors import DataError

_TIMESTAMP = struct.Struct(">Q")


class TlogWriter(Resource):
    """Writes ``(arrival time, frame)`` records to a tlog; a context manager that always closes.

    >>> with TlogWriter("flight.tlog") as log:   # doctest: +SKIP
    ...     log.write(frame, arrival_unix_ns)
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.frames = 0
        self.bytes_written = 0
        self._file: BinaryIO | None = None

    def open(self) -> Self:
        """Creates (or truncates) the file; ``with TlogWriter(path)`` calls this for you."""
        if self._file is None:
            try:
                self._file = self.path.open("wb")
            except OSError as exc:
                raise DataError(f"cannot create tlog {self.path}: {exc.strerror}") from exc
        return self

    def write(self, frame: bytes, arrival_unix_ns: int) -> None:
        """Appends one frame with its receive time (Unix ns, stored as µs)."""
        if self._file is None:
            raise DataError(f"tlog {self.path} is not open; use `with TlogWriter(path) as log:`")
        if arrival_unix_ns < 0:
            raise DataError(f"arrival time must be a Unix time in ns >= 0, got {arrival_unix_ns}")
        record = _TIMESTAMP.pack(arrival_unix_ns // 1_000) + frame
        self._file.write(record)
        self.frames += 1
        self.bytes_written += len(record)

    def close(self) -> None:
        """Flushes and closes the file (safe to call twice)."""
        if self._file is not None:
            file, self._file = self._file, None
            file.close()
