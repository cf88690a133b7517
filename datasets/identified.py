"""A vehicle's closed loop identified from its own logged flights: the gray-box route of
``twin finetune``.

The closed loop is taken to be linear in the setpoint frame, ``edot = A e`` (e: the 12-D state
relative to the setpoint, as the operator sees it). Six of its rows are kinematics and are fixed:
position rates are the velocity (``A[0:3, 3:6] = I``) and, to first order about hover, the
Euler-angle rates are the body rates (``A[6:9, 9:12] = I``). The other six rows, the
accelerations (``vdot``, ``omegadot``: what the vehicle's mass, thrust, drag and the autopilot's
cascade of gains make of an error), are fitted by ridge regression on the log windows' label
splines: their values ``e(t)`` and derivatives ``edot(t)`` at ``n_points`` times over the
horizon, shrunk toward the reference closed loop's hover linearisation (``prior``) so that what
the logs do not excite stays as the reference vehicle has it. The ridge weight starts at
``ridge`` times the mean diagonal of the regressors' Gram matrix and grows tenfold until the
closed loop is stable (every eigenvalue's real part below ``-STABILITY_MARGIN``).

``identified_rows`` regenerates the paper's dataset from it: initial conditions uniform in the
paper's box, rolled out exactly (matrix exponential) and fitted to the model's B-spline, the
rows ``twin finetune --route graybox`` mixes with the windows in place of the reference closed
loop's. The identified matrix is written to the model file (``recipe.finetune.identified``), where
the physics baseline of the evaluation finds it (``PhysicsBaseline.for_model``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from twin.errors import ConfigError
from twin.operator.bspline import BSplineBasis, SplineFitter
from twin.state import PAPER_BOX, STATE_DIM

#: Rows of A fitted from the logs: the velocity and body-rate derivatives.
FITTED_ROWS: tuple[int, ...] = (3, 4, 5, 9, 10, 11)
#: The fitted closed loop must decay at least this fast (1/s) in its slowest mode.
STABILITY_MARGIN = 0.05


@dataclass(frozen=True)
class IdentifiedLoop:
    """A linear closed loop ``edot = a e`` (``a``: (12, 12), 1/s) identified from ``samples``
    (time, window) points; ``r2`` the coefficient of determination of each fitted row on them;
    ``ridge`` the weight the fit ended with; ``slowest`` the largest real part of a's
    eigenvalues (1/s, negative: stable)."""

    a: np.ndarray
    r2: dict[int, float]
    samples: int
    ridge: float
    slowest: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (for the model file)."""
        return {
            "model": "linear closed loop in the setpoint frame, kinematic rows fixed",
            "a": np.round(self.a, 8).tolist(),
            "fitted_rows": list(FITTED_ROWS),
            "r2": {str(k): round(v, 4) for k, v in self.r2.items()},
            "samples": self.samples,
            "ridge": self.ridge,
            "slowest_mode_per_s": round(self.slowest, 4),
        }


def kinematic_rows() -> np.ndarray:
    """The fixed part of A (12, 12): position rates = velocity, angle rates = body rates."""
    a = np.zeros((STATE_DIM, STATE_DIM))
    a[0:3, 3:6] = np.eye(3)
    a[6:9, 9:12] = np.eye(3)
    return a


def identify_closed_loop(
    ctrl: np.ndarray,
    basis: BSplineBasis,
    prior: np.ndarray,
    *,
    n_points: int = 26,
    ridge: float = 1e-3,
) -> IdentifiedLoop:
    """Fits the closed loop to windows' label control points ``ctrl`` (N, l, 12) (setpoint
    frame) on ``basis``, shrunk toward ``prior`` (12, 12) (see the module doc)."""
    ctrl = np.asarray(ctrl, dtype=float)
    prior = np.asarray(prior, dtype=float)
    if ctrl.ndim != 3 or ctrl.shape[0] == 0 or ctrl.shape[2] != STATE_DIM:
        raise ConfigError(f"need label control points (N >= 1, l, 12), got {ctrl.shape}")
    if prior.shape != (STATE_DIM, STATE_DIM):
        raise ConfigError(f"the prior must be 12 x 12, got {prior.shape}")
    lo, hi = basis.domain
    fine = np.linspace(lo, hi, 4 * (n_points - 1) + 1)
    e = basis.evaluate(ctrl, fine)  # (N, M, 12)
    # integral form: e(t_k) - e(0) = A int_0^t_k e, k = 1..n_points-1 (trapezoids on `fine`)
    steps = 0.5 * (e[:, 1:] + e[:, :-1]) * np.diff(fine)[None, :, None]
    area = np.concatenate([np.zeros_like(e[:, :1]), np.cumsum(steps, axis=1)], axis=1)
    at = np.arange(4, fine.size, 4)
    x = area[:, at].reshape(-1, STATE_DIM)  # (N (K - 1), 12)
    y = (e[:, at] - e[:, :1]).reshape(-1, STATE_DIM)
    keep = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
    x, y = x[keep], y[keep]
    gram = x.T @ x
    scale = float(np.trace(gram)) / STATE_DIM or 1.0
    rows = list(FITTED_ROWS)
    weight = ridge
    for _ in range(12):
        lam = weight * scale
        coef = np.linalg.solve(
            gram + lam * np.eye(STATE_DIM), x.T @ y[:, rows] + lam * prior[rows].T
        )
        a = kinematic_rows()
        a[rows] = coef.T
        slowest = float(np.max(np.linalg.eigvals(a).real))
        if slowest < -STABILITY_MARGIN:
            break
        weight *= 10.0
    else:
        a, slowest = prior.copy(), float(np.max(np.linalg.eigvals(prior).real))
    resid = y[:, rows] - x @ a[rows].T
    var = np.var(y[:, rows], axis=0)
    r2 = {
        r: float(1.0 - np.mean(resid[:, j] ** 2) / var[j]) if var[j] > 0 else 0.0
        for j, r in enumerate(rows)
    }
    return IdentifiedLoop(a, r2, int(x.shape[0]), float(weight), slowest)


def identified_rows(
    loop: IdentifiedLoop,
    n: int,
    basis: BSplineBasis,
    n_samples: int,
    seed: int = 0,
    box: np.ndarray = PAPER_BOX,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's dataset regenerated from the identified loop: ``n`` initial conditions
    (n, 12) uniform in ``box`` (seeded) and their trajectories' control points (n, l, 12) on
    ``basis``, sampled at ``n_samples`` points, fitted with the first point pinned to x0."""
    from scipy.linalg import expm

    from twin.datasets.sampling import sample_initial_conditions

    lo, hi = basis.domain
    times = np.linspace(lo, hi, n_samples)
    x0 = sample_initial_conditions(n, seed, box)
    phi = np.stack([expm(loop.a * float(tk)) for tk in times])  # (K, 12, 12)
    states = np.einsum("kij,nj->nki", phi, x0)  # (n, K, 12)
    ctrl = SplineFitter(basis, times).fit(states, initial=x0)
    return x0, ctrl


__all__ = ["FITTED_ROWS", "IdentifiedLoop", "identified_rows", "identify_closed_loop"]
