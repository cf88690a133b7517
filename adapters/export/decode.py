"""The twin's JSON payloads as Arrow tables and arrays.

Estimates and errors go through Arrow's JSON reader with the schema the twin writes them with
(``twin.adapters.mcap.twin_channels``); forecasts are cut in three: their knots (one JSON text
shared by most, parsed once), their control points (fixed decimals, ``l`` rows of 12, parsed as
CSV) and the rest (JSON); stats (nested, their fields growing during a run) through Arrow's JSON
reader with the types inferred, then flattened. Whatever is not of the expected form is read
again message by message with ``json`` and, if it is still not, a ``DataError`` says which
channel.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.json as pa_json

from twin.adapters.export import columns as col
from twin.adapters.export.mcap_read import Payloads
from twin.errors import DataError
from twin.state import STATE_DIM, STATE_NAMES

_F64, _I64 = pa.float64(), pa.int64()
ESTIMATE_SCHEMA = pa.schema(
    [("t_ns", _I64)]
    + [(n, _F64) for n in STATE_NAMES]
    + [(f"sigma_{n}", _F64) for n in STATE_NAMES]
    + [("nis", _F64), ("nis_dim", _I64), ("measurement", pa.string())]
    + [("accepted", pa.bool_()), ("reinitialised", pa.bool_())]
)
_SETPOINT = pa.struct([(k, _F64) for k in ("x", "y", "z", "yaw")])
#: a forecast without its knots, control points and end (those are read apart)
FORECAST_HEAD_SCHEMA = pa.schema(
    [
        ("t0_ns", _I64),
        ("horizon_s", _F64),
        ("degree", _I64),
        ("state_names", pa.list_(pa.string())),
        ("setpoint", _SETPOINT),
        ("model_id", pa.string()),
        ("method", pa.string()),
    ]
)
#: the forecast message's fields around the two arrays, in the order the twin writes them
_KNOTS = b'"knots":'
_CONTROL_POINTS = b',"control_points":[['
_END = b',"end":'
_NO_POINTS = np.empty((0, STATE_DIM))


def _json_lines(data: Sequence[bytes], schema: pa.Schema, unexpected: str) -> pa.Table:
    """Arrow's JSON reader over the payloads joined as JSON lines (compact JSON has no raw
    newlines), typed by ``schema``; fields outside it ``unexpected`` ("ignore" or "infer")."""
    options = pa_json.ParseOptions(explicit_schema=schema, unexpected_field_behavior=unexpected)
    return pa_json.read_json(pa.BufferReader(b"\n".join(data)), parse_options=options)


def _rows(data: Sequence[bytes], what: str) -> list[dict[str, Any]]:
    """Every payload through ``json.loads``; a ``DataError`` at the first that is no object."""
    rows = []
    for i, raw in enumerate(data):
        try:
            obj = json.loads(raw)
        except ValueError as exc:
            raise DataError(f"{what} message {i} is not JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise DataError(f"{what} message {i} is not a JSON object")
        rows.append(obj)
    return rows


def _typed(data: Sequence[bytes], schema: pa.Schema, what: str, unexpected: str) -> pa.Table:
    """``_json_lines``, else the payloads one by one into ``schema`` (a ``DataError`` if not)."""
    if not data:
        return schema.empty_table()
    try:
        return _json_lines(data, schema, unexpected)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        pass
    try:
        return pa.Table.from_pylist(_rows(data, what), schema=schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError) as exc:
        raise DataError(f"{what} messages are not what the twin writes ({exc})") from None


def _required(table: pa.Table, names: Sequence[str], what: str) -> pa.Table:
    """``table``, or a ``DataError`` when a message lacks one of the fields ``names``."""
    for name in names:
        if table.column(name).null_count:
            raise DataError(f"{what}: a message without {name}")
    return table


def estimates_table(p: Payloads, what: str = "/twin/estimate") -> pa.Table:
    """``/twin/estimate`` payloads as a table with the message's own field names (E rows)."""
    return _required(_typed(p.data, ESTIMATE_SCHEMA, what, "ignore"), ["t_ns"], what)


