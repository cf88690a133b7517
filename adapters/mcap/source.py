"""MAVLink-in-MCAP files (docs/architecture.md §5) as a source, read back into pymavlink messages.

MAVLink comes as JSON channels ``/mavlink/<sys>/<comp>/<MSG>``, rebuilt into pymavlink messages
(``message_from_json``) so that the same decoders apply; ``/truth/state`` as ``TruthState``
(key name ``TRUTH``); frames outside the common dialect as ``mavlink.UNKNOWN`` channels (the raw
frame, base64) as ``McapMavlinkWriter`` writes them. Invalid JSON is counted ``invalid`` and
skipped; a truncated or damaged file yields what is readable and says so in ``problems``.
Channels of other tools (e.g. a twin output's ``/twin/*``) are not input and are ignored.
"""

from __future__ import annotations

import base64
import json
import math
import struct
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import cache, partial
from operator import itemgetter
from pathlib import Path
from typing import Any, Final, Self

import numpy as np
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, McapRecord, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.adapters.mavlink.decode import InvalidMessage
from twin.adapters.mavlink.framing import FRAME_OK, FrameDecoder
from twin.adapters.mavlink.schema import message_class
from twin.adapters.mcap.damage import damage_reason, is_damage
from twin.adapters.mcap.mavlink_channels import SOURCE_JSON_ATTR, TRUTH_TOPIC, UNKNOWN_SCHEMA_NAME
from twin.adapters.source_base import FileSource, SourceOptions
from twin.errors import DataError
from twin.messages import TruthState
from twin.state import STATE_NAMES
from twin.stream.source import Received

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_UNSET: Final = object()
#: In the problem said when damage stopped the reading before the file's end (``twin replay``
#: exits 1 on it).
STOPPED_EARLY: Final = "damaged or truncated near byte"
#: ``json.loads``'s own decoder (``json.loads(b)`` with no options is ``_JSON.decode`` of ``b``
#: decoded as ``json.detect_encoding`` says)
_JSON: Final = json.JSONDecoder()
_TRUTH_FIELDS: Final = itemgetter("t_ns", *STATE_NAMES)
_RECORD_START: Final = struct.Struct("<BQ")  # opcode, length
_MESSAGE_START: Final = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class McapSource(FileSource):
    """MAVLink-in-MCAP (docs/architecture.md §5), read sequentially so that a truncated or damaged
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
            except Exception as exc:  # no usable summary: no hint (a bug still propagates)
                if not (is_damage(exc) or isinstance(exc, OSError)):  # (OSError: a seek)
                    raise
                self._message_count = None
            finally:
                self._file.seek(where)
        return self._message_count

    def _generate(self) -> Iterator[Received]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Callable[[Message], list[Received]]] = {}
        for record in self._records():
            if isinstance(record, Message):  # the most of them, by far
                handler = channels.get(record.channel_id)
                if handler is not None:
                    yield from handler(record)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = self._channel_reader(record, schemas.get(record.schema_id))

    def _records(self) -> Iterator[McapRecord]:
        """The file's records in order, those of a chunk in its place, as the mcap
        ``StreamReader`` gives them. Damage ends them, said in ``problems`` (a ``DataError``
        when no message came before it)."""
        assert self._file is not None
        messages = 0
        good_until = 0  # the file position after the last record read whole
        records = _IndexSkippingReader(self._file, validate_crcs=True, emit_chunks=True).records
        while True:
            try:
                record = next(records)
                # its records, or what the reader would have raised breaking it up
                chunk = chunk_records(record) if isinstance(record, Chunk) else None
            except StopIteration:
                break
            except Exception as exc:
                if not is_damage(exc):  # a bug, not damage: raised as it is
                    raise
                where = good_until
                self.stats.bad_bytes += max(0, self.size_bytes - where)
                reason = damage_reason(exc)
                if messages == 0:
                    raise DataError(
                        f"{self.path}: damaged or truncated MCAP, no messages readable ({reason})"
                    ) from None
                self.problems.append(
                    f"{self.path}: {STOPPED_EARLY} {where} of {self.size_bytes} "
                    f"({reason}); read the {messages} messages before it"
                )
                break
            good_until = self.position
            for one in (record,) if chunk is None else chunk:
                if isinstance(one, Message):
                    messages += 1
                yield one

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
            return partial(self._mavlink_message, sysid, compid, name)
        return _ignore  # another tool's channel (e.g. a twin output's /twin/*): not input

    def _json(self, message: Message) -> dict[str, Any] | None:
        raw = message.data
        try:
            if raw[:1] == b"{" and raw[1:2] != b"\x00":  # what json.detect_encoding calls UTF-8
                text = raw.decode("utf-8", "surrogatepass")
                data, end = _JSON.raw_decode(text)
                if end != len(text):  # trailing whitespace, or extra data
                    data = _JSON.decode(text)
            else:
                data = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            data = None
        if not isinstance(data, dict):
            self.stats.invalid += 1
            return None
        return data

    def _mavlink_message(
        self, sysid: int, compid: int, name: str, message: Message
    ) -> list[Received]:
        fields = self._json(message)
        if fields is None:
            self.stats.by_type[name] += 1
            return []
        try:
            msg = message_from_json(name, fields, sysid, compid, message.sequence % 256)
            setattr(msg, SOURCE_JSON_ATTR, message.data)  # passthrough copies these bytes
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
        if status != FRAME_OK:
            self.stats.by_type[name] += 1
            self.stats.invalid += 1
            return []
        return self._pipeline.mavlink(msg, message.log_time)

    def _truth_message(self, message: Message) -> list[Received]:
        fields = self._json(message)
        if fields is None:
            return []
        try:
            t_ns, *values = _TRUTH_FIELDS(fields)
            if not isinstance(t_ns, int) or isinstance(t_ns, bool):
                raise TypeError
            if None in values:
                x = tuple(math.nan if v is None else float(v) for v in values)
            else:
                x = tuple(map(float, values))
        except (KeyError, TypeError, ValueError):
            self.stats.invalid += 1
            return []
        return self._pipeline.truth(TruthState(t_ns, x), message.log_time)


class _IndexSkippingReader(StreamReader):
    """mcap's ``StreamReader`` that reads past message index records without parsing them:
    a reader in file order never uses them, and parsing costs two calls per message of the
    chunk before (about a tenth of the reading). Their bytes are still read, so the data
    section's CRC is checked as before."""

    def _read_record(self, opcode: int, length: int) -> McapRecord | None:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


