"""The twin's own output channels (docs/architecture.md §5): topics, JSON schemas and message
builders.

Every message is JSON with a jsonschema whose ``title`` names it; times are integer ns on the
autopilot clock; values a person plots are named scalars (``x``, ``sigma_x``,
``vs_truth.position.t1_0``) because viewers plot a whole array as one series. NaN never reaches
the JSON: unknown values are ``null``. Every schema lists its required fields, and every object
in them is closed (``additionalProperties: false``) but ``/twin/stats``, a run summary that
carries more counts as the twin grows (``status`` and ``inputs`` are required there).

Each ``*_message`` builder has a ``*_json`` twin that writes the same object straight to compact
JSON bytes (one %-format over plain floats, no dict): byte for byte what
``json.dumps(message, separators=(",", ":"), allow_nan=False)`` writes, except that the rounded
forecast control points are written with fixed decimals (``0.1250000`` for ``0.125``), which
read back as the same numbers.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from twin.adapters.jsonable import jsonable
from twin.state import STATE_NAMES, STATE_UNITS
from twin.stream.outputs import ERROR_GROUPS, Estimate, Forecast, ForecastError

ESTIMATE_TOPIC = "/twin/estimate"
FORECAST_TOPIC = "/twin/forecast"
ERROR_TOPIC = "/twin/forecast/error"
BOUNDS_TOPIC = "/twin/forecast/bounds"
STATS_TOPIC = "/twin/stats"


def vehicle_topic(topic: str, sysid: int) -> str:
    """A per-vehicle topic of a vehicle other than the run's primary one: its system id after
    the first part (``/twin/estimate`` -> ``/twin/2/estimate``, ``/viewer/pose`` ->
    ``/viewer/2/pose``); the primary vehicle keeps the topics as they are."""
    head, _, rest = topic.lstrip("/").partition("/")
    return f"/{head}/{sysid}/{rest}" if rest else f"/{head}/{sysid}"


_SCHEMA_URL = "https://json-schema.org/draft/2020-12/schema"
_NUMBER_OR_NULL = {"type": ["number", "null"]}
_INT = {"type": "integer"}


#: ``json.dumps(..., separators=(",", ":"), allow_nan=False)``, with one encoder for every call.
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
_encode_str = json.encoder.encode_basestring_ascii  # a str as json.dumps writes it
_BOOL = {True: "true", False: "false"}


def dumps(obj: Any) -> bytes:
    """Compact JSON bytes; NaN refused (a NaN that slipped through is a bug)."""
    return _ENCODE(obj).encode()


def template(obj: Any, *markers: str) -> str:
    """A %-template of ``obj``'s compact JSON in which each string value ``marker`` becomes a
    ``%s`` slot (in the order of ``markers``, which must match their order in the text)."""
    text = _ENCODE(obj).replace("%", "%%")
    for marker in markers:
        quoted = _encode_str(marker)
        if text.count(quoted) != 1 or text.index(quoted) < text.rfind("%s"):
            raise ValueError(f"marker {marker!r} must appear once, after the previous one")
        text = text.replace(quoted, "%s")
    return text


def float_texts(values: list[float]) -> list[Any]:
    """JSON texts for plain floats: the floats themselves where all are finite (``%s`` of a
    float is its JSON), else their texts with ``null`` for NaN/inf."""
    if math.isfinite(sum(values)):
        return values
    return [repr(v) if math.isfinite(v) else "null" for v in values]


def _finite(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _named(values: np.ndarray, prefix: str = "") -> dict[str, float | None]:
    return {f"{prefix}{n}": _finite(v) for n, v in zip(STATE_NAMES, values, strict=True)}


def _state_properties(prefix: str = "", what: str = "") -> dict[str, Any]:
    return {
        f"{prefix}{n}": {**_NUMBER_OR_NULL, "description": f"{what}unit: {u}"}
        for n, u in zip(STATE_NAMES, STATE_UNITS, strict=True)
    }


def horizon_key(tau_s: float) -> str:
    """A plot-friendly key for a horizon: 0.5 s -> ``t0_5``."""
    return "t" + f"{tau_s:.1f}".replace(".", "_")


def _closed(properties: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """An object schema of exactly these properties: every one required, no others."""
    return {
        "type": "object",
        **extra,
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


def _state_object(description: str) -> dict[str, Any]:
    """The 12 state components by name, each a number or null, all required."""
    return _closed(_state_properties(), description=description)


def _schema(
    title: str, description: str, properties: dict[str, Any], required: list[str] | None = None
) -> dict[str, Any]:
    """A channel's top-level schema: closed (``_closed``) unless ``required`` names the fields
    that must be there, and then open to others."""
    head = {"$schema": _SCHEMA_URL, "title": title, "description": description}
    if required is None:
        return {**head, **_closed(properties)}
    return {**head, "type": "object", "properties": properties, "required": required}


ESTIMATE_SCHEMA = _schema(
    "twin.Estimate",
    "Kalman-filter state estimate: local NED position/velocity, ZYX Euler, FRD body rates",
    {
        "t_ns": {**_INT, "description": "autopilot boot clock, ns"},
        **_state_properties(),
        **_state_properties("sigma_", "1-sigma, "),
        "nis": {**_NUMBER_OR_NULL, "description": "normalised innovation squared of the update"},
        "nis_dim": {**_INT, "description": "degrees of freedom of the NIS"},
        "measurement": {"type": "string", "description": "record type of the update"},
        "accepted": {"type": "boolean", "description": "false: rejected by the chi-square gate"},
        "reinitialised": {
            "type": "boolean",
            "description": "true: restarted from the measurement (the estimates jump here)",
        },
    },
)


def estimate_message(est: Estimate) -> dict[str, Any]:
    """``/twin/estimate`` JSON for one estimate."""
    return {
        "t_ns": int(est.t_ns),
        **_named(est.x),
        **_named(est.sigma, "sigma_"),
        "nis": _finite(est.nis),
        "nis_dim": int(est.nis_dim),
        "measurement": est.measurement,
        "accepted": bool(est.accepted),
        "reinitialised": bool(est.reinitialised),
    }


_ESTIMATE_TEMPLATE = template(
    {
        "t_ns": "@t",
        **{n: f"@{n}" for n in STATE_NAMES},
        **{f"sigma_{n}": f"@s{n}" for n in STATE_NAMES},
        "nis": "@nis",
        "nis_dim": "@dim",
        "measurement": "@m",
        "accepted": "@a",
        "reinitialised": "@reinit",
    },
    "@t", *(f"@{n}" for n in STATE_NAMES), *(f"@s{n}" for n in STATE_NAMES), "@nis", "@dim", "@m",
    "@a", "@reinit",
)  # fmt: skip
_TEXTS: dict[str, str] = {}  # JSON of the few distinct strings (measurement types, models)


def _text(value: Any) -> str:
    if type(value) is not str:
        return _ENCODE(value)
    text = _TEXTS.get(value)
    if text is None:
        text = _encode_str(value)
        if len(_TEXTS) < 1024:
            _TEXTS[value] = text
    return text


def _sigma(P: np.ndarray) -> list[float]:
    """``Estimate.sigma`` for the covariance ``P``, as floats: the same numpy calls
    (``np.clip(d, 0.0, None)`` is ``np.maximum(d, 0.0)``) without the wrappers around them."""
    return np.sqrt(np.maximum(np.diagonal(P), 0.0)).tolist()


def estimate_json(est: Estimate) -> bytes:
    """``estimate_message(est)`` as compact JSON bytes."""
    values = np.asarray(est.x, dtype=float).tolist() + _sigma(est.P)
    if len(values) != 2 * len(STATE_NAMES):
        return dumps(estimate_message(est))  # let the dict builder say what is wrong
    nis = float(est.nis)
    return (
        _ESTIMATE_TEMPLATE
        % (
            int(est.t_ns),
            *float_texts(values),
            nis if math.isfinite(nis) else "null",
            int(est.nis_dim),
            _text(est.measurement),
            _BOOL[bool(est.accepted)],
            _BOOL[bool(est.reinitialised)],
        )
    ).encode()


_SETPOINT = _closed(
    {k: {"type": "number"} for k in ("x", "y", "z", "yaw")},
    description="the setpoint the forecast is relative to: local NED m, yaw rad",
)

FORECAST_SCHEMA = _schema(
    "twin.Forecast",
    "B-spline forecast: evaluate sum_i B_i(t - t0) control_points[i] for t - t0 in [0, horizon]",
    {
        "t0_ns": {**_INT, "description": "autopilot boot clock, ns"},
        "horizon_s": {"type": "number"},
        "degree": _INT,
        "knots": {"type": "array", "items": {"type": "number"}, "description": "s after t0"},
        "control_points": {
            "type": "array",
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 12, "maxItems": 12},
            "description": "l x 12, state order x..r, local NED, yaw continuous",
        },
        "state_names": {"type": "array", "items": {"type": "string"}},
        "setpoint": _SETPOINT,
        "model_id": {"type": "string"},
        "method": {
            "type": "string",
            "description": "operator, or constant-velocity outside the operator's domain",
        },
        "end": _state_object("the forecast state at t0 + horizon (the last control point)"),
    },
)


def forecast_message(fc: Forecast) -> dict[str, Any]:
    """``/twin/forecast`` JSON: enough to evaluate the spline anywhere."""
    sp = fc.setpoint
    return {
        "t0_ns": int(fc.t0_ns),
        "horizon_s": float(fc.horizon_s),
        "degree": int(fc.degree),
        "knots": np.round(np.asarray(fc.knots, dtype=float), 12).tolist(),
        # 1e-7 in state units (m, m/s, rad, rad/s): below the float32 operator's resolution
        "control_points": np.round(np.asarray(fc.control_points, dtype=float), 7).tolist(),
        "state_names": list(STATE_NAMES),
        "setpoint": {
            "x": sp.pos_ned_m[0],
            "y": sp.pos_ned_m[1],
            "z": sp.pos_ned_m[2],
            "yaw": sp.yaw_rad,
        },
        "model_id": fc.model_id,
        "method": fc.method,
        "end": _named(fc.control_points[-1]),
    }


_NAMED_TEMPLATE = template({n: f"@{n}" for n in STATE_NAMES}, *(f"@{n}" for n in STATE_NAMES))


def _named_json(values: np.ndarray) -> str:
    """``_named(values)`` as compact JSON text."""
    floats = np.asarray(values, dtype=float).tolist()
    if len(floats) != len(STATE_NAMES):
        return _ENCODE(_named(values))  # let the dict builder say what is wrong
    return _NAMED_TEMPLATE % tuple(float_texts(floats))


_FORECAST_TEMPLATE = template(
    {
        "t0_ns": "@t0", "horizon_s": "@h", "degree": "@deg", "knots": "@knots",
        "control_points": "@cp", "state_names": list(STATE_NAMES), "setpoint": "@sp",
        "model_id": "@model", "method": "@method", "end": "@end",
    },
    "@t0", "@h", "@deg", "@knots", "@cp", "@sp", "@model", "@method", "@end",
)  # fmt: skip
_KNOTS: dict[bytes, str] = {}  # knot vector -> its JSON (forecasts share a few)
#: control points: 1e-7 in state units, written with 7 decimals (the same numbers as the
#: shortest form of the rounded values, and several times cheaper to format)
_CP_DECIMALS = 7
_CP_FORMATS: dict[tuple[int, ...], str] = {}  # shape -> %-format of the whole array


def _knots_json(knots: np.ndarray) -> str:
    key = knots.tobytes() + repr(knots.shape).encode()
    text = _KNOTS.get(key)
    if text is None:
        text = _ENCODE(np.round(knots, 12).tolist())
        if len(_KNOTS) < 64:
            _KNOTS[key] = text
    return text


def _control_points_json(cp: np.ndarray) -> str | None:
    """``np.round(cp, 7).tolist()`` as JSON with fixed decimals; None when it is not a finite
    2-D array (the dict path then answers)."""
    rounded = np.round(cp, _CP_DECIMALS)
    if rounded.ndim != 2 or not np.isfinite(rounded).all():
        return None
    fmt = _CP_FORMATS.get(rounded.shape)
    if fmt is None:
        row = "[" + ",".join([f"%.{_CP_DECIMALS}f"] * rounded.shape[1]) + "]"
        fmt = "[" + ",".join([row] * rounded.shape[0]) + "]"
        if len(_CP_FORMATS) < 16:
            _CP_FORMATS[rounded.shape] = fmt
    return fmt % tuple(rounded.ravel().tolist())


_SETPOINT_TEMPLATE = '{"x":%r,"y":%r,"z":%r,"yaw":%r}'  # all four plain finite floats


def _setpoint_json(sp: Any) -> str:
    """The forecast's ``setpoint`` object as JSON text."""
    pos = sp.pos_ned_m
    values = (pos[0], pos[1], pos[2], sp.yaw_rad)
    if all(type(v) is float for v in values) and math.isfinite(sum(values)):
        return _SETPOINT_TEMPLATE % values  # %r of a float is its JSON
    return _ENCODE({"x": values[0], "y": values[1], "z": values[2], "yaw": values[3]})