@dataclass
class ForecastArrays:
    """F forecasts of one vehicle in file order: ``t0_ns`` (F,) int64, ``horizon_s`` (F,),
    ``degree`` (F,) int; forecast i's knots (l + degree + 1,) s after t0 are
    ``knot_vectors[knot_id[i]]`` (forecasts share a few); ``control_points`` (sum of l, 12) local
    NED (yaw continuous), forecast i's from row ``ctrl_offsets[i]`` on (``ctrl_offsets``
    (F + 1,)); ``setpoint`` (F, 4) x, y, z m and yaw rad; ``method`` and ``model_id`` string
    arrays (F,); the messages' MCAP log times and file positions (F,)."""

    t0_ns: np.ndarray
    horizon_s: np.ndarray
    degree: np.ndarray
    knot_vectors: list[np.ndarray]
    knot_id: np.ndarray
    control_points: np.ndarray
    ctrl_offsets: np.ndarray
    setpoint: np.ndarray
    method: pa.Array
    model_id: pa.Array
    log_time_ns: np.ndarray
    position: np.ndarray

    def __len__(self) -> int:
        return len(self.t0_ns)

    def first_points(self) -> np.ndarray:
        """Every forecast's first control point, x0 (F, 12)."""
        return self.control_points[self.ctrl_offsets[:-1]].reshape(-1, STATE_DIM)


def forecast_arrays(p: Payloads, what: str = "/twin/forecast") -> ForecastArrays:
    """``/twin/forecast`` payloads as arrays (the fast path, else message by message)."""
    try:
        head, knots, knot_id, ctrl = _split_forecasts(p.data)
    except (ValueError, pa.ArrowInvalid, pa.ArrowTypeError):
        head, knots, knot_id, ctrl = _forecasts_one_by_one(p.data, what)
    _required(head, ["t0_ns", "degree"], what)
    names = head.column("state_names")
    if len(names) and names[0].as_py() not in (None, list(STATE_NAMES)):
        raise DataError(f"{what}: state order {names[0].as_py()} is not the twin's")
    sp = head.column("setpoint").combine_chunks()
    setpoint = np.column_stack(
        [sp.field(k).to_numpy(zero_copy_only=False) for k in ("x", "y", "z", "yaw")]
    ).reshape(len(head), 4)
    degree = head.column("degree").to_numpy()
    n_ctrl = np.array([len(k) for k in knots], dtype=np.int64)[knot_id] - degree - 1
    return ForecastArrays(
        t0_ns=head.column("t0_ns").to_numpy(),
        horizon_s=head.column("horizon_s").to_numpy(zero_copy_only=False),
        degree=degree,
        knot_vectors=knots,
        knot_id=knot_id,
        control_points=ctrl,
        ctrl_offsets=np.concatenate([[0], np.cumsum(n_ctrl)]).astype(np.int64),
        setpoint=setpoint.astype(float),
        method=head.column("method").combine_chunks(),
        model_id=head.column("model_id").combine_chunks(),
        log_time_ns=np.asarray(p.log_time_ns, dtype=np.int64),
        position=np.asarray(p.position, dtype=np.int64),
    )


Split = tuple[pa.Table, list[np.ndarray], np.ndarray, np.ndarray]  # head, knots, ids, points


def _knot_vectors(texts: Sequence[bytes]) -> tuple[list[np.ndarray], np.ndarray]:
    """The distinct knot vectors of the forecasts (each JSON text parsed once) and each
    forecast's index into them (F,)."""
    ids: dict[bytes, int] = {}
    index = np.array([ids.setdefault(t, len(ids)) for t in texts], dtype=np.int64)
    vectors = [np.asarray(json.loads(t), dtype=float).reshape(-1) for t in ids]
    return vectors, index