def _ignore(message: Message) -> list[Received]:
    return []


def chunk_records(chunk: Chunk) -> list[McapRecord]:
    """``breakup_chunk(chunk, validate_crc=True)`` of the mcap library: the same records, or
    the same exception. Its messages are cut here, in one ``struct`` call each, rather than
    field by field; a chunk holding anything else, or anything unusual, is the library's."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)  # decompressed, CRC checked
    data = stream.read(size)  # all of it (b"" for none)
    records: list[McapRecord] = []
    pos = 0
    while pos < size:
        if size - pos < _RECORD_START.size:
            return breakup_chunk(chunk, validate_crc=True)
        opcode, length = _RECORD_START.unpack_from(data, pos)
        start, pos = pos + _RECORD_START.size, pos + _RECORD_START.size + length
        if opcode != Opcode.MESSAGE or length < _MESSAGE_START.size or pos > size:
            return breakup_chunk(chunk, validate_crc=True)
        channel_id, sequence, log_time, publish_time = _MESSAGE_START.unpack_from(data, start)
        records.append(
            Message(
                channel_id=channel_id,
                log_time=log_time,
                data=data[start + _MESSAGE_START.size : pos],
                publish_time=publish_time,
                sequence=sequence,
            )
        )
    return records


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


def _json_field(value: Any, ctype: str, length: int, where: str) -> Any:
    """One field's constructor argument from its JSON value; InvalidMessage when unusable."""
    if ctype == "char":
        if not isinstance(value, str):
            raise InvalidMessage(f"{where} must be a string, got {value!r}")
        return value.encode("utf-8")
    if length:
        if not isinstance(value, list) or len(value) != length:
            raise InvalidMessage(f"{where} must be a list of {length} values")
        return [_json_scalar(v, ctype, where) for v in value]
    return _json_scalar(value, ctype, where)


def _picker(positions: Sequence[Any]) -> Callable[[Any], tuple[Any, ...]]:
    """``values`` → the tuple of ``values[i]`` for ``positions`` (any count, zero included;
    ``itemgetter`` alone gives a bare value for one position)."""
    if len(positions) > 1:
        return itemgetter(*positions)
    if positions:
        only = positions[0]
        return lambda values: (values[only],)
    return lambda values: ()


_FLOAT_ONLY: Final = frozenset({float})
_INT_ONLY: Final = frozenset({int})
_UNUSUAL: Final = object()  # _JsonPlan: "take the field-by-field path"