def forecast_json(fc: Forecast) -> bytes:
    """``forecast_message(fc)`` as compact JSON bytes (control points with fixed decimals)."""
    cp = np.asarray(fc.control_points, dtype=float)
    cp_text = _control_points_json(cp)
    if cp_text is None:
        return dumps(forecast_message(fc))
    return (
        _FORECAST_TEMPLATE
        % (
            int(fc.t0_ns),
            float(fc.horizon_s),
            int(fc.degree),
            _knots_json(np.asarray(fc.knots, dtype=float)),
            cp_text,
            _setpoint_json(fc.setpoint),
            _text(fc.model_id),
            _text(fc.method),
            _named_json(cp[-1]),
        )
    ).encode()


BOUNDS_SCHEMA = _schema(
    "twin.ForecastBounds",
    "per component, the box spanned by the forecast's control points; the curve lies inside it",
    {
        "t0_ns": _INT,
        "horizon_s": {"type": "number"},
        "lower": _state_object("the smallest control point value per component"),
        "upper": _state_object("the largest control point value per component"),
    },
)


def bounds_message(fc: Forecast) -> dict[str, Any]:
    """``/twin/forecast/bounds`` JSON."""
    lo, hi = fc.bounds()
    return {
        "t0_ns": int(fc.t0_ns),
        "horizon_s": float(fc.horizon_s),
        "lower": _named(lo),
        "upper": _named(hi),
    }