def _split_forecasts(data: Sequence[bytes]) -> Split:
    """Every forecast cut in three: its knots (JSON text, the same for most), its control
    points (``[[...],...,[...]]``: numbers only, read as CSV rows of 12) and the rest (Arrow's
    JSON reader; the end point, a copy of the last control point, left out). ValueError or
    ArrowInvalid when a payload is not of the form the twin writes."""
    heads, knots, texts = [], [], []
    for raw in data:
        k = raw.index(_KNOTS)  # ValueError when absent
        i = raw.index(_CONTROL_POINTS, k)
        j = raw.rindex(b"]]", i)  # from the end: the control points are the last nested list
        e = raw.rindex(_END, j)
        if raw[j + 2 : j + 3] != b",":
            raise ValueError("no field after the control points")
        heads.append(raw[:k] + raw[j + 3 : e] + b"}")
        knots.append(raw[k + len(_KNOTS) : i])
        texts.append(memoryview(raw)[i + len(_CONTROL_POINTS) : j])
    if not data:
        return FORECAST_HEAD_SCHEMA.empty_table(), [], np.zeros(0, np.int64), _NO_POINTS
    head = _json_lines(heads, FORECAST_HEAD_SCHEMA, "ignore")
    vectors, knot_id = _knot_vectors(knots)
    n_ctrl = np.array([len(v) for v in vectors])[knot_id] - head.column("degree").to_numpy() - 1
    if np.any(n_ctrl < 1):
        raise ValueError("a forecast with fewer knots than its degree needs")
    names = [f"c{c}" for c in range(STATE_DIM)]
    table = pa_csv.read_csv(
        pa.BufferReader(b"\n".join(texts).replace(b"],[", b"\n")),
        read_options=pa_csv.ReadOptions(column_names=names),
        convert_options=pa_csv.ConvertOptions(column_types=dict.fromkeys(names, _F64)),
    )
    if table.num_rows != int(n_ctrl.sum()) or any(c.null_count for c in table.columns):
        raise ValueError("control points of an unexpected shape")
    return head, vectors, knot_id, np.column_stack([c.to_numpy() for c in table.columns])


def _forecasts_one_by_one(data: Sequence[bytes], what: str) -> Split:
    """``_split_forecasts`` through ``json.loads``; a ``DataError`` on what it cannot read."""
    rows = _rows(data, what)
    ctrl, knots = [], []
    for i, row in enumerate(rows):
        try:
            cp = np.asarray(row.pop("control_points"), dtype=float)
            knots.append(json.dumps(row.pop("knots")).encode())
            n = len(json.loads(knots[-1])) - int(row["degree"]) - 1
        except (KeyError, TypeError, ValueError):
            raise DataError(f"{what} message {i} has no usable knots and control points") from None
        if cp.shape != (n, STATE_DIM) or n < 1:
            raise DataError(f"{what} message {i}: control points {cp.shape}, expected {n} x 12")
        ctrl.append(cp)
    try:
        head = pa.Table.from_pylist(rows, schema=FORECAST_HEAD_SCHEMA)
        vectors, knot_id = _knot_vectors(knots)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError) as exc:
        raise DataError(f"{what} messages are not what the twin writes ({exc})") from None
    return head, vectors, knot_id, np.concatenate(ctrl) if ctrl else _NO_POINTS


def _error_schema(horizon_keys: list[str]) -> pa.Schema:
    per_tau = pa.struct([(k, _F64) for k in horizon_keys])
    block = pa.struct([(g, per_tau) for g in col.GROUP_UNITS])
    fields = [("t0_ns", _I64), ("setpoint_changed", pa.bool_()), ("setpoint_stale", pa.bool_())]
    return pa.schema(fields + [(b, block) for b in col.ERROR_BLOCKS])


def error_table(
    p: Payloads, horizon_keys: list[str], what: str = "/twin/forecast/error"
) -> pa.Table:
    """``/twin/forecast/error`` payloads flattened: ``t0_ns``, the two flags, and one column
    per block, group and horizon (``vs_truth_position_m_tau2_5s``; null where the block is);
    fields the twin does not write today are kept, flattened too."""
    table = _required(_typed(p.data, _error_schema(horizon_keys), what, "infer"), ["t0_ns"], what)
    if "horizons_s" in table.column_names:  # in the column names already
        table = table.drop_columns(["horizons_s"])
    table = explode(table)
    return table.rename_columns([_error_name(n) for n in table.column_names])


def _error_name(name: str) -> str:
    parts = name.split(".")
    if len(parts) == 3 and parts[0] in col.ERROR_BLOCKS and parts[1] in col.GROUP_UNITS:
        return col.error_column(*parts)
    return name.replace(".", "_")


