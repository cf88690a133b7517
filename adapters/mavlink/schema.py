"""JSON schemas for MAVLink messages, generated from pymavlink's field names, types and lengths.

One schema per message type (title ``mavlink.<MSGNAME>``), and ``message_to_json`` that writes a
pymavlink message as the JSON object that schema describes: pymavlink's field names, NaN and
infinities as ``null`` (JSON has no NaN), char arrays as strings, and ``float`` (float32) fields
as the shortest decimal that reads back as the same float32 (``0.1``, not
``0.10000000149011612``), so nothing is lost and nothing spurious is added. ``message_json`` gives
the same object as compact JSON bytes directly (the passthrough's path: no dict, one
format per message).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from functools import cache
from operator import attrgetter, itemgetter
from typing import Any

import numpy as np

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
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


_F32 = np.float32


def _float32_texts(values: Sequence[Any]) -> list[str] | None:
    """The JSON text of each float32 value (its shortest decimal), from one numpy conversion;
    None when one is not finite (or not a number): the per-value path handles those."""
    if not math.isfinite(sum(values)):  # a NaN or infinity (and sum refuses non-numbers)
        return None
    texts = list(map(str, np.array(values, dtype=_F32)))
    joined = "".join(texts)
    if "e" in joined or "n" in joined:  # exponent forms (numpy's differ from Python's), inf
        for i, t in enumerate(texts):
            if "e" in t or "n" in t:
                f = float(t)
                if not math.isfinite(f):  # a double beyond the float32 range
                    return None
                texts[i] = repr(f)
    return texts


class _Plan:
    """How one message class becomes JSON: its fields, where the float32 values are, and a
    %-template of the whole object."""

    __slots__ = (
        "converters",
        "fast",
        "floats",
        "getter",
        "ints",
        "names",
        "others",
        "scalar_floats",
        "simple",
        "template",
    )

    def __init__(self, cls: type[MAVLinkMessage]) -> None:
        array_lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        self.converters = _converters(cls)
        self.names = tuple(cls.fieldnames)
        self.getter = _tuple_getter(self.names)
        # per field: "f" float32 scalar, "F" float32 array, "i" integer scalar, "o" other
        kinds = []
        for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
            if ctype == "float":
                kinds.append("F" if array_lengths[name] else "f")
            elif ctype in INTEGER_RANGES and not array_lengths[name]:
                kinds.append("i")
            else:
                kinds.append("o")
        self.floats = tuple((i, k == "F") for i, k in enumerate(kinds) if k in "fF")
        #: the float32 fields when none is an array (the fast path), else ()
        self.scalar_floats = tuple(i for i, _ in self.floats) if "F" not in kinds else ()
        self.ints = tuple(i for i, k in enumerate(kinds) if k == "i")
        self.others = tuple(i for i, k in enumerate(kinds) if k == "o")
        if not all(n.isidentifier() for n in self.names):  # pymavlink's are; JSON needs no escape
            raise DataError(f"{cls.msgname}: field names must be identifiers, got {self.names}")
        self.template = "{" + ",".join(f'"{n}":%s' for n in self.names) + "}"
        #: scalar integers and float32 only (most messages): (the integers' getter, the
        #: floats' getter, their texts back in field order), else None
        self.simple: tuple[Callable, Callable, Callable] | None = None
        if self.scalar_floats and not self.others:
            ints = [self.names[i] for i in self.ints]
            floats = [self.names[i] for i in self.scalar_floats]
            position = {i: k for k, i in enumerate((*self.ints, *self.scalar_floats))}
            order = itemgetter(*(position[i] for i in range(len(self.names))))
            if len(self.names) == 1:
                order = _tuple_getter_of(order)
            self.simple = (_tuple_getter(ints), _tuple_getter(floats), order)
        self.fast = self._fast_path(kinds, array_lengths) if "o" not in kinds else None

    def _fast_path(self, kinds: list[str], array_lengths: dict[str, int]) -> tuple | None:
        """For a message of integers, float32 values and float32 arrays only (most are):
        (the integers' getter, the float32 scalars' getter, the arrays' getter or None, the
        arrays' lengths, the reorder into field order, a %-template with one slot per value).
        The slots take (*integers, *float32 texts), the texts of the scalars then of each
        array's items; None for a message without fields."""
        ints = [n for n, k in zip(self.names, kinds, strict=True) if k == "i"]
        scalars = [n for n, k in zip(self.names, kinds, strict=True) if k == "f"]
        arrays = [n for n, k in zip(self.names, kinds, strict=True) if k == "F"]
        lengths = tuple(array_lengths[n] for n in arrays)
        position = {n: (i,) for i, n in enumerate((*ints, *scalars))}
        start = len(ints) + len(scalars)
        for n, length in zip(arrays, lengths, strict=True):
            position[n] = tuple(range(start, start + length))
            start += length
        if not start:
            return None
        slots = [i for n in self.names for i in position[n]]
        order = itemgetter(*slots) if len(slots) > 1 else _tuple_getter_of(itemgetter(*slots))
        fields = [
            f'"{n}":[' + ",".join(["%s"] * array_lengths[n]) + "]" if k == "F" else f'"{n}":%s'
            for n, k in zip(self.names, kinds, strict=True)
        ]
        template = "{" + ",".join(fields) + "}"
        get_arrays = _tuple_getter(arrays) if arrays else None
        return (_tuple_getter(ints), _tuple_getter(scalars), get_arrays, lengths, order, template)


def _tuple_getter(names: Any) -> Callable[[Any], tuple]:
    """``attrgetter(*names)`` that always gives a tuple."""
    if not names:
        return lambda obj: ()
    getter = attrgetter(*names)
    return _tuple_getter_of(getter) if len(names) == 1 else getter


def _tuple_getter_of(getter: Callable[[Any], Any]) -> Callable[[Any], tuple]:
    return lambda obj: (getter(obj),)


@cache
def _plan(cls: type[MAVLinkMessage]) -> _Plan:
    return _Plan(cls)


#: Encodes one JSON value exactly as ``json.dumps(..., separators=(",", ":"),
#: allow_nan=False)`` does.
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode


def _json_texts(msg: MAVLinkMessage, plan: _Plan) -> list[Any]:
    """Every field of ``msg`` as its JSON text (or an int, whose %s is its JSON), in field
    order."""
    values = list(plan.getter(msg))
    texts: list[Any] = values  # filled in place
    if plan.scalar_floats:  # no float arrays: the usual case
        idx = plan.scalar_floats
        converted = _float32_texts([values[i] for i in idx])
        if converted is not None:
            for i, t in zip(idx, converted, strict=True):
                texts[i] = t
    else:
        flat: list[Any] = []
        for i, is_array in plan.floats:
            if is_array:
                flat.extend(values[i])
            else:
                flat.append(values[i])
        converted = _float32_texts(flat) if flat else []
        if converted is not None:
            pos = 0
            for i, is_array in plan.floats:
                if is_array:
                    n = len(values[i])
                    texts[i] = "[" + ",".join(converted[pos : pos + n]) + "]"
                    pos += n
                else:
                    texts[i] = converted[pos]
                    pos += 1
    if converted is None:  # a NaN, an infinity: the per-value path writes null
        for i, _ in plan.floats:
            texts[i] = _ENCODE(plan.converters[i][1](values[i]))
    for i in plan.ints:
        if type(values[i]) is not int:  # an int's %s is its JSON; anything else is encoded
            texts[i] = _ENCODE(values[i])
    for i in plan.others:
        texts[i] = _ENCODE(plan.converters[i][1](values[i]))
    return texts


_INT_ONLY = frozenset({int})
_PLANS: dict[type, _Plan] = {}  # ``_plan`` without the cache wrapper, for the per-message path


def _fast_json(msg: MAVLinkMessage, fast: tuple) -> bytes | None:
    """``message_json`` by the plan's fast path; None where it does not apply (an integer
    field that is not an int, an array of another length, a value that is not finite)."""
    int_getter, float_getter, arrays_getter, lengths, order, template = fast
    ints = int_getter(msg)
    if not set(map(type, ints)) <= _INT_ONLY:  # an int's %s is its JSON; others are encoded
        return None
    floats = float_getter(msg)
    if arrays_getter is not None:
        floats = list(floats)
        for values, length in zip(arrays_getter(msg), lengths, strict=True):
            if len(values) != length:
                return None
            floats += values
    if floats:
        texts = _float32_texts(floats)
        if texts is None:
            return None
        return (template % order((*ints, *texts))).encode()
    return (template % order(ints)).encode()


def message_json(msg: MAVLinkMessage) -> bytes:
    """``message_to_json(msg)`` as compact JSON bytes (``separators=(",", ":")``, NaN refused):
    byte for byte what ``json.dumps`` writes for it, without building the dict."""
    cls = type(msg)
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = _plan(cls)
    if plan.fast is not None:  # integers as they are (an int's %s is its JSON), float texts
        data = _fast_json(msg, plan.fast)
        if data is not None:
            return data
    return (plan.template % tuple(_json_texts(msg, plan))).encode()


def message_to_json(msg: MAVLinkMessage) -> dict[str, Any]:
    """A pymavlink message as a JSON-ready dict: its field names, NaN/inf → None, text → str,
    float32 fields as their shortest exact decimal."""
    plan = _plan(type(msg))
    if plan.simple is not None:  # integers as they are, float32 values from one conversion
        int_getter, float_getter, order = plan.simple
        texts = _float32_texts(float_getter(msg))
        if texts is not None:
            values = order((*int_getter(msg), *map(float, texts)))
            return dict(zip(plan.names, values, strict=True))
    values = list(plan.getter(msg))
    converted: list[str] | None = None
    if plan.scalar_floats:  # the float32 values converted in one go (see _float32_texts)
        converted = _float32_texts([values[i] for i in plan.scalar_floats])
    if converted is None:
        for i, _ in plan.floats:
            values[i] = plan.converters[i][1](values[i])
    else:
        for i, t in zip(plan.scalar_floats, converted, strict=True):
            values[i] = float(t)
    for i in plan.others:  # integers go as they are
        values[i] = plan.converters[i][1](values[i])
    return dict(zip(plan.names, values, strict=True))
