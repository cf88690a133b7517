"""Integrators for the closed loop: a batched fixed-step RK4 and a scipy reference.

The batched RK4 advances N initial conditions at once in component-first layout (12, N); it is
the default for data. ``solve_reference`` wraps ``scipy.integrate.solve_ivp`` for checks.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from twin.errors import ConfigError

RhsCF = Callable[[np.ndarray], np.ndarray]  # component-first: (12, N) -> (12, N)


def _check_times(t_eval: np.ndarray) -> np.ndarray:
    t = np.asarray(t_eval, dtype=float)
    if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)):
        raise ConfigError("t_eval must be a non-empty 1-D array of finite times (s)")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ConfigError("t_eval must be strictly increasing")
    return t


def rk4(rhs_cf: RhsCF, x0: np.ndarray, t_eval: np.ndarray, substeps: int = 4) -> np.ndarray:
    """Integrate ``sdot = rhs_cf(s)`` from x0 (N, 12) and sample at t_eval (K,) s -> (N, K, 12).

    Each interval between consecutive sample times is split into ``substeps`` classical RK4
    steps. ``t_eval[0]`` is the time of x0.
    """
    t = _check_times(t_eval)
    if substeps < 1:
        raise ConfigError(f"substeps must be >= 1, got {substeps}")
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2:
        raise ConfigError(f"x0 must be (N, state_dim), got shape {x0.shape}")
    s = np.ascontiguousarray(x0.T)
    out = np.empty((t.size, *s.shape))
    out[0] = s
    for k in range(1, t.size):
        h = (t[k] - t[k - 1]) / substeps
        for _ in range(substeps):
            k1 = rhs_cf(s)
            k2 = rhs_cf(s + (0.5 * h) * k1)
            k3 = rhs_cf(s + (0.5 * h) * k2)
            k4 = rhs_cf(s + h * k3)
            s = s + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        out[k] = s
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def solve_reference(
    rhs_cf: RhsCF,
    x0: np.ndarray,
    t_eval: np.ndarray,
    method: str = "DOP853",
    rtol: float = 1e-10,
    atol: float = 1e-10,
) -> np.ndarray:
    """One trajectory by ``scipy.integrate.solve_ivp``: x0 (12,) -> samples (K, 12) at t_eval."""
    from scipy.integrate import solve_ivp

    t = _check_times(t_eval)
    x0 = np.asarray(x0, dtype=float)
    sol = solve_ivp(
        lambda _t, y: rhs_cf(y),
        (t[0], t[-1]),
        x0,
        method=method,
        t_eval=t,
        rtol=rtol,
        atol=atol,
    )
    if not sol.success:
        raise RuntimeError(f"solve_ivp ({method}) failed: {sol.message}")
    return sol.y.T
