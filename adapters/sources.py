"""Every input as one ``Source``: ``open_source("flight.tlog" | "log.mcap" | "udp:14550")``.

``open_source`` picks the implementation from what it is given (registries, DESIGN section 9):
a path by its suffix (``FILE_SOURCES``), a link by its scheme (``LINK_SOURCES``), as pymavlink
spells them (``udp:PORT`` is the user's shorthand for ``udpin:0.0.0.0:PORT``). Each source reads
MAVLink frames, decodes them (``mavlink_decode``), puts them through a ``Sequencer`` and yields
``Received`` items in arrival order, counting everything in ``stats`` (``SourceStats``).

- tlog: records of an 8-byte big-endian Unix time (µs) and a frame. The frames are parsed here
  (pymavlink decodes each one), so a damaged file re-syncs: a frame failing its CRC is counted
  ``bad_crc``, the bytes up to the next good record ``bad_bytes``, and reading goes on. The
  simulator's truth beside it (``<stem>.truth.npz``) is merged in as ``TruthState`` items.
- MCAP: MAVLink as JSON channels ``/mavlink/<sys>/<comp>/<MSG>`` (DESIGN section 6), rebuilt
  into pymavlink messages so the same decoders apply; ``/truth/state`` as ``TruthState``
  (key name ``TRUTH``); frames outside the common dialect as ``mavlink.UNKNOWN`` channels (the
  raw frame, base64) as ``twin convert`` writes them. Invalid JSON is counted ``invalid`` and
  skipped; a truncated or damaged file yields what is readable and says so in ``problems``.
- Live links (UDP, TCP): plain sockets polled with ``select``, so ``stop()``, ``idle_timeout_s``
  and Ctrl-C end the iteration promptly; ``arrival_ns`` is the wall clock at ``recv``.

Every message read is yielded, in arrival order, unless the sequencer drops it (duplicate, out
of order, stale; ``keep_dropped=True`` yields those too, with ``record=None``): messages without
a decoder, or whose fields are unusable, come with ``record=None`` and their raw message, for
passthrough. A ``ClockReset`` item (``raw=None``) goes before the first message of a new epoch.

Sources are single-pass iterables and ``Resource`` s (``with open_source(...) as src:``);
``live`` tells a link from a file, ``size_hint`` estimates the item count for progress bars.
``describe`` names the input; ``problems`` lists what a reader had to skip or could not read.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import errno
import json
import math
import mmap
import re
import select
import socket
import struct
import threading
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping
from functools import cache
from pathlib import Path
from typing import IO, Any, Final, Self

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from twin.adapters._pymavlink import MAVLinkMessage, mavlink
from twin.adapters._resource import Resource
from twin.adapters.mavlink_decode import InvalidMessage, MavlinkDecoder
from twin.adapters.mavlink_schema import message_class
from twin.adapters.mcap_mavlink import (
    MESSAGE_ENCODING,
    TRUTH_TOPIC,
    McapMavlinkWriter,
    mavlink_topic,
)
from twin.adapters.sim_output import truth_path
from twin.errors import ConfigError, DataError
from twin.messages import TruthState
from twin.sequencer import DEFAULT_RESET_THRESHOLD_NS, DEFAULT_STALE_GRACE_NS, Sequencer
from twin.source import Received, SourceStats, StreamKey
from twin.state import STATE_DIM, STATE_NAMES

TRUTH_KEY: Final = StreamKey(0, 0, "TRUTH")
UNKNOWN_SCHEMA_NAME: Final = "mavlink.UNKNOWN"

VALID_FORMS: Final = (
    "a .tlog or .mcap file, or a MAVLink link: udp:PORT (= udpin:0.0.0.0:PORT), "
    "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT"
)


@dataclasses.dataclass(frozen=True, slots=True)
class SourceOptions:
    """Options every source accepts (``open_source(spec, **options)``).

    ``reset_threshold_ns`` / ``stale_grace_ns``: the ``Sequencer``'s settings.
    ``keep_dropped``: also yield what the sequencer drops (duplicates, out of order, stale), with
    ``record=None`` and the raw message, for lossless copying. ``truth``: merge the simulator's
    ``<stem>.truth.npz`` beside a tlog. ``idle_timeout_s``: a live link ends after this long
    without data (None: never). ``poll_s``: how often a live link checks ``stop()``.
    ``heartbeat_s``: ``udpout:`` announces itself with a ground-station HEARTBEAT this often
    (0: never), so that the far end learns where to send. ``connect_timeout_s``: ``tcp:``.
    """

    reset_threshold_ns: int = DEFAULT_RESET_THRESHOLD_NS
    stale_grace_ns: int = DEFAULT_STALE_GRACE_NS
    keep_dropped: bool = False
    truth: bool = True
    idle_timeout_s: float | None = None
    poll_s: float = 0.2
    heartbeat_s: float = 1.0
    connect_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("poll_s", "connect_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number of seconds, got {value!r}")
        if self.idle_timeout_s is not None and not self.idle_timeout_s > 0:
            raise ConfigError(f"idle_timeout_s must be > 0 or None, got {self.idle_timeout_s!r}")
        if not self.heartbeat_s >= 0:
            raise ConfigError(f"heartbeat_s must be >= 0 (0: none), got {self.heartbeat_s!r}")

    @classmethod
    def from_kwargs(cls, options: Mapping[str, Any]) -> SourceOptions:
        """The options from keyword arguments; an unknown name is a ConfigError listing all."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise ConfigError(
                f"unknown source option(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}"
            )
        return cls(**options)