class _JsonPlan:
    """``message_from_json``'s shortcut for one message type: the values of each kind of scalar
    field taken from the JSON object in one go and checked by type in groups, float32 values
    rounded through one ``Struct``, arrays and strings one by one, then all put in the
    constructor's order. ``args`` gives None whenever anything is unusual (a missing field, a
    wrong type, an int or null where a float goes, a float32 overflow): the field-by-field path
    then gives the same arguments, or says what is wrong."""

    __slots__ = ("doubles", "float32", "ints", "order", "others", "pack32")

    def __init__(self, cls: type[MAVLinkMessage]) -> None:
        ints: list[str] = []
        float32: list[str] = []
        doubles: list[str] = []
        #: arrays and strings: (name, C type, array length, float32 Struct of that length)
        others: list[tuple[str, str, int, struct.Struct]] = []
        for name, ctype, length in _field_plan(cls):
            if ctype == "char" or length:
                others.append((name, ctype, length, struct.Struct(f"<{length}f")))
            elif ctype == "float":
                float32.append(name)
            elif ctype == "double":
                doubles.append(name)
            else:
                ints.append(name)
        self.ints = _picker(ints)  # KeyError when one is missing
        self.float32 = _picker(float32)
        self.doubles = _picker(doubles)
        self.others = tuple(others)
        self.pack32 = struct.Struct(f"<{len(float32)}f")
        grouped = [*ints, *float32, *doubles, *(name for name, _, _, _ in others)]
        self.order = _picker([grouped.index(name) for name in cls.fieldnames])

    def args(self, fields: Mapping[str, Any]) -> tuple[Any, ...] | None:
        """The constructor's arguments from ``fields``, or None (see the class doc)."""
        try:
            ints, floats, doubles = self.ints(fields), self.float32(fields), self.doubles(fields)
        except KeyError:
            return None
        if not (
            _INT_ONLY.issuperset(map(type, ints))
            and _FLOAT_ONLY.issuperset(map(type, floats))
            and _FLOAT_ONLY.issuperset(map(type, doubles))
        ):
            return None
        try:  # each one the float32 nearest to it, as np.float32 rounds
            rounded = self.pack32.unpack(self.pack32.pack(*floats))
        except OverflowError:
            return None
        grouped = ints + rounded + doubles
        if self.others:
            others = tuple(_other(fields.get(name), *how) for name, *how in self.others)
            if _UNUSUAL in others:
                return None
            grouped += others
        return self.order(grouped)


def _other(value: Any, ctype: str, length: int, pack32: struct.Struct) -> Any:
    """``_json_field`` of a string or an array field in the usual case, else ``_UNUSUAL``."""
    if ctype == "char":
        if type(value) is not str:
            return _UNUSUAL
        try:
            return value.encode("utf-8")
        except UnicodeEncodeError:  # a lone surrogate: the field-by-field path raises it
            return _UNUSUAL
    if type(value) is not list or len(value) != length:
        return _UNUSUAL
    if ctype == "float":
        if not _FLOAT_ONLY.issuperset(map(type, value)):
            return _UNUSUAL
        try:
            return list(pack32.unpack(pack32.pack(*value)))
        except OverflowError:
            return _UNUSUAL
    wanted = _FLOAT_ONLY if ctype == "double" else _INT_ONLY
    return list(value) if wanted.issuperset(map(type, value)) else _UNUSUAL


@cache
def _json_plan(name: str) -> tuple[type[MAVLinkMessage], _JsonPlan]:
    """The class of the message ``name`` and its plan; DataError outside the common dialect."""
    cls = message_class(name)
    return cls, _JsonPlan(cls)


def _args_by_field(cls: type[MAVLinkMessage], fields: Mapping[str, Any]) -> list[Any]:
    """The constructor's arguments from ``fields``, field by field; InvalidMessage for the first
    one missing or unusable."""
    args = []
    for field, ctype, length in _field_plan(cls):
        where = f"{cls.msgname}.{field}"
        if field not in fields:
            raise InvalidMessage(f"{where} is missing")
        args.append(_json_field(fields[field], ctype, length, where))
    return args


def message_from_json(
    name: str, fields: Mapping[str, Any], sysid: int, compid: int, seq: int
) -> MAVLinkMessage:
    """Rebuilds the pymavlink message ``name`` (common dialect) from its MCAP JSON fields
    (``mavlink_schema.message_to_json``'s form), with its header set; InvalidMessage when a field
    is missing or of the wrong type."""
    try:
        cls, plan = _json_plan(name)
    except DataError as exc:
        raise InvalidMessage(str(exc)) from None
    args = plan.args(fields)
    if args is None:  # field by field: the same arguments, or what is wrong with them
        args = _args_by_field(cls, fields)
    msg = cls(*args)
    msg._header = mavlink.MAVLink_header(cls.id, 0, 0, 0, seq, sysid, compid)
    return msg


__all__ = [
    "MCAP_MAGIC",
    "STOPPED_EARLY",
    "McapSource",
    "chunk_records",
    "message_from_json",
]
