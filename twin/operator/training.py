"""Training the operator: loss = MSE of the sampled trajectory through the basis (as the paper).

Adam with a cosine learning-rate decay over the run, a target loss that stops early, periodic
checkpoints and resume, seeds. With ``epochs`` set the schedule is by epochs only, so a run is
reproducible bit for bit (same data, seed and thread count) whatever the machine's load, and a
resumed run ends where an uninterrupted one does; a time budget then only stops it early, and the
state says so (``stopped_by``). Without ``epochs`` the schedule follows the wall clock (not
reproducible). Arrays in, operator out: the caller loads datasets and writes files.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from twin.errors import ConfigError
from twin.operator.architectures import build, count_parameters
from twin.operator.spline_operator import BSplineOperator, normalisation


@dataclass(frozen=True)
class TrainConfig:
    """A training recipe. Either ``epochs`` or ``time_budget_s`` bounds the run (or both: the
    schedule then runs over the epochs and the budget may stop it early)."""

    architecture: str = "resmlp"
    options: dict[str, int] = field(default_factory=dict)
    epochs: int | None = None
    time_budget_s: float | None = 600.0
    target_loss: float | None = None
    batch_size: int = 256
    lr: float = 1e-3
    lr_final: float = 1e-6
    val_fraction: float = 0.05
    seed: int = 0
    threads: int = 2
    checkpoint_every_s: float = 60.0

    def __post_init__(self) -> None:
        if self.epochs is None and self.time_budget_s is None:
            raise ConfigError("give a number of epochs or a time budget (or both)")
        if self.epochs is not None and self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ConfigError(f"the time budget must be positive, got {self.time_budget_s} s")
        if self.batch_size < 1 or not (self.lr > 0 and 0 <= self.lr_final <= self.lr):
            raise ConfigError("batch size must be >= 1 and 0 <= lr_final <= lr, lr > 0")
        if not 0 < self.val_fraction < 1:
            raise ConfigError(f"val_fraction must be in (0, 1), got {self.val_fraction}")


@dataclass
class TrainState:
    """Everything a checkpoint holds to resume: epoch, elapsed time, history, optimiser."""

    epoch: int = 0
    elapsed_s: float = 0.0
    history: list[dict[str, float]] = field(default_factory=list)
    best_val: float = math.inf
    optimizer: dict[str, Any] | None = None
    rng: torch.Tensor | None = None
    #: why the run ended: "epochs", "time-budget", "target-loss" or "stopped" (by the caller)
    stopped_by: str = ""


Progress = Callable[[TrainState, float], None]  # (state, fraction done)


def split_groups(groups: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, ...]:
    """Train/validation row indices, splitting by group (rotated copies of one IC stay together)."""
    uniq = np.unique(groups)
    rng = np.random.default_rng(seed)
    n_val = max(1, round(val_fraction * uniq.size))
    val_groups = rng.choice(uniq, size=n_val, replace=False)
    is_val = np.isin(groups, val_groups)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def make_operator(
    config: TrainConfig,
    x0: np.ndarray,
    ctrl: np.ndarray,
    knots: np.ndarray,
    degree: int,
    n_samples: int,
) -> BSplineOperator:
    """A fresh operator for ``config`` with normalisation from the training data."""
    torch.manual_seed(config.seed)
    n_ctrl = ctrl.shape[1]
    net = build(config.architecture, n_ctrl - 1, n_ctrl, **config.options)
    in_mean, in_std, out_scale = normalisation(x0, ctrl)
    return BSplineOperator(net, knots, degree, in_mean, in_std, out_scale, n_samples)


def _lr(config: TrainConfig, fraction: float) -> float:
    f = min(max(fraction, 0.0), 1.0)
    return config.lr_final + 0.5 * (config.lr - config.lr_final) * (1 + math.cos(math.pi * f))


def _fraction(config: TrainConfig, epoch: float, elapsed_s: float) -> float:
    """How far the learning-rate schedule is: by epochs when they are set, else by the clock."""
    if config.epochs is not None:
        return epoch / config.epochs
    assert config.time_budget_s is not None
    return elapsed_s / config.time_budget_s


def _stop_reason(config: TrainConfig, epoch: int, elapsed_s: float) -> str:
    """'' while the run goes on, else why it ends (epochs done or time budget spent)."""
    if config.epochs is not None and epoch >= config.epochs:
        return "epochs"
    if config.time_budget_s is not None and elapsed_s >= config.time_budget_s:
        return "time-budget"
    return ""


@torch.no_grad()
def evaluate_mse(op: BSplineOperator, x0: torch.Tensor, ctrl: torch.Tensor) -> float:
    """Trajectory MSE of the operator against label control points, in batches."""
    op.eval()
    total = 0.0
    for i in range(0, x0.shape[0], 4096):
        pred = op(x0[i : i + 4096])
        total += float(op.trajectory_mse(pred, ctrl[i : i + 4096])) * pred.shape[0]
    return total / x0.shape[0]


def train(
    op: BSplineOperator,
    config: TrainConfig,
    x0: np.ndarray,
    ctrl: np.ndarray,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    state: TrainState | None = None,
    progress: Progress | None = None,
    checkpoint: Callable[[BSplineOperator, TrainState], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> TrainState:
    """Train ``op`` in place on x0 (N, 12) -> ctrl (N, l, 12) rows ``train_idx``.

    Validates on ``val_idx`` after each epoch; calls ``checkpoint`` every
    ``config.checkpoint_every_s`` and at the end; returns the final state (history per epoch).
    """
    torch.set_num_threads(config.threads)
    state = state or TrainState()
    xt = torch.as_tensor(x0, dtype=torch.float32)
    ct = torch.as_tensor(ctrl, dtype=torch.float32)
    x_tr, c_tr = xt[train_idx], ct[train_idx]
    x_va, c_va = xt[val_idx], ct[val_idx]
    opt = torch.optim.Adam(op.parameters(), lr=config.lr)
    if state.optimizer is not None:
        opt.load_state_dict(state.optimizer)
    gen = torch.Generator().manual_seed(config.seed)
    if state.rng is not None:
        gen.set_state(state.rng)
    n = x_tr.shape[0]
    steps_per_epoch = math.ceil(n / config.batch_size)
    start = time.perf_counter() - state.elapsed_s
    last_ckpt = time.perf_counter()
    state.stopped_by = ""
    while True:
        state.stopped_by = _stop_reason(config, state.epoch, time.perf_counter() - start)
        if not state.stopped_by and stop and stop():
            state.stopped_by = "stopped"
        if state.stopped_by:
            break
        op.train()
        perm = torch.randperm(n, generator=gen)
        running = 0.0
        for k in range(steps_per_epoch):
            frac = _fraction(config, state.epoch + k / steps_per_epoch, time.perf_counter() - start)
            for group in opt.param_groups:
                group["lr"] = _lr(config, frac)
            idx = perm[k * config.batch_size : (k + 1) * config.batch_size]
            loss = op.trajectory_mse(op(x_tr[idx]), c_tr[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += float(loss.detach()) * idx.numel()
        state.epoch += 1
        state.elapsed_s = time.perf_counter() - start
        val = evaluate_mse(op, x_va, c_va)
        state.best_val = min(state.best_val, val)
        state.history.append(
            {
                "epoch": state.epoch,
                "elapsed_s": round(state.elapsed_s, 2),
                "train_mse": running / n,
                "val_mse": val,
                "lr": opt.param_groups[0]["lr"],
            }
        )
        if progress:
            progress(state, min(1.0, _fraction(config, state.epoch, state.elapsed_s)))
        if checkpoint and time.perf_counter() - last_ckpt >= config.checkpoint_every_s:
            state.optimizer, state.rng = opt.state_dict(), gen.get_state()
            checkpoint(op, state)
            last_ckpt = time.perf_counter()
        if config.target_loss is not None and val <= config.target_loss:
            state.stopped_by = "target-loss"
            break
        if not math.isfinite(val):
            raise ConfigError("training diverged (NaN loss); lower the learning rate")
    state.optimizer, state.rng = opt.state_dict(), gen.get_state()
    if checkpoint:
        checkpoint(op, state)
    op.eval()
    return state


def recipe(config: TrainConfig, **extra: Any) -> dict[str, Any]:
    """The JSON-serialisable recipe stored in a model file."""
    return {**asdict(config), **extra}


__all__ = [
    "TrainConfig", "TrainState", "count_parameters", "evaluate_mse", "make_operator", "recipe",
    "split_groups", "train",
]  # fmt: skip
