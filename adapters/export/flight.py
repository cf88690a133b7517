"""One flight's twin output read back for its report page (``twin report``): a ``Flight``.

The data are read with ``twin export``'s readers (this package); the hold baseline, which the
output does not record, is computed from the written estimates as the export's hold column is.
Anything that is not a readable twin output is a ``DataError``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from twin.adapters.export.decode import ForecastArrays, estimates_table, forecast_arrays
from twin.adapters.export.forecasts import realised, series_ids
from twin.adapters.export.mcap_read import Payloads, read_twin_channels
from twin.adapters.mcap.mavlink_channels import TRUTH_TOPIC
from twin.errors import DataError
from twin.evaluation.flight_report import Flight
from twin.state import STATE_NAMES

#: the measurement name of an estimate that fused nothing
_NO_MEASUREMENT = "(none)"


def _json_object(text: str | bytes | None, what: str) -> dict[str, Any]:
    if text is None:
        return {}
    try:
        obj = json.loads(text)
    except ValueError:
        raise DataError(f"{what} is not JSON") from None
    if not isinstance(obj, dict):
        raise DataError(f"{what} is not a JSON object")
    return obj


def _vehicle_summary(run: dict[str, Any], sysid: int | None) -> tuple[dict[str, Any], int | None]:
    """The summary of vehicle ``sysid`` (the primary one for None) and its sysid."""
    for vehicle in run.get("vehicles") or []:
        if isinstance(vehicle, dict) and (
            vehicle.get("sysid") == sysid if sysid is not None else vehicle.get("primary")
        ):
            return vehicle, vehicle.get("sysid")
    return run, sysid


def _truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The ``/truth/state`` times (ns) and states of a simulated log's output (empty if none)."""
    t, x = [], []
    try:
        with path.open("rb") as f:
            for _s, _c, message in make_reader(f).iter_messages(topics=[TRUTH_TOPIC]):
                obj = json.loads(message.data)
                t.append(obj["t_ns"])
                x.append([math.nan if obj[n] is None else obj[n] for n in STATE_NAMES])
    except (McapError, ValueError, KeyError, TypeError, OSError) as exc:
        raise DataError(f"{path}: unreadable {TRUTH_TOPIC} ({exc})") from None
    return np.asarray(t, dtype=np.int64), np.asarray(x, dtype=float).reshape(-1, 12)


def read_flight(path: str | Path, sysid: int | None = None) -> Flight:
    """Vehicle ``sysid``'s run (the primary vehicle's for None) from a twin output MCAP."""
    path = Path(path)
    channels = read_twin_channels(path)
    meta = channels.metadata or {}
    run = _json_object(meta.get("summary"), f"{path}: the twin record's summary")
    if not run:  # an interrupted run: its last statistics snapshot
        stats = channels.payloads.get(("stats", None))
        if stats and stats.data:
            run = _json_object(stats.data[-1], f"{path}: the last /twin/stats message")
    summary, found = _vehicle_summary(run, sysid)
    key = None if sysid is None or (summary is not run and summary.get("primary")) else sysid
    estimates = channels.payloads.get(("estimate", key))
    if estimates is None or not estimates.data:
        who = "the primary vehicle" if key is None else f"vehicle {sysid}"
        raise DataError(f"{path} holds no estimates of {who}: nothing to report")
    table = estimates_table(estimates)
    t_ns = table.column("t_ns").to_numpy()
    t0 = int(t_ns[0])
    cols = {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names}
    est_x = np.column_stack([np.asarray(cols[n], dtype=float) for n in STATE_NAMES])
    nis = np.asarray(table.column("nis").to_numpy(zero_copy_only=False), dtype=float)
    dims = table.column("nis_dim").fill_null(0).to_numpy(zero_copy_only=False).astype(int)
    names = [m or _NO_MEASUREMENT for m in table.column("measurement").to_pylist()]
    forecasts = forecast_arrays(channels.payloads.get(("forecast", key), Payloads()))
    error_data = channels.payloads.get(("error", key), Payloads()).data
    errors = [_json_object(raw, f"{path}: /twin/forecast/error message") for raw in error_data]
    truth_t, truth_x = _truth(path) if key is None else (np.zeros(0, np.int64), np.zeros((0, 12)))
    reinit = np.asarray(table.column("reinitialised").fill_null(False).to_pylist(), dtype=bool)
    est_positions = np.asarray(estimates.position, dtype=np.int64)
    with_hold(errors, forecasts, (t_ns, est_x, reinit, est_positions), truth_t, truth_x)
    record = {k: v for k, v in meta.items() if k not in ("summary", "config")}
    return Flight(
        source=path,
        sysid=found,
        t0_ns=t0,
        est_t=(t_ns - t0) / 1e9,
        est_x=est_x,
        nis=nis,
        nis_dim=dims,
        measurement=names,
        truth_t=(truth_t - t0) / 1e9,
        truth_x=truth_x,
        forecasts=forecasts,
        errors=errors,
        summary=summary,
        run=run,
        record=record,
        config=_json_object(meta.get("config"), f"{path}: the twin record's config"),
    )


