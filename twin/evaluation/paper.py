"""Offline evaluation as the paper does it: Table I, error vs IC radius, rotation test, IC families.

Arrays and operators in, numbers out: the caller loads the model and test files and writes the
report. States follow ``twin.state``: (N, K, 12) in raw SI units (local NED, ZYX Euler angles,
FRD body rates), sampled on the model's grid (251 samples x 0.01 s over T = 2.5 s).

- Accuracy: MSE over all 12 components and all samples of the predicted vs the TRUE trajectory,
  its spread over trajectories (std of the per-trajectory MSE) and a bootstrap 95 % interval of
  the mean, per group, max abs error. The truth of every accuracy row is an independent
  high-accuracy solve per IC (``twin.evaluation.truth``: scipy DOP853 at rtol = atol = 1e-10 by
  default), not the test set's samples (those are our RK4's, one of the compared methods); the
  samples' own error against that truth is reported beside it.
- Timing: ``torch.inference_mode``, the trajectory ``B C(x0)`` from a ready float32 tensor;
  median over repeats of (batch time / batch) at batch 1000, and the median batch-1 latency.
- ODE baselines in the same run: scipy ``solve_ivp`` RK45 at its default tolerance (as the
  paper), LSODA at rtol = atol = 1e-8, and the batched numpy RK4 (dt 2.5 ms and 10 ms).
- Rotation test: rotating an IC about z is NOT a symmetry of this closed loop (docs/architecture.md
§4),
  so a model's deviation ``R^T P(R x0) - P(x0)`` is reported beside the system's own.

torch is imported here; import this module only where a model is run.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from twin.errors import ConfigError, DataError
from twin.evaluation.truth import DEFAULT_REFERENCE, ReferenceSolver, Truth
from twin.frames import rotate_about_z
from twin.operator.architectures import count_parameters
from twin.operator.model_file import ModelInfo
from twin.operator.spline_operator import BSplineOperator
from twin.state import GROUPS, IPITCH, IQ, IVY, IY, IYAW, IZ, PAPER_BOX, STATE_DIM, wrap_angle
from twin.vehicle.integrate import RhsCF, rk4, solve_reference

#: Progress callback: (stage, done, total).
Progress = Callable[[str, int, int], None]

#: The paper's rotation test: 85 evenly spaced angles (rad) in [pi/8, 15 pi/8].
PAPER_ROTATION_ANGLES: np.ndarray = np.linspace(np.pi / 8, 15 * np.pi / 8, 85)

#: scipy's own default tolerances of ``solve_ivp`` (the paper's "ODE solver").
SCIPY_DEFAULT_RTOL, SCIPY_DEFAULT_ATOL = 1e-3, 1e-6

#: The components shown in the IC-family figure (the paper shows four).
FAMILY_COMPONENTS: tuple[int, ...] = (IY, IVY, IPITCH, IQ)


@dataclass(frozen=True, eq=False)
class EvalModel:
    """A loaded model to evaluate, under a display name."""

    name: str
    operator: BSplineOperator
    info: ModelInfo


@dataclass(frozen=True)
class Row:
    """One row of Table I. Times in ms per trajectory; MSE in raw state units squared."""

    method: str
    kind: str  # "model" | "ode" | "paper"
    parameters: int | None = None
    mse: float | None = None
    mse_std: float | None = None  # std over trajectories of the per-trajectory MSE
    mse_ci95: tuple[float, float] | None = None  # bootstrap interval of the mean
    group_mse: dict[str, float] | None = None
    max_abs: float | None = None
    n_eval: int | None = None  # trajectories the MSE is over
    time_ms: float | None = None  # per trajectory, at batch size ``batch``
    time_std_ms: float | None = None
    batch: int | None = None
    latency_ms: float | None = None  # one trajectory alone (batch 1), median
    budget: str = ""
    note: str = ""
    truth: str = ""  # what the MSE is measured against (``ReferenceSolver.short``)


@dataclass(frozen=True)
class EvalSettings:
    """How much of each analysis to run (subsample sizes take the first ICs of the test set)."""

    baseline_ics: int = 50
    rk4_batch: int = 1000
    timing_batch: int = 1000
    timing_repeats: int = 7
    latency_calls: int = 200
    rotation_ics: int = 200  # 0: no rotation test
    angles_rad: tuple[float, ...] = tuple(PAPER_ROTATION_ANGLES.tolist())
    family_size: int = 5
    radius_bins: int = 10
    bootstrap: int = 1000
    seed: int = 0
    reference: ReferenceSolver = DEFAULT_REFERENCE  # the truth of every accuracy row
    truth_ics: int = 0  # test ICs solved by the reference (0: all; at least baseline_ics)
    workers: int = 1  # processes for the reference solve

    def __post_init__(self) -> None:
        if self.truth_ics < 0:
            raise ConfigError(f"truth_ics must be >= 0 (0: all), got {self.truth_ics}")
        for name in ("baseline_ics", "rk4_batch", "timing_batch", "timing_repeats", "workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.rotation_ics < 0 or self.family_size < 2 or self.radius_bins < 1:
            raise ConfigError("rotation_ics >= 0, family_size >= 2 and radius_bins >= 1 needed")
        if self.rotation_ics and not self.angles_rad:
            raise ConfigError("the rotation test needs at least one angle")


# --------------------------------------------------------------------------------------------
# prediction, accuracy, timing


def check_compatible(model: EvalModel, times_s: np.ndarray, n_ctrl: int) -> None:
    """Raise DataError (one line) unless the model predicts on the test set's grid and basis."""
    op = model.operator
    if op.in_mean.shape != (STATE_DIM,):
        raise DataError(f"model {model.name} takes a {op.in_mean.shape[0]}-D state, not 12-D")
    if op.n_ctrl != n_ctrl:
        raise DataError(
            f"model {model.name} has {op.n_ctrl} control points per component but the test set "
            f"{n_ctrl}; evaluate on a test set made with `twin dataset generate --n-ctrl "
            f"{op.n_ctrl}`"
        )
    lo, hi = op.basis.domain
    n_samples = op.design.shape[0]
    if n_samples != times_s.size or abs(lo - times_s[0]) > 1e-9 or abs(hi - times_s[-1]) > 1e-9:
        raise DataError(
            f"model {model.name} predicts {n_samples} samples on [{lo:g}, {hi:g}] s but the test "
            f"set has {times_s.size} on [{times_s[0]:g}, {times_s[-1]:g}] s"
        )


