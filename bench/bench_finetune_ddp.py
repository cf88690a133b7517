"""Fine-tuning's training loop in one process and data-parallel on 2 ranks, in one run.

The same ``twin.operator.finetune.finetune`` on the same rows (the shipped model's own
forecasts of ``--rows`` inputs near hover, shifted 0.2 m, plus as many rehearsal rows; 25 % as
many to validate), for ``--epochs`` epochs (no early stop):

- 1 process, 2 threads (``FinetuneConfig.threads``' default: plain ``twin finetune``);
- 1 process, 1 thread;
- 2 ranks of 1 thread each (gloo, DistributedDataParallel: what
  ``torchrun --nproc-per-node 2 -m twin finetune`` runs, started here with
  ``torch.multiprocessing`` instead of torchrun).

Alternating, ``--repeats`` times; prints the medians of the loop's own time (not the start-up)
in seconds per epoch, the speed-ups, and the load average (other work on the cores skews it).

    python bench/bench_finetune_ddp.py                  # 4000 rows, 5 epochs, 3 repeats
    python bench/bench_finetune_ddp.py --rows 1000 --epochs 3 --repeats 1
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

from twin.operator.distributed import World, joined
from twin.operator.finetune import FinetuneConfig, finetune
from twin.operator.model_file import DEFAULT_MODEL, load_model


def _rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """x0 (n, 12) near hover and the base model's control points for them, shifted 0.2 m."""
    op, _ = load_model(DEFAULT_MODEL)
    x0 = np.random.default_rng(seed).normal(0.0, 0.3, (n, 12)).astype(np.float32)
    with torch.no_grad():
        ctrl = op(torch.as_tensor(x0)).numpy().copy()
    ctrl[:, 1:, 0] += 0.2
    return x0, ctrl


def _fit(n: int, epochs: int, threads: int, world: World | None = None) -> float:
    """Seconds per epoch of one fine-tuning of ``n`` window rows (and ``n`` rehearsal rows)."""
    train, val, rehearsal = _rows(n, 0), _rows(max(1, n // 4), 1), _rows(n, 2)
    op, _ = load_model(DEFAULT_MODEL)
    config = FinetuneConfig(max_epochs=epochs, patience=epochs + 1, threads=threads)
    t0 = time.perf_counter()
    finetune(op, train, val, config, rehearsal, world=world)
    return (time.perf_counter() - t0) / epochs


def _rank(rank: int, port: int, n: int, epochs: int, out: str) -> None:
    """One of 2 ranks (spawned): its seconds per epoch into ``out/rank``."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    with joined(World(rank, 2, rank, 2)) as world:
        s = _fit(n, epochs, 2, world)  # 2 threads a node, 1 a rank
    with open(os.path.join(out, str(rank)), "w") as f:
        f.write(repr(s))


def _two_ranks(n: int, epochs: int) -> float:
    """Seconds per epoch on 2 ranks (rank 0's loop; it waits for the other at each step)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as out:
        torch.multiprocessing.spawn(_rank, args=(port, n, epochs, out), nprocs=2)
        with open(os.path.join(out, "0")) as f:
            return float(f.read())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rows", type=int, default=4000, help="window rows (default 4000)")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    runs: dict[str, list[float]] = {"1 process, 2 threads": [], "1 process, 1 thread": []}
    runs["2 ranks, 1 thread each"] = []
    load = []
    for _ in range(args.repeats):
        load.append(os.getloadavg()[0])
        runs["1 process, 2 threads"].append(_fit(args.rows, args.epochs, 2))
        runs["1 process, 1 thread"].append(_fit(args.rows, args.epochs, 1))
        runs["2 ranks, 1 thread each"].append(_two_ranks(args.rows, args.epochs))
    medians = {k: statistics.median(v) for k, v in runs.items()}
    print(f"{2 * args.rows:,} rows an epoch ({args.rows:,} windows + rehearsal), "
          f"{args.epochs} epochs, {args.repeats} repeat(s), {os.cpu_count()} CPUs, "
          f"load average {min(load):.1f}-{max(load):.1f} at the starts")  # fmt: skip
    base = medians["1 process, 2 threads"]
    for name, s in medians.items():
        print(f"  {name:24s} {s:6.3f} s/epoch  ({base / s:.2f}x the 2-thread process)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