def with_hold(
    errors: list[dict[str, Any]],
    fc: ForecastArrays,
    estimates: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    truth_t_ns: np.ndarray,
    truth_x: np.ndarray,
) -> None:
    """Adds to each realised-error record the hold baseline's position error at its horizons,
    ``hold_vs_estimate`` (and ``hold_vs_truth`` with truth): ``|p0 - p(t0 + tau)|`` m, ``p0``
    the first control point of the record's forecast (same ``t0_ns``), ``p`` the written
    estimates interpolated as ``twin export``'s realised columns are (within the forecast's
    series of estimates; ``estimates`` = (t_ns (E,), x (E, 12), reinitialised (E,), file
    position (E,))) or the truth interpolated linearly; null where they do not bracket it."""
    forecast_of = {t: k for k, t in enumerate(fc.t0_ns.tolist())}
    picked = [
        (r, forecast_of[r["t0_ns"]])
        for r in errors
        if r.get("t0_ns") in forecast_of and r.get("horizons_s")
    ]
    if not picked:
        return
    t_e, x_e, reinit, pos_e = estimates
    series = series_ids(t_e, reinit)
    before = np.searchsorted(pos_e, fc.position, side="right") - 1  # the last estimate before
    fc_series = series[np.maximum(before, 0)] if len(series) else np.zeros(len(fc), np.int64)
    x0 = fc.first_points()[:, 0:3]
    taus = [np.asarray(r["horizons_s"], dtype=float) for r, _ in picked]
    ks = np.concatenate([np.full(len(tau), k) for (_, k), tau in zip(picked, taus, strict=True)])
    q_ns = np.concatenate(
        [
            r["t0_ns"] + np.round(tau * 1e9).astype(np.int64)
            for (r, _), tau in zip(picked, taus, strict=True)
        ]
    )
    errs = {"hold_vs_estimate": realised(t_e, x_e, series, q_ns, fc_series[ks])[:, 0:3]}
    if len(truth_t_ns) > 1:
        errs["hold_vs_truth"] = np.column_stack(
            [
                np.interp(q_ns, truth_t_ns, truth_x[:, i], left=np.nan, right=np.nan)
                for i in range(3)
            ]
        )
    norms = {key: np.linalg.norm(ref - x0[ks], axis=1).tolist() for key, ref in errs.items()}
    at = 0
    for (record, _), tau in zip(picked, taus, strict=True):
        keys = list(((record.get("vs_estimate") or {}).get("position") or {}).keys())
        if len(keys) != len(tau):
            keys = [f"{t:g}" for t in tau.tolist()]
        for block, values in norms.items():
            row = values[at : at + len(tau)]
            record[block] = {
                "position": {
                    k: v if math.isfinite(v) else None for k, v in zip(keys, row, strict=True)
                }
            }
        at += len(tau)
