"""A vehicle's closed loop identified from its own logged flights: the gray-box route of
``twin finetune``.

The closed loop is taken to be linear in the setpoint frame, ``edot = A e`` (e: the 12-D state
relative to the setpoint, as the operator sees it). Six of its rows are kinematics and are fixed:
position rates are the velocity (``A[0:3, 3:6] = I``) and, to first order about hover, the
Euler-angle rates are the body rates (``A[6:9, 9:12] = I``). The other six rows, the
accelerations (``vdot``, ``omegadot``: what the vehicle's mass, thrust, drag and the autopilot's
cascade of gains make of an error), are fitted to the log windows by output error: the
trajectories ``expm(A t) e0`` from each window's input, at ``n_points`` times over the horizon,
against the window's label spline there, each component weighted by one over its spread, with a
small ridge toward the reference closed loop's hover linearisation (``prior``, also the start).
L-BFGS on torch's differentiable matrix exponential. The multi-step fit is what a forecast
needs: fitting derivatives (equation error) on the same windows gave a loop no better than the
prior, its fits unstable without heavy shrinkage. A fit that is not stable (an eigenvalue's real
part above ``-STABILITY_MARGIN``) falls back to the prior.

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
    (time, window) points; ``r2`` per state component, the fraction of its variance over those
    points that the rollouts explain; ``ridge`` the fit's weight toward the prior; ``slowest``
    the largest real part of a's eigenvalues (1/s, negative: stable)."""

    a: np.ndarray
    r2: dict[int, float]
    samples: int
    ridge: float
    slowest: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (for the model file)."""
        return {
            "model": "linear closed loop in the setpoint frame, kinematic rows fixed, output error",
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
    n_points: int = 10,
    ridge: float = 1e-3,
    max_windows: int = 4000,
    iterations: int = 150,
    seed: int = 0,
) -> IdentifiedLoop:
    """Fits the closed loop to windows' label control points ``ctrl`` (N, l, 12) (setpoint
    frame) on ``basis``, starting from and shrunk toward ``prior`` (12, 12): the module doc's
    output-error fit, on at most ``max_windows`` windows (a seeded choice), ``iterations`` of
    L-BFGS."""
    import torch

    ctrl = np.asarray(ctrl, dtype=float)
    prior = np.asarray(prior, dtype=float)
    if ctrl.ndim != 3 or ctrl.shape[0] == 0 or ctrl.shape[2] != STATE_DIM:
        raise ConfigError(f"need label control points (N >= 1, l, 12), got {ctrl.shape}")
    if prior.shape != (STATE_DIM, STATE_DIM):
        raise ConfigError(f"the prior must be 12 x 12, got {prior.shape}")
    ctrl = ctrl[np.all(np.isfinite(ctrl), axis=(1, 2))]
    if len(ctrl) > max_windows:
        ctrl = ctrl[np.random.default_rng(seed).choice(len(ctrl), max_windows, replace=False)]
    lo, hi = basis.domain
    times = np.linspace(lo, hi, n_points + 1)[1:]
    target = basis.evaluate(ctrl, times)  # (N, K, 12)
    spread = target.reshape(-1, STATE_DIM).std(axis=0)
    weight = 1.0 / np.where(spread > 1e-9, spread, 1.0)
    rows = list(FITTED_ROWS)
    with torch.enable_grad():
        t = torch.as_tensor(times, dtype=torch.float64)
        e0 = torch.as_tensor(ctrl[:, 0], dtype=torch.float64)
        y = torch.as_tensor(target * weight, dtype=torch.float64)
        w = torch.as_tensor(weight, dtype=torch.float64)
        fixed = torch.as_tensor(prior, dtype=torch.float64)
        start = fixed[rows].clone()
        theta = start.clone().requires_grad_(True)
        scale = float(np.mean(start.numpy() ** 2)) or 1.0
        mask = torch.zeros(STATE_DIM, STATE_DIM, dtype=torch.float64)
        mask[rows] = 1.0

        def matrix(theta: torch.Tensor) -> torch.Tensor:
            a = fixed * (1 - mask)
            return a.index_put((torch.tensor(rows),), theta)

        def loss_of(theta: torch.Tensor) -> torch.Tensor:
            phi = torch.linalg.matrix_exp(matrix(theta)[None] * t[:, None, None])  # (K, 12, 12)
            pred = torch.einsum("kij,nj->nki", phi, e0) * w
            fit = torch.mean((pred - y) ** 2)
            return fit + ridge * torch.mean((theta - start) ** 2) / scale

        opt = torch.optim.LBFGS([theta], max_iter=iterations, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = loss_of(theta)
            loss.backward()
            return loss

        opt.step(closure)
        a = matrix(theta.detach()).numpy().copy()
        phi = torch.linalg.matrix_exp(torch.as_tensor(a)[None] * t[:, None, None])
        pred = torch.einsum("kij,nj->nki", phi, e0).numpy()
    slowest = float(np.max(np.linalg.eigvals(a).real))
    if not (np.all(np.isfinite(a)) and slowest < -STABILITY_MARGIN):
        a, slowest = prior.copy(), float(np.max(np.linalg.eigvals(prior).real))
        pred = None
    explained = {}
    for k in range(STATE_DIM):
        var = float(np.var(target[..., k]))
        resid = target[..., k] - (pred[..., k] if pred is not None else 0.0)
        explained[k] = float(1.0 - np.mean(resid**2) / var) if var > 0 else 0.0
    return IdentifiedLoop(a, explained, int(target.shape[0] * target.shape[1]), ridge, slowest)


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
