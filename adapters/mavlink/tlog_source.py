"""tlog files: records of an 8-byte big-endian Unix time (µs) and a MAVLink frame, repeated.

The frames are parsed here (pymavlink decodes each one), so a damaged file re-syncs: a frame
failing its CRC is counted ``bad_crc``, the bytes up to the next good record ``bad_bytes``, and
reading goes on. The simulator's truth beside it (``<stem>.truth.npz``) is merged in as
``TruthState`` items, in arrival order.
"""

from __future__ import annotations

import binascii
import mmap
import struct
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Final, Self

import numpy as np

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.adapters.mavlink.framing import (
    FRAME_BAD_CRC,
    FRAME_INCOMPLETE,
    FRAME_OK,
    STX_PATTERN,
    STX_V1,
    STX_V2,
    FrameDecoder,
)
from twin.adapters.sim_output import truth_path
from twin.adapters.source_base import FileSource, SourceOptions
from twin.errors import DataError
from twin.messages import TruthState
from twin.state import STATE_DIM
from twin.stream.source import Received

_TLOG_TIME: Final = struct.Struct(">Q")
#: what np.load raises on a damaged or foreign .npz
_NPZ_ERRORS: Final = (OSError, EOFError, KeyError, ValueError, binascii.Error, zipfile.BadZipFile)
_TLOG_MIN_RECORD: Final = 8 + 8  # timestamp + the smallest MAVLink 1 frame
#: Plausible tlog record times (Unix µs) while re-syncing: 2000-01-01 .. 2100-01-01.
_TLOG_TIME_RANGE_US: Final = (946_684_800 * 10**6, 4_102_444_800 * 10**6)
_PROBE_AHEAD: Final = 4  # candidate records a re-sync may look at past a garbage region


class TlogSource(FileSource):
    """A tlog (8-byte big-endian Unix µs, then a MAVLink frame, repeated), parsed frame by frame
    so that damage is skipped and counted; plus ``<stem>.truth.npz`` when it is there."""

    def __init__(self, path: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(path, options or SourceOptions(), "tlog")
        self._map: mmap.mmap | None = None
        self._pos = 0
        self._size_hint: int | None = None
        self.truth_file: Path | None = None

    @property
    def position(self) -> int:
        return self._pos

    def open(self) -> Self:
        if self._file is None:
            self._file = self._open_file("MAVLink frames")
            self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        return self

    def close(self) -> None:
        mapped, self._map = self._map, None
        if mapped is not None:
            mapped.close()
        super().close()

    @property
    def size_hint(self) -> int | None:
        """Records in the file (walking the frame lengths, nothing decoded), plus truth."""
        if self._map is None:
            return None
        if self._size_hint is None:
            buf, pos, n = self._map, 0, 0
            end = len(buf)
            while pos + 10 < end and buf[pos + 8] in (STX_V1, STX_V2):
                stx, payload_len, flags = buf[pos + 8], buf[pos + 9], buf[pos + 10]
                signed = stx == STX_V2 and flags & mavlink.MAVLINK_IFLAG_SIGNED
                pos += 8 + (12 if stx == STX_V2 else 8) + payload_len + (13 if signed else 0)
                n += 1
            if pos < end:  # damaged: extrapolate from the part walked
                n = round(n * end / pos) if pos else end // 40
            self._size_hint = n + self._truth_count()
        return self._size_hint

    def _truth_count(self) -> int:
        path = truth_path(self.path)
        if not self.options.truth or not path.is_file():
            return 0
        try:
            with path.open("rb") as file, np.load(file, allow_pickle=False) as data:
                return int(np.asarray(data["t_ns"]).size)
        except _NPZ_ERRORS:
            return 0

    def _truth_items(self) -> list[tuple[int, TruthState]]:
        path = truth_path(self.path)
        if not self.options.truth or not path.is_file():
            return []
        try:
            # np.load leaks the file it opened when it fails: open it here
            with path.open("rb") as file, np.load(file, allow_pickle=False) as data:
                t_ns = np.asarray(data["t_ns"], dtype=np.int64)
                x = np.asarray(data["x"], dtype=float)
                boot_unix_ns = int(data["boot_unix_ns"])
        except _NPZ_ERRORS as exc:
            self.problems.append(f"{path}: not a readable truth file ({exc}); truth skipped")
            return []
        if x.shape != (t_ns.size, STATE_DIM):
            self.problems.append(f"{path}: truth has shape {x.shape}; truth skipped")
            return []
        self.truth_file = path
        return [
            (boot_unix_ns + t, TruthState(t, tuple(row)))
            for t, row in zip(t_ns.tolist(), x.tolist(), strict=True)
        ]

    def _generate(self) -> Iterator[Received]:
        truth = self._truth_items()
        pipeline = self._pipeline
        k, n = 0, len(truth)
        for arrival_ns, msg in self._frames():
            while k < n and truth[k][0] <= arrival_ns:
                yield from pipeline.truth(truth[k][1], truth[k][0])
                k += 1
            yield from pipeline.mavlink(msg, arrival_ns)
        for arrival_ns, record in truth[k:]:
            yield from pipeline.truth(record, arrival_ns)

    # -- frames -------------------------------------------------------------------------------

    def _frames(self) -> Iterator[tuple[int, MAVLinkMessage]]:
        buf = self._map
        assert buf is not None
        end = len(buf)
        frames = FrameDecoder()
        frame_at, record_time = frames.at, _TLOG_TIME.unpack_from
        found = 0
        while self._pos < end:
            pos = self._pos
            status, msg, length = (
                frame_at(buf, pos + 8, end) if end - pos > 8 else (FRAME_INCOMPLETE, None, 0)
            )
            if status == FRAME_OK:
                self._pos = pos + 8 + length
                found += 1
                yield record_time(buf, pos)[0] * 1_000, msg
                continue
            if status == FRAME_BAD_CRC:
                self.stats.bad_crc += 1
            nxt = self._resync(frames, buf, pos + 1, end)
            self.stats.bad_bytes += nxt - pos
            if nxt >= end and status == FRAME_INCOMPLETE:
                self.problems.append(
                    f"{self.path}: the last record is cut off at byte {pos} of {end} "
                    "(truncated file); read everything before it"
                )
            self._pos = nxt
        if found == 0:
            raise DataError(
                f"{self.path}: no MAVLink frames in {end} bytes; is it a tlog (8-byte time, then "
                "a frame, repeated)?"
            )

    def _plausible_record(self, frames: FrameDecoder, buf: mmap.mmap, pos: int, end: int) -> bool:
        """Whether a good record starts at ``pos`` (while re-syncing: stricter than in sync)."""
        if end - pos < _TLOG_MIN_RECORD:
            return False
        lo, hi = _TLOG_TIME_RANGE_US
        if not lo <= _TLOG_TIME.unpack_from(buf, pos)[0] < hi:
            return False
        status, msg, length = frames.at(buf, pos + 8, end)
        if status != FRAME_OK:
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):  # no CRC: the next record must fit too
            after = pos + 8 + length
            return after == end or (end - after > 8 and buf[after + 8] in (STX_V1, STX_V2))
        return True

    def _resync(self, frames: FrameDecoder, buf: mmap.mmap, start: int, end: int) -> int:
        """The start of the next good record at or after ``start`` (``end`` if none)."""
        search = start + 8
        while True:
            match = STX_PATTERN.search(buf, search)
            if match is None:
                return end
            candidate = match.start() - 8
            if candidate >= start and self._plausible_record(frames, buf, candidate, end):
                return candidate
            search = match.start() + 1


__all__ = [
    "TlogSource",
]