_BOUNDS_TEMPLATE = template(
    {"t0_ns": "@t0", "horizon_s": "@h", "lower": "@lo", "upper": "@hi"}, "@t0", "@h", "@lo", "@hi"
)


#: the bounds with both boxes' values as slots: one %-format for the message
_BOUNDS_VALUES_TEMPLATE = template(
    {
        "t0_ns": "@t0",
        "horizon_s": "@h",
        "lower": {n: f"@lo_{n}" for n in STATE_NAMES},
        "upper": {n: f"@hi_{n}" for n in STATE_NAMES},
    },
    "@t0", "@h", *(f"@lo_{n}" for n in STATE_NAMES), *(f"@hi_{n}" for n in STATE_NAMES),
)  # fmt: skip


def bounds_json(fc: Forecast) -> bytes:
    """``bounds_message(fc)`` as compact JSON bytes."""
    lo, hi = fc.bounds()
    values = np.asarray(lo, dtype=float).tolist() + np.asarray(hi, dtype=float).tolist()
    if len(values) != 2 * len(STATE_NAMES):
        return (
            _BOUNDS_TEMPLATE
            % (int(fc.t0_ns), float(fc.horizon_s), _named_json(lo), _named_json(hi))
        ).encode()
    return (
        _BOUNDS_VALUES_TEMPLATE % (int(fc.t0_ns), float(fc.horizon_s), *float_texts(values))
    ).encode()


