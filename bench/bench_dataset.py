"""Benchmark: generating the paper's training set (5000 ICs x 8 rotations = 40,000 trajectories).

Measures ``twin.datasets.synthetic.generate`` end to end (sampling, process pool start, batched
RK4 at dt = 2.5 ms, least-squares control points, float32 trajectories back in the parent), the
median over repeats. In the same run, on the same cores, the baseline: scipy ``solve_ivp`` LSODA
at rtol = atol = 1e-8 on an evenly spaced subsample of the same initial conditions, timed twice
so that every ratio compares like with like:

- per core: our generator with 1 worker (in process, on a slice of the same ICs in chunks of the
  same size) against LSODA in 1 process, in wall time and in CPU time (CPU time leaves out
  the waits for a core on a busy machine, not the slowdown of a shared one);
- on the same pool: our generator with ``--workers`` processes against LSODA spread over the
  same number of spawned worker processes (pool started and warmed before timing, which favours
  LSODA: our time includes starting our pool).

Every process computes on one BLAS thread. Also the max abs difference of our trajectories
(float32) from LSODA's.

    python bench/bench_dataset.py                  # 5000 x 8, 3 repeats, 200 LSODA trajectories
    python bench/bench_dataset.py --n 500 --repeats 1
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one BLAS thread in this process and in every worker it spawns

import argparse  # noqa: E402
import multiprocessing  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402

from twin.datasets.sampling import PAPER_ROTATIONS  # noqa: E402
from twin.datasets.synthetic import MAX_CHUNK, generate, simulate  # noqa: E402
from twin.state import wrap_angle  # noqa: E402
from twin.vehicle.closed_loop import ClosedLoop  # noqa: E402
from twin.vehicle.integrate import solve_reference  # noqa: E402

#: Target: the paper's 40,000 trajectories in at most 60 s on two cores; other sizes scale, plus
#: a fixed allowance for starting the worker processes.
TARGET_S_PER_40K = 60.0
STARTUP_ALLOWANCE_S = 2.0

_WORKER: dict[str, object] = {}


def _lsoda(loop: ClosedLoop, x0: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """LSODA at rtol = atol = 1e-8: x0 (12,) -> samples (K, 12)."""
    return solve_reference(loop.rhs_cf, x0, times_s, "LSODA", 1e-8, 1e-8)


def _init_lsoda_worker(
    preset: str, times_s: np.ndarray, x_warm: np.ndarray, barrier: object
) -> None:
    """Worker initializer: build the closed loop once and solve one trajectory (imports, caches)."""
    loop = ClosedLoop.reference(preset)
    _WORKER.update(loop=loop, times_s=times_s, barrier=barrier)
    _lsoda(loop, x_warm, times_s)


def _ready() -> int:
    """Block until every worker holds one of these tasks (so all are started and warm)."""
    _WORKER["barrier"].wait(timeout=120)  # type: ignore[attr-defined]
    return os.getpid()


def _lsoda_chunk(x0: np.ndarray) -> np.ndarray:
    """LSODA on a chunk of ICs (n, 12) in a worker -> (n, K, 12)."""
    loop, times_s = _WORKER["loop"], _WORKER["times_s"]
    return np.stack([_lsoda(loop, x, times_s) for x in x0])  # type: ignore[arg-type]


def lsoda_pool(preset: str, x0: np.ndarray, times_s: np.ndarray, workers: int) -> float:
    """Wall seconds to solve x0 (n, 12) with LSODA over ``workers`` spawned, warmed processes."""
    ctx = multiprocessing.get_context("spawn")
    init = (preset, times_s, x0[0], ctx.Barrier(workers))
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_lsoda_worker,
                             initargs=init) as pool:  # fmt: skip
        for f in [pool.submit(_ready) for _ in range(workers)]:
            f.result()
        t0 = time.perf_counter()
        list(pool.map(_lsoda_chunk, np.array_split(x0, 4 * workers)))
        return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="base initial conditions (x8 rotations)")
    ap.add_argument("--repeats", type=int, default=3, help="timed generations (median)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (ours and LSODA's)")
    ap.add_argument("--lsoda-n", type=int, default=200, help="trajectories solved by LSODA")
    ap.add_argument(
        "--single-n", type=int, default=4 * MAX_CHUNK,
        help="trajectories our generator makes with 1 worker (per-core pair)",
    )  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    times = []
    ds = None
    for r in range(args.repeats):
        ds = None  # free the previous set before timing the next
        t0 = time.perf_counter()
        ds = generate(args.n, rotations=PAPER_ROTATIONS, seed=args.seed, workers=args.workers)
        times.append(time.perf_counter() - t0)
        print(f"repeat {r + 1}/{args.repeats}: {len(ds)} trajectories in {times[-1]:.2f} s")
    assert ds is not None
    total = len(ds)
    ours_s = statistics.median(times)
    ours_us = 1e6 * ours_s / total
    m = ds.metadata
    print(
        f"ours, {args.workers} workers: median {ours_s:.2f} s for {total} trajectories = "
        f"{ours_us:.0f} us/traj (RK4 dt = {m['dt_s'] * 1e3:g} ms, {m['n_samples']} samples, "
        "pool start included)"
    )
    print(
        f"fit: MSE {m['fit_mse']:.2e} (median per trajectory {m['fit_mse_median']:.2e}, "
        f"{m['fit_mse_above_1e-8']} of {total} above 1e-8)"
    )
    n1 = min(args.single_n, total)
    t0, c0 = time.perf_counter(), time.process_time()
    simulate(ds.x0[:n1], preset=m["preset"], workers=1)
    ours1_us = 1e6 * (time.perf_counter() - t0) / n1
    ours1_cpu_us = 1e6 * (time.process_time() - c0) / n1
    print(
        f"ours, 1 worker (in process): {n1} of the same ICs at {ours1_us:.0f} us/traj "
        f"({ours1_cpu_us:.0f} CPU-us/traj)"
    )

    loop = ClosedLoop.reference(m["preset"])
    rows = np.unique(np.linspace(0, total - 1, args.lsoda_n).round().astype(int))
    lsoda_s, errors = [], []
    c0 = time.process_time()
    for i in rows:
        t0 = time.perf_counter()
        ref = _lsoda(loop, ds.x0[i], ds.times_s)
        lsoda_s.append(time.perf_counter() - t0)
        errors.append(float(np.abs(ds.trajectories[i] - ref).max()))
    lsoda1_cpu_us = 1e6 * (time.process_time() - c0) / rows.size
    lsoda1_us = 1e6 * statistics.mean(lsoda_s)
    lsoda_pool_us = 1e6 * lsoda_pool(m["preset"], ds.x0[rows], ds.times_s, args.workers) / rows.size
    print(
        f"LSODA(rtol=atol=1e-8), {rows.size} trajectories: 1 process {lsoda1_us:.0f} us/traj "
        f"(median {1e6 * statistics.median(lsoda_s):.0f}, {lsoda1_cpu_us:.0f} CPU-us/traj); "
        f"{args.workers} worker processes "
        f"{lsoda_pool_us:.0f} us/traj (wall / trajectories)"
    )
    per_core = lsoda1_us / ours1_us
    per_core_cpu = lsoda1_cpu_us / ours1_cpu_us
    same_pool = lsoda_pool_us / ours_us
    print(
        f"ratios (like with like): per core {per_core:.1f}x wall, {per_core_cpu:.1f}x CPU time "
        f"(ours 1 worker vs LSODA 1 process); {args.workers} processes each {same_pool:.1f}x wall"
    )
    errors_arr = np.array(errors)
    yaw = wrap_angle(ds.trajectories[rows, :, 8].astype(float))
    crosses = np.abs(np.diff(yaw, axis=1)).max(axis=1) > np.pi  # yaw passes +-pi
    print(
        f"max abs difference ours (float32) vs LSODA: {errors_arr.max():.2e} "
        f"(median of per-trajectory max {np.median(errors_arr):.2e}; "
        f"{int(crosses.sum())} of {rows.size} trajectories pass yaw = +-pi"
        + (f", max without them {errors_arr[~crosses].max():.2e})" if crosses.any() else ")")
    )
    target_s = TARGET_S_PER_40K * total / 40_000 + (STARTUP_ALLOWANCE_S if total < 40_000 else 0)
    met = ours_s <= target_s
    print(f"target: <= {target_s:.0f} s for {total} trajectories: {'met' if met else 'MISSED'}")
    print(
        f"dataset: {total} traj in {ours_s:.1f} s ({ours_us:.0f} us/traj, {args.workers} "
        f"workers), {same_pool:.0f}x faster than LSODA(1e-8) on {args.workers} processes, "
        f"{per_core_cpu:.0f}x per core (CPU time)"
    )
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
