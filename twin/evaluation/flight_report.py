"""One flight's twin output as a self-contained HTML page (``twin report``).

The page has inline CSS and its figures embedded as base64 PNG (matplotlib, Agg); no script, no
external resource. Sections: the trajectory with a sample of forecast splines (top view and
altitude), the realised error vs horizon of the twin and the constant-velocity and hold
baselines, the
estimator's consistency (NIS against its chi-square band), counts and rates, the model card.
The page is drawn from a ``Flight`` (plain arrays and records); reading one from a twin output
MCAP is the adapters' work (``twin.adapters.export.flight.read_flight``).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: the chi-square band drawn around the NIS (two-sided, this probability inside)
NIS_BAND = 0.95
#: error blocks of the realised-error records: (record key, method, reference)
ERROR_KEYS = (
    ("vs_truth", "twin", "truth"),
    ("cv_vs_truth", "cv", "truth"),
    ("vs_estimate", "twin", "estimate"),
    ("cv_vs_estimate", "cv", "estimate"),
)
#: the hold baseline's blocks, which the reader (``read_flight``) adds to each record (position
#: only): the output records the twin and constant velocity, not hold
HOLD_KEYS = (("hold_vs_truth", "hold", "truth"), ("hold_vs_estimate", "hold", "estimate"))
GROUP_UNITS = {"position": "m", "velocity": "m/s", "attitude": "rad", "rates": "rad/s"}
_METHOD_STYLE = {
    "twin": ("tab:blue", "-"),
    "cv": ("tab:orange", "--"),
    "hold": ("tab:gray", ":"),
}
_METHOD_NAMES = {"twin": "twin", "cv": "constant velocity", "hold": "hold"}


@dataclass
class Flight:
    """One vehicle's run read back: times in s since the first estimate (autopilot clock).

    ``est_x`` (E, 12) our state order; ``nis`` (E,) NaN where an estimate fused nothing,
    ``nis_dim`` (E,), ``measurement`` (E,) the fused measurement's name; ``forecasts`` the
    forecasts as ``twin export`` decodes them (``t0_ns`` (F,), control points, knots);
    ``truth_*`` empty without truth; ``errors`` the realised-error records, each with the
    hold baseline's position error added (``with_hold``); ``summary`` the vehicle's summary
    (the run's where it has no per-vehicle one); ``run`` the run's summary; ``record`` the
    ``twin`` metadata record's plain fields; ``config`` its configuration.
    """

    source: Path
    sysid: int | None
    t0_ns: int
    est_t: np.ndarray
    est_x: np.ndarray
    nis: np.ndarray
    nis_dim: np.ndarray
    measurement: list[str]
    truth_t: np.ndarray
    truth_x: np.ndarray
    forecasts: Any
    errors: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    run: dict[str, Any] = field(default_factory=dict)
    record: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)


# -- numbers ----------------------------------------------------------------------------------


def forecast_paths(
    flight: Flight, n: int, samples: int = 41
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` forecasts evenly spread over the run as (times s (M,), states (M, 12)) sampled on
    their own knots."""
    from twin.operator.bspline import BSplineBasis

    fc = flight.forecasts
    if len(fc) == 0 or n <= 0:
        return []
    paths = []
    for k in np.unique(np.linspace(0, len(fc) - 1, n).round().astype(int)).tolist():
        basis = BSplineBasis(fc.knot_vectors[fc.knot_id[k]], int(fc.degree[k]))
        tau = np.linspace(*basis.domain, samples)
        ctrl = fc.control_points[fc.ctrl_offsets[k] : fc.ctrl_offsets[k + 1]]
        t0 = (int(fc.t0_ns[k]) - flight.t0_ns) / 1e9
        paths.append((t0 + tau, basis.design_matrix(tau) @ ctrl))
    return paths


def _steady(record: dict[str, Any]) -> bool:
    return not (record.get("setpoint_changed") or record.get("setpoint_stale"))


def error_curves(flight: Flight) -> tuple[np.ndarray, dict[str, dict[str, Any]]]:
    """Horizons (H,) s and, per split (``steady``, ``changed``), the forecasts' ``count`` and
    ``<method>_vs_<reference>`` -> group -> RMSE (H,): the summary's own, else computed from
    the realised-error records (RMS over the forecasts; NaN where there is none). The hold
    baseline (``hold_vs_<reference>``, position only) comes from the records in both cases."""
    own = flight.summary.get("error_summary")
    if isinstance(own, dict) and own.get("horizons_s"):
        horizons = np.asarray(own["horizons_s"], dtype=float)
        splits = {split: dict(own.get(split) or {}) for split in ("steady", "changed")}
        keys: tuple[tuple[str, str, str], ...] = HOLD_KEYS
    elif flight.errors:
        horizons = np.asarray(flight.errors[0].get("horizons_s", []), dtype=float)
        splits = {"steady": {}, "changed": {}}
        keys = ERROR_KEYS + HOLD_KEYS
    else:
        return np.zeros(0), {}
    for split, steady in (("steady", True), ("changed", False)):
        rows = [e for e in flight.errors if _steady(e) == steady]
        out = splits[split]
        out.setdefault("count", len(rows))
        for key, method, reference in keys:
            blocks = [r[key] for r in rows if isinstance(r.get(key), dict)]
            if not blocks:
                continue
            out[f"{method}_vs_{reference}"] = {
                group: _rms([list((b.get(group) or {}).values()) for b in blocks], len(horizons))
                for group in GROUP_UNITS
                if any(group in b for b in blocks)
            }
    return horizons, splits


def _rms(rows: list[list[Any]], width: int) -> list[float]:
    values = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        for j, v in enumerate(row[:width]):
            values[i, j] = math.nan if v is None else float(v)
    with np.errstate(all="ignore"):
        counts = np.sum(np.isfinite(values), axis=0)
        total = np.nansum(values**2, axis=0)
    return np.where(counts > 0, np.sqrt(total / np.maximum(counts, 1)), np.nan).tolist()


@dataclass
class NisStats:
    """NIS of one measurement kind: its degrees of freedom, the count, the mean and the share
    inside the ``NIS_BAND`` chi-square interval."""

    measurement: str
    dof: int
    n: int
    mean: float
    inside: float
    band: tuple[float, float]


def nis_stats(flight: Flight) -> list[NisStats]:
    """Per measurement kind (most frequent first), the NIS of its estimates with one dof."""
    from twin.stream.chi2 import chi2_ppf

    kinds: dict[str, list[int]] = {}
    for i, (name, dim) in enumerate(zip(flight.measurement, flight.nis_dim, strict=True)):
        if dim > 0 and np.isfinite(flight.nis[i]):
            kinds.setdefault(name, []).append(i)
    out = []
    for name, idx in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
        dims = flight.nis_dim[idx]
        dof = int(np.bincount(dims).argmax())
        values = flight.nis[idx][dims == dof]
        lo, hi = chi2_ppf((1 - NIS_BAND) / 2, dof), chi2_ppf((1 + NIS_BAND) / 2, dof)
        share = float(np.mean((values >= lo) & (values <= hi)))
        out.append(NisStats(name, dof, len(values), float(np.mean(values)), share, (lo, hi)))
    return out


# -- figures ----------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory_figure(flight: Flight, n_forecasts: int = 8) -> Figure:
    """Top view (east vs north) and altitude vs time: estimates, truth, forecast splines."""
    plt = _pyplot()
    fig, (top, alt) = plt.subplots(
        1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1, 1.5]}, constrained_layout=True
    )
    x = flight.est_x
    top.plot(x[:, 1], x[:, 0], color="tab:blue", lw=1.2, label="estimate")
    alt.plot(flight.est_t, -x[:, 2], color="tab:blue", lw=1.2, label="estimate")
    if len(flight.truth_t):
        tx = flight.truth_x
        top.plot(tx[:, 1], tx[:, 0], color="k", lw=0.7, ls=":", label="truth")
        alt.plot(flight.truth_t, -tx[:, 2], color="k", lw=0.7, ls=":", label="truth")
    for k, (t, states) in enumerate(forecast_paths(flight, n_forecasts)):
        label = "forecasts" if k == 0 else None
        top.plot(states[:, 1], states[:, 0], color="tab:purple", lw=1.0, alpha=0.85, label=label)
        top.plot(states[0, 1], states[0, 0], "o", color="tab:purple", ms=3)
        alt.plot(t, -states[:, 2], color="tab:purple", lw=1.0, alpha=0.85, label=label)
    sp = flight.forecasts.setpoint
    if len(sp):
        sp = np.unique(sp[np.all(np.isfinite(sp[:, :3]), axis=1), :3], axis=0)
        top.plot(sp[:, 1], sp[:, 0], "x", color="tab:green", ms=7, mew=2, label="setpoints")
    top.plot(x[0, 1], x[0, 0], "s", color="tab:blue", ms=5)
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_aspect("equal", adjustable="datalim")
    top.set_title("top view")
    alt.set_xlabel("time since the first estimate (s)")
    alt.set_ylabel("altitude, -z (m)")
    alt.set_title("altitude")
    for ax in (top, alt):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    return fig


def error_figure(horizons: np.ndarray, splits: dict[str, dict[str, Any]]) -> Figure:
    """Position RMSE vs horizon, twin, constant velocity and hold, one panel per split."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True, squeeze=False)
    titles = {"steady": "setpoint held over the horizon", "changed": "setpoint changed"}
    for ax, (split, title) in zip(axes[0], titles.items(), strict=True):
        block = splits.get(split) or {}
        ax.set_title(f"{title} ({block.get('count', 0)} forecasts)", fontsize=10)
        drawn = False
        for method, (colour, style) in _METHOD_STYLE.items():
            for reference, marker, alpha in (("truth", "o", 1.0), ("estimate", "s", 0.55)):
                values = (block.get(f"{method}_vs_{reference}") or {}).get("position")
                if values is None or not np.any(np.isfinite(np.asarray(values, dtype=float))):
                    continue
                name = _METHOD_NAMES[method]
                ax.plot(
                    horizons, np.asarray(values, dtype=float), style, color=colour,
                    marker=marker, ms=4, alpha=alpha, label=f"{name} vs {reference}",
                )  # fmt: skip
                drawn = True
        if drawn:
            ax.set_yscale("log")
            _plain_log_ticks(ax)
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no forecasts", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlabel("forecast horizon tau (s)")
        ax.set_ylabel("position RMSE (m)")
        ax.grid(alpha=0.3, which="both")
    return fig


def _plain_log_ticks(ax: Any) -> None:
    """Log-axis tick labels as plain numbers (0.2, not 2 x 10^-1)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def nis_figure(flight: Flight, stats: Sequence[NisStats]) -> Figure:
    """NIS over time, one panel per measurement kind, with its chi-square band and dof line."""
    plt = _pyplot()
    rows = max(1, len(stats))
    fig, axes = plt.subplots(
        rows, 1, figsize=(10, 1.2 + 2.0 * rows), sharex=True, constrained_layout=True,
        squeeze=False,
    )  # fmt: skip
    names = np.asarray(flight.measurement)
    for ax, s in zip(axes[:, 0], stats, strict=False):
        pick = (names == s.measurement) & (flight.nis_dim == s.dof) & np.isfinite(flight.nis)
        values = np.maximum(flight.nis[pick], 1e-3)
        ax.axhspan(*s.band, color="tab:green", alpha=0.18, lw=0, label=f"{NIS_BAND:.0%} band")
        ax.axhline(s.dof, color="tab:green", lw=1.0, ls="--", label=f"dof = {s.dof}")
        ax.plot(flight.est_t[pick], values, ".", color="tab:blue", ms=3, label="NIS")
        ax.set_yscale("log")
        ax.set_ylabel("NIS")
        ax.set_title(
            f"{s.measurement}: mean {s.mean:.2f} (dof {s.dof}), {s.inside:.0%} inside", fontsize=10
        )
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="upper right", ncol=3)
    if not stats:
        axes[0, 0].text(0.5, 0.5, "no fused measurement has a NIS", ha="center", va="center")
    axes[-1, 0].set_xlabel("time since the first estimate (s)")
    return fig