def predict(op: BSplineOperator, x0: np.ndarray, batch: int = 4096) -> np.ndarray:
    """Predicted trajectories (N, M, 12) float64 for x0 (N, 12), on the model's sample grid."""
    x0 = np.asarray(x0, dtype=np.float32)
    out = np.empty((x0.shape[0], op.design.shape[0], STATE_DIM))
    with torch.inference_mode():
        for i in range(0, x0.shape[0], batch):
            out[i : i + batch] = op.trajectory(torch.from_numpy(x0[i : i + batch])).numpy()
    return out


def per_trajectory_mse(pred: np.ndarray, truth: np.ndarray, wrap_yaw: bool = False) -> np.ndarray:
    """Mean over samples and components of (pred - truth)^2 per trajectory: (N, K, 12) -> (N,).

    With ``wrap_yaw`` the yaw difference is wrapped to (-pi, pi] first.
    """
    d = np.asarray(pred, dtype=float) - np.asarray(truth, dtype=float)
    if wrap_yaw:
        d[..., IYAW] = wrap_angle(d[..., IYAW])
    return np.einsum("nkc,nkc->n", d, d) / (d.shape[1] * d.shape[2])


@dataclass(frozen=True, eq=False)
class Accuracy:
    """Accuracy of predictions (N, K, 12) against the truth, in raw state units."""

    mse: float
    mse_std: float  # std over trajectories of the per-trajectory MSE
    mse_ci95: tuple[float, float]  # bootstrap 95 % interval of the mean
    group_mse: dict[str, float]
    max_abs: float
    per_traj_mse: np.ndarray  # (N,)

    @property
    def per_traj_rmse(self) -> np.ndarray:
        """Per-trajectory RMSE (N,), raw units."""
        return np.sqrt(self.per_traj_mse)


