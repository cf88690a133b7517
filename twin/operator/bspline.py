"""B-splines on a fixed knot vector: basis (Cox-de Boor), design matrix, least-squares fit.

A spline of degree d with l control points on knots ``t`` (length l + d + 1, non-decreasing) is
``s(t) = sum_i c_i B_{i,d}(t)``. For trajectories the control points are (l, n) arrays, one column
per state component, and batches are (N, l, n). The paper's basis is ``BSplineBasis.clamped
(50, 3, 2.5)``: knots ``[0, 0, 0, linspace(0, T, l - 2), T, T, T]``.

The basis is evaluated on ``[t_0, t_end]`` (the knot span); the right end belongs to the last
non-empty interval so that ``s(T)`` equals the last control point on clamped knots.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twin.errors import ConfigError


def cox_de_boor(knots: np.ndarray, degree: int, t: np.ndarray) -> np.ndarray:
    """All B-spline basis functions of ``degree`` at times t (M,) -> (M, len(knots) - degree - 1).

    The recursion ``B_{i,k} = w_{i,k} B_{i,k-1} + (1 - w_{i+1,k}) B_{i+1,k-1}`` with
    ``w_{i,k}(t) = (t - t_i) / (t_{i+k} - t_i)`` and 0/0 taken as 0.
    """
    knots = np.asarray(knots, dtype=float)
    t = np.atleast_1d(np.asarray(t, dtype=float))
    n_intervals = knots.size - 1
    # degree 0: indicator of [t_i, t_{i+1}); t == t_end goes to the last non-empty interval
    b = ((knots[:-1] <= t[:, None]) & (t[:, None] < knots[1:])).astype(float)
    nonempty = np.flatnonzero(knots[1:] > knots[:-1])
    last = nonempty[-1]
    b[t == knots[last + 1], :] = 0.0
    b[t == knots[last + 1], last] = 1.0
    for k in range(1, degree + 1):
        n_funcs = n_intervals - k
        left_den = knots[k : k + n_funcs] - knots[:n_funcs]
        right_den = knots[k + 1 : k + 1 + n_funcs] - knots[1 : 1 + n_funcs]
        with np.errstate(divide="ignore", invalid="ignore"):
            left = np.where(left_den > 0, (t[:, None] - knots[:n_funcs]) / left_den, 0.0)
            right = np.where(
                right_den > 0, (knots[k + 1 : k + 1 + n_funcs] - t[:, None]) / right_den, 0.0
            )
        b = left * b[:, :n_funcs] + right * b[:, 1 : n_funcs + 1]
    return b


def clamped_uniform_knots(n_ctrl: int, degree: int, horizon_s: float) -> np.ndarray:
    """Clamped uniform knots on [0, T]: d repeated zeros, linspace(0, T, l - d + 1), d T's."""
    _check_counts(n_ctrl, degree)
    if not (np.isfinite(horizon_s) and horizon_s > 0):
        raise ConfigError(f"the horizon must be a positive number of seconds, got {horizon_s}")
    inner = np.linspace(0.0, horizon_s, n_ctrl - degree + 1)
    return np.concatenate([np.zeros(degree), inner, np.full(degree, float(horizon_s))])


def _check_counts(n_ctrl: int, degree: int) -> None:
    if int(degree) != degree or degree < 0:
        raise ConfigError(f"the degree must be a non-negative integer, got {degree}")
    if int(n_ctrl) != n_ctrl or n_ctrl < degree + 1:
        raise ConfigError(
            f"a degree-{degree} B-spline needs at least {degree + 1} control points, got {n_ctrl}"
        )


