"""Fine-tuning a trained operator on windows of a vehicle's own flights (``twin finetune``).

The base model's network and normalisation are trained further on log windows
(``twin.datasets.logged``), mixed with rehearsal rows of the synthetic set it was trained on so
that what the logs do not cover is kept (``rehearsal``: synthetic rows per window row; 0 trains
on the windows alone). Adam at a constant rate; after each epoch the trajectory MSE on the
validation flights' windows decides: the best epoch's weights are kept, and training stops after
``patience`` epochs without improvement, ``max_epochs`` or the time budget. ``improved`` says
whether the result beats the base model on validation; the caller refuses to write it when not.

Data-parallel (``world``: the ranks ``torchrun`` started, their process group joined, see
``twin.operator.distributed``): every rank holds all the windows and draws the same rehearsal
pick and permutation from the same seeded generator; each step's global batch of
``batch_size // size * size`` rows of that permutation is split ``rank::size`` among the ranks
(the permutation's last ``len % size`` rows are left out that epoch, so every rank takes the same
number of equal steps) and DistributedDataParallel averages the gradients, so a step is the
single-process step on the same rows up to rounding. Rank 0 validates; its validation MSE and
clock, broadcast, make every decision (best epoch, early stop, time budget) on every rank alike.
Each rank uses ``threads // LOCAL_WORLD_SIZE`` threads (at least 1). Without ``world`` the loop
is the single-process one, bit for bit.

Arrays in, operator out: the caller reads logs and writes files. torch is imported here.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from twin.errors import ConfigError
from twin.operator.distributed import World, broadcast, data_parallel, sum_all
from twin.operator.spline_operator import BSplineOperator
from twin.operator.training import evaluate_mse


@dataclass(frozen=True)
class FinetuneConfig:
    """A fine-tuning recipe (see the module doc). ``time_budget_s``: wall-clock limit of the
    training loop; ``batch_size`` rows per step; ``lr`` Adam's rate; ``seed`` for shuffling."""

    time_budget_s: float = 300.0
    max_epochs: int = 200
    patience: int = 8
    batch_size: int = 128
    lr: float = 3e-4
    rehearsal: float = 1.0
    seed: int = 0
    threads: int = 2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_budget_s) and self.time_budget_s > 0):
            raise ConfigError(f"the time budget must be positive seconds, got {self.time_budget_s}")
        if self.max_epochs < 1 or self.patience < 1 or self.batch_size < 1:
            raise ConfigError("max_epochs, patience and batch_size must be >= 1")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"lr must be a positive number, got {self.lr}")
        if not (self.rehearsal >= 0 and math.isfinite(self.rehearsal)):
            raise ConfigError(f"rehearsal must be >= 0 rows per window, got {self.rehearsal}")