# == MAVLink frames ==========================================================================

_STX_V1: Final = mavlink.PROTOCOL_MARKER_V1
_STX_V2: Final = mavlink.PROTOCOL_MARKER_V2
_STX: Final = re.compile(rb"[\xfd\xfe]")
_V2_HEADER: Final = struct.Struct("<BBBBBBBHB")
_V1_HEADER: Final = struct.Struct("<BBBBBB")

_OK, _INCOMPLETE, _BAD_CRC, _BAD = range(4)


class FrameDecoder:
    """Decodes one MAVLink 1 or 2 frame at a time with pymavlink (common dialect).

    ``at(buf, start, end)`` → ``(status, message, length)``: a known message passes its CRC; a
    message outside the dialect (its CRC cannot be checked) comes back as pymavlink's
    ``MAVLink_unknown`` with its header filled in, so ``get_srcSystem()`` / ``get_seq()`` work.
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)

    def at(self, buf: bytes | mmap.mmap, start: int, end: int) -> tuple[int, Any, int]:
        if end - start < 3:
            return _INCOMPLETE, None, 0
        stx, payload_len, flags = buf[start], buf[start + 1], buf[start + 2]
        if stx == _STX_V2:
            if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return _BAD, None, 0
            length = 12 + payload_len + (13 if flags & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif stx == _STX_V1:
            length = 8 + payload_len
        else:
            return _BAD, None, 0
        if end - start < length:
            return _INCOMPLETE, None, length
        frame = bytearray(buf[start : start + length])
        try:
            msg = self._mav.decode(frame)
        except mavlink.MAVError as exc:
            return (_BAD_CRC if "CRC" in exc.message else _BAD), None, length
        if isinstance(msg, mavlink.MAVLink_unknown):
            _fill_unknown_header(msg, frame)
        return _OK, msg, length


def _fill_unknown_header(msg: MAVLinkMessage, frame: bytearray) -> None:
    if frame[0] == _STX_V2:
        _, mlen, incompat, compat, seq, sysid, compid, lo, hi = _V2_HEADER.unpack_from(frame)
        msg_id = lo | hi << 16
    else:
        _, mlen, seq, sysid, compid, msg_id = _V1_HEADER.unpack_from(frame)
        incompat = compat = 0
    msg._header = mavlink.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)


class StreamFramer:
    """Splits a byte stream (TCP) or datagrams (UDP) into MAVLink messages, re-syncing on
    garbage: bytes that are not part of a frame are counted ``bad_bytes``; a frame that fails
    its CRC where a frame was due (right after a good one, or at a datagram's start) is counted
    ``bad_crc``. A frame of an unknown type (no CRC check possible) is accepted only when what
    follows it is another frame's start or the end of the data."""

    def __init__(self, stats: SourceStats) -> None:
        self.stats = stats
        self._frames = FrameDecoder()
        self._buf = bytearray()
        self._in_sync = True

    def feed(self, data: bytes, *, datagram: bool = False) -> list[MAVLinkMessage]:
        """The messages completed by ``data``. ``datagram``: ``data`` is a whole UDP datagram
        (frames never span datagrams: what is left at its end is counted bad)."""
        if datagram:
            self._buf = bytearray(data)
            self._in_sync = True
        else:
            self._buf += data
        out: list[MAVLinkMessage] = []
        buf, pos, end = self._buf, 0, len(self._buf)
        while pos < end:
            if buf[pos] not in (_STX_V1, _STX_V2):
                match = _STX.search(buf, pos)
                nxt = end if match is None else match.start()
                self.stats.bad_bytes += nxt - pos
                pos, self._in_sync = nxt, False
                continue
            status, msg, length = self._frames.at(buf, pos, end)
            if status == _INCOMPLETE and not datagram:
                break
            if status == _OK and isinstance(msg, mavlink.MAVLink_unknown):
                after = pos + length
                if after < end and buf[after] not in (_STX_V1, _STX_V2):
                    status = _BAD
            if status == _OK:
                out.append(msg)
                pos += length
                self._in_sync = True
                continue
            if status == _BAD_CRC and self._in_sync:
                self.stats.bad_crc += 1
            self.stats.bad_bytes += 1
            pos += 1
            self._in_sync = False
        if datagram:
            self.stats.bad_bytes += end - pos
            pos = end
        del self._buf[:pos]
        return out

    def finish(self) -> None:
        """End of stream: what is left over was not a frame."""
        self.stats.bad_bytes += len(self._buf)
        self._buf.clear()


# == the shared pipeline: count, decode, sequence ===========================================


class _Pipeline:
    """Turns (message, arrival) into ``Received`` items: by_type, decoding, sequencing."""

    def __init__(self, stats: SourceStats, options: SourceOptions) -> None:
        self.stats = stats
        self.decoder = MavlinkDecoder(stats)
        self.sequencer = Sequencer(stats, options.reset_threshold_ns, options.stale_grace_ns)
        self.keep_dropped = options.keep_dropped

    def mavlink(self, msg: MAVLinkMessage, arrival_ns: int) -> list[Received]:
        name = msg.get_type()
        self.stats.by_type[name] += 1
        key = StreamKey(msg.get_srcSystem(), msg.get_srcComponent(), name)
        record, own_time = self.decoder.decode(msg)
        t_ns = record.t_ns if record is not None and own_time else None
        return self._admit(key, t_ns, msg.get_seq(), record, arrival_ns, msg)

    def truth(self, record: TruthState, arrival_ns: int) -> list[Received]:
        return self._admit(TRUTH_KEY, record.t_ns, -1, record, arrival_ns, None)

    def _admit(
        self,
        key: StreamKey,
        t_ns: int | None,
        seq: int,
        record: Any,
        arrival_ns: int,
        raw: Any,
    ) -> list[Received]:
        verdict = self.sequencer.admit(key, t_ns, seq, record, arrival_ns)
        out: list[Received] = []
        if verdict.reset is not None:
            out.append(Received(arrival_ns, key, verdict.reset))
        if verdict.keep:
            out.append(Received(arrival_ns, key, record, raw=raw, seq=seq))
        elif self.keep_dropped:
            out.append(Received(arrival_ns, key, None, raw=raw, seq=seq))
        return out


class _SourceBase(Resource):
    """What every source shares: stats, problems, single-pass iteration, the pipeline."""

    #: True for live links (arrival is the wall clock; latency is meaningful).
    live: bool = False

    def __init__(self, describe: str, options: SourceOptions) -> None:
        self.describe = describe
        self.options = options
        self.stats = SourceStats()
        self.problems: list[str] = []
        self._pipeline = _Pipeline(self.stats, options)
        self._items: Iterator[Received] | None = None

    @property
    def size_hint(self) -> int | None:
        """About how many items the source will yield (for progress bars), or None."""
        return None

    def __iter__(self) -> Iterator[Received]:
        if self._items is None:
            self.open()
            self._items = self._generate()
        return self._items

    def _generate(self) -> Iterator[Received]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.describe}>"