def accuracy(pred: np.ndarray, truth: np.ndarray, n_boot: int = 1000, seed: int = 0) -> Accuracy:
    """MSE of pred vs truth (N, K, 12) over all samples and components, with its spread."""
    d = np.asarray(pred, dtype=float) - np.asarray(truth, dtype=float)
    per = np.einsum("nkc,nkc->n", d, d) / (d.shape[1] * d.shape[2])
    rng = np.random.default_rng(seed)
    boot = per[rng.integers(0, per.size, size=(n_boot, per.size))].mean(axis=1)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    groups = {name: float(np.mean(d[..., sl] ** 2)) for name, sl in GROUPS.items()}
    return Accuracy(
        mse=float(per.mean()),
        mse_std=float(per.std()),
        mse_ci95=(float(lo), float(hi)),
        group_mse=groups,
        max_abs=float(np.abs(d).max()),
        per_traj_mse=per,
    )


@dataclass(frozen=True)
class Timing:
    """Evaluation time of a model: per trajectory at ``batch`` and alone (ms)."""

    per_traj_ms: float  # median over repeats of batch time / batch
    per_traj_spread_ms: float  # std over repeats of the same
    batch: int
    latency_ms: float  # median of single-IC calls
    latency_std_ms: float
    threads: int


def time_model(
    op: BSplineOperator,
    x0: np.ndarray,
    batch: int = 1000,
    repeats: int = 7,
    latency_calls: int = 200,
) -> Timing:
    """Time ``op.trajectory`` under ``torch.inference_mode`` on ICs x0 (N, 12), tiled to ``batch``.

    The input tensor is built once (float32); each timed call returns the (batch, M, 12) samples.
    """
    x0 = np.asarray(x0, dtype=np.float32)
    xb = torch.from_numpy(np.resize(x0, (batch, STATE_DIM)).copy())
    x1 = torch.from_numpy(x0[:1].copy())
    with torch.inference_mode():
        op.trajectory(xb)
        per = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            op.trajectory(xb)
            per.append((time.perf_counter() - t0) / batch * 1e3)
        for _ in range(10):
            op.trajectory(x1)
        lat = []
        for _ in range(latency_calls):
            t0 = time.perf_counter()
            op.trajectory(x1)
            lat.append((time.perf_counter() - t0) * 1e3)
    return Timing(
        per_traj_ms=statistics.median(per),
        per_traj_spread_ms=statistics.pstdev(per),
        batch=batch,
        latency_ms=statistics.median(lat),
        latency_std_ms=statistics.pstdev(lat),
        threads=torch.get_num_threads(),
    )


def training_budget(info: ModelInfo) -> str:
    """What the model's training cost, from its recipe and metrics, e.g. '12.0 min, 300 ep';
    a model trained in stages (``twin train --init``) gives each stage, oldest first, e.g.
    '79.8 + 20.5 min, 1100 + 300 ep'. A model with an expert trained from it (``twin model
    combine``) gives the expert's stages, which include the model's own."""
    stages: list[tuple[dict, dict]] = []
    m, r = info.metrics or {}, info.recipe or {}
    if isinstance(info.expert, dict):
        m, r = info.expert.get("metrics") or {}, info.expert.get("recipe") or {}
    while True:
        stages.insert(0, (m, r))
        first = r.get("init")
        if not isinstance(first, dict) or len(stages) > 16:
            break
        m, r = first.get("metrics") or {}, first.get("recipe") or {}

    def each(values: list[Any], unit: str) -> str | None:
        if any(v is None for v in values):
            return None
        return " + ".join(str(v) for v in values) + unit

    times = [m.get("train_time_s") for m, _ in stages]
    if None in times:
        time_text = None
    elif all(float(t) >= 60 for t in times):
        time_text = " + ".join(f"{float(t) / 60:.1f}" for t in times) + " min"
    else:
        time_text = " + ".join(f"{float(t):.2g} s" for t in times)
    parts = [
        time_text,
        each([m.get("epochs") for m, _ in stages], " ep"),
        each([(r.get("dataset") or {}).get("kept") for _, r in stages], " ICs"),
    ]
    threads = stages[-1][1].get("threads")
    if threads is not None:
        parts.append(f"{threads} thr")
    return ", ".join(p for p in parts if p) or "unknown"


