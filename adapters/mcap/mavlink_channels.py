"""MAVLink in MCAP: one JSON channel per (sysid, compid, message type), as docs/architecture.md §5
says.

Topic ``/mavlink/<sysid>/<compid>/<MSGNAME>``, message encoding ``json``, schema encoding
``jsonschema``, schema name and title ``mavlink.<MSGNAME>``. ``log_time`` is the receive time
(Unix ns), ``publish_time`` the autopilot time (ns) where the message carries one
(``time_boot_ms`` x 1e6, else ``time_usec`` x 1e3), else the receive time; ``sequence`` is the
MAVLink seq. A frame of a message outside the common dialect is kept whole: topic
``/mavlink/<sysid>/<compid>/UNKNOWN_<msgid>``, schema ``mavlink.UNKNOWN``, JSON
``{"msgid": ..., "frame": <the frame in base64>}``, which ``mcap_source`` parses back into the same
message. Simulated logs add ``/truth/state``. The file is chunked, compressed where the
installed packages allow, with CRCs, summary and indexes, and it is finished (valid MCAP) however
the writing ends. It is written by ``McapFile``: the records and bytes ``mcap``'s own
``Writer`` writes, with a cheaper path per message (see there).
"""

from __future__ import annotations

import base64
import importlib.util
import json
import math
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO, Self

import numpy as np
from mcap.writer import CompressionType

from twin import __version__
from twin.adapters._resource import Resource
from twin.adapters.jsonable import jsonable
from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.adapters.mavlink.packed import SOURCE_JSON_ATTR, PackedMessage
from twin.adapters.mavlink.schema import message_json, schema_for
from twin.adapters.mcap.file_writer import McapFile
from twin.adapters.onboard import OnboardMessage
from twin.errors import ConfigError, DataError
from twin.state import STATE_DIM, STATE_NAMES, STATE_UNITS

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
TRUTH_TOPIC = "/truth/state"
TRUTH_SCHEMA_NAME = "twin.TruthState"
UNKNOWN_SCHEMA_NAME = "mavlink.UNKNOWN"

#: compression name → (the package it needs, or None; mcap's compression type).
COMPRESSIONS: dict[str, tuple[str | None, CompressionType]] = {
    "zstd": ("zstandard", CompressionType.ZSTD),
    "lz4": ("lz4", CompressionType.LZ4),
    "none": (None, CompressionType.NONE),
}
#: order of preference for ``compression="auto"``.
_AUTO_ORDER = ("zstd", "lz4", "none")

#: fields that carry the autopilot time, tried in order: (field name, ns per unit).
PUBLISH_TIME_FIELDS: tuple[tuple[str, int], ...] = (
    ("time_boot_ms", 1_000_000),
    ("time_usec", 1_000),
)


def mavlink_topic(sysid: int, compid: int, msgname: str) -> str:
    """The MCAP topic of a MAVLink message type from one component."""
    return f"/mavlink/{sysid}/{compid}/{msgname}"


def publish_time_ns(msg: MAVLinkMessage, log_time_ns: int) -> int:
    """The autopilot time of ``msg`` in ns (from ``time_boot_ms`` or ``time_usec``), else
    ``log_time_ns``."""
    for field, ns_per_unit in PUBLISH_TIME_FIELDS:
        value = getattr(msg, field, None)
        if isinstance(value, int):
            return value * ns_per_unit
    return log_time_ns


def truth_schema() -> dict[str, Any]:
    """JSON schema of a ``/truth/state`` message: ``t_ns`` and the 12 named state components."""
    properties: dict[str, Any] = {
        "t_ns": {"type": "integer", "description": "autopilot boot clock, ns"}
    }
    for name, unit in zip(STATE_NAMES, STATE_UNITS, strict=True):
        properties[name] = {"type": ["number", "null"], "description": f"unit: {unit}"}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": TRUTH_SCHEMA_NAME,
        "description": "simulated true state: position/velocity local NED, ZYX Euler, FRD rates",
        "type": "object",
        "properties": properties,
        "required": ["t_ns", *STATE_NAMES],
        "additionalProperties": False,
    }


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


def resolve_compression(name: str) -> CompressionType:
    """``"zstd" | "lz4" | "none"`` or ``"auto"`` (the best one whose package is installed)."""
    if name == "auto":
        for candidate in _AUTO_ORDER:
            package, kind = COMPRESSIONS[candidate]
            if package is None or importlib.util.find_spec(package) is not None:
                return kind
    try:
        package, kind = COMPRESSIONS[name]
    except KeyError:
        choices = ", ".join(["auto", *COMPRESSIONS])
        raise ConfigError(f"unknown MCAP compression {name!r}; choose one of: {choices}") from None
    if package is not None and importlib.util.find_spec(package) is None:
        raise ConfigError(f"MCAP compression {name!r} needs `pip install {package}`")
    return kind