# == files ===================================================================================


def _check_file(path: Path, what: str) -> None:
    """A readable, non-empty regular file, or one clear DataError."""
    if not path.exists():
        raise DataError(f"{path}: no such file; give {VALID_FORMS}")
    if path.is_dir():
        raise DataError(f"{path} is a directory; give {VALID_FORMS}")
    if not path.is_file():
        raise DataError(f"{path} is not a regular file; give {VALID_FORMS}")
    if path.stat().st_size == 0:
        raise DataError(f"{path} is empty: no {what} in it")


class _FileSource(_SourceBase):
    """A source reading one file; ``size_bytes`` and ``position`` give progress."""

    def __init__(self, path: str | Path, options: SourceOptions, kind: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path} ({kind})", options)
        self.size_bytes = 0
        self._file: IO[bytes] | None = None

    @property
    def position(self) -> int:
        """Bytes of the file read so far."""
        raise NotImplementedError

    def _open_file(self, what: str) -> IO[bytes]:
        _check_file(self.path, what)
        try:
            file = self.path.open("rb")
        except OSError as exc:
            raise DataError(f"cannot read {self.path}: {exc.strerror}") from exc
        self.size_bytes = self.path.stat().st_size
        return file

    def close(self) -> None:
        file, self._file = self._file, None
        if file is not None:
            file.close()