def _error_block_schema(horizons: tuple[float, ...]) -> dict[str, Any]:
    per_tau = {horizon_key(t): _NUMBER_OR_NULL for t in horizons}
    block = _closed({g: _closed(per_tau) for g in ERROR_GROUPS})
    return {**block, "type": ["object", "null"]}


def error_schema(horizons: tuple[float, ...]) -> dict[str, Any]:
    """``/twin/forecast/error`` schema for these horizons (s)."""
    block = _error_block_schema(horizons)
    return _schema(
        "twin.ForecastError",
        "realised forecast error norms per group (position m, velocity m/s, attitude rad, "
        "rates rad/s) at fixed horizons; cv_* is the constant-velocity baseline",
        {
            "t0_ns": _INT,
            "horizons_s": {"type": "array", "items": {"type": "number"}},
            "setpoint_changed": {"type": "boolean"},
            "setpoint_stale": {
                "type": "boolean",
                "description": "made against a setpoint other than the one in effect at t0",
            },
            "vs_estimate": block,
            "vs_truth": block,
            "cv_vs_estimate": block,
            "cv_vs_truth": block,
        },
    )


def _error_block(values: np.ndarray | None, horizons: tuple[float, ...]) -> dict | None:
    if values is None:
        return None
    return {
        g: {horizon_key(t): _finite(values[i, j]) for i, t in enumerate(horizons)}
        for j, g in enumerate(ERROR_GROUPS)
    }


