"""JSON schemas for MAVLink messages, generated from pymavlink's field names, types and lengths.

One schema per message type (title ``mavlink.<MSGNAME>``), and ``message_to_json`` that writes a
pymavlink message as the JSON object that schema describes: pymavlink's field names, NaN and
infinities as ``null`` (JSON has no NaN), char arrays as strings, and ``float`` (float32) fields
as the shortest decimal that reads back as the same float32 (``0.1``, not
``0.10000000149011612``), so nothing is lost and nothing spurious is added.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

from twin.adapters._pymavlink import MAVLinkMessage, mavlink
from twin.errors import DataError

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: MAVLink C integer type → (minimum, maximum).
INTEGER_RANGES: dict[str, tuple[int, int]] = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}
FLOAT_TYPES = frozenset({"float", "double"})


def _scalar_schema(ctype: str, where: str) -> dict[str, Any]:
    if ctype in FLOAT_TYPES:
        return {"type": ["number", "null"]}  # NaN (MAVLink's "unknown") is written as null
    if ctype in INTEGER_RANGES:
        lo, hi = INTEGER_RANGES[ctype]
        return {"type": "integer", "minimum": lo, "maximum": hi}
    raise DataError(f"{where}: MAVLink type {ctype!r} has no JSON schema mapping")


def _field_schema(ctype: str, array_length: int, units: str, where: str) -> dict[str, Any]:
    if ctype == "char":
        schema: dict[str, Any] = {"type": "string"}
        if array_length:
            schema["maxLength"] = array_length
    elif array_length:
        schema = {
            "type": "array",
            "items": _scalar_schema(ctype, where),
            "maxItems": array_length,
        }
    else:
        schema = _scalar_schema(ctype, where)
    if units:
        schema["description"] = f"unit: {units}"
    return schema


@cache
def _classes_by_name() -> dict[str, type[MAVLinkMessage]]:
    return {cls.msgname: cls for cls in mavlink.mavlink_map.values()}


def message_class(msgname: str) -> type[MAVLinkMessage]:
    """The pymavlink (common dialect) class of the message called ``msgname``."""
    try:
        return _classes_by_name()[msgname]
    except KeyError:
        raise DataError(f"{msgname!r} is not a message of the MAVLink common dialect") from None


@cache
def _schema_for_class(cls: type[MAVLinkMessage]) -> dict[str, Any]:
    # pymavlink lists fieldtypes in declaration order and array_lengths in wire order.
    array_lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    properties = {
        name: _field_schema(
            ctype,
            array_lengths[name],
            cls.fieldunits_by_name.get(name, ""),
            f"{cls.msgname}.{name}",
        )
        for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True)
    }
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": f"mavlink.{cls.msgname}",
        "description": f"MAVLink common message {cls.msgname} (id {cls.id}), pymavlink's fields",
        "type": "object",
        "properties": properties,
        "required": list(cls.fieldnames),
        "additionalProperties": False,
    }


def schema_for(msg: MAVLinkMessage | type[MAVLinkMessage] | str) -> dict[str, Any]:
    """The JSON schema (a dict; do not mutate) of a message, its class, or its name."""
    if isinstance(msg, str):
        cls = message_class(msg)
    elif isinstance(msg, type):
        cls = msg
    else:
        cls = message_class(msg.get_type())
    return _schema_for_class(cls)


def _float32(value: float) -> float | None:
    if not math.isfinite(value):
        return None
    return float(str(np.float32(value)))  # the shortest decimal with the same float32


def _float64(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _text(value: bytes | str) -> str:
    if isinstance(value, bytes | bytearray):
        return value.decode("utf-8", errors="backslashreplace").rstrip("\x00")
    return value.rstrip("\x00")


def _as_is(value: Any) -> Any:
    return value


def _array_of(convert: Callable[[Any], Any]) -> Callable[[Any], Any]:
    return lambda values: [convert(v) for v in values]


_SCALAR_CONVERTERS: dict[str, Callable[[Any], Any]] = {"float": _float32, "double": _float64}


@cache
def _converters(cls: type[MAVLinkMessage]) -> tuple[tuple[str, Callable[[Any], Any]], ...]:
    array_lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    out = []
    for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        if ctype == "char":
            convert = _text
        else:
            convert = _SCALAR_CONVERTERS.get(ctype, _as_is)
            if array_lengths[name]:
                convert = _array_of(convert)
        out.append((name, convert))
    return tuple(out)


def message_to_json(msg: MAVLinkMessage) -> dict[str, Any]:
    """A pymavlink message as a JSON-ready dict: its field names, NaN/inf → None, text → str,
    float32 fields as their shortest exact decimal."""
    return {name: convert(getattr(msg, name)) for name, convert in _converters(type(msg))}