def model_row(model: EvalModel, acc: Accuracy, timing: Timing, truth: str = "") -> Row:
    """The Table I row of a model; ``truth`` names what ``acc`` was measured against."""
    return Row(
        method=model.name,
        kind="model",
        parameters=count_parameters(model.operator),  # with an expert's, when it has one
        mse=acc.mse,
        mse_std=acc.mse_std,
        mse_ci95=acc.mse_ci95,
        group_mse=acc.group_mse,
        max_abs=acc.max_abs,
        n_eval=int(acc.per_traj_mse.size),
        time_ms=timing.per_traj_ms,
        time_std_ms=timing.per_traj_spread_ms,
        batch=timing.batch,
        latency_ms=timing.latency_ms,
        budget=training_budget(model.info),
        note=f"{model.info.architecture} {model.info.options or ''}".strip(),
        truth=truth,
    )


#: The paper's Table I (their hardware; the +- is over 9-10 trained models, not trajectories).
PAPER_ROWS: tuple[Row, ...] = (
    Row("paper: ODE solver", "paper", time_ms=4.9, time_std_ms=1.5, batch=1, note="scipy"),
    Row(
        "paper: FCNN", "paper", parameters=219_360, mse=1.4e-5, mse_std=0.2e-5, time_ms=0.97,
        time_std_ms=0.23, budget="<= 2 h", note="+- over 9 models",
    ),
    Row(
        "paper: RNN", "paper", parameters=78_732, mse=2.9e-6, mse_std=0.6e-6, time_ms=28.0,
        time_std_ms=3.0, budget="<= 2 h", note="+- over 10 models",
    ),
)  # fmt: skip


# --------------------------------------------------------------------------------------------
# ODE baselines


def _scipy_row(
    name: str,
    rhs_cf: RhsCF,
    truth: Truth,
    method: str,
    tol: tuple[float, float],
    tick: Callable[[], None],
) -> Row:
    x0, t_eval = truth.x0, truth.t_eval
    preds, times = np.empty_like(truth.trajectories, dtype=float), []
    for i in range(x0.shape[0]):
        t0 = time.perf_counter()
        preds[i] = solve_reference(rhs_cf, x0[i], t_eval, method=method, rtol=tol[0], atol=tol[1])
        times.append((time.perf_counter() - t0) * 1e3)
        tick()
    acc = accuracy(preds, truth.trajectories)
    return Row(
        method=name, kind="ode", mse=acc.mse, mse_std=acc.mse_std, mse_ci95=acc.mse_ci95,
        group_mse=acc.group_mse, max_abs=acc.max_abs, n_eval=x0.shape[0],
        time_ms=float(np.mean(times)), time_std_ms=float(np.std(times)), batch=1,
        latency_ms=statistics.median(times),
        note=f"rtol={tol[0]:g} atol={tol[1]:g}; time: mean +- std over ICs",
        truth=truth.solver.short,
    )  # fmt: skip


def _rk4_row(rhs_cf: RhsCF, truth: Truth, substeps: int, batch: int) -> Row:
    x0, t_eval = truth.x0, truth.t_eval
    dt_ms = (t_eval[1] - t_eval[0]) / substeps * 1e3
    xb = np.resize(x0, (batch, STATE_DIM))
    t0 = time.perf_counter()
    yb = rk4(rhs_cf, xb, t_eval, substeps=substeps)
    per = (time.perf_counter() - t0) / batch * 1e3
    lat = []
    for _ in range(3):
        t1 = time.perf_counter()
        rk4(rhs_cf, x0[:1], t_eval, substeps=substeps)
        lat.append((time.perf_counter() - t1) * 1e3)
    n = min(x0.shape[0], batch)
    acc = accuracy(yb[:n], truth.trajectories[:n])
    return Row(
        method=f"numpy RK4 dt={dt_ms:g} ms", kind="ode", mse=acc.mse, mse_std=acc.mse_std,
        mse_ci95=acc.mse_ci95, group_mse=acc.group_mse, max_abs=acc.max_abs, n_eval=n,
        time_ms=per, batch=batch, latency_ms=statistics.median(lat),
        note="batched, one timed run" + ("" if n >= batch else f" ({n} ICs tiled)"),
        truth=truth.solver.short,
    )  # fmt: skip


