"""Figures a person would rather look at than read. matplotlib is imported lazily (Agg backend).

Functions return a ``matplotlib.figure.Figure``; the caller saves it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from twin.bspline import BSplineBasis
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
