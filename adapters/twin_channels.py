"""The twin's own output channels (DESIGN §6): topics, JSON schemas and message builders.

Every message is JSON with a jsonschema whose ``title`` names it; times are integer ns on the
autopilot clock; values a person plots are named scalars (``x``, ``sigma_x``,
``vs_truth.position.t1_0``) because viewers plot a whole array as one series. NaN never reaches
the JSON: unknown values are ``null``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from twin.outputs import ERROR_GROUPS, Estimate, Forecast, ForecastError
from twin.state import STATE_NAMES, STATE_UNITS

ESTIMATE_TOPIC = "/twin/estimate"
FORECAST_TOPIC = "/twin/forecast"
ERROR_TOPIC = "/twin/forecast/error"
BOUNDS_TOPIC = "/twin/forecast/bounds"
STATS_TOPIC = "/twin/stats"

_SCHEMA_URL = "https://json-schema.org/draft/2020-12/schema"
_NUMBER_OR_NULL = {"type": ["number", "null"]}
_INT = {"type": "integer"}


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


def _schema(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": _SCHEMA_URL,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
    }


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
    }


_SETPOINT = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "yaw")},
    "description": "the setpoint the forecast is relative to: local NED m, yaw rad",
}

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
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 12},
            "description": "l x 12, state order x..r, local NED, yaw continuous",
        },
        "state_names": {"type": "array", "items": {"type": "string"}},
        "setpoint": _SETPOINT,
        "model_id": {"type": "string"},
        "method": {
            "type": "string",
            "description": "operator, or constant-velocity outside the operator's domain",
        },
        "end": {
            "type": "object",
            "properties": _state_properties(),
            "description": "the forecast state at t0 + horizon (the last control point)",
        },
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


BOUNDS_SCHEMA = _schema(
    "twin.ForecastBounds",
    "per component, the box spanned by the forecast's control points; the curve lies inside it",
    {
        "t0_ns": _INT,
        "horizon_s": {"type": "number"},
        "lower": {"type": "object", "properties": _state_properties()},
        "upper": {"type": "object", "properties": _state_properties()},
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


def _error_block_schema(horizons: tuple[float, ...]) -> dict[str, Any]:
    per_tau = {horizon_key(t): _NUMBER_OR_NULL for t in horizons}
    return {
        "type": ["object", "null"],
        "properties": {g: {"type": "object", "properties": per_tau} for g in ERROR_GROUPS},
    }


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
)


def jsonable(obj: Any) -> Any:
    """``obj`` with NaN/inf floats as None and numpy scalars as Python numbers (for JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj
