"""Text renderings of an evaluation: the Table I as plain text and the Markdown report."""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import pairwise

import numpy as np

from twin.evaluation.paper import Evaluation, Row
from twin.state import GROUPS


def _sci(v: float | None, std: float | None = None) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.2e}" if std is None else f"{v:.2e} ± {std:.1e}"


def _ms(v: float | None, std: float | None = None) -> str:
    if v is None:
        return "-"
    text = f"{v:.3g}" if v < 100 else f"{v:.0f}"
    return text if std is None else f"{text} ± {std:.2g}"


TABLE_COLUMNS: tuple[str, ...] = (
    "method", "params", "test MSE ± std", "position", "velocity", "attitude", "rates",
    "max |err|", "n", "ms/traj (batch)", "ms batch-1", "training", "truth",
)  # fmt: skip


def table_cells(rows: Sequence[Row]) -> list[list[str]]:
    """Table I as strings, one list per row in ``TABLE_COLUMNS`` order."""
    out = []
    for r in rows:
        g = r.group_mse or {}
        out.append([
            r.method,
            f"{r.parameters:,}" if r.parameters is not None else "-",
            _sci(r.mse, r.mse_std),
            *(_sci(g.get(k)) for k in GROUPS),
            _sci(r.max_abs),
            str(r.n_eval) if r.n_eval is not None else "-",
            f"{_ms(r.time_ms, r.time_std_ms)}" + (f" ({r.batch})" if r.batch else ""),
            _ms(r.latency_ms),
            r.budget or "-",
            r.truth or "-",
        ])  # fmt: skip
    return out


def format_table(rows: Sequence[Row]) -> str:
    """Table I as aligned plain text."""
    cells = [list(TABLE_COLUMNS), *table_cells(rows)]
    widths = [max(len(c[i]) for c in cells) for i in range(len(TABLE_COLUMNS))]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    return "\n".join([line(header), "|" + "---|" * len(header), *map(line, rows)])


def report_markdown(ev: Evaluation, figures: dict[str, str] | None = None) -> str:
    """The Markdown report: Table I, radius profile, rotation test, families; ``figures`` maps a
    figure's role ("radius", "rotation", "families") to its file name beside the report."""
    figures = figures or {}
    c = ev.context
    out = [
        "# twin evaluation",
        "",
        f"Test set: {c['n_test']} ICs, {c['n_samples']} samples over {c['horizon_s']:g} s. "
        f"torch threads: {c['torch_threads']}.",
        "",
        "## Table I (side by side with the paper)",
        "",
        markdown_table(TABLE_COLUMNS, table_cells(ev.rows)),
        "",
        *(f"- {note}" for note in c["notes"]),
        "",
        "## Error vs initial-condition radius",
        "",
        "Radius: ||x0 / box||₂ in the paper's box-normalised coordinates (12-D). Per-trajectory "
        "RMSE, mean ± std per bin:",
        "",
    ]
    for name, prof in ev.profiles.items():
        header = ["radius bin", *(f"{a:.2f}–{b:.2f}" for a, b in pairwise(prof["edges"]))]
        body = [
            ["n", *map(str, prof["count"])],
            ["RMSE", *(_sci(m, sd) for m, sd in zip(prof["mean"], prof["std"], strict=True))],
        ]  # fmt: skip
        out += [f"**{name}**", "", markdown_table(header, body), ""]
    if "radius" in figures:
        out += [f"![error vs radius]({figures['radius']})", ""]
    out += ["## Rotation test", ""]
    r = ev.rotation
    if r is None:
        out += ["(not run)", ""]
    else:
        out += [
            f"{r.radius.size} test ICs rotated about z to {r.angles_rad.size} angles in "
            f"[{r.angles_rad[0]:.3f}, {r.angles_rad[-1]:.3f}] rad; RMS over samples and "
            "components (yaw wrapped) of R⁻¹P(R x0) − P(x0). Rotation is not a symmetry of this "
            "closed loop, so the system's own deviation (RK4) is the reference.",
            "",
        ]
        body = [["system (RK4)", _sci(float(r.system_dev.mean())),
                 _sci(float(np.median(r.system_dev))), "-", "-"]]  # fmt: skip
        for name in r.model_dev:
            d, e = r.model_dev[name], r.model_err[name]
            gap = float(np.mean(np.abs(d - r.system_dev)))
            body.append([name, _sci(float(d.mean())), _sci(float(np.median(d))),
                         _sci(float(e.mean())), _sci(gap)])  # fmt: skip
        header = ["", "deviation mean", "deviation median", "error vs truth at angle",
                  "mean |model dev − system dev|"]  # fmt: skip
        out += [markdown_table(header, body), ""]
        if "rotation" in figures:
            out += [f"![rotation test]({figures['rotation']})", ""]
    out += ["## Hand-picked initial conditions", ""]
    fam = ev.families
    header = ["family", *fam.rmse]
    body = [[f.label, *(_sci(fam.rmse[m][f.name]) for m in fam.rmse)] for f in fam.families]
    out += ["RMSE vs the true trajectory (RK4), all components:", "", markdown_table(header, body)]
    if "families" in figures:
        out += ["", f"![IC families]({figures['families']})"]
    return "\n".join(out) + "\n"


__all__ = ["TABLE_COLUMNS", "format_table", "markdown_table", "report_markdown", "table_cells"]