def error_message(err: ForecastError) -> dict[str, Any]:
    """``/twin/forecast/error`` JSON for one realised forecast."""
    h = tuple(err.horizons_s)
    return {
        "t0_ns": int(err.t0_ns),
        "horizons_s": list(h),
        "setpoint_changed": bool(err.setpoint_changed),
        "setpoint_stale": bool(err.setpoint_stale),
        "vs_estimate": _error_block(err.vs_estimate, h),
        "vs_truth": _error_block(err.vs_truth, h),
        "cv_vs_estimate": _error_block(err.cv_vs_estimate, h),
        "cv_vs_truth": _error_block(err.cv_vs_truth, h),
    }


_ERROR_TEMPLATE = template(
    {
        "t0_ns": "@t0", "horizons_s": "@h", "setpoint_changed": "@c", "setpoint_stale": "@s",
        "vs_estimate": "@ve", "vs_truth": "@vt", "cv_vs_estimate": "@ce", "cv_vs_truth": "@ct",
    },
    "@t0", "@h", "@c", "@s", "@ve", "@vt", "@ce", "@ct",
)  # fmt: skip
_ERROR_BLOCKS: dict[tuple[float, ...], tuple[str, str]] = {}  # horizons -> (block %-template,
# horizons JSON)


def _error_templates(h: tuple[float, ...]) -> tuple[str, str] | None:
    """(the %-template of one error block, the horizons' JSON); None when two horizons share
    a key (the dict keeps the last: the dict path answers)."""
    found = _ERROR_BLOCKS.get(h)
    if found is None:
        if len({horizon_key(t) for t in h}) != len(h):
            return None
        marks = [[f"@{i}_{j}" for i in range(len(h))] for j in range(len(ERROR_GROUPS))]
        block = {
            g: {horizon_key(t): marks[j][i] for i, t in enumerate(h)}
            for j, g in enumerate(ERROR_GROUPS)
        }
        found = (template(block, *(m for row in marks for m in row)), _ENCODE(list(h)))
        if len(_ERROR_BLOCKS) < 16:
            _ERROR_BLOCKS[h] = found
    return found


def _error_block_json(values: np.ndarray | None, block: str, h: tuple[float, ...]) -> str:
    if values is None:
        return "null"
    a = np.asarray(values, dtype=float)
    if a.shape != (len(h), len(ERROR_GROUPS)):
        return _ENCODE(_error_block(values, h))  # as the dict path does (or fails)
    return block % tuple(float_texts(a.T.ravel().tolist()))  # group-major, as the dict


def _error_blocks_json(err: ForecastError, h: tuple[float, ...]) -> bytes:
    """``error_json`` block by block: the path for odd horizons or block shapes."""
    templates = _error_templates(h)
    if templates is None:
        return dumps(error_message(err))
    block, horizons = templates
    return (
        _ERROR_TEMPLATE
        % (
            int(err.t0_ns),
            horizons,
            _BOOL[bool(err.setpoint_changed)],
            _BOOL[bool(err.setpoint_stale)],
            _error_block_json(err.vs_estimate, block, h),
            _error_block_json(err.vs_truth, block, h),
            _error_block_json(err.cv_vs_estimate, block, h),
            _error_block_json(err.cv_vs_truth, block, h),
        )
    ).encode()