def horizon_keys(p: Payloads) -> list[str]:
    """The horizon keys (``t0_5`` ...) of the first error message, in its order."""
    if not p.data:
        return []
    first = _rows(p.data[:1], "/twin/forecast/error")[0]
    for block in col.ERROR_BLOCKS:
        groups = first.get(block)
        if isinstance(groups, dict) and isinstance(groups.get("position"), dict):
            return list(groups["position"])
    return []


def flatten(obj: dict[str, Any], prefix: str = "", out: dict[str, Any] | None = None) -> dict:
    """A nested JSON object as one level: ``{"a": {"b": 1}, "c": [2, {"d": 3}]}`` ->
    ``{"a.b": 1, "c.0": 2, "c.1.d": 3}``."""
    out = {} if out is None else out
    for key, value in obj.items():
        _flatten_value(value, f"{prefix}{key}", out)
    return out


def _flatten_value(value: Any, name: str, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        flatten(value, name + ".", out)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _flatten_value(item, f"{name}.{i}", out)
    else:
        out[name] = value


def stats_table(parts: list[tuple[str, Payloads]]) -> pa.Table:
    """The stats channels (topic, payloads), one row per message: ``topic``, ``log_time_ns``,
    ``log_time_s`` and the snapshot flattened as ``flatten`` names it
    (``inputs.by_type.ATTITUDE``, ``vehicles.0.sysid``, ...)."""
    data = [raw for _, p in parts for raw in p.data]
    try:
        body = explode(_json_lines(data, pa.schema([]), "infer")) if data else pa.table({})
    except (pa.ArrowInvalid, pa.ArrowTypeError):  # a field of two kinds: one by one
        body = _stats_one_by_one(parts)
    topics = [topic for topic, p in parts for _ in p.data]
    t = np.asarray([ns for _, p in parts for ns in p.log_time_ns], dtype=np.int64)
    head = [pa.array(topics, pa.string()), pa.array(t), pa.array(t / 1e9)]
    return pa.table(head + body.columns, names=[*col.STATS_HEAD, *body.column_names])


def explode(table: pa.Table) -> pa.Table:
    """Nested columns as flat ones, as ``flatten`` names them: a struct's fields as
    ``name.field``, a list's items as ``name.0``, ``name.1``, ... (null past a row's end),
    until none is left."""
    while True:
        names: list[str] = []
        arrays: list[pa.Array] = []
        nested = False
        for name, column in zip(table.column_names, table.columns, strict=True):
            array = column.combine_chunks()
            if pa.types.is_struct(array.type):
                nested = True
                children = array.flatten()  # the parent's nulls applied
                names += [f"{name}.{array.type.field(k).name}" for k in range(len(children))]
                arrays += children
            elif pa.types.is_list(array.type):
                nested = True
                for i, item in enumerate(_list_items(array)):
                    names.append(f"{name}.{i}")
                    arrays.append(item)
            else:
                names.append(name)
                arrays.append(array)
        table = pa.table(arrays, names=names)
        if not nested:
            return table


def _list_items(array: pa.ListArray) -> list[pa.Array]:
    """A list column's i-th items, one array per i up to the longest list (null where a row's
    list is shorter, or null)."""
    lengths = array.value_lengths().fill_null(0).to_numpy(zero_copy_only=False)
    if len(lengths) == 0:
        return []
    starts = array.offsets.to_numpy()[:-1].astype(np.int64)
    return [
        array.values.take(pa.array(starts + i, mask=lengths <= i))
        for i in range(int(lengths.max()))
    ]


def _stats_one_by_one(parts: list[tuple[str, Payloads]]) -> pa.Table:
    """``stats_table``'s body through ``json.loads``: a column per flattened name (first seen
    first), each of Arrow's type for its values or, mixed, their JSON text."""
    flat = [flatten(row) for topic, p in parts for row in _rows(p.data, topic)]
    names = list(dict.fromkeys(name for row in flat for name in row))
    return pa.table([_column([row.get(n) for row in flat]) for n in names], names=names)


def _column(values: list[Any]) -> pa.Array:
    """One stats column: Arrow's own type for the values (ints, floats, bools, strings, with
    nulls); mixed kinds as their JSON text."""
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, OverflowError):
        texts = [v if v is None or isinstance(v, str) else json.dumps(v) for v in values]
        return pa.array(texts, pa.string())
