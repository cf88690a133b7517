"""The four exported tables, built from a twin output and written as Parquet or CSV.

``estimates`` (one row per estimate), ``forecasts`` (one row per forecast and tau, see
``twin.adapters.export.forecasts``), ``errors`` (the ``/twin/forecast/error`` records) and
``stats`` (the ``/twin/stats`` snapshots), every vehicle of the run in the same table with its
``sysid``: the primary vehicle's channels are ``/twin/...``, the others' ``/twin/<sysid>/...``
(``twin_channels.vehicle_topic``); the primary's system id comes from the run's summary (null
when the output has none). Columns are named in ``columns`` and documented in docs/export.md.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from twin.adapters.export import columns as col
from twin.adapters.export.decode import (
    error_table,
    estimates_table,
    forecast_arrays,
    horizon_keys,
    stats_table,
)
from twin.adapters.export.forecasts import forecast_table, sysid_column
from twin.adapters.export.mcap_read import Payloads, TwinChannels, read_twin_channels
from twin.adapters.mcap.twin_channels import horizon_key
from twin.errors import ConfigError
from twin.state import STATE_NAMES
from twin.stream.outputs import ERROR_HORIZONS_S

FORMATS = ("parquet", "csv")
TABLES = ("estimates", "forecasts", "errors", "stats")
DEFAULT_TAU_STEP_S = 0.1
_CSV_SPLIT_ROWS = 50_000  # rows from which a CSV is formatted in two halves at once
#: (stage, done, total): ``read`` in bytes of the file, then ``write`` in tables
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class ExportSummary:
    """What one export wrote: a file and a row count per table, the vehicles, the wall time."""

    source: Path
    directory: Path
    format: str
    files: dict[str, Path]
    rows: dict[str, int]
    vehicles: list[int | None]
    seconds: float


def export_tables(
    path: str | Path,
    directory: str | Path,
    fmt: str = "parquet",
    tau_step_s: float = DEFAULT_TAU_STEP_S,
    progress: Progress | None = None,
) -> ExportSummary:
    """Reads the twin output MCAP at ``path`` and writes ``<table>.parquet`` (or ``.csv``) for
    each of ``TABLES`` into ``directory`` (created if missing)."""
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format {fmt!r}: choose {' or '.join(FORMATS)}")
    start = time.perf_counter()
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"{directory} is a file; give a folder for the tables")

    def read_progress(done: int, total: int) -> None:
        if progress is not None:
            progress("read", done, total)

    channels = read_twin_channels(path, read_progress)
    if progress is not None:
        progress("write", 0, len(TABLES))
    directory.mkdir(parents=True, exist_ok=True)
    files = {name: directory / f"{name}.{fmt}" for name in TABLES}
    write = _write_parquet if fmt == "parquet" else _write_csv
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="export") as pool:
        writes: list[Future[None]] = []

        def table_done(name: str, table: pa.Table) -> None:  # written while the rest is built
            writes.append(pool.submit(write, table, files[name]))

        tables = build_tables(channels, tau_step_s, pool, table_done)
        for done, job in enumerate(writes, 1):
            job.result()
            if progress is not None:
                progress("write", done, len(writes))
    return ExportSummary(
        source=Path(path),
        directory=directory,
        format=fmt,
        files=files,
        rows={name: t.num_rows for name, t in tables.items()},
        vehicles=list(_vehicles(channels).values()),
        seconds=time.perf_counter() - start,
    )


def _write_parquet(table: pa.Table, path: Path) -> None:
    """Snappy Parquet; dictionaries only for the string columns (a float column of distinct
    values gains nothing from one and costs the most time)."""
    strings = [f.name for f in table.schema if pa.types.is_string(f.type)]
    pq.write_table(table, path, compression="snappy", use_dictionary=strings)


def _write_csv(table: pa.Table, path: Path) -> None:
    """CSV with a header row; floats as Arrow writes them (the shortest text that reads back
    to the same double), null as an empty field, booleans as ``true``/``false``. A long table
    is formatted in two halves at once (Arrow formats without the GIL; formatting the floats
    is most of the time), written one after the other: the same bytes as one call."""
    if table.num_rows < _CSV_SPLIT_ROWS:
        pa_csv.write_csv(table, path)
        return
    half = table.num_rows // 2
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="export-csv") as pool:
        second = pool.submit(_csv_bytes, table.slice(half), False)
        first = _csv_bytes(table.slice(0, half), True)
        with path.open("wb") as f:
            f.write(first)
            f.write(second.result())


def _csv_bytes(table: pa.Table, header: bool) -> pa.Buffer:
    out = pa.BufferOutputStream()
    pa_csv.write_csv(table, out, pa_csv.WriteOptions(include_header=header))
    return out.getvalue()


def primary_sysid(metadata: dict[str, str] | None) -> int | None:
    """The system id of the run's primary vehicle from the ``twin`` record's summary: its
    ``vehicles`` entry marked primary, else the one the inputs followed; None if neither."""
    try:
        summary = json.loads((metadata or {}).get("summary") or "{}")
        for vehicle in summary.get("vehicles") or []:
            if vehicle.get("primary"):
                return int(vehicle["sysid"])
        followed = (summary.get("inputs") or {}).get("followed_sysid")
        return None if followed is None else int(followed)
    except (ValueError, TypeError, AttributeError, KeyError):
        return None


def _vehicles(channels: TwinChannels) -> dict[int | None, int | None]:
    """Topic sysid (None: the primary's /twin/... topics) -> the sysid to write, primary
    first, then the others by system id."""
    others = sorted({s for kind, s in channels.payloads if s is not None and kind != "stats"})
    found: dict[int | None, int | None] = {}
    if any(s is None for kind, s in channels.payloads if kind != "stats") or not others:
        found[None] = primary_sysid(channels.metadata)
    found.update({s: s for s in others})
    return found


def _topic(kind: str, sysid: int | None) -> str:
    name = {"estimate": "estimate", "forecast": "forecast", "error": "forecast/error"}
    name["stats"] = "stats"
    return f"/twin/{name[kind]}" if sysid is None else f"/twin/{sysid}/{name[kind]}"


def build_tables(
    channels: TwinChannels,
    tau_step_s: float,
    pool: Executor | None = None,
    table_done: Callable[[str, pa.Table], None] | None = None,
) -> dict[str, pa.Table]:
    """The four tables of a twin output, every vehicle in each. With a ``pool`` the estimates,
    errors and stats are decoded on it while this thread reads the forecasts (Arrow's readers
    and numpy release the GIL); ``table_done(name, table)`` is called as each table is done."""
    vehicles = _vehicles(channels)
    errors = [p for (kind, _), p in channels.payloads.items() if kind == "error" and p.data]
    keys = (horizon_keys(errors[0]) if errors else []) or [horizon_key(t) for t in ERROR_HORIZONS_S]
    run = pool.submit if pool is not None else _now

    def get(kind: str, topic_sysid: int | None) -> Payloads:
        return channels.payloads.get((kind, topic_sysid), Payloads())

    def vehicle_errors(topic_sysid: int | None, sysid: int | None) -> pa.Table:
        p = get("error", topic_sysid)
        return _errors_out(error_table(p, keys, _topic("error", topic_sysid)), p, sysid)

    stats_parts = [
        (_topic("stats", s), p)
        for (kind, s), p in sorted(channels.payloads.items(), key=lambda kv: _order(kv[0][1]))
        if kind == "stats"
    ]
    estimates = {
        v: run(estimates_table, get("estimate", v), _topic("estimate", v)) for v in vehicles
    }
    errors_job = run(lambda: _concat([vehicle_errors(v, s) for v, s in vehicles.items()]))
    stats_job = run(stats_table, stats_parts)
    forecasts = {v: forecast_arrays(get("forecast", v), _topic("forecast", v)) for v in vehicles}
    tables: dict[str, pa.Table] = {}

    def done(name: str, table: pa.Table) -> None:
        tables[name] = table
        if table_done is not None:
            table_done(name, table)

    est = {v: job.result() for v, job in estimates.items()}
    rows = [_estimates_out(est[v], get("estimate", v), s) for v, s in vehicles.items()]
    done("estimates", _concat(rows))
    rows = []
    for v, s in vehicles.items():
        series = _estimate_arrays(est[v], get("estimate", v))
        rows.append(forecast_table(forecasts[v], s, series, tau_step_s))
    done("forecasts", _concat(rows))
    done("errors", errors_job.result())
    done("stats", stats_job.result())
    return {name: tables[name] for name in TABLES}


def _order(sysid: int | None) -> tuple[bool, int]:
    """The primary's topics (None) first, then by system id."""
    return sysid is not None, sysid or 0


def _now(fn: Callable[..., Any], *args: Any) -> Future[Any]:
    """``fn(*args)`` run here, as a finished future (``build_tables`` without a pool)."""
    future: Future[Any] = Future()
    future.set_result(fn(*args))
    return future


def _concat(tables: list[pa.Table]) -> pa.Table:
    return pa.concat_tables(tables, promote_options="default")


def _estimates_out(est: pa.Table, p: Payloads, sysid: int | None) -> pa.Table:
    """The ``estimates`` rows of one vehicle (``columns.ESTIMATE_COLUMNS``)."""
    n = est.num_rows
    t_ns = est.column("t_ns")
    head = [
        sysid_column(sysid, n),
        pa.array(np.asarray(p.log_time_ns, dtype=np.int64)),
        t_ns,
        pa.array(t_ns.to_numpy(zero_copy_only=False) / 1e9) if n else pa.array([], pa.float64()),
    ]
    states = [est.column(name) for name in STATE_NAMES]
    sigmas = [est.column(f"sigma_{name}") for name in STATE_NAMES]
    tail = [est.column(name) for name in ("nis", "nis_dim", "measurement", "accepted")]
    tail.append(est.column("reinitialised"))
    return pa.table(head + states + sigmas + tail, names=col.ESTIMATE_COLUMNS)


def _estimate_arrays(
    est: pa.Table, p: Payloads
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns (E,), x (E, 12) NaN where null, reinitialised (E,), file position (E,))."""
    t = est.column("t_ns").to_numpy(zero_copy_only=False).astype(np.int64)
    x = np.column_stack(
        [est.column(n).to_numpy(zero_copy_only=False) for n in STATE_NAMES]
    ).reshape(-1, len(STATE_NAMES))
    reinit = est.column("reinitialised").fill_null(False).to_numpy(zero_copy_only=False)
    return t, x.astype(float), reinit.astype(bool), np.asarray(p.position, dtype=np.int64)


def _errors_out(err: pa.Table, p: Payloads, sysid: int | None) -> pa.Table:
    """The ``errors`` rows of one vehicle: ``columns.ERROR_HEAD``, then the error columns."""
    n = err.num_rows
    t0 = err.column("t0_ns")
    head: list[Any] = [
        sysid_column(sysid, n),
        pa.array(np.asarray(p.log_time_ns, dtype=np.int64)),
        t0,
        pa.array(t0.to_numpy(zero_copy_only=False) / 1e9) if n else pa.array([], pa.float64()),
        err.column("setpoint_changed"),
        err.column("setpoint_stale"),
    ]
    rest = [c for c in err.column_names if c not in ("t0_ns", "setpoint_changed", "setpoint_stale")]
    return pa.table(head + [err.column(c) for c in rest], names=col.ERROR_HEAD + rest)
