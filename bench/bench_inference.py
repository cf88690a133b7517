"""Forecast latency: x0 -> the 251 x 12 trajectory, by every route, against the ODE baselines.

In one run, on the same initial conditions (uniform in the paper's box):

- batch 1 (one IC per call, numpy in, numpy out): eager torch (autograd on, as a plain call),
  torch ``inference_mode``, the numpy fast path (``twin.operator.fast_operator``) with its
  network in numpy, and the same with its compiled forward (``twin/operator/_resmlp.c``, the
  default where it is built): median and p99;
- batch 1000: time per trajectory for torch ``inference_mode`` and the numpy path, and which
  route ``predict_batch`` takes at a few batch sizes (it should take the faster one);
- baselines: scipy ``solve_ivp`` LSODA at rtol = atol = 1e-8 (a few ICs, one at a time), and our
  batched RK4 (dt = 0.01 s by default) at batch 1 and at batch 1000, per trajectory;
- ratios baseline / ours, and the fast path's max abs difference from the torch model.

Targets: <= 100 us median at batch 1 (numpy), <= 20 us per trajectory at batch 1000 (the faster
route), fast path within 1e-5 of torch; exits 1 when one is missed. The route check is
reported (to tune ``TORCH_MIN_BATCH``), not a target.

    python bench/bench_inference.py                       # the shipped model
    python bench/bench_inference.py --model run.pt --repeats 500 --batch-repeats 3
    OPENBLAS_NUM_THREADS=1 python bench/bench_inference.py --threads 1   # one core each
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from twin.errors import DataError
from twin.operator.architectures import build
from twin.operator.bspline import BSplineBasis
from twin.operator.fast_operator import TORCH_MIN_BATCH, FastOperator, predict_batch, predict_torch
from twin.operator.model_file import load_model, resolve_model
from twin.operator.model_file import operator_weights as fast_weights
from twin.operator.spline_operator import BSplineOperator
from twin.state import PAPER_BOX
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import rk4, solve_reference

TARGET_BATCH1_US = 100.0
TARGET_BATCH_US = 20.0
TARGET_MAX_DIFF = 1e-5


def _untrained_default() -> BSplineOperator:
    """A randomly initialised resmlp of the shipped shape (4 x 256, l = 50): the same cost."""
    torch.manual_seed(0)
    basis = BSplineBasis.clamped(50, 3, 2.5)
    net = build("resmlp", basis.n_ctrl - 1, basis.n_ctrl)
    std = PAPER_BOX / np.sqrt(3.0)  # uniform in the box
    return BSplineOperator(net, basis.knots, 3, np.zeros(12), std, 0.1 * std, 251).eval()


def _times_ns(fn: Callable[[int], object], repeats: int, warmup: int) -> np.ndarray:
    """Per-call wall times (ns) of fn(i), i = 0.., after ``warmup`` untimed calls."""
    for i in range(warmup):
        fn(i)
    out = np.empty(repeats, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(repeats):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def _us(ns: np.ndarray, q: float = 50.0) -> float:
    return float(np.percentile(ns, q)) / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="model file (default: the shipped model)")
    ap.add_argument("--repeats", type=int, default=5000, help="timed batch-1 calls per route")
    ap.add_argument("--batch", type=int, default=1000, help="the big batch size")
    ap.add_argument("--batch-repeats", type=int, default=20, help="timed big-batch calls")
    ap.add_argument("--lsoda-ics", type=int, default=5, help="ICs solved by LSODA")
    ap.add_argument("--rk4-substeps", type=int, default=1, help="RK4 steps per 0.01 s sample")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: its own)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    try:
        op, info = load_model(resolve_model(args.model))
        label = f"{info.model_id or info.architecture} ({info.architecture} {info.options})"
        preset = info.preset
    except DataError as exc:
        if args.model is not None:
            print(f"bench_inference: error: {exc}", file=sys.stderr)
            return 1
        op, preset = _untrained_default(), "rigid-body"
        label = "UNTRAINED resmlp 4 x 256 (the shipped model is missing; same cost, timing only)"
    n_par = sum(p.numel() for p in op.net.parameters())
    expert = (
        ""
        if op.expert is None
        else " (and a box expert of the same shape; the box ICs timed here run on it)"
    )
    print(f"model: {label}, {n_par:,} parameters per forecast{expert}, l = {op.n_ctrl}")
    print(
        f"threads: torch {torch.get_num_threads()} (--threads), numpy BLAS "
        f"{os.environ.get('OPENBLAS_NUM_THREADS', 'default')} (OPENBLAS_NUM_THREADS)"
    )
    fast = FastOperator.from_operator(op)
    plain = FastOperator.from_weights(
        fast_weights(op), fast.architecture, op.basis, n_out=op.net.n_out_points, compiled=False
    )
    rng = np.random.default_rng(args.seed)
    ics = rng.uniform(-PAPER_BOX, PAPER_BOX, size=(max(args.batch, 256), 12))
    singles = [np.ascontiguousarray(x) for x in ics[:256]]
    ns = len(singles)

    # --- batch 1 ---
    def eager(i: int) -> np.ndarray:
        return (
            op.trajectory(torch.as_tensor(singles[i % ns], dtype=torch.float32)[None])[0]
            .detach()
            .numpy()
        )

    def inference(i: int) -> np.ndarray:
        with torch.inference_mode():
            xt = torch.as_tensor(singles[i % ns], dtype=torch.float32)[None]
            return op.trajectory(xt)[0].numpy()

    def numpy_path(i: int) -> np.ndarray:
        return fast.trajectory(singles[i % ns])

    def numpy_network(i: int) -> np.ndarray:
        return plain.trajectory(singles[i % ns])

    warm = min(500, args.repeats)
    b1 = {
        "eager torch": _times_ns(eager, args.repeats, warm),
        "torch inference_mode": _times_ns(inference, args.repeats, warm),
        "fast path, numpy net": _times_ns(numpy_network, args.repeats, warm),
        "numpy fast path": _times_ns(numpy_path, args.repeats, warm),
    }
    if not fast.compiled:
        print("note: no compiled forward for this network (or not built): both fast rows numpy")
    print(f"\nbatch 1, x0 -> {fast.times_s.size} x 12 trajectory ({args.repeats} calls each):")
    print(f"  (numpy fast path: the default, its network {'in C' if fast.compiled else 'numpy'})")
    for name, t in b1.items():
        print(f"  {name:22s} median {_us(t):8.1f} us   p99 {_us(t, 99):8.1f} us")

    # --- big batch ---
    xb = ics[: args.batch]
    xbt = torch.as_tensor(xb, dtype=torch.float32)

    def torch_batch(_i: int) -> np.ndarray:  # float64 in, float32 out
        with torch.inference_mode():
            return op.trajectory(torch.as_tensor(xb, dtype=torch.float32)).numpy()

    def numpy_batch(_i: int) -> np.ndarray:  # the same: float32 in and out
        return fast.trajectory(xb.astype(np.float32))

    reps = args.batch_repeats
    bb = {
        "torch inference_mode": _us(_times_ns(torch_batch, reps, 2)) / args.batch,
        "numpy fast path": _us(_times_ns(numpy_batch, reps, 2)) / args.batch,
    }
    print(f"\nbatch {args.batch}, per trajectory, float32 out (median of {reps} calls):")
    for name, t in bb.items():
        print(f"  {name:22s} {t:8.2f} us")
    best_batch = min(bb.values())

    print(
        f"\nroute check, control points + trajectories, float64 out "
        f"(predict_batch sends N >= {TORCH_MIN_BATCH} to torch):"
    )
    route_ok = True
    for n in (16, 64, TORCH_MIN_BATCH, args.batch):
        x = ics[:n]
        r = max(3, min(200, 20_000 // n))
        t_np = _us(_times_ns(lambda _i, x=x: fast.predict(x), r, 2))
        t_th = _us(_times_ns(lambda _i, x=x: predict_torch(op, x), r, 2))
        chose_torch = n >= TORCH_MIN_BATCH
        faster_torch = t_th < t_np
        ok = chose_torch == faster_torch or abs(t_th - t_np) < 0.15 * min(t_th, t_np)
        route_ok &= ok
        print(
            f"  N = {n:5d}: numpy {t_np / n:7.2f} us/traj, torch {t_th / n:7.2f} us/traj; "
            f"takes {'torch' if chose_torch else 'numpy'}{'' if ok else '  <- the slower route'}"
        )

    # --- equivalence ---
    with torch.inference_mode():
        ref = op.trajectory(xbt).double().numpy()
    diff = float(np.abs(fast.trajectory(xb) - ref).max())
    auto = predict_batch(op, xb).trajectories
    diff_auto = float(np.abs(auto - ref).max())
    print(
        f"\nmax |numpy - torch| over {args.batch} trajectories: {diff:.2e} "
        f"(predict_batch {diff_auto:.2e})"
    )

    # --- ODE baselines ---
    loop = ClosedLoop.reference(preset)
    t_eval = fast.times_s
    lsoda = _times_ns(
        lambda i: solve_reference(loop.rhs_cf, ics[i], t_eval, "LSODA", 1e-8, 1e-8),
        args.lsoda_ics,
        1,
    )
    rk1 = _times_ns(
        lambda i: rk4(loop.rhs_cf, ics[i : i + 1], t_eval, args.rk4_substeps), max(3, reps // 4), 1
    )
    rkb = _times_ns(
        lambda _i: rk4(loop.rhs_cf, xb, t_eval, args.rk4_substeps), max(1, reps // 10), 1
    )
    t_lsoda, t_rk1, t_rkb = _us(lsoda), _us(rk1), _us(rkb) / args.batch
    dt_ms = 10.0 / args.rk4_substeps
    print(f"\nbaselines ({preset}), per trajectory:")
    print(f"  scipy LSODA rtol=atol=1e-8      {t_lsoda:10.1f} us  ({args.lsoda_ics} ICs)")
    print(f"  batched RK4 dt={dt_ms:g} ms, batch 1 {t_rk1:10.1f} us")
    print(f"  batched RK4, batch {args.batch:<5d}       {t_rkb:10.2f} us")

    ours1 = _us(b1["numpy fast path"])
    print("\nratios (baseline / ours):")
    print(f"  batch 1:  LSODA / numpy {t_lsoda / ours1:8.0f}x   RK4 / numpy {t_rk1 / ours1:8.0f}x")
    print(
        f"            eager torch / numpy {_us(b1['eager torch']) / ours1:6.1f}x   "
        f"inference_mode / numpy {_us(b1['torch inference_mode']) / ours1:6.1f}x   "
        f"numpy net / default {_us(b1['fast path, numpy net']) / ours1:6.2f}x"
    )
    print(f"  batch {args.batch}: RK4 / best route {t_rkb / best_batch:8.1f}x")

    checks = [
        (
            f"batch-1 median <= {TARGET_BATCH1_US:g} us",
            ours1 <= TARGET_BATCH1_US,
            f"{ours1:.1f} us",
        ),
        (
            f"batch-{args.batch} <= {TARGET_BATCH_US:g} us/traj",
            best_batch <= TARGET_BATCH_US,
            f"{best_batch:.2f} us",
        ),
        (f"numpy within {TARGET_MAX_DIFF:g} of torch", diff <= TARGET_MAX_DIFF, f"{diff:.1e}"),
    ]
    if not route_ok:
        print("\nnote: predict_batch took the slower route somewhere; retune TORCH_MIN_BATCH")
    print("\ntargets:")
    for name, ok, value in checks:
        print(f"  {'met   ' if ok else 'MISSED'} {name}: {value}")
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