_TLOG_TIME: Final = struct.Struct(">Q")
#: what np.load raises on a damaged or foreign .npz
_NPZ_ERRORS: Final = (OSError, EOFError, KeyError, ValueError, binascii.Error, zipfile.BadZipFile)
_TLOG_MIN_RECORD: Final = 8 + 8  # timestamp + the smallest MAVLink 1 frame
#: Plausible tlog record times (Unix µs) while re-syncing: 2000-01-01 .. 2100-01-01.
_TLOG_TIME_RANGE_US: Final = (946_684_800 * 10**6, 4_102_444_800 * 10**6)
_PROBE_AHEAD: Final = 4  # candidate records a re-sync may look at past a garbage region


class TlogSource(_FileSource):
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
            while pos + 10 < end and buf[pos + 8] in (_STX_V1, _STX_V2):
                stx, payload_len, flags = buf[pos + 8], buf[pos + 9], buf[pos + 10]
                signed = stx == _STX_V2 and flags & mavlink.MAVLINK_IFLAG_SIGNED
                pos += 8 + (12 if stx == _STX_V2 else 8) + payload_len + (13 if signed else 0)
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
        k = 0
        for arrival_ns, msg in self._frames():
            while k < len(truth) and truth[k][0] <= arrival_ns:
                yield from self._pipeline.truth(truth[k][1], truth[k][0])
                k += 1
            yield from self._pipeline.mavlink(msg, arrival_ns)
        for arrival_ns, record in truth[k:]:
            yield from self._pipeline.truth(record, arrival_ns)

    # -- frames -------------------------------------------------------------------------------

    def _frames(self) -> Iterator[tuple[int, MAVLinkMessage]]:
        buf = self._map
        assert buf is not None
        end = len(buf)
        frames = FrameDecoder()
        found = 0
        while self._pos < end:
            pos = self._pos
            status, msg, length = (
                frames.at(buf, pos + 8, end) if end - pos > 8 else (_INCOMPLETE, None, 0)
            )
            if status == _OK:
                self._pos = pos + 8 + length
                found += 1
                yield _TLOG_TIME.unpack_from(buf, pos)[0] * 1_000, msg
                continue
            if status == _BAD_CRC:
                self.stats.bad_crc += 1
            nxt = self._resync(frames, buf, pos + 1, end)
            self.stats.bad_bytes += nxt - pos
            if nxt >= end and status == _INCOMPLETE:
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
        if status != _OK:
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):  # no CRC: the next record must fit too
            after = pos + 8 + length
            return after == end or (end - after > 8 and buf[after + 8] in (_STX_V1, _STX_V2))
        return True

    def _resync(self, frames: FrameDecoder, buf: mmap.mmap, start: int, end: int) -> int:
        """The start of the next good record at or after ``start`` (``end`` if none)."""
        search = start + 8
        while True:
            match = _STX.search(buf, search)
            if match is None:
                return end
            candidate = match.start() - 8
            if candidate >= start and self._plausible_record(frames, buf, candidate, end):
                return candidate
            search = match.start() + 1


MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_UNSET: Final = object()


