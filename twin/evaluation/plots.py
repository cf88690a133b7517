"""Figures a person would rather look at than read. matplotlib is imported lazily (Agg backend).

Functions return a ``matplotlib.figure.Figure``; the caller saves it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from twin.operator.bspline import BSplineBasis
from twin.state import STATE_NAMES, STATE_UNITS

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def flight_figure(
    t_s: np.ndarray, x: np.ndarray, setpoint_t_s: np.ndarray, setpoints: np.ndarray
) -> Figure:
    """True position, attitude and rates of a flight, with the setpoints as steps.

    ``t_s`` (K,) s, ``x`` (K, 12) our state order; ``setpoint_t_s`` (S,) activation times (s),
    ``setpoints`` (S, 4) = x, y, z (m, local NED), yaw (rad).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    sp_t = np.append(setpoint_t_s, t_s[-1])
    sp_v = np.vstack([setpoints, setpoints[-1:]])
    for i, name in enumerate("xyz"):
        (line,) = axes[0].plot(t_s, x[:, i], label=name)
        axes[0].step(sp_t, sp_v[:, i], where="post", ls="--", color=line.get_color(), lw=0.8)
    axes[0].set_ylabel("position (m, NED)")
    axes[0].legend(loc="upper right", ncol=3, fontsize=8)
    for i in range(3, 6):
        axes[1].plot(t_s, x[:, i], label=STATE_NAMES[i])
    axes[1].set_ylabel("velocity (m/s)")
    for i in range(6, 9):
        axes[2].plot(t_s, x[:, i], label=STATE_NAMES[i])
    axes[2].step(sp_t, sp_v[:, 3], where="post", ls="--", color="k", lw=0.8, label="yaw sp")
    axes[2].set_ylabel("attitude (rad)")
    for i in range(9, 12):
        axes[3].plot(t_s, x[:, i], label=STATE_NAMES[i])
    axes[3].set_ylabel("body rates (rad/s)")
    axes[3].set_xlabel("time since boot (s)")
    for ax in axes[1:]:
        ax.legend(loc="upper right", ncol=4, fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle("simulated flight: truth (solid) and setpoints (dashed)")
    fig.tight_layout()
    return fig


def spline_fit_figure(
    times_s: np.ndarray, samples: np.ndarray, basis: BSplineBasis, ctrl: np.ndarray
) -> Figure:
    """One trajectory's samples (M, 12) at ``times_s`` against its B-spline (l, 12), per component.

    The control points are drawn at their Greville abscissae (knot averages), the spline densely.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(3, 4, figsize=(13, 7), sharex=True)
    d = basis.degree
    greville = np.array([basis.knots[i + 1 : i + d + 1].mean() for i in range(basis.n_ctrl)])
    dense = np.linspace(*basis.domain, 600)
    curve = basis.evaluate(ctrl, dense)
    for j, ax in enumerate(axes.T.ravel()):
        ax.plot(times_s, samples[:, j], "k.", ms=2, label="samples")
        ax.plot(dense, curve[:, j], "C0", lw=1, label="spline")
        ax.plot(greville, ctrl[:, j], "C1o", ms=2.5, alpha=0.7, label="control points")
        ax.set_title(f"{STATE_NAMES[j]} ({STATE_UNITS[j]})", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"least-squares cubic B-spline, {basis.n_ctrl} control points per component")
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------
# evaluation figures (``twin evaluate``)


def _positive(v: np.ndarray) -> np.ndarray:
    """Values clipped away from zero for a log axis."""
    return np.maximum(np.asarray(v, dtype=float), 1e-16)


def radius_error_figure(
    radius: np.ndarray,
    rmse: dict[str, np.ndarray],
    profiles: dict[str, dict[str, list[float]]],
) -> Figure:
    """Per-trajectory RMSE vs IC radius (the paper's Fig. 1), one row per model.

    ``radius`` (N,) box-normalised, ``rmse[name]`` (N,) raw units, ``profiles[name]`` with bin
    ``centres``, ``mean`` and ``std`` (``twin.evaluation.paper.binned_profile``). Left: scatter and
    binned mean +- std; right: the RMSE histogram (the paper's profile beside the scatter).
    """
    plt = _pyplot()
    n = len(rmse)
    fig, axes = plt.subplots(
        n, 2, figsize=(9, 3.2 * n), squeeze=False, sharey="row",
        gridspec_kw={"width_ratios": [4, 1]}, layout="constrained",
    )  # fmt: skip
    for (name, e), (ax, hax) in zip(rmse.items(), axes, strict=True):
        e = _positive(e)
        ax.scatter(radius, e, s=4, alpha=0.35, color="C0", label="trajectories")
        prof = profiles[name]
        c, m, s = (np.asarray(prof[k], dtype=float) for k in ("centres", "mean", "std"))
        ok = np.isfinite(m)
        lower = np.minimum(s[ok], 0.95 * m[ok])  # keep the lower bar on a log axis
        ax.errorbar(c[ok], m[ok], yerr=[lower, s[ok]], fmt="o-", color="C3", ms=4, capsize=3,
                    label="bin mean ± std")  # fmt: skip
        ax.set_yscale("log")
        ax.set_xlabel("IC radius ‖x0 / box‖₂ (box-normalised, 12-D)")
        ax.set_ylabel("RMSE (raw units)")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="upper left")
        bins = np.logspace(np.log10(e.min()), np.log10(e.max()) + 1e-9, 30)
        hax.hist(e, bins=bins, orientation="horizontal", color="C0", alpha=0.6)
        hax.set_xlabel("count")
        hax.grid(alpha=0.3)
    fig.suptitle("error vs initial-condition radius")
    return fig


def rotation_figure(
    angles_rad: np.ndarray,
    system_dev: np.ndarray,
    model_dev: dict[str, np.ndarray],
    model_err: dict[str, np.ndarray],
    radius: np.ndarray,
) -> Figure:
    """The rotation test: deviations (A, n) vs angle (mean over ICs) and vs IC radius (n,).

    ``system_dev``: the true system's R^T F(R x0) - F(x0); ``model_dev[name]`` the model's; and
    ``model_err[name]`` its error vs the truth at each rotated IC (RMS, raw units).
    """
    plt = _pyplot()
    fig, (ax, rax) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    deg = np.degrees(angles_rad)
    ax.plot(deg, _positive(system_dev.mean(axis=1)), "k-", lw=2, label="system (RK4) deviation")
    rax.scatter(radius, _positive(system_dev.mean(axis=0)), s=6, color="k", alpha=0.5,
                label="system")  # fmt: skip
    for i, name in enumerate(model_dev):
        colour = f"C{i}"
        ax.plot(deg, _positive(model_dev[name].mean(axis=1)), "-", color=colour,
                label=f"{name}: deviation")  # fmt: skip
        ax.plot(deg, _positive(model_err[name].mean(axis=1)), "--", color=colour,
                label=f"{name}: error vs truth")  # fmt: skip
        rax.scatter(radius, _positive(model_dev[name].mean(axis=0)), s=6, color=colour,
                    alpha=0.5, label=name)  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("rotation about z (deg)")
    ax.set_ylabel("RMS of R⁻¹P(R x0) − P(x0), mean over ICs")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    rax.set_yscale("log")
    rax.set_xlabel("IC radius ‖x0 / box‖₂ (box-normalised, 12-D)")
    rax.set_ylabel("deviation, mean over angles")
    rax.grid(alpha=0.3, which="both")
    rax.legend(fontsize=7)
    fig.suptitle("rotation test (rotation about z is not a symmetry of the closed loop)")
    return fig


def ic_family_figure(
    t_s: np.ndarray,
    labels: list[str],
    colours: list[str],
    truths: list[np.ndarray],
    preds: dict[str, list[np.ndarray]],
    components: tuple[int, ...],
) -> Figure:
    """Hand-picked IC families: true trajectories (lines) and the band of the predictions.

    ``truths[f]`` (k, K, 12) per family; ``preds[name][f]`` the same per model. One row per
    state component in ``components``, one column per model.
    """
    plt = _pyplot()
    nc, nm = len(components), len(preds)
    fig, axes = plt.subplots(
        nc, nm, figsize=(5.5 * nm, 2.4 * nc), squeeze=False, sharex=True, layout="constrained"
    )
    for col, (name, fam_preds) in enumerate(preds.items()):
        for row, j in enumerate(components):
            ax = axes[row, col]
            for label, colour, y, p in zip(labels, colours, truths, fam_preds, strict=True):
                ax.fill_between(t_s, p[:, :, j].min(axis=0), p[:, :, j].max(axis=0),
                                color=colour, alpha=0.25, lw=0)  # fmt: skip
                for i, yi in enumerate(y):
                    ax.plot(t_s, yi[:, j], color=colour, lw=0.8,
                            label=label if (i == 0 and row == 0) else None)  # fmt: skip
            ax.set_ylabel(f"{STATE_NAMES[j]} ({STATE_UNITS[j]})")
            ax.grid(alpha=0.3)
        axes[0, col].set_title(f"{name}: truth (lines), predictions (bands)", fontsize=9)
        axes[-1, col].set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    return fig


def twin_run_figure(
    estimate_t_s: np.ndarray,
    estimate_x: np.ndarray,
    truth_t_s: np.ndarray,
    truth_x: np.ndarray,
    forecasts: list[tuple[float, np.ndarray]],
    horizons_s: np.ndarray,
    rmse: dict[str, np.ndarray],
    reference: str,
) -> Figure:
    """A replay at a glance: position truth/estimate with forecast paths, and error vs horizon.

    ``estimate_*`` / ``truth_*``: times (s) and states (K, 12) (truth may be empty);
    ``forecasts``: (t0 s, sampled states (M, 12) at t0 + linspace(0, T, M)) to draw;
    ``horizons_s`` (H,) and ``rmse``: method name -> position RMSE (H,) in m against
    ``reference`` ("truth" or "estimate").
    """
    plt = _pyplot()
    fig, axes = plt.subplots(
        2, 1, figsize=(10, 8), gridspec_kw={"height_ratios": [2, 1]}, constrained_layout=True
    )
    ax = axes[0]
    colors = {}
    for i, name in enumerate("xyz"):
        (line,) = ax.plot(estimate_t_s, estimate_x[:, i], lw=1.0, label=f"{name} estimate")
        colors[i] = line.get_color()
        if len(truth_t_s):
            ax.plot(truth_t_s, truth_x[:, i], color="k", lw=0.6, ls=":", alpha=0.8)
    for k, (t0, states) in enumerate(forecasts):
        tt = t0 + np.linspace(0.0, 2.5, states.shape[0])
        for i in range(3):
            ax.plot(
                tt, states[:, i], color="tab:purple", lw=0.9, alpha=0.8,
                label="forecasts (2.5 s)" if k == 0 and i == 0 else None,
            )  # fmt: skip
    if len(truth_t_s):
        ax.plot([], [], color="k", lw=0.6, ls=":", label="truth")
    ax.set_ylabel("position (m, local NED)")
    ax.set_xlabel("autopilot time (s)")
    ax.legend(loc="upper right", ncol=3, fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("estimates, truth and a sample of the twin's forecasts")
    ax = axes[1]
    for name, values in rmse.items():
        ax.plot(horizons_s, values, marker="o", label=name)
    ax.set_xlabel("forecast horizon tau (s)")
    ax.set_ylabel(f"position RMSE vs {reference} (m)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("realised forecast error (forecasts without a setpoint change)")
    return fig


#: Colours of the predictors in log-evaluation figures: the twin and the free baselines.
PREDICTOR_STYLE: dict[str, tuple[str, str]] = {
    "twin": ("tab:blue", "-"),
    "hold": ("tab:gray", ":"),
    "cv": ("tab:orange", "--"),
    "setpoint": ("tab:green", "-."),
    "physics": ("tab:purple", "-"),
}


def log_error_figure(tables: dict[str, list], title: str) -> Figure:
    """Position RMSE (m) vs horizon (s) of the twin and the baselines, one panel per split.

    ``tables``: split name -> the ``HorizonScore`` list of that split (``twin.evaluation
    .log_evaluation``); panels without pairs say so.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(tables), figsize=(4.2 * len(tables), 3.6), squeeze=False)
    for ax, (split, rows) in zip(axes[0], tables.items(), strict=True):
        taus = [h.tau_s for h in rows if h.n]
        ax.set_title(f"{split} (n at 2.5 s: {rows[-1].n})" if rows else split)
        if not taus:
            ax.text(0.5, 0.5, "no pairs", ha="center", va="center", transform=ax.transAxes)
            continue
        for name, (colour, style) in PREDICTOR_STYLE.items():
            values = [h.rmse[name] for h in rows if h.n]
            ax.plot(taus, values, style, color=colour, marker="o", ms=3, label=name)
        horizon_axes(ax)
    return finish_panels(fig, axes, title)


def horizon_axes(ax: Any) -> None:
    """A position-RMSE-vs-horizon panel's labels and grid."""
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("position RMSE (m)")
    ax.grid(alpha=0.3)


def finish_panels(fig: Figure, axes: Any, title: str) -> Figure:
    """A row of panels finished: the legend in the first, the title, a tight layout."""
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
