"""Reading a twin output MCAP back into arrays: estimates, truth, forecasts, errors, summary.

The mirror of ``mcap_twin.McapTwinSink`` (round-trip tested), for plots, reports and tests;
``non_strict_json`` counts the JSON texts of a file that a strict reader would refuse.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from twin.adapters.mcap import twin_channels as ch
from twin.adapters.mcap.mavlink_channels import TRUTH_TOPIC
from twin.errors import DataError
from twin.state import STATE_NAMES


def _state(obj: dict[str, Any], prefix: str = "") -> list[float]:
    return [np.nan if obj[prefix + n] is None else obj[prefix + n] for n in STATE_NAMES]


@dataclass
class TwinOutput:
    """A twin run as arrays (autopilot clock, ns; our state order).

    ``estimate_t_ns`` (E,), ``estimate_x`` / ``estimate_sigma`` (E, 12); ``truth_t_ns`` (K,),
    ``truth_x`` (K, 12) (empty without truth); ``forecast_t0_ns`` (F,), ``forecast_ctrl``
    (F, l, 12), ``forecast_knots`` (l + 4,); ``errors``: the ``/twin/forecast/error`` JSON
    objects; ``summary``: the final ``twin`` metadata record's summary; ``topics``: counts.
    """

    estimate_t_ns: np.ndarray
    estimate_x: np.ndarray
    estimate_sigma: np.ndarray
    truth_t_ns: np.ndarray
    truth_x: np.ndarray
    forecast_t0_ns: np.ndarray
    forecast_ctrl: np.ndarray
    forecast_knots: np.ndarray
    errors: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    topics: dict[str, int] = field(default_factory=dict)


def read_twin_output(path: str | Path, sysid: int | None = None) -> TwinOutput:
    """Reads a ``twin replay``/``twin listen`` output (CRCs validated): the primary vehicle's
    twin (the run's first vehicle, on the ``/twin/...`` topics), or that of vehicle ``sysid``
    (on ``/twin/<sysid>/...`` unless it is the primary). Truth and the summary are the run's."""
    path = Path(path)
    topics_of = {"estimate": ch.ESTIMATE_TOPIC, "forecast": ch.FORECAST_TOPIC}
    topics_of["error"] = ch.ERROR_TOPIC
    if sysid is not None and _primary_sysid(path) != sysid:
        topics_of = {k: ch.vehicle_topic(v, sysid) for k, v in topics_of.items()}
    estimate_topic, forecast_topic = topics_of["estimate"], topics_of["forecast"]
    error_topic = topics_of["error"]
    est_t, est_x, est_s, tr_t, tr_x, fc_t, fc_c = [], [], [], [], [], [], []
    knots: list[float] = []
    errors: list[dict[str, Any]] = []
    topics: dict[str, int] = {}
    summary: dict[str, Any] = {}
    try:
        with path.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for _schema, channel, message in reader.iter_messages():
                topic = channel.topic
                topics[topic] = topics.get(topic, 0) + 1
                if topic == estimate_topic:
                    obj = json.loads(message.data)
                    est_t.append(obj["t_ns"])
                    est_x.append(_state(obj))
                    est_s.append(_state(obj, "sigma_"))
                elif topic == TRUTH_TOPIC:
                    obj = json.loads(message.data)
                    tr_t.append(obj["t_ns"])
                    tr_x.append(_state(obj))
                elif topic == forecast_topic:
                    obj = json.loads(message.data)
                    fc_t.append(obj["t0_ns"])
                    fc_c.append(obj["control_points"])
                    knots = obj["knots"]
                elif topic == error_topic:
                    errors.append(json.loads(message.data))
            for record in reader.iter_metadata():
                if record.name == "twin" and "summary" in record.metadata:
                    summary = json.loads(record.metadata["summary"])
    except FileNotFoundError:
        raise DataError(f"{path} does not exist") from None
    except (McapError, ValueError, KeyError, OSError) as exc:
        raise DataError(f"{path} is not a readable twin output MCAP ({exc})") from None

    def arr(rows: list, width: int = 12) -> np.ndarray:
        return np.asarray(rows, dtype=float).reshape(-1, width)

    return TwinOutput(
        np.asarray(est_t, dtype=np.int64),
        arr(est_x),
        arr(est_s),
        np.asarray(tr_t, dtype=np.int64),
        arr(tr_x),
        np.asarray(fc_t, dtype=np.int64),
        np.asarray(fc_c, dtype=float).reshape(len(fc_c), -1, 12),
        np.asarray(knots, dtype=float),
        errors,
        summary,
        topics,
    )


def _refuse_constant(token: str) -> None:
    raise ValueError(f"{token} is not JSON")


def strict_loads(data: bytes | str) -> Any:
    """``json.loads`` as a strict reader (``JSON.parse``, a browser) parses: ``NaN``,
    ``Infinity`` and ``-Infinity`` are refused (ValueError)."""
    return json.loads(data, parse_constant=_refuse_constant)


def non_strict_json(path: str | Path) -> dict[str, int]:
    """How many JSON texts of an MCAP a strict reader refuses, by where they are: a message's
    topic, ``schema:<name>`` for a jsonschema record, ``metadata:<record>`` for a metadata
    value that holds a JSON object or array. Empty when every one parses (CRCs validated)."""
    bad: dict[str, int] = {}

    def check(where: str, data: bytes | str) -> None:
        try:
            strict_loads(data)
        except ValueError:
            bad[where] = bad.get(where, 0) + 1

    with Path(path).open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        schemas: set[int] = set()
        for schema, channel, message in reader.iter_messages():
            if schema is not None and schema.id not in schemas:
                schemas.add(schema.id)
                if schema.encoding == "jsonschema":
                    check(f"schema:{schema.name}", schema.data)
            if channel.message_encoding == "json":
                check(channel.topic, message.data)
        for record in reader.iter_metadata():
            for value in record.metadata.values():
                if value.lstrip()[:1] in ("{", "["):
                    check(f"metadata:{record.name}", value)
    return bad


def _primary_sysid(path: Path) -> int | None:
    """The system id of an output's primary vehicle (from its summary), None if unknown."""
    try:
        with path.open("rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == "twin" and "summary" in record.metadata:
                    for vehicle in json.loads(record.metadata["summary"]).get("vehicles", []):
                        if vehicle.get("primary"):
                            return int(vehicle["sysid"])
    except (OSError, McapError, ValueError, KeyError, TypeError):
        return None  # read_twin_output says what is wrong with the file
    return None


def _steady(e: dict[str, Any]) -> bool:
    return not (e["setpoint_changed"] or e.get("setpoint_stale", False))


def position_rmse(
    errors: list[dict[str, Any]], key: str, steady: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(horizons s (H,), RMSE m (H,)) of the position error in ``key`` (``vs_truth``,
    ``cv_vs_truth``, ``vs_estimate``, ``cv_vs_estimate``) over the forecasts made against the
    setpoint that stayed in effect over their horizon (``steady``) or the others; NaN where
    there is none."""
    rows = [e for e in errors if _steady(e) == steady and e.get(key)]
    if not errors:
        return np.array([]), np.array([])
    horizons = np.asarray(errors[0]["horizons_s"], dtype=float)
    keys = [ch.horizon_key(t) for t in horizons]
    if not rows:
        return horizons, np.full(len(horizons), np.nan)
    values = np.array(
        [
            [np.nan if r[key]["position"][k] is None else r[key]["position"][k] for k in keys]
            for r in rows
        ]
    )
    return horizons, np.sqrt(np.nanmean(values**2, axis=0))


def run_figure(out: TwinOutput, n_forecasts: int = 12):  # -> matplotlib Figure
    """``twin.evaluation.plots.twin_run_figure`` of a read-back run: ``n_forecasts`` evenly spread
    forecast paths, and twin vs constant-velocity error (vs truth when the log has it)."""
    from twin.evaluation.plots import twin_run_figure
    from twin.operator.bspline import BSplineBasis

    if len(out.estimate_t_ns) == 0:
        raise DataError("the output holds no estimates to plot")
    t_ref = int(out.estimate_t_ns[0])
    forecasts = []
    if len(out.forecast_t0_ns):
        basis = BSplineBasis(out.forecast_knots, 3)
        design = basis.design_matrix(np.linspace(*basis.domain, 51))
        picks = np.unique(np.linspace(0, len(out.forecast_t0_ns) - 1, n_forecasts).astype(int))
        for k in picks:
            t0 = (int(out.forecast_t0_ns[k]) - t_ref) / 1e9
            forecasts.append((t0, design @ out.forecast_ctrl[k]))
    reference = "truth" if len(out.truth_t_ns) else "estimate"
    rmse = {}
    horizons = np.array([])
    for label, key in (("twin", f"vs_{reference}"), ("constant velocity", f"cv_vs_{reference}")):
        horizons, values = position_rmse(out.errors, key)
        rmse[label] = values
    return twin_run_figure(
        (out.estimate_t_ns - t_ref) / 1e9,
        out.estimate_x,
        (out.truth_t_ns - t_ref) / 1e9,
        out.truth_x,
        forecasts,
        horizons,
        rmse,
        reference,
    )
