"""MAVLink-in-MCAP files (DESIGN section 6) as a source, read back into pymavlink messages.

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
from collections.abc import Callable, Iterator, Mapping
from functools import cache
from pathlib import Path
from typing import Any, Final, Self

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from twin.adapters._pymavlink import MAVLinkMessage, mavlink
from twin.adapters.mavlink_decode import InvalidMessage
from twin.adapters.mavlink_framing import FRAME_OK, FrameDecoder
from twin.adapters.mavlink_schema import message_class
from twin.adapters.mcap_mavlink import SOURCE_JSON_ATTR, TRUTH_TOPIC, UNKNOWN_SCHEMA_NAME
from twin.adapters.source_base import FileSource, SourceOptions
from twin.errors import DataError
from twin.messages import TruthState
from twin.source import Received
from twin.state import STATE_NAMES

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_UNSET: Final = object()


class McapSource(FileSource):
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


__all__ = [
    "MCAP_MAGIC",
    "McapSource",
    "message_from_json",
]