#: (horizons, which blocks are there) -> the %-template of the whole message: t0_ns, the two
#: flags, then every value of the blocks there, each group-major, in message order
_ERROR_MESSAGES: dict[tuple[tuple[float, ...], tuple[bool, ...]], str | None] = {}
_ERROR_BLOCK_NAMES = ("vs_estimate", "vs_truth", "cv_vs_estimate", "cv_vs_truth")


def _error_message_template(h: tuple[float, ...], present: tuple[bool, ...]) -> str | None:
    """The message's %-template; None when two horizons share a key (see ``_error_templates``)."""
    key = (h, present)
    if key in _ERROR_MESSAGES:
        return _ERROR_MESSAGES[key]
    found = None
    if len({horizon_key(t) for t in h}) == len(h):
        message: dict[str, Any] = {
            "t0_ns": "@t0", "horizons_s": list(h), "setpoint_changed": "@c", "setpoint_stale": "@s"
        }  # fmt: skip
        marks: list[str] = []
        for b, (name, there) in enumerate(zip(_ERROR_BLOCK_NAMES, present, strict=True)):
            block = None
            if there:
                block = {}
                for j, g in enumerate(ERROR_GROUPS):
                    block[g] = {horizon_key(t): f"@{b}_{j}_{i}" for i, t in enumerate(h)}
                    marks += block[g].values()
            message[name] = block
        found = template(message, "@t0", "@c", "@s", *marks)
    if len(_ERROR_MESSAGES) < 64:
        _ERROR_MESSAGES[key] = found
    return found


def error_json(err: ForecastError) -> bytes:
    """``error_message(err)`` as compact JSON bytes: one %-format of all the values."""
    h = tuple(err.horizons_s)
    blocks = (err.vs_estimate, err.vs_truth, err.cv_vs_estimate, err.cv_vs_truth)
    fmt = _error_message_template(h, tuple(b is not None for b in blocks))
    if fmt is None:
        return dumps(error_message(err))
    arrays = [np.asarray(b, dtype=float) for b in blocks if b is not None]
    if any(a.shape != (len(h), len(ERROR_GROUPS)) for a in arrays):
        return _error_blocks_json(err, h)  # which writes what the dict path writes, or fails
    values = np.concatenate([a.T for a in arrays]).ravel().tolist() if arrays else []
    return (
        fmt
        % (
            int(err.t0_ns),
            _BOOL[bool(err.setpoint_changed)],
            _BOOL[bool(err.setpoint_stale)],
            *float_texts(values),
        )
    ).encode()


STATS_SCHEMA = _schema(
    "twin.Stats",
    "running and final run statistics: inputs by type, dropped/duplicated/out-of-order, "
    "filter rejections, forecasts, latency",
    {
        "status": {"type": "string", "description": "running, complete, stopped, interrupted"},
        "inputs": {"type": "object"},
        "estimator": {"type": "object"},
        "forecasts": _INT,
        "errors": _INT,
        "latency": {"type": "object"},
        "processing": {"type": "object"},
    },
    # a run's summary, which grows with the run: what every snapshot has is required
    required=["status", "inputs"],
)


_CONTAINERS = frozenset({dict, list, tuple})
_LEAVES = frozenset({str, int, bool, type(None)})


def _is_plain(obj: dict | list | tuple) -> bool:
    """Whether a dict (str keys), list or tuple holds nothing but JSON values: str, int, bool,
    None, finite floats and such containers (what ``jsonable`` returns unchanged)."""
    if type(obj) is dict:
        if not all(type(k) is str for k in obj):
            return False
        values: Any = obj.values()
    else:
        values = obj
    for v in values:
        t = type(v)
        if t is float:
            if not math.isfinite(v):
                return False
        elif t in _CONTAINERS:
            if not _is_plain(v):
                return False
        elif t not in _LEAVES:
            return False
    return True


def stats_json(snapshot: dict[str, Any]) -> bytes:
    """``/twin/stats``: ``dumps(jsonable(snapshot))``, straight from the snapshot when it is
    plain JSON already (the usual case)."""
    if type(snapshot) is dict and _is_plain(snapshot):
        return dumps(snapshot)
    return dumps(jsonable(snapshot))