@dataclass(frozen=True, eq=False)
class BSplineBasis:
    """A fixed B-spline basis: knots (l + d + 1,) and degree d; l = number of control points."""

    knots: np.ndarray
    degree: int = 3

    def __post_init__(self) -> None:
        knots = np.asarray(self.knots, dtype=float)
        d = self.degree
        if int(d) != d or d < 0:
            raise ConfigError(f"the degree must be a non-negative integer, got {d}")
        if knots.ndim != 1 or not np.all(np.isfinite(knots)):
            raise ConfigError("knots must be a 1-D array of finite values")
        if knots.size < 2 * (d + 1):
            raise ConfigError(
                f"a degree-{d} B-spline needs at least {2 * (d + 1)} knots "
                f"({d + 1} control points), got {knots.size}"
            )
        if np.any(np.diff(knots) < 0):
            raise ConfigError("knots must be non-decreasing")
        if knots[-1] <= knots[0]:
            raise ConfigError("knots must span a non-empty interval")
        _, counts = np.unique(knots, return_counts=True)
        if counts.max() > d + 1:
            raise ConfigError(f"no knot may repeat more than degree + 1 = {d + 1} times")
        knots.setflags(write=False)
        object.__setattr__(self, "knots", knots)
        object.__setattr__(self, "degree", int(d))

    @classmethod
    def clamped(cls, n_ctrl: int = 50, degree: int = 3, horizon_s: float = 2.5) -> BSplineBasis:
        """Clamped uniform basis with ``n_ctrl`` control points on [0, horizon_s]."""
        return cls(clamped_uniform_knots(n_ctrl, degree, horizon_s), degree)

    @property
    def n_ctrl(self) -> int:
        """Number of control points (basis functions), l."""
        return self.knots.size - self.degree - 1

    @property
    def domain(self) -> tuple[float, float]:
        """The interval [t_start, t_end] (s) on which the spline is defined."""
        return float(self.knots[self.degree]), float(self.knots[-self.degree - 1])

    def _check_t(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lo, hi = self.domain
        tol = 1e-12 * max(1.0, hi - lo)
        if np.any(~np.isfinite(t)) or np.any(t < lo - tol) or np.any(t > hi + tol):
            raise ConfigError(f"evaluation times must lie in [{lo}, {hi}] s")
        return np.clip(t, lo, hi)

    def design_matrix(self, t: np.ndarray) -> np.ndarray:
        """Basis values at times t (M,) s -> design matrix (M, l)."""
        return cox_de_boor(self.knots, self.degree, self._check_t(t))

    def derivative_matrix(self, t: np.ndarray) -> np.ndarray:
        """First-derivative basis values at t (M,) -> (M, l), so that s'(t) = D c.

        ``B'_{i,d} = d/(t_{i+d} - t_i) B_{i,d-1} - d/(t_{i+d+1} - t_{i+1}) B_{i+1,d-1}``.
        """
        d, k = self.degree, self.knots
        if d == 0:
            raise ConfigError("a degree-0 spline has no continuous derivative")
        lower = cox_de_boor(k, d - 1, self._check_t(t))  # (M, l + 1)
        i = np.arange(self.n_ctrl)
        with np.errstate(divide="ignore"):
            a = np.where(k[i + d] > k[i], d / (k[i + d] - k[i]), 0.0)
            b = np.where(k[i + d + 1] > k[i + 1], d / (k[i + d + 1] - k[i + 1]), 0.0)
        return lower[:, :-1] * a - lower[:, 1:] * b

    def evaluate(self, ctrl: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Evaluate control points (..., l, n) at times t (M,) -> (..., M, n)."""
        return np.matmul(self.design_matrix(t), self._check_ctrl(ctrl))

    def evaluate_derivative(self, ctrl: np.ndarray, t: np.ndarray) -> np.ndarray:
        """First time-derivative of the spline (..., l, n) at t (M,) -> (..., M, n), per s."""
        return np.matmul(self.derivative_matrix(t), self._check_ctrl(ctrl))

    def _check_ctrl(self, ctrl: np.ndarray) -> np.ndarray:
        ctrl = np.asarray(ctrl, dtype=float)
        if ctrl.ndim < 2 or ctrl.shape[-2] != self.n_ctrl:
            raise ConfigError(
                f"control points must be (..., {self.n_ctrl}, n), got shape {ctrl.shape}"
            )
        return ctrl


@dataclass(frozen=True, eq=False)
class SplineFitter:
    """Least-squares control points for samples at fixed times: C = pinv(B_m) Y, one matmul."""

    basis: BSplineBasis
    times_s: np.ndarray
    design: np.ndarray = field(init=False, repr=False)
    pinv: np.ndarray = field(init=False, repr=False)
    pinv_rest: np.ndarray = field(init=False, repr=False)  # pinv of the design less column 0

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=float)
        design = self.basis.design_matrix(t)
        if np.linalg.matrix_rank(design) < self.basis.n_ctrl:
            raise ConfigError(
                f"{t.size} samples do not determine {self.basis.n_ctrl} control points: "
                "sample more densely or use fewer control points"
            )
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "design", design)
        object.__setattr__(self, "pinv", np.linalg.pinv(design))
        object.__setattr__(self, "pinv_rest", np.linalg.pinv(design[:, 1:]))

    @classmethod
    def paper(cls, n_ctrl: int = 50, horizon_s: float = 2.5, step_s: float = 0.01) -> SplineFitter:
        """The paper's set-up: cubic, clamped uniform, samples every ``step_s`` on [0, T]."""
        n = round(horizon_s / step_s) + 1
        return cls(BSplineBasis.clamped(n_ctrl, 3, horizon_s), np.linspace(0.0, horizon_s, n))

    def fit(self, samples: np.ndarray, initial: np.ndarray | None = None) -> np.ndarray:
        """Samples (..., M, n) at ``times_s`` -> least-squares control points (..., l, n).

        With ``initial`` (..., n) the first control point is pinned to it (on clamped knots the
        spline then starts exactly there) and the rest solve
        ``C_rest = pinv(B[:, 1:]) (Y - B[:, 0] c_0)``; otherwise ``C = pinv(B) Y``.
        """
        y = np.asarray(samples, dtype=float)
        if y.ndim < 2 or y.shape[-2] != self.times_s.size:
            raise ConfigError(f"samples must be (..., {self.times_s.size}, n), got shape {y.shape}")
        if initial is None:
            return np.matmul(self.pinv, y)
        c0 = np.asarray(initial, dtype=float)
        if c0.shape != y.shape[:-2] + y.shape[-1:]:
            raise ConfigError(f"initial must be {y.shape[:-2] + y.shape[-1:]}, got {c0.shape}")
        rest = np.matmul(self.pinv_rest, y - self.design[:, :1] * c0[..., None, :])
        return np.concatenate([c0[..., None, :], rest], axis=-2)

    def reconstruct(self, ctrl: np.ndarray) -> np.ndarray:
        """Control points (..., l, n) -> the spline at ``times_s`` (..., M, n)."""
        return np.matmul(self.design, ctrl)


def control_point_bounds(ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-component bounds (lo, hi), each (..., n), of control points (..., l, n).

    By the convex-hull property the spline lies inside [lo, hi] componentwise on its domain.
    """
    ctrl = np.asarray(ctrl, dtype=float)
    return ctrl.min(axis=-2), ctrl.max(axis=-2)