def png_base64(fig: Figure, dpi: int = 100) -> str:
    """The figure as a base64 PNG (and closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


# -- the page ---------------------------------------------------------------------------------

CSS = """
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #222;
  background: #fafafa; margin: 0; }
main { max-width: 1040px; margin: 0 auto; padding: 16px 20px 40px; background: #fff; }
h1 { font-size: 24px; margin: 8px 0 4px; }
h2 { font-size: 18px; margin: 28px 0 8px; padding-bottom: 4px; border-bottom: 1px solid #ddd; }
p.sub { color: #555; margin: 0 0 12px; }
figure { margin: 8px 0; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { color: #555; font-size: 13px; }
table { border-collapse: collapse; margin: 8px 0; font-size: 13px; }
th, td { padding: 3px 10px; border-bottom: 1px solid #eee; text-align: right; }
th:first-child, td:first-child { text-align: left; }
thead th { background: #f0f0f0; }
.cards { display: flex; flex-wrap: wrap; gap: 10px; margin: 10px 0; }
.card { border: 1px solid #ddd; border-radius: 6px; padding: 6px 12px; min-width: 120px; }
.card b { display: block; font-size: 18px; }
.card span { color: #666; font-size: 12px; }
.grid { display: flex; flex-wrap: wrap; gap: 24px; align-items: flex-start; }
"""


def _e(value: Any) -> str:
    return html.escape(str(value))


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return "–" if not math.isfinite(value) else f"{value:.{digits}g}"
    return str(value)


def _table(head: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    th = "".join(f"<th>{_e(h)}</th>" for h in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{_e(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    attr = f' class="{cls}"' if cls else ""
    return f"<table{attr}><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _figure(b64: str, ident: str, caption: str) -> str:
    return (
        f'<figure id="fig-{ident}"><img alt="{_e(caption)}" src="data:image/png;base64,{b64}">'
        f"<figcaption>{_e(caption)}</figcaption></figure>"
    )


def _per_s(count: Any, span: float) -> float | None:
    return count / span if isinstance(count, int | float) and span > 0 else None


def _counts(flight: Flight) -> str:
    """The counts-and-rates section's tables."""
    s, run = flight.summary, flight.run
    span = float(s.get("autopilot_span_s") or run.get("autopilot_span_s") or 0.0)
    inputs = run.get("inputs") or {}
    rows: list[list[Any]] = [
        ["input messages", inputs.get("messages", inputs.get("decoded")), None],
        ["estimates", s.get("estimates"), None],
        ["estimates written", s.get("estimates_written"), None],
        ["forecasts", s.get("forecasts"), None],
        ["realised-error records", s.get("errors"), None],
    ]
    for row in rows:
        row[2] = _per_s(row[1], span)
    run_rows = [
        ["autopilot span (s)", span],
        ["wall time (s)", run.get("wall_s")],
        ["times real time", run.get("x_realtime")],
        ["status", run.get("status")],
        ["processing p50 / p99 (µs)", _pair(s.get("processing"))],
        ["latency p50 / p99 (µs)", _pair(s.get("latency"))],
    ]
    problems = [
        [k.replace("_", " "), v]
        for k, v in inputs.items()
        if isinstance(v, int)
        and v
        and k not in ("decoded", "messages", "vehicles", "followed_sysid")
    ]
    by_type = sorted((inputs.get("by_type") or {}).items(), key=lambda kv: -kv[1])
    msg_rows = [[name, n, _per_s(n, span)] for name, n in by_type]
    est = s.get("estimator") or {}
    kinds = sorted({k.split(".")[0] for k in est if "." in k})
    est_rows = [
        [k, est.get(f"{k}.seen"), est.get(f"{k}.fused"), est.get(f"{k}.rejected")]
        for k in kinds
        if est.get(f"{k}.seen")
    ]
    tracker = s.get("tracker") or {}
    track_rows = [[k.replace("_", " "), v] for k, v in tracker.items() if isinstance(v, int)]
    return (
        '<div class="grid">'
        + _table(["count", "n", "per s"], rows, "counts")
        + _table(["run", ""], run_rows)
        + (_table(["input problem", "n"], problems) if problems else "")
        + '</div><div class="grid">'
        + _table(["MAVLink message", "n", "Hz"], msg_rows)
        + _table(["measurement", "seen", "fused", "rejected"], est_rows)
        + _table(["error tracker", "n"], track_rows)
        + "</div>"
    )


def _pair(latency: Any) -> str:
    if not isinstance(latency, dict) or latency.get("p50_us") is None:
        return "–"
    p50, p99 = latency.get("p50_us"), latency.get("p99_us") or math.nan
    return f"{p50:,.0f} / {p99:,.0f}"


def _error_table(horizons: np.ndarray, splits: dict[str, dict[str, Any]]) -> str:
    """The steady split's RMSE per group, method and reference, one column per horizon."""
    block = splits.get("steady") or {}
    rows = []
    keys = ("twin_vs_truth", "cv_vs_truth", "hold_vs_truth")
    for key in (*keys, *(k.replace("truth", "estimate") for k in keys)):
        groups = block.get(key) or {}
        for group, unit in GROUP_UNITS.items():
            if group in groups:
                values = [_fmt(v) for v in groups[group]]
                rows.append([key.replace("_", " "), f"{group} ({unit})", *values])
    head = ["RMSE, setpoint held", "group", *[f"τ = {t:g} s" for t in horizons]]
    return _table(head, rows, "errors") if rows else "<p>No realised errors in this output.</p>"


def _model_card(flight: Flight) -> str:
    """The model card: the model, the run's software and the forecaster's settings."""
    fc = flight.forecasts
    methods: dict[str, int] = {}
    for m in fc.method.to_pylist():
        methods[m or "?"] = methods.get(m or "?", 0) + 1
    ids = sorted({m for m in fc.model_id.to_pylist() if m})
    n_ctrl = int(np.diff(fc.ctrl_offsets)[0]) if len(fc) else None
    rows = [
        ["model id", flight.record.get("model_id") or flight.run.get("model_id") or ", ".join(ids)],
        ["model file", flight.record.get("model")],
        ["twin version", flight.record.get("version")],
        ["input", flight.record.get("input") or flight.run.get("source")],
        ["forecast horizon (s)", float(fc.horizon_s[0]) if len(fc) else None],
        ["spline degree", int(fc.degree[0]) if len(fc) else None],
        ["control points per state", n_ctrl],
        ["forecasts by method", ", ".join(f"{k}: {v}" for k, v in methods.items()) or "–"],
    ]
    if flight.sysid is not None:
        rows.insert(0, ["vehicle (sysid)", flight.sysid])
    config = flight.config.get("forecaster") or {}
    conf_rows = [[k.replace("_", " "), v] for k, v in config.items()]
    pipeline = flight.config.get("pipeline") or {}
    conf_rows += [[k.replace("_", " "), v] for k, v in pipeline.items()]
    return (
        '<div class="grid">'
        + _table(["model", ""], rows, "model")
        + (_table(["forecaster and pipeline", ""], conf_rows) if conf_rows else "")
        + "</div>"
    )


def _nis_table(stats: Sequence[NisStats]) -> str:
    rows = [
        [s.measurement, s.dof, s.n, s.mean, f"{s.band[0]:.3g} – {s.band[1]:.3g}", f"{s.inside:.1%}"]
        for s in stats
    ]
    head = ["measurement", "dof", "n", "mean NIS", f"{NIS_BAND:.0%} band", "inside"]
    return _table(head, rows, "nis")


def render_html(flight: Flight, n_forecasts: int = 8) -> str:
    """The report page of one flight (self-contained HTML)."""
    horizons, splits = error_curves(flight)
    stats = nis_stats(flight)
    figures = {
        "trajectory": png_base64(trajectory_figure(flight, n_forecasts)),
        "error": png_base64(error_figure(horizons, splits)),
        "nis": png_base64(nis_figure(flight, stats)),
    }
    s, run = flight.summary, flight.run
    model_id = flight.record.get("model_id") or run.get("model_id") or "?"
    span = s.get("autopilot_span_s") or run.get("autopilot_span_s")
    steady = (splits.get("steady") or {}).get("twin_vs_truth") or (splits.get("steady") or {}).get(
        "twin_vs_estimate"
    )
    last = (steady or {}).get("position") or [None]
    cards = [
        ("flight", f"{_fmt(span)} s"),
        ("estimates", _fmt(s.get("estimates", len(flight.est_t)))),
        ("forecasts", _fmt(s.get("forecasts", len(flight.forecasts)))),
        ("error records", _fmt(s.get("errors", len(flight.errors)))),
        (
            f"position RMSE at {horizons[-1]:g} s" if len(horizons) else "RMSE",
            f"{_fmt(last[-1])} m",
        ),
        ("model", model_id),
    ]
    title = f"twin report: {flight.source.name}"
    vehicle = "" if flight.sysid is None else f", vehicle {flight.sysid}"
    truth = "truth" if len(flight.truth_t) else "the estimates (no truth in this log)"
    parts = [
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}'
        f"</title><style>{CSS}</style></head><body><main>",
        f'<h1>{_e(title)}</h1><p class="sub">{_e(run.get("source") or flight.source)}'
        f"{_e(vehicle)} · status {_e(run.get('status', 'unknown'))}</p>",
        '<section id="overview"><div class="cards">'
        + "".join(f'<div class="card"><b>{_e(v)}</b><span>{_e(k)}</span></div>' for k, v in cards)
        + "</div></section>",
        '<section id="trajectory"><h2>Trajectory and forecasts</h2>',
        _figure(
            figures["trajectory"],
            "trajectory",
            f"Estimates, truth where the log has it, and {n_forecasts} of the "
            f"{len(flight.forecasts)} forecast splines (2.5 s each).",
        ),
        "</section>",
        '<section id="error"><h2>Error vs horizon</h2>',
        _figure(
            figures["error"],
            "error",
            "Realised position error of the twin's forecasts and of the constant-velocity and "
            f"hold (the position kept) baselines, against {truth}.",
        ),
        _error_table(horizons, splits),
        "</section>",
        '<section id="consistency"><h2>Estimator consistency (NIS)</h2>',
        _figure(
            figures["nis"],
            "nis",
            f"Normalised innovation squared of each fused measurement, with the {NIS_BAND:.0%} "
            "chi-square band of its degrees of freedom; a consistent filter keeps about that "
            "share inside and a mean near the dof.",
        ),
        _nis_table(stats),
        "</section>",
        '<section id="counts"><h2>Counts and rates</h2>',
        _counts(flight),
        "</section>",
        '<section id="model"><h2>Model card</h2>',
        _model_card(flight),
        "</section></main></body></html>",
    ]
    return "\n".join(parts)


def write_report(flight: Flight, output: str | Path, n_forecasts: int = 8) -> Path:
    """Writes ``flight``'s report page to ``output``; returns the page's path."""
    page = render_html(flight, n_forecasts)
    out = Path(output)
    out.write_text(page, encoding="utf-8")
    return out