def ode_baselines(
    rhs_cf: RhsCF,
    truth: Truth,
    n_scipy: int = 50,
    rk4_batch: int = 1000,
    progress: Progress | None = None,
) -> list[Row]:
    """Classical solvers on the ICs of ``truth`` vs its reference trajectories.

    ``truth`` (``ReferenceSolver.truth``: an independent high-accuracy solve, never one of the
    compared methods) holds the ICs (N, 12), the sample times (K,) s and the trajectories
    (N, K, 12). scipy RK45 at its default tolerance and LSODA at 1e-8 on the first ``n_scipy`` ICs
    (one call each), and the batched RK4 at dt 2.5 ms and 10 ms on the first ``rk4_batch`` (tiled
    up to ``rk4_batch`` when fewer) timed as one batch.
    """
    if not isinstance(truth, Truth):
        raise ConfigError(
            "the ODE baselines are measured against a ReferenceSolver's Truth (an independent "
            f"solve), not bare samples (got {type(truth).__name__})"
        )
    n = min(n_scipy, len(truth))
    head = truth.head(n)
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress:
            progress("ODE baselines", done[0], 2 * n)

    rows = [
        _scipy_row(
            "scipy RK45 (default tol)", rhs_cf, head, "RK45",
            (SCIPY_DEFAULT_RTOL, SCIPY_DEFAULT_ATOL), tick,
        ),
        _scipy_row("scipy LSODA 1e-8", rhs_cf, head, "LSODA", (1e-8, 1e-8), tick),
    ]  # fmt: skip
    rk4_truth = truth.head(min(rk4_batch, len(truth)))
    rows.append(_rk4_row(rhs_cf, rk4_truth, 4, rk4_batch))
    rows.append(_rk4_row(rhs_cf, rk4_truth, 1, rk4_batch))
    return rows


# --------------------------------------------------------------------------------------------
# error vs radius


def ic_radius(x0: np.ndarray) -> np.ndarray:
    """Radius (..., ) of ICs (..., 12) in the paper's box-normalised coordinates: ||x0 / box||_2."""
    return np.linalg.norm(np.asarray(x0, dtype=float) / PAPER_BOX, axis=-1)


def binned_profile(r: np.ndarray, v: np.ndarray, n_bins: int = 10) -> dict[str, list[float]]:
    """Mean and std of v in equal-width bins of r over [min r, max r]; empty bins give NaN."""
    lo, hi = (float(np.min(r)), float(np.max(r))) if np.size(r) else (0.0, 1.0)
    edges = np.linspace(lo, hi if hi > lo else lo + 1.0, n_bins + 1)
    idx = np.clip(np.digitize(r, edges) - 1, 0, n_bins - 1)
    mean, std, count = [], [], []
    for b in range(n_bins):
        sel = v[idx == b]
        count.append(int(sel.size))
        mean.append(float(sel.mean()) if sel.size else math.nan)
        std.append(float(sel.std()) if sel.size else math.nan)
    centres = 0.5 * (edges[1:] + edges[:-1])
    return {"edges": edges.tolist(), "centres": centres.tolist(), "mean": mean, "std": std,
            "count": count}  # fmt: skip


# --------------------------------------------------------------------------------------------
# rotation test