class McapSource(_FileSource):
    """MAVLink-in-MCAP (DESIGN section 6), read sequentially so that a truncated or damaged
    file gives everything before the damage."""

    def __init__(self, path: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(path, options or SourceOptions(), "mcap")
        self._unknown_frames = FrameDecoder()
        self._message_count: Any = _UNSET

    @property
    def position(self) -> int:
        return self._file.tell() if self._file is not None else self.size_bytes

    def open(self) -> Self:
        if self._file is None:
            file = self._open_file("MCAP records")
            magic = file.read(8)
            file.seek(0)
            if magic != MCAP_MAGIC:
                file.close()
                raise DataError(f"{self.path} is not an MCAP file (its first bytes are {magic!r})")
            self._file = file
        return self

    @property
    def size_hint(self) -> int | None:
        """Messages in the file, from its summary (None when it has none, e.g. truncated)."""
        if self._file is None:
            return None
        if self._message_count is _UNSET:
            self._message_count = None
            where = self._file.tell()
            try:
                summary = make_reader(self._file).get_summary()
                if summary is not None and summary.statistics is not None:
                    self._message_count = summary.statistics.message_count
            except Exception:  # no usable summary: no hint
                self._message_count = None
            finally:
                self._file.seek(where)
        return self._message_count

    def _generate(self) -> Iterator[Received]:
        assert self._file is not None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Callable[[Message], list[Received]]] = {}
        messages = 0
        good_until = 0  # the file position after the last record read whole
        records = StreamReader(self._file, validate_crcs=True).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as exc:  # any damage the mcap reader trips on
                where = good_until
                self.stats.bad_bytes += max(0, self.size_bytes - where)
                reason = str(exc) or type(exc).__name__
                if messages == 0:
                    raise DataError(
                        f"{self.path}: damaged or truncated MCAP, no messages readable ({reason})"
                    ) from None
                self.problems.append(
                    f"{self.path}: damaged or truncated near byte {where} of {self.size_bytes} "
                    f"({reason}); read the {messages} messages before it"
                )
                break
            good_until = self.position
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = self._channel_reader(record, schemas.get(record.schema_id))
            elif isinstance(record, Message):
                messages += 1
                handler = channels.get(record.channel_id)
                if handler is not None:
                    yield from handler(record)

    # -- channels -----------------------------------------------------------------------------

    def _channel_reader(
        self, channel: Channel, schema: Schema | None
    ) -> Callable[[Message], list[Received]]:
        if channel.topic == TRUTH_TOPIC:
            return self._truth_message
        parts = channel.topic.split("/")
        if len(parts) == 5 and parts[:2] == ["", "mavlink"] and channel.message_encoding == "json":
            try:
                sysid, compid = int(parts[2]), int(parts[3])
            except ValueError:
                return _ignore
            name = parts[4]
            if schema is not None and schema.name == UNKNOWN_SCHEMA_NAME:
                return lambda m: self._unknown_message(m, name)
            return lambda m: self._mavlink_message(m, sysid, compid, name)
        return _ignore  # another tool's channel (e.g. a twin output's /twin/*): not input

    def _json(self, message: Message) -> dict[str, Any] | None:
        try:
            data = json.loads(message.data)
        except (ValueError, UnicodeDecodeError):
            data = None
        if not isinstance(data, dict):
            self.stats.invalid += 1
            return None
        return data

    def _mavlink_message(
        self, message: Message, sysid: int, compid: int, name: str
    ) -> list[Received]:
        fields = self._json(message)
        if fields is None:
            self.stats.by_type[name] += 1
            return []
        try:
            msg = message_from_json(name, fields, sysid, compid, message.sequence % 256)
        except InvalidMessage as exc:
            self.stats.by_type[name] += 1
            self.stats.invalid += 1
            if len(self.problems) < 20:
                self.problems.append(f"{self.path}: {name} at {message.log_time}: {exc}")
            return []
        return self._pipeline.mavlink(msg, message.log_time)

    def _unknown_message(self, message: Message, name: str) -> list[Received]:
        fields = self._json(message)
        frame = None
        if fields is not None:
            try:
                frame = base64.b64decode(fields["frame"], validate=True)
            except (KeyError, TypeError, ValueError):
                self.stats.invalid += 1
        if frame is None:
            self.stats.by_type[name] += 1
            return []
        status, msg, _ = self._unknown_frames.at(frame, 0, len(frame))
        if status != _OK:
            self.stats.by_type[name] += 1
            self.stats.invalid += 1
            return []
        return self._pipeline.mavlink(msg, message.log_time)

    def _truth_message(self, message: Message) -> list[Received]:
        fields = self._json(message)
        if fields is None:
            return []
        try:
            t_ns = fields["t_ns"]
            values = [fields[name] for name in STATE_NAMES]
            if not isinstance(t_ns, int) or isinstance(t_ns, bool):
                raise TypeError
            x = tuple(math.nan if v is None else float(v) for v in values)
        except (KeyError, TypeError, ValueError):
            self.stats.invalid += 1
            return []
        return self._pipeline.truth(TruthState(t_ns, x), message.log_time)


def _ignore(message: Message) -> list[Received]:
    return []