@dataclass
class FinetuneResult:
    """How a fine-tuning went: validation trajectory MSE of the base and of the kept weights,
    the epoch they are from, epochs run, why it stopped, and the history per epoch."""

    base_val_mse: float
    val_mse: float
    best_epoch: int
    epochs: int
    stopped: str
    elapsed_s: float
    history: list[dict[str, float]] = field(default_factory=list)
    world_size: int = 1

    @property
    def improved(self) -> bool:
        """Whether the kept weights beat the base on the validation flights."""
        return self.val_mse < self.base_val_mse

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready figures (for the model file and the report)."""
        out = {k: v for k, v in asdict(self).items() if k != "history"}
        out["improved"] = self.improved
        return out


Progress = Callable[[int, float, float], None]  # (epoch, validation MSE, fraction of budget)
#: Called with a resumable checkpoint (plain data and tensors: ``torch.save`` it).
Checkpoint = Callable[[dict[str, Any]], None]


def finetune(
    op: BSplineOperator,
    train: tuple[np.ndarray, np.ndarray],
    val: tuple[np.ndarray, np.ndarray],
    config: FinetuneConfig,
    rehearsal: tuple[np.ndarray, np.ndarray] | None = None,
    progress: Progress | None = None,
    checkpoint: Checkpoint | None = None,
    resume: dict[str, Any] | None = None,
    checkpoint_every_s: float = 30.0,
    world: World | None = None,
) -> FinetuneResult:
    """Fine-tunes ``op`` in place on ``train`` windows (x0 (N, 12), ctrl (N, l, 12)),
    validating on ``val``; ``rehearsal`` rows (x0, ctrl) are mixed in at ``config.rehearsal``
    per window row each epoch. ``op`` ends with the best epoch's weights (the base's when none
    beat it). ``checkpoint`` is given a resumable state every ``checkpoint_every_s`` and at the
    end; ``resume`` (such a state, with the same data and config) continues from it: the time
    budget counts the time already spent. ``world``: data-parallel over its ranks (see the
    module doc); ``progress`` and ``checkpoint`` are then called on rank 0 only, and every rank
    ends with the same weights and result."""
    if len(train[0]) == 0 or len(val[0]) == 0:
        raise ConfigError("fine-tuning needs training and validation windows")
    torch.set_num_threads(config.threads if world is None else world.per_rank(config.threads))
    size, rank = (1, 0) if world is None else (world.size, world.rank)
    main = rank == 0
    step = config.batch_size if world is None else max(1, config.batch_size // size) * size
    gen = torch.Generator().manual_seed(config.seed)
    x_tr, c_tr = (torch.as_tensor(a, dtype=torch.float32) for a in train)
    x_va, c_va = (torch.as_tensor(a, dtype=torch.float32) for a in val)
    if rehearsal is not None and config.rehearsal > 0 and len(rehearsal[0]):
        x_re, c_re = (torch.as_tensor(a, dtype=torch.float32) for a in rehearsal)
        n_re = min(len(x_re), round(config.rehearsal * len(x_tr)))
    else:
        x_re = c_re = None
        n_re = 0
    opt = torch.optim.Adam(op.parameters(), lr=config.lr)
    history: list[dict[str, float]] = []
    first = 1
    if resume is None:
        base = _on_main(world, lambda: evaluate_mse(op, x_va, c_va))
        best, best_epoch, best_state = base, 0, copy.deepcopy(op.state_dict())
        spent = 0.0
    else:
        op.load_state_dict(resume["weights"])
        opt.load_state_dict(resume["optimizer"])
        gen.set_state(resume["generator"])
        base, best, best_epoch = (
            resume["base_val_mse"],
            resume["best_val_mse"],
            resume["best_epoch"],
        )
        best_state, history = resume["best_weights"], list(resume["history"])
        first, spent = int(resume["epoch"]) + 1, float(resume["elapsed_s"])
    model = op if world is None else data_parallel(op)
    start = time.perf_counter() - spent
    last_checkpoint = time.perf_counter()

    def state_now(epoch: int) -> dict[str, Any]:
        return {
            "weights": copy.deepcopy(op.state_dict()),
            "optimizer": copy.deepcopy(opt.state_dict()),
            "generator": gen.get_state(),
            "base_val_mse": base,
            "best_val_mse": best,
            "best_epoch": best_epoch,
            "best_weights": best_state,
            "history": [dict(h) for h in history],
            "epoch": epoch,
            "elapsed_s": time.perf_counter() - start,
            "world_size": size,
        }

    stopped = "max_epochs"
    epoch = first - 1
    if resume is not None and resume.get("stopped"):  # it had finished
        stopped = str(resume["stopped"])
        first = config.max_epochs + 1
    for epoch in range(first, config.max_epochs + 1):
        if x_re is not None and n_re:
            pick = torch.randperm(len(x_re), generator=gen)[:n_re]
            xs, cs = torch.cat([x_tr, x_re[pick]]), torch.cat([c_tr, c_re[pick]])
        else:
            xs, cs = x_tr, c_tr
        perm = torch.randperm(len(xs), generator=gen)
        if world is not None:  # every rank the same number of equal steps
            perm = perm[: len(perm) - len(perm) % size]
        op.train()
        running = 0.0
        for k in range(0, len(perm), step):
            idx = perm[k : k + step]
            if world is not None:
                idx = idx[rank::size]
            loss = op.trajectory_mse(model(xs[idx]), cs[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += float(loss.detach()) * len(idx)
        if world is not None:
            (running,) = sum_all([running])
        val_mse, elapsed = _on_main(
            world, lambda: (evaluate_mse(op, x_va, c_va), time.perf_counter() - start)
        )
        history.append(
            {
                "epoch": epoch,
                "train_mse": running / max(1, len(perm)),
                "val_mse": val_mse,
                "elapsed_s": elapsed,
            }
        )
        if not math.isfinite(val_mse):
            stopped = "diverged"
            break
        if val_mse < best:
            best, best_epoch, best_state = val_mse, epoch, copy.deepcopy(op.state_dict())
        if progress is not None and main:
            progress(epoch, val_mse, min(1.0, elapsed / config.time_budget_s))
        if (
            checkpoint is not None
            and main
            and time.perf_counter() - last_checkpoint >= checkpoint_every_s
        ):
            checkpoint(state_now(epoch))
            last_checkpoint = time.perf_counter()
        if epoch - best_epoch >= config.patience:
            stopped = "early_stop"
            break
        if elapsed >= config.time_budget_s:
            stopped = "time_budget"
            break
    if checkpoint is not None and main:
        checkpoint({**state_now(epoch), "stopped": stopped})
    op.load_state_dict(best_state)
    op.eval()
    return FinetuneResult(
        base_val_mse=base,
        val_mse=best,
        best_epoch=best_epoch,
        epochs=epoch,
        stopped=stopped,
        elapsed_s=round(time.perf_counter() - start, 2),
        history=history,
        world_size=size,
    )


def _on_main(world: World | None, fn: Callable[[], Any]) -> Any:
    """``fn()``; in a world, rank 0's, broadcast to every rank (the others do not run it)."""
    if world is None:
        return fn()
    return broadcast(world, fn() if world.is_main else None)


__all__ = ["FinetuneConfig", "FinetuneResult", "finetune"]