def _rms(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-trajectory RMS difference (N,) of (N, K, 12) arrays, yaw difference wrapped."""
    return np.sqrt(per_trajectory_mse(a, b, wrap_yaw=True))


@dataclass(frozen=True, eq=False)
class RotationResult:
    """Deviations (A angles, n ICs), RMS over samples and the 12 components (yaw wrapped).

    ``system_dev``: ``R^T F(R x0) - F(x0)`` for the true flow F (RK4); ``model_dev``: the same for
    each model's operator P; ``model_err``: P(R x0) vs F(R x0) at each angle; ``base_err``: P(x0)
    vs F(x0) (n,).
    """

    angles_rad: np.ndarray
    radius: np.ndarray
    system_dev: np.ndarray
    model_dev: dict[str, np.ndarray]
    model_err: dict[str, np.ndarray]
    base_err: dict[str, np.ndarray]


def rotation_test(
    models: Sequence[EvalModel],
    rhs_cf: RhsCF,
    x0: np.ndarray,
    t_eval: np.ndarray,
    angles_rad: Sequence[float] = tuple(PAPER_ROTATION_ANGLES),
    chunk: int = 2000,
    progress: Progress | None = None,
) -> RotationResult:
    """Rotate ICs x0 (n, 12) about z to each angle, predict and simulate, rotate back, compare.

    Rotated ICs are simulated with the batched RK4 (dt 2.5 ms), about ``chunk`` at a time.
    """
    x0 = np.asarray(x0, dtype=float)
    angles = np.asarray(angles_rad, dtype=float)
    n = x0.shape[0]
    base_true = rk4(rhs_cf, x0, t_eval)
    base_pred = {m.name: predict(m.operator, x0) for m in models}
    sys_dev = np.empty((angles.size, n))
    dev = {m.name: np.empty((angles.size, n)) for m in models}
    err = {m.name: np.empty((angles.size, n)) for m in models}
    per_chunk = max(1, chunk // max(n, 1))
    for start in range(0, angles.size, per_chunk):
        group = angles[start : start + per_chunk]
        xr = np.concatenate([rotate_about_z(x0, a) for a in group])
        true_r = rk4(rhs_cf, xr, t_eval)
        preds = {m.name: predict(m.operator, xr) for m in models}
        for j, a in enumerate(group):
            sl = slice(j * n, (j + 1) * n)
            sys_dev[start + j] = _rms(rotate_about_z(true_r[sl], -a), base_true)
            for name, p in preds.items():
                dev[name][start + j] = _rms(rotate_about_z(p[sl], -a), base_pred[name])
                err[name][start + j] = _rms(p[sl], true_r[sl])
        if progress:
            progress("rotation test", min(start + per_chunk, angles.size), angles.size)
    return RotationResult(
        angles_rad=angles,
        radius=ic_radius(x0),
        system_dev=sys_dev,
        model_dev=dev,
        model_err=err,
        base_err={k: _rms(p, base_true) for k, p in base_pred.items()},
    )


# --------------------------------------------------------------------------------------------
# hand-picked IC families


@dataclass(frozen=True, eq=False)
class ICFamily:
    """A set of ICs (k, 12) varied about a central value along some dimensions."""

    name: str
    label: str
    colour: str
    x0: np.ndarray


def paper_ic_families(k: int = 5) -> list[ICFamily]:
    """The paper's hand-picked families (Results), ``k`` ICs each, unspecified components 0.

    1. y in [0.8, 1.2] m; 2. y = 1 m, vy in [0.8, 1.2] m/s; 3. y = -1 m, pitch rate q in [4, 6]
    rad/s; 4. y = -1 m, q = 5 rad/s, pitch in pi/16 (3..5) (5 pi/16 lies outside the box's pi/4);
    5. every component at half its box bound R/2 except z = -R/2, all scaled by 0.9..1.1.
    """
    u = np.linspace(0.0, 1.0, k)

    def fam(cols: dict[int, np.ndarray | float]) -> np.ndarray:
        x = np.zeros((k, STATE_DIM))
        for i, v in cols.items():
            x[:, i] = v
        return x

    half = PAPER_BOX / 2
    half[IZ] = -half[IZ]
    return [
        ICFamily("y", "y ∈ [0.8, 1.2] m", "tab:red", fam({IY: 0.8 + 0.4 * u})),
        ICFamily(
            "vy", "y = 1 m, vy ∈ [0.8, 1.2] m/s", "tab:blue",
            fam({IY: 1.0, IVY: 0.8 + 0.4 * u}),
        ),
        ICFamily(
            "q", "y = −1 m, q ∈ [4, 6] rad/s", "tab:green",
            fam({IY: -1.0, IQ: 4.0 + 2.0 * u}),
        ),
        ICFamily(
            "pitch", "y = −1 m, q = 5 rad/s, pitch ∈ π/16·[3, 5]", "tab:orange",
            fam({IY: -1.0, IQ: 5.0, IPITCH: np.pi / 16 * (3 + 2 * u)}),
        ),
        ICFamily("half", "x0 = R/2 (z = −R/2), scaled 0.9–1.1", "black",
                 (0.9 + 0.2 * u)[:, None] * half),
    ]  # fmt: skip


@dataclass(frozen=True, eq=False)
class FamilyResult:
    """True (RK4) and predicted trajectories (k, K, 12) per family, and RMSE per model/family."""

    families: list[ICFamily]
    truths: list[np.ndarray]
    preds: dict[str, list[np.ndarray]]
    rmse: dict[str, dict[str, float]]


def family_trajectories(
    models: Sequence[EvalModel], families: Sequence[ICFamily], rhs_cf: RhsCF, t_eval: np.ndarray
) -> FamilyResult:
    """Simulate (RK4, dt 2.5 ms) and predict every family's ICs."""
    truths = [rk4(rhs_cf, f.x0, t_eval) for f in families]
    preds = {m.name: [predict(m.operator, f.x0) for f in families] for m in models}
    rmse = {
        name: {
            f.name: float(np.sqrt(np.mean((p - y) ** 2)))
            for f, p, y in zip(families, ps, truths, strict=True)
        }
        for name, ps in preds.items()
    }
    return FamilyResult(list(families), truths, preds, rmse)


# --------------------------------------------------------------------------------------------
# the whole evaluation


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Everything ``evaluate`` measured; ``to_dict`` gives the JSON report."""

    rows: list[Row]
    radius: np.ndarray  # (N,) box-normalised IC radius
    rmse: dict[str, np.ndarray]  # per-trajectory RMSE (N,) per model
    profiles: dict[str, dict[str, list[float]]]
    rotation: RotationResult | None
    families: FamilyResult
    context: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready report (NaN and infinities become None)."""
        rot = None
        if self.rotation is not None:
            r = self.rotation
            rot = {
                "angles_rad": r.angles_rad.tolist(),
                "n_ics": int(r.radius.size),
                "radius": r.radius.tolist(),
                "system": _dev_summary(r.system_dev),
                "models": {
                    name: {
                        "deviation": _dev_summary(r.model_dev[name]),
                        "error_at_angle": _dev_summary(r.model_err[name]),
                        "error_unrotated_mean": float(r.base_err[name].mean()),
                    }
                    for name in r.model_dev
                },
            }
        fam = self.families
        out = {
            "context": self.context,
            "table": [_row_dict(row) for row in self.rows],
            "radius": {
                "definition": "||x0 / PAPER_BOX||_2 (box-normalised 12-D radius)",
                "values": self.radius.tolist(),
                "rmse": {k: v.tolist() for k, v in self.rmse.items()},
                "profiles": self.profiles,
            },
            "rotation": rot,
            "families": {
                "definitions": [
                    {"name": f.name, "label": f.label, "x0": f.x0.tolist()} for f in fam.families
                ],
                "rmse": fam.rmse,
            },
        }
        return _finite(out)


def _dev_summary(a: np.ndarray) -> dict[str, list[float]]:
    """Per-angle mean/median/p90 over ICs and per-IC mean over angles of an (A, n) array."""
    return {
        "per_angle_mean": a.mean(axis=1).tolist(),
        "per_angle_median": np.median(a, axis=1).tolist(),
        "per_angle_p90": np.quantile(a, 0.9, axis=1).tolist(),
        "per_ic_mean": a.mean(axis=0).tolist(),
        "overall_mean": float(a.mean()),
    }


def _row_dict(row: Row) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in row.__dict__.items()}


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


def evaluate(
    models: Sequence[EvalModel],
    x0: np.ndarray,
    samples: np.ndarray,
    t_eval: np.ndarray,
    rhs_cf: RhsCF,
    settings: EvalSettings | None = None,
    progress: Progress | None = None,
) -> Evaluation:
    """Table I, error vs radius, rotation test and IC families for ``models`` on a test set.

    x0 (N, 12) test ICs, samples (N, K, 12) the test set's simulated trajectories at t_eval (K,)
    s, rhs_cf the closed loop that made them. Every accuracy row is measured against
    ``settings.reference`` solved from the first ``truth_ics`` ICs (all by default); the samples
    are only compared with that truth (``context["truth"]``). Baselines, rotated ICs and
    families use ``rhs_cf``.
    """
    s = settings or EvalSettings()
    if not models:
        raise ConfigError("give at least one model to evaluate")
    names = [m.name for m in models]
    if len(set(names)) != len(names):
        raise ConfigError(f"model names must be unique, got {names}")
    x0, t_eval = np.asarray(x0, dtype=float), np.asarray(t_eval, dtype=float)
    samples = np.asarray(samples)
    if x0.ndim != 2 or x0.shape[1] != STATE_DIM or samples.shape != (x0.shape[0], t_eval.size, 12):
        raise DataError(f"test set shapes x0 {x0.shape}, samples {samples.shape} do not match")
    n_truth = (
        x0.shape[0] if s.truth_ics == 0 else min(max(s.truth_ics, s.baseline_ics), x0.shape[0])
    )
    t0 = time.perf_counter()
    truth = s.reference.truth(
        rhs_cf, x0[:n_truth], t_eval, s.workers,
        (lambda done, total: progress("reference solve", done, total)) if progress else None,
    )  # fmt: skip
    truth_s = time.perf_counter() - t0
    ref = truth.trajectories
    labels = accuracy(samples[:n_truth], ref, s.bootstrap, s.seed)
    radius = ic_radius(truth.x0)
    rows, rmse, profiles, vs_labels = [], {}, {}, {}
    for i, m in enumerate(models):
        pred = predict(m.operator, truth.x0)
        acc = accuracy(pred, ref, s.bootstrap, s.seed)
        vs_labels[m.name] = float(per_trajectory_mse(pred, samples[:n_truth]).mean())
        timing = time_model(m.operator, x0, s.timing_batch, s.timing_repeats, s.latency_calls)
        rows.append(model_row(m, acc, timing, truth.solver.short))
        rmse[m.name] = acc.per_traj_rmse
        profiles[m.name] = binned_profile(radius, acc.per_traj_rmse, s.radius_bins)
        if progress:
            progress("models", i + 1, len(models))
    rows += ode_baselines(rhs_cf, truth, s.baseline_ics, s.rk4_batch, progress)
    rows += list(PAPER_ROWS)
    rotation = None
    if s.rotation_ics:
        n = min(s.rotation_ics, x0.shape[0])
        rotation = rotation_test(models, rhs_cf, x0[:n], t_eval, s.angles_rad, progress=progress)
    families = family_trajectories(models, paper_ic_families(s.family_size), rhs_cf, t_eval)
    context = {
        "n_test": int(x0.shape[0]),
        "horizon_s": float(t_eval[-1] - t_eval[0]),
        "n_samples": int(t_eval.size),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "settings": {
            k: (v.label if isinstance(v, ReferenceSolver) else v)
            for k, v in s.__dict__.items()
            if k != "angles_rad"
        },
        "truth": {
            "solver": truth.solver.label,
            "n_ics": n_truth,
            "seconds": truth_s,
            "workers": s.workers,
            "samples_vs_truth": {"mse": labels.mse, "max_abs": labels.max_abs},
            "models_mse_vs_samples": vs_labels,
        },
        "n_angles": len(s.angles_rad) if s.rotation_ics else 0,
        "models": {m.name: _model_context(m) for m in models},
        "notes": [
            "MSE: raw state units, all 12 components x all samples, vs the truth: "
            f"{truth.solver.label}, on the first {n_truth} test ICs (a row's n: its ICs); the "
            f"test set's own samples vs that truth: MSE {labels.mse:.1e}, max |err| "
            f"{labels.max_abs:.1e}",
            "+- on our rows: std over trajectories of the per-trajectory MSE (mse_ci95: "
            "bootstrap 95% interval of the mean); the paper's +- is over 9-10 trained models",
            "times: ms per trajectory; models: median of repeats at the given batch under "
            "torch.inference_mode; latency: median single-IC call",
            "subsamples (baselines, rotation test) are the first ICs of the test set",
        ],
    }
    return Evaluation(rows, radius, rmse, profiles, rotation, families, context)


def _model_context(m: EvalModel) -> dict[str, Any]:
    info = m.info
    return {
        "model_id": info.model_id,
        "architecture": info.architecture,
        "options": info.options,
        "preset": info.preset,
        "parameters_file": (info.metrics or {}).get("parameters"),
        "val_mse": (info.metrics or {}).get("val_mse"),
        "budget": training_budget(info),
    }


__all__ = [
    "FAMILY_COMPONENTS", "PAPER_ROTATION_ANGLES", "PAPER_ROWS", "Accuracy",
    "EvalModel", "EvalSettings", "Evaluation", "FamilyResult", "ICFamily", "RotationResult",
    "Row", "Timing", "accuracy", "binned_profile", "check_compatible", "evaluate",
    "family_trajectories", "ic_radius", "model_row", "ode_baselines", "paper_ic_families",
    "per_trajectory_mse", "predict", "rotation_test", "time_model", "training_budget",
]  # fmt: skip
