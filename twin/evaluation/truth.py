"""The truth of accuracy figures: an independent high-accuracy solve of each initial condition.

Table I's accuracy rows (the models' test MSE and the ODE baselines) are measured against
trajectories from a ``ReferenceSolver``: scipy ``solve_ivp`` with a high-order method at tight
tolerances (DOP853 at rtol = atol = 1e-10 by default), one call per IC. It is never one of the
compared methods: its tolerances must be at most ``MAX_TOLERANCE``, tighter than any baseline
(RK45 at 1e-3, LSODA at 1e-8), and it is not the batched RK4 that made the test set's samples.
States follow ``twin.state`` (local NED, ZYX Euler angles, FRD body rates, SI units).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from twin.errors import ConfigError
from twin.state import STATE_DIM
from twin.vehicle.integrate import RhsCF, solve_reference

#: A reference solve must be at least this tight (rtol and atol).
MAX_TOLERANCE = 1e-9

#: scipy ``solve_ivp`` methods a reference may use.
METHODS: tuple[str, ...] = ("DOP853", "Radau", "BDF", "LSODA", "RK45", "RK23")


@dataclass(frozen=True)
class ReferenceSolver:
    """scipy ``solve_ivp`` with ``method`` at ``rtol`` / ``atol`` (both <= ``MAX_TOLERANCE``)."""

    method: str = "DOP853"
    rtol: float = 1e-10
    atol: float = 1e-10

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown reference method {self.method!r}; one of {METHODS}")
        for name in ("rtol", "atol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= MAX_TOLERANCE):
                raise ConfigError(
                    f"a reference solve needs 0 < {name} <= {MAX_TOLERANCE:g} (tighter than "
                    f"every compared method), got {v:g}"
                )

    @property
    def label(self) -> str:
        """A description, e.g. 'scipy DOP853 rtol=1e-10 atol=1e-10, per IC'."""
        return f"scipy {self.method} rtol={self.rtol:g} atol={self.atol:g}, per IC"

    @property
    def short(self) -> str:
        """A table cell, e.g. 'DOP853 1e-10'."""
        tol = f"{self.rtol:g}" if self.rtol == self.atol else f"{self.rtol:g}/{self.atol:g}"
        return f"{self.method} {tol}"

    def truth(
        self,
        rhs_cf: RhsCF,
        x0: np.ndarray,
        t_eval: np.ndarray,
        workers: int = 1,
        progress: Callable[[int, int], None] | None = None,
    ) -> Truth:
        """The reference trajectories of x0 (N, 12) at t_eval (K,) s, with their provenance."""
        x0 = np.array(x0, dtype=float)
        t_eval = np.array(t_eval, dtype=float)
        traj = self.solve(rhs_cf, x0, t_eval, workers, progress)
        return Truth(x0=x0, t_eval=t_eval, trajectories=traj, solver=self)

    def solve(
        self,
        rhs_cf: RhsCF,
        x0: np.ndarray,
        t_eval: np.ndarray,
        workers: int = 1,
        progress: Callable[[int, int], None] | None = None,
    ) -> np.ndarray:
        """Trajectories (N, K, 12) float64 from x0 (N, 12), sampled at t_eval (K,) s.

        ``workers`` > 1 spreads the ICs over spawned processes (``rhs_cf`` must pickle, and a
        calling script needs the ``if __name__ == "__main__":`` guard); the result does not
        depend on it. ``progress(done, total)`` is called as ICs complete.
        """
        x0 = np.asarray(x0, dtype=float)
        t_eval = np.asarray(t_eval, dtype=float)
        if x0.ndim != 2 or x0.shape[1] != STATE_DIM:
            raise ConfigError(f"initial conditions must be (N, {STATE_DIM}), got {x0.shape}")
        if int(workers) != workers or workers < 1:
            raise ConfigError(f"workers must be a positive integer, got {workers}")
        n = x0.shape[0]
        out = np.empty((n, t_eval.size, STATE_DIM))
        if n == 0:
            return out
        parts = np.array_split(np.arange(n), min(n, 4 * int(workers)))
        done = 0
        if workers == 1 or len(parts) == 1:
            for idx in parts:
                out[idx] = _solve_chunk(self, rhs_cf, x0[idx], t_eval)
                done += idx.size
                if progress:
                    progress(done, n)
            return out
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        try:
            with ProcessPoolExecutor(int(workers), mp_context=ctx) as pool:
                futures = [
                    pool.submit(_solve_chunk, self, rhs_cf, x0[idx], t_eval) for idx in parts
                ]
                for idx, fut in zip(parts, futures, strict=True):
                    out[idx] = fut.result()
                    done += idx.size
                    if progress:
                        progress(done, n)
        except BrokenProcessPool:
            raise ConfigError(
                "worker processes could not start: call this from a script file under "
                "`if __name__ == '__main__':` (workers are spawned), or use workers=1"
            ) from None
        return out


@dataclass(frozen=True, eq=False)
class Truth:
    """Reference trajectories (N, K, 12) of ICs x0 (N, 12) at t_eval (K,) s, and their solver.

    Made by ``ReferenceSolver.truth``; accuracy rows take one of these, never bare samples.
    """

    x0: np.ndarray
    t_eval: np.ndarray
    trajectories: np.ndarray
    solver: ReferenceSolver

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    def head(self, n: int) -> Truth:
        """The first ``n`` ICs and their trajectories."""
        return Truth(self.x0[:n], self.t_eval, self.trajectories[:n], self.solver)


#: The reference of Table I: DOP853 at rtol = atol = 1e-10.
DEFAULT_REFERENCE = ReferenceSolver()


def _solve_chunk(
    solver: ReferenceSolver, rhs_cf: RhsCF, x0: np.ndarray, t_eval: np.ndarray
) -> np.ndarray:
    """One reference solve per row of x0 (n, 12) -> (n, K, 12)."""
    return np.stack(
        [solve_reference(rhs_cf, x, t_eval, solver.method, solver.rtol, solver.atol) for x in x0]
    )


__all__ = ["DEFAULT_REFERENCE", "MAX_TOLERANCE", "METHODS", "ReferenceSolver", "Truth"]
