"""Data-parallel fine-tuning under ``torchrun``: which process this is, and the few collectives
``twin finetune`` needs (gloo backend, CPU tensors).

torchrun starts one process per rank with ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``LOCAL_WORLD_SIZE``, ``MASTER_ADDR`` and ``MASTER_PORT`` set; ``world_from_env`` reads them
(None outside torchrun: the single-process path, which imports nothing from here but the
dataclass). ``joined`` opens the process group and always closes it. An error a rank can act on
(``TwinError``, ``OSError``) inside ``agree`` or ``from_main`` is raised on rank 0 alone, so it
is said once; the other ranks leave quietly with exit status 0, so that torchrun waits for rank
0 to say it and takes rank 0's status (1) as the run's.

torch.distributed is imported inside the functions that use it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

from twin.errors import ConfigError, TwinError

T = TypeVar("T")
BACKEND = "gloo"


@dataclass(frozen=True)
class World:
    """This process's place among ``size`` ranks (``local_size`` of them on this node)."""

    rank: int
    size: int
    local_rank: int = 0
    local_size: int = 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that prints, checkpoints and writes."""
        return self.rank == 0

    def per_rank(self, per_node: int) -> int:
        """A node's budget (threads, worker processes) shared by its ranks: at least 1 each."""
        return max(1, per_node // self.local_size)


def world_from_env(env: Mapping[str, str] | None = None) -> World | None:
    """The world torchrun describes in ``env`` (default ``os.environ``); None outside it."""
    env = os.environ if env is None else env
    if "RANK" not in env or "WORLD_SIZE" not in env:
        return None
    try:
        rank, size = int(env["RANK"]), int(env["WORLD_SIZE"])
        local_rank = int(env.get("LOCAL_RANK", "0"))
        local_size = int(env.get("LOCAL_WORLD_SIZE", str(size)))
    except ValueError:
        raise ConfigError(
            "RANK, WORLD_SIZE, LOCAL_RANK must be integers (torchrun sets them)"
        ) from None
    if not (size >= 1 and 0 <= rank < size and 1 <= local_size <= size):
        raise ConfigError(f"RANK {rank} is not one of WORLD_SIZE {size} ranks")
    return World(rank, size, local_rank, local_size)


@contextmanager
def joined(world: World) -> Iterator[World]:
    """The process group of ``world`` (``env://``: torchrun's rendezvous), destroyed on the
    way out, errors included."""
    import torch.distributed as dist

    dist.init_process_group(BACKEND, rank=world.rank, world_size=world.size)
    try:
        yield world
    finally:
        dist.destroy_process_group()


def _said(exc: BaseException) -> str:
    """An error as the CLI says it (one line)."""
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    return str(exc)


def _outcome(fn: Callable[[], T]) -> tuple[bool, Any]:
    """(True, fn()) or (False, the error it raised)."""
    try:
        return True, fn()
    except (TwinError, OSError) as exc:
        return False, exc


def _settle(world: World, outcomes: list[tuple[bool, Any]], own: tuple[bool, Any]) -> None:
    """Raises when any rank failed: rank 0 its own error, or the first other's as a
    ``TwinError`` naming the rank; the other ranks leave quietly (``SystemExit(0)``: a rank
    that exits non-zero first would have torchrun stop rank 0 before it says why)."""
    failed = [(r, v) for r, (ok, v) in enumerate(outcomes) if not ok]
    if not failed:
        return
    if not world.is_main:
        raise SystemExit(0)
    if not own[0]:
        raise own[1]
    rank, message = failed[0]
    raise TwinError(f"rank {rank}: {message}")


def agree(world: World, fn: Callable[[], T]) -> T:
    """``fn()`` on every rank, this rank's value; when it failed on any rank, see ``_settle``."""
    import torch.distributed as dist

    own = _outcome(fn)
    sent = (True, None) if own[0] else (False, _said(own[1]))
    outcomes: list[Any] = [None] * world.size
    dist.all_gather_object(outcomes, sent)
    _settle(world, outcomes, own)
    return own[1]


def gather(world: World, value: T) -> list[T]:
    """Every rank's ``value`` (picklable), in rank order, on every rank."""
    import torch.distributed as dist

    out: list[Any] = [None] * world.size
    dist.all_gather_object(out, value)
    return out


def from_main(world: World, fn: Callable[[], T]) -> T:
    """``fn()`` run on rank 0 only, its value (picklable) on every rank; its error as in
    ``_settle``."""
    import torch.distributed as dist

    own = _outcome(fn) if world.is_main else (True, None)
    box: list[Any] = [own if own[0] else (False, _said(own[1]))]
    dist.broadcast_object_list(box, src=0)
    ok, value = box[0]
    _settle(world, [(ok, value)], own)
    return value


def broadcast(world: World, value: T) -> T:
    """Rank 0's ``value`` (picklable) on every rank (the others pass anything, e.g. None)."""
    import torch.distributed as dist

    box: list[Any] = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def sum_all(values: list[float]) -> list[float]:
    """Elementwise sums over the ranks of ``values`` (float64)."""
    import torch
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t)
    return t.tolist()


def data_parallel(module: Any) -> Any:
    """``module`` wrapped in ``DistributedDataParallel``: rank 0's parameters copied to every
    rank, gradients averaged over the ranks in ``backward`` (the buffers, constants here, are
    re-sent from rank 0 each forward: DDP's default, about 60 kB a step for this operator)."""
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module)


__all__ = [
    "World",
    "agree",
    "broadcast",
    "data_parallel",
    "from_main",
    "gather",
    "joined",
    "sum_all",
    "world_from_env",
]