#: compact JSON, NaN refused: a NaN that slipped through is a bug, not something to write as
#: "NaN". One encoder for every call (``json.dumps`` with arguments builds one per call).
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return _ENCODER.encode(obj).encode()


def strict_json(data: bytes) -> bytes:
    """JSON bytes as a strict JSON reader takes them: an input log's ``NaN`` / ``Infinity``
    tokens (Python's json writes them; browsers and ``JSON.parse`` refuse them) become null;
    anything else passes unchanged, without parsing."""
    if b"NaN" not in data and b"Infinity" not in data:
        return data
    return _dumps(jsonable(json.loads(data)))


def _json_type(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": ["number", "null"]}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list | tuple):
        items = _json_type(value[0]) if value else {}
        return {"type": "array", "items": items}
    return {}


def onboard_schema(name: str, fields: Mapping[str, Any]) -> dict[str, Any]:
    """The jsonschema of an onboard log's message type ``name`` (``dataflash.ATT``) from one
    message's fields: every field required, with the JSON type of its value."""
    return {
        "title": name,
        "type": "object",
        "properties": {k: _json_type(v) for k, v in fields.items()},
        "required": list(fields),
    }


def _metadata_strings(data: Mapping[str, Any]) -> dict[str, str]:
    """Metadata values as strings: strings as they are, anything else as strict JSON (a NaN
    or infinity as null)."""
    return {
        str(k): v if isinstance(v, str) else json.dumps(jsonable(v), allow_nan=False)
        for k, v in data.items()
    }


class McapMavlinkWriter(Resource):
    """Writes MAVLink messages (and simulated truth) to an MCAP file; a context manager.

    ``metadata`` (values that are not strings are written as JSON) goes into a metadata record
    named ``metadata_name`` at the start. Leaving the ``with`` block, normally or by any
    exception (KeyboardInterrupt included), finishes the file: summary, indexes, CRCs.
    ``tee(file)``, when given, wraps the record layer once the file is open (a live server's
    ``LiveServer.tee``: every record also published). ``sync_interval_s`` (a live recording):
    the file is synced as it is written (``McapFile``'s ``sync_interval_ns``), its header at
    once, so that a killed run leaves what ``twin recover`` rebuilds.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        *,
        metadata_name: str = "twin",
        compression: str = "auto",
        chunk_size: int = 1 << 20,
        tee: Callable[[McapFile], Any] | None = None,
        sync_interval_s: float | None = None,
    ) -> None:
        self.path = Path(path)
        self.metadata = dict(metadata or {})
        self.metadata_name = metadata_name
        self.sync_interval_s = sync_interval_s
        self.tee = tee  # wraps the record layer, e.g. ``LiveServer.tee``: records also go there
        self.compression = resolve_compression(compression)
        self.chunk_size = chunk_size
        self.counts: Counter[str] = Counter()  # messages written, by topic
        self._file: BinaryIO | None = None
        self._writer: McapFile | None = None
        self._schemas: dict[str, int] = {}  # schema name → id
        # (sysid, compid, name) → (channel id, topic, outside the dialect)
        self._channels: dict[tuple[int, int, str], tuple[int, str, bool]] = {}
        self._truth_channel: int | None = None
        self._json_channels: dict[str, int] = {}  # topic → id, for write_json (and protobuf)
        self._proto_schemas: dict[str, int] = {}  # protobuf schema name → id

    # -- life cycle ---------------------------------------------------------------------------

    def open(self) -> Self:
        """Creates the file and writes the header; ``with McapMavlinkWriter(...)`` calls this."""
        if self._writer is not None:
            return self
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise DataError(f"cannot create MCAP file {self.path}: {exc.strerror}") from exc
        interval = self.sync_interval_s
        self._writer = McapFile(
            self._file,
            self.chunk_size,
            self.compression,
            sync_interval_ns=None if interval is None else round(interval * 1e9),
        )
        if self.tee is not None:
            self._writer = self.tee(self._writer)
        self._writer.start(profile="", library=f"twin {__version__}")
        if self.metadata:
            self.add_metadata(self.metadata_name, self.metadata)
        if interval is not None:
            self._writer.sync()  # the header on disk before the first message
        return self

    def close(self) -> None:
        """Finishes the MCAP (summary, indexes, CRCs) and closes the file; safe to call twice."""
        writer, self._writer = self._writer, None
        file, self._file = self._file, None
        try:
            if writer is not None:
                writer.finish()
        finally:
            if file is not None:
                file.close()

    # -- records ------------------------------------------------------------------------------

    @property
    def _open_writer(self) -> McapFile:
        if self._writer is None:
            raise DataError(
                f"MCAP file {self.path} is not open; use `with McapMavlinkWriter(path) as out:`"
            )
        return self._writer

    def _schema_id(self, name: str, schema: Mapping[str, Any]) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._open_writer.register_schema(
                name=name, encoding=SCHEMA_ENCODING, data=_dumps(schema)
            )
        return self._schemas[name]

    def _mavlink_channel(
        self, sysid: int, compid: int, msgname: str, unknown: bool = False
    ) -> tuple[int, str, bool]:
        key = (sysid, compid, msgname)
        if key not in self._channels:
            schema = unknown_schema() if unknown else schema_for(msgname)
            topic = mavlink_topic(sysid, compid, msgname)
            channel = self._open_writer.register_channel(
                topic=topic,
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema_id(schema["title"], schema),
            )
            self._channels[key] = (channel, topic, unknown)
        return self._channels[key]

    def write(self, msg: MAVLinkMessage | OnboardMessage, log_time_ns: int) -> None:
        """Writes one MAVLink message (packed or decoded, so its header is set) received at
        ``log_time_ns`` (Unix ns). A message outside the common dialect (pymavlink's
        ``MAVLink_unknown``) is written whole, as ``mavlink.UNKNOWN`` (see the module's doc).
        An onboard log's message (``OnboardMessage``) goes on its own topic (``write_onboard``).
        """
        writer = self._open_writer
        if type(msg) is PackedMessage:
            msg = msg.message()
        if type(msg) is OnboardMessage:
            self.write_onboard(msg, log_time_ns)
            return
        header = msg._header
        msgname = msg._type  # get_type()
        key = (header.srcSystem, header.srcComponent, msgname)
        known = self._channels.get(key)
        if known is None:
            known = self._mavlink_channel(*key, isinstance(msg, mavlink.MAVLink_unknown))
        channel, topic, unknown = known
        if unknown:
            frame = base64.b64encode(bytes(msg.get_msgbuf())).decode("ascii")
            data = _dumps({"msgid": header.msgId, "frame": frame})
            publish_time = log_time_ns  # no fields: no autopilot time
        else:
            source = getattr(msg, SOURCE_JSON_ATTR, None)
            data = strict_json(source) if source else message_json(msg)
            publish_time = publish_time_ns(msg, log_time_ns)
        writer.add_message(channel, log_time_ns, data, publish_time, header.seq)
        self.counts[topic] += 1

    def write_onboard(self, msg: OnboardMessage, log_time_ns: int) -> None:
        """Writes one message of an onboard log on its topic (``/dataflash/<TYPE>``,
        ``/ulog/<topic>``) as JSON, non-finite numbers as null; the channel's jsonschema is
        made from the first message's fields. ``publish_time`` is the message's boot time."""
        writer = self._open_writer
        channel = self._json_channels.get(msg.topic)
        if channel is None:
            schema = onboard_schema(msg.schema_name, msg.fields)
            channel = self._json_channels[msg.topic] = writer.register_channel(
                topic=msg.topic,
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema_id(msg.schema_name, schema),
            )
        try:
            data = _dumps(msg.fields)
        except ValueError:  # a NaN or infinity: JSON has none, write null
            data = _dumps(jsonable(msg.fields))
        publish = msg.t_ns if msg.t_ns >= 0 else log_time_ns
        writer.add_message(channel, log_time_ns, data, publish, 0)
        self.counts[msg.topic] += 1

    def write_encoded(
        self,
        sysid: int,
        compid: int,
        msgname: str,
        seq: int,
        data: bytes,
        log_time_ns: int,
        publish_time: int,
    ) -> None:
        """``write`` for a message of the dialect already in its JSON (``data``, as read from
        MAVLink in MCAP) with its autopilot time ``publish_time`` (ns)."""
        writer = self._open_writer
        key = (sysid, compid, msgname)
        known = self._channels.get(key)
        if known is None:
            known = self._mavlink_channel(*key)
        channel, topic, _ = known
        writer.add_message(channel, log_time_ns, strict_json(data), publish_time, seq)
        self.counts[topic] += 1

    def write_truth(self, t_ns: int, x: np.ndarray, log_time_ns: int) -> None:
        """Writes the true state ``x`` (12,) at boot time ``t_ns`` on ``/truth/state``."""
        writer = self._open_writer
        t_ns = int(t_ns)
        data = None
        if type(x) is tuple and len(x) == STATE_DIM:  # a TruthState's own floats: no array
            try:
                if math.isfinite(sum(x)):  # one format: the bytes json writes for the dict
                    data = (_TRUTH_TEMPLATE % (t_ns, *map(float.__repr__, x))).encode()
            except TypeError:  # not all floats: the general path converts them
                data = None
        if data is None:
            values = np.asarray(x, dtype=float)
            if values.shape != (STATE_DIM,):
                raise DataError(f"truth state must have shape ({STATE_DIM},), got {values.shape}")
            record: dict[str, Any] = {"t_ns": t_ns}
            for name, value in zip(STATE_NAMES, values.tolist(), strict=True):
                record[name] = value if math.isfinite(value) else None
            data = _dumps(record)
        channel = self._truth_channel
        if channel is None:
            channel = self._truth_channel = writer.register_channel(
                topic=TRUTH_TOPIC,
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema_id(TRUTH_SCHEMA_NAME, truth_schema()),
            )
        counts = self.counts
        count = counts[TRUTH_TOPIC]
        writer.add_message(channel, log_time_ns, data, t_ns, count & 0xFFFF_FFFF)
        counts[TRUTH_TOPIC] = count + 1

    def json_channel(self, topic: str, schema: Mapping[str, Any]) -> int:
        """The channel id of ``topic``, registered on first use with ``schema`` (whose
        ``title`` names it)."""
        channel = self._json_channels.get(topic)
        if channel is None:
            channel = self._open_writer.register_channel(
                topic=topic,
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema_id(schema["title"], schema),
            )
            self._json_channels[topic] = channel
        return channel

    def write_json(
        self,
        topic: str,
        schema: Mapping[str, Any],
        obj: Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Writes ``obj`` as JSON on ``topic`` (registered on first use with ``schema``, whose
        ``title`` names it). NaN is not valid JSON: callers write None instead."""
        self.write_json_bytes(topic, schema, _dumps(obj), log_time_ns, publish_time_ns)

    def write_json_bytes(
        self,
        topic: str,
        schema: Mapping[str, Any],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """``write_json`` for a message already encoded: ``data`` must be the compact JSON of
        an object ``schema`` describes (the caller's promise; it is not parsed here)."""
        writer = self._writer
        channel = self._json_channels.get(topic)
        if channel is None or writer is None:
            writer = self._open_writer  # which says how, when the file is not open
            channel = self.json_channel(topic, schema)
        counts = self.counts
        count = counts[topic]
        writer.add_message(
            channel,
            log_time_ns,
            data,
            log_time_ns if publish_time_ns is None else publish_time_ns,
            count & 0xFFFF_FFFF,  # the uint32 sequence: the count modulo 2**32
        )
        counts[topic] = count + 1

    def write_protobuf(
        self,
        topic: str,
        schema_name: str,
        schema_data: bytes,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> None:
        """Writes ``data``, one protobuf message of type ``schema_name``, on ``topic``
        (registered on first use: message encoding ``protobuf``, a schema of encoding
        ``protobuf`` whose data is ``schema_data``, the type's serialised FileDescriptorSet)."""
        channel = self._json_channels.get(topic)
        if channel is None:
            schema_id = self._proto_schemas.get(schema_name)
            if schema_id is None:
                schema_id = self._proto_schemas[schema_name] = self._open_writer.register_schema(
                    name=schema_name, encoding="protobuf", data=schema_data
                )
            channel = self._json_channels[topic] = self._open_writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_id
            )
        count = self.counts[topic]
        self._open_writer.add_message(
            channel,
            log_time_ns,
            data,
            log_time_ns if publish_time_ns is None else publish_time_ns,
            count & 0xFFFF_FFFF,
        )
        self.counts[topic] = count + 1

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Adds a metadata record; values that are not strings are written as JSON text."""
        self._open_writer.add_metadata(name=name, data=_metadata_strings(data))


#: ``/truth/state`` JSON with every value finite: what ``_dumps`` writes for its dict.
_TRUTH_TEMPLATE = '{"t_ns":%d,' + ",".join(f'"{n}":%s' for n in STATE_NAMES) + "}"