@cache
def _field_plan(cls: type[MAVLinkMessage]) -> tuple[tuple[str, str, int], ...]:
    """(name, C type, array length) per field, in the constructor's order."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return tuple(
        (name, ctype, lengths[name])
        for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True)
    )


def _json_scalar(value: Any, ctype: str, where: str) -> Any:
    if ctype in ("float", "double"):
        if value is None:
            return math.nan
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InvalidMessage(f"{where} must be a number or null, got {value!r}")
        # a float32 field: the exact float32 value, as a frame would give it
        return float(np.float32(value)) if ctype == "float" else float(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidMessage(f"{where} must be an integer, got {value!r}")
    return value


def message_from_json(
    name: str, fields: Mapping[str, Any], sysid: int, compid: int, seq: int
) -> MAVLinkMessage:
    """Rebuilds the pymavlink message ``name`` (common dialect) from its MCAP JSON fields
    (``mavlink_schema.message_to_json``'s form), with its header set; InvalidMessage when a field
    is missing or of the wrong type."""
    try:
        cls = message_class(name)
    except DataError as exc:
        raise InvalidMessage(str(exc)) from None
    args: list[Any] = []
    for field, ctype, length in _field_plan(cls):
        where = f"{name}.{field}"
        if field not in fields:
            raise InvalidMessage(f"{where} is missing")
        value = fields[field]
        if ctype == "char":
            if not isinstance(value, str):
                raise InvalidMessage(f"{where} must be a string, got {value!r}")
            args.append(value.encode("utf-8"))
        elif length:
            if not isinstance(value, list) or len(value) != length:
                raise InvalidMessage(f"{where} must be a list of {length} values")
            args.append([_json_scalar(v, ctype, where) for v in value])
        else:
            args.append(_json_scalar(value, ctype, where))
    msg = cls(*args)
    msg._header = mavlink.MAVLink_header(cls.id, 0, 0, 0, seq, sysid, compid)
    return msg


# == live links ===============================================================================


def _address(spec: str, text: str, default_host: str | None) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT`` where a default host exists) → (host, port)."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    if not host:
        if default_host is None:
            raise ConfigError(f"bad link {spec!r}: give HOST:PORT; valid forms: {VALID_FORMS}")
        host = default_host
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            f"bad link {spec!r}: port {port_text!r} is not a number; valid forms: {VALID_FORMS}"
        ) from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"bad link {spec!r}: port must be in 0..65535")
    return host, port


def _socket_error(spec: str, port: int, exc: OSError) -> DataError:
    if exc.errno == errno.EADDRINUSE:
        return DataError(
            f"{spec}: port {port} is in use by another program (a ground station, MAVProxy, "
            "another twin?); stop it or listen on another port"
        )
    if exc.errno == errno.EACCES:
        return DataError(f"{spec}: permission denied for port {port}; use a port above 1023")
    if exc.errno == errno.ECONNREFUSED:
        return DataError(f"{spec}: connection refused; is the vehicle or simulator running?")
    return DataError(f"{spec}: {exc.strerror or exc}")


class _LiveSource(_SourceBase):
    """A socket source: ``stop()`` (from any thread), ``idle_timeout_s`` or Ctrl-C end it."""

    live = True

    def __init__(self, spec: str, options: SourceOptions) -> None:
        super().__init__(spec, options)
        self.spec = spec
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._framer = StreamFramer(self.stats)

    def stop(self) -> None:
        """Ends the iteration at the next poll (within ``poll_s``); safe from other threads."""
        self._stop.set()

    @property
    def address(self) -> tuple[str, int]:
        """The local (host, port) the socket is bound to (useful with port 0)."""
        if self._sock is None:
            raise DataError(f"{self.spec} is not open")
        host, port = self._sock.getsockname()[:2]
        return host, port

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _wait_readable(self, sock: socket.socket, idle_since: float) -> bool | None:
        """True when ``sock`` has data; None when the iteration must end (stop, idle)."""
        while not self._stop.is_set():
            timeout = self.options.poll_s
            if self.options.idle_timeout_s is not None:
                left = idle_since + self.options.idle_timeout_s - time.monotonic()
                if left <= 0:
                    return None
                timeout = min(timeout, left)
            readable, _, _ = select.select([sock], [], [], timeout)
            if readable:
                return True
            self._tick()
        return None

    def _tick(self) -> None:
        """Called at every poll without data (udpout: the heartbeat)."""

    def _emit(self, data: bytes, *, datagram: bool) -> Iterator[Received]:
        arrival_ns = time.time_ns()
        for msg in self._framer.feed(data, datagram=datagram):
            yield from self._pipeline.mavlink(msg, arrival_ns)


class UdpSource(_LiveSource):
    """MAVLink over UDP. ``udpin``: listens on HOST:PORT (``0.0.0.0``: all interfaces).
    ``udpout``: sends a ground-station HEARTBEAT to HOST:PORT every ``heartbeat_s`` and reads
    what comes back."""

    MAX_DATAGRAM: Final = 65535
    RECV_BUFFER_BYTES: Final = 1 << 22

    def __init__(self, spec: str, host: str, port: int, listen: bool, options: SourceOptions):
        super().__init__(spec, options)
        self.host, self.port, self.listen = host, port, listen
        self._next_heartbeat = 0.0
        self._mav = mavlink.MAVLink(
            None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER
        )

    def open(self) -> Self:
        if self._sock is not None:
            return self
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:
            raise _socket_error(self.spec, self.port, exc) from exc
        try:
            sock.bind((self.host, self.port) if self.listen else ("", 0))
            sock.setblocking(False)
            # room for bursts (the kernel caps it at net.core.rmem_max)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.RECV_BUFFER_BYTES)
        except OSError as exc:
            sock.close()
            raise _socket_error(self.spec, self.port, exc) from exc
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        if not self.listen:
            self._tick()
        return self

    def _tick(self) -> None:
        if self.listen or self.options.heartbeat_s == 0 or self._sock is None:
            return
        now = time.monotonic()
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + self.options.heartbeat_s
        beat = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        try:
            self._sock.sendto(beat.pack(self._mav), (self.host, self.port))
        except OSError as exc:
            if len(self.problems) < 20:
                self.problems.append(f"{self.spec}: heartbeat not sent: {exc.strerror or exc}")
        self._mav.seq = (self._mav.seq + 1) % 256

    def _generate(self) -> Iterator[Received]:
        sock = self._sock
        assert sock is not None
        idle_since = time.monotonic()
        while self._wait_readable(sock, idle_since):
            while True:  # drain what is queued
                try:
                    data = sock.recv(self.MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:  # udpout: nobody at the far end (ICMP)
                    break
                idle_since = time.monotonic()
                yield from self._emit(data, datagram=True)
            self._tick()


class TcpSource(_LiveSource):
    """MAVLink over TCP. ``tcp:HOST:PORT`` connects (to SITL, MAVProxy, a router);
    ``tcpin:HOST:PORT`` listens and serves one connection at a time. The stream ends when the
    peer closes (``tcp:``), or on ``stop()`` / idle timeout."""

    def __init__(self, spec: str, host: str, port: int, listen: bool, options: SourceOptions):
        super().__init__(spec, options)
        self.host, self.port, self.listen = host, port, listen
        self._conn: socket.socket | None = None

    def open(self) -> Self:
        if self._sock is not None:
            return self
        try:
            if self.listen:
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                try:
                    sock.bind((self.host, self.port))
                    sock.listen(1)
                except BaseException:
                    sock.close()
                    raise
            else:
                sock = socket.create_connection(
                    (self.host, self.port), timeout=self.options.connect_timeout_s
                )
            sock.setblocking(False)
        except TimeoutError:
            raise DataError(
                f"{self.spec}: no answer within {self.options.connect_timeout_s:g} s"
            ) from None
        except OSError as exc:
            raise _socket_error(self.spec, self.port, exc) from exc
        self._sock = sock
        return self

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()
        super().close()

    def _generate(self) -> Iterator[Received]:
        assert self._sock is not None
        idle_since = time.monotonic()
        conn = None if self.listen else self._sock
        while True:
            sock = conn if conn is not None else self._sock
            if not self._wait_readable(sock, idle_since):
                break
            if conn is None:  # tcpin: a client is connecting
                conn, _ = self._sock.accept()
                conn.setblocking(False)
                self._conn = conn
                continue
            try:
                data = conn.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                self.problems.append(f"{self.spec}: connection lost: {exc.strerror or exc}")
                data = b""
            if not data:  # the peer closed
                self._framer.finish()
                if not self.listen:
                    break
                conn.close()
                conn = self._conn = None
                continue
            idle_since = time.monotonic()
            yield from self._emit(data, datagram=False)


# == dispatch =================================================================================

LinkFactory = Callable[[str, str, SourceOptions], _LiveSource]
FileFactory = Callable[[Path, SourceOptions], _FileSource]


def _udp(default_listen: bool, needs_host: bool) -> LinkFactory:
    def make(spec: str, rest: str, options: SourceOptions) -> _LiveSource:
        host, port = _address(spec, rest, None if needs_host else "0.0.0.0")
        return UdpSource(spec, host, port, default_listen, options)

    return make


def _tcp(listen: bool) -> LinkFactory:
    def make(spec: str, rest: str, options: SourceOptions) -> _LiveSource:
        host, port = _address(spec, rest, "0.0.0.0" if listen else None)
        return TcpSource(spec, host, port, listen, options)

    return make


#: link scheme → factory (``udp:`` and ``udpin:`` listen; ``udp:PORT`` = all interfaces).
LINK_SOURCES: dict[str, LinkFactory] = {
    "udp": _udp(True, False),
    "udpin": _udp(True, False),
    "udpout": _udp(False, True),
    "tcp": _tcp(False),
    "tcpin": _tcp(True),
}

#: file suffix → source class.
FILE_SOURCES: dict[str, FileFactory] = {
    ".tlog": TlogSource,
    ".mcap": McapSource,
}

_LINK: Final = re.compile(r"^([a-z]+):(.*)$")


def open_source(spec: str | Path, **options: Any) -> _SourceBase:
    """The source for ``spec`` (a .tlog / .mcap path, or a link such as ``udp:14550``), opened;
    options: see ``SourceOptions``. Bad specs, missing files and busy ports raise one clear
    ``ConfigError`` / ``DataError``."""
    opts = SourceOptions.from_kwargs(options)
    if isinstance(spec, str):
        match = _LINK.match(spec.strip())
        if match is not None and len(match.group(1)) > 1:  # not a Windows drive letter
            scheme, rest = match.groups()
            factory = LINK_SOURCES.get(scheme)
            if factory is None:
                raise ConfigError(f"unknown link type {scheme!r} in {spec!r}; give {VALID_FORMS}")
            return factory(spec.strip(), rest, opts).open()
    path = Path(spec)
    file_factory = FILE_SOURCES.get(path.suffix.lower())
    if file_factory is None:
        if path.is_dir():
            raise DataError(f"{path} is a directory; give {VALID_FORMS}")
        raise ConfigError(f"cannot tell what {str(path)!r} is; give {VALID_FORMS}")
    return file_factory(path, opts).open()


# == lossless MCAP copies ====================================================================


def unknown_schema() -> dict[str, Any]:
    """JSON schema of a frame outside the common dialect, kept whole (``mavlink.UNKNOWN``)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": UNKNOWN_SCHEMA_NAME,
        "description": "a MAVLink frame of a message outside the common dialect, kept whole",
        "type": "object",
        "properties": {
            "msgid": {"type": "integer", "minimum": 0, "maximum": 2**24 - 1},
            "frame": {"type": "string", "contentEncoding": "base64"},
        },
        "required": ["msgid", "frame"],
        "additionalProperties": False,
    }


