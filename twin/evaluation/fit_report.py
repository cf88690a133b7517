"""The report of a fine-tuning: the base and the fine-tuned model on the same validation
flights, per horizon, beside every simple baseline (``twin finetune`` prints it and writes the
PNG; ``twin evaluate MODEL --logs`` gives the same scores for any one model).

Both models forecast at the same times from the same estimates (the forecaster's rate and
domain do not depend on the model), so their pairs are the same; the baselines come from the
base model's run.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from twin.evaluation.log_evaluation import HorizonScore
from twin.evaluation.plots import PREDICTOR_STYLE, _pyplot, finish_panels, horizon_axes

#: The splits the report shows.
SPLITS = ("held", "changed", "all")


def fit_table(base: Sequence[HorizonScore], tuned: Sequence[HorizonScore]) -> str:
    """One line per horizon: n, the base's and the fine-tuned model's RMSE (m), hold, constant
    velocity, setpoint, the physics rollout, the best baseline over the fine-tuned model and its
    95 % band, and the fine-tuned model over the base."""
    head = (
        f"{'tau':>5s} {'n':>6s} {'base':>8s} {'tuned':>8s} {'hold':>8s} {'cv':>8s} "
        f"{'setpoint':>8s} {'physics':>8s} {'best/tuned':>10s} {'95% band':>15s} "
        f"{'tuned/base':>10s}"
    )
    lines = [head]
    for b, t in zip(base, tuned, strict=True):
        if not t.n:
            continue
        band = f"[{t.ratio_low:5.2f}, {t.ratio_high:5.2f}]"
        r = t.rmse
        lines.append(
            f"{t.tau_s:5.1f} {t.n:6d} {b.rmse['twin']:8.3f} {r['twin']:8.3f} {r['hold']:8.3f} "
            f"{r['cv']:8.3f} {r['setpoint']:8.3f} {r['physics']:8.3f} {t.ratio:10.2f} {band:>15s} "
            f"{r['twin'] / b.rmse['twin']:10.2f}"
        )
    return "\n".join(lines)


def fit_figure(
    tables: dict[str, tuple[Sequence[HorizonScore], Sequence[HorizonScore]]], title: str
) -> Any:
    """Position RMSE (m) vs horizon (s), one panel per split: the fine-tuned model, the base
    (thin) and the baselines. ``tables``: split -> (base rows, fine-tuned rows)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(tables), figsize=(4.2 * len(tables), 3.6), squeeze=False)
    for ax, (split, (base, tuned)) in zip(axes[0], tables.items(), strict=True):
        rows = [(b, t) for b, t in zip(base, tuned, strict=True) if t.n]
        ax.set_title(f"{split} (n at 2.5 s: {tuned[-1].n if tuned else 0})")
        if not rows:
            ax.text(0.5, 0.5, "no pairs", ha="center", va="center", transform=ax.transAxes)
            continue
        taus = [t.tau_s for _, t in rows]
        colour, style = PREDICTOR_STYLE["twin"]
        ax.plot(taus, [t.rmse["twin"] for _, t in rows], style, color=colour, marker="o", ms=3,
                label="fine-tuned")  # fmt: skip
        ax.plot(taus, [b.rmse["twin"] for b, _ in rows], style, color=colour, alpha=0.4, lw=1,
                label="base")  # fmt: skip
        for name in ("hold", "cv", "setpoint", "physics"):
            colour, style = PREDICTOR_STYLE[name]
            ax.plot(taus, [t.rmse[name] for _, t in rows], style, color=colour, label=name)
        horizon_axes(ax)
    return finish_panels(fig, axes, title)


__all__ = ["SPLITS", "fit_figure", "fit_table"]