class LosslessMcapWriter(McapMavlinkWriter):
    """``McapMavlinkWriter`` that also keeps frames outside the common dialect: topic
    ``/mavlink/<sys>/<comp>/UNKNOWN_<id>``, schema ``mavlink.UNKNOWN``, the whole frame in
    base64, which ``McapSource`` parses back into the same message."""

    def write(self, msg: MAVLinkMessage, log_time_ns: int) -> None:
        if not isinstance(msg, mavlink.MAVLink_unknown):
            super().write(msg, log_time_ns)
            return
        writer = self._open_writer
        name = msg.get_type()
        key = (msg.get_srcSystem(), msg.get_srcComponent(), name)
        topic = mavlink_topic(*key)
        if key not in self._channels:
            self._channels[key] = writer.register_channel(
                topic=topic,
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema_id(UNKNOWN_SCHEMA_NAME, unknown_schema()),
            )
        frame = bytes(msg.get_msgbuf())
        data = {"msgid": msg._header.msgId, "frame": base64.b64encode(frame).decode("ascii")}
        writer.add_message(
            channel_id=self._channels[key],
            log_time=log_time_ns,
            data=json.dumps(data, separators=(",", ":")).encode(),
            publish_time=log_time_ns,
            sequence=msg.get_seq(),
        )
        self.counts[topic] += 1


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
    spec: str | Path | _SourceBase,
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
    opened = spec if isinstance(spec, _SourceBase) else open_source(spec, keep_dropped=True)
    with opened as source:
        if not source.options.keep_dropped:
            raise ConfigError("convert_to_mcap needs a source opened with keep_dropped=True")
        out = LosslessMcapWriter(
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
                    if progress is not None and isinstance(source, _FileSource):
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
            if progress is not None and isinstance(source, _FileSource):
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
    "FILE_SOURCES",
    "LINK_SOURCES",
    "TRUTH_KEY",
    "VALID_FORMS",
    "ConversionSummary",
    "FrameDecoder",
    "LosslessMcapWriter",
    "McapSource",
    "SourceOptions",
    "StreamFramer",
    "TcpSource",
    "TlogSource",
    "UdpSource",
    "convert_to_mcap",
    "message_from_json",
    "open_source",
    "unknown_schema",
]
