"""Benchmark: generating the paper's training set (5000 ICs x 8 rotations = 40,000 trajectories).

Measures ``twin.datasets.synthetic.generate`` end to end (sampling, process pool start, batched
RK4 at dt = 2.5 ms, least-squares control points, float32 trajectories back in the parent), the
median over repeats; then, in the same run, scipy ``solve_ivp`` LSODA at rtol = atol = 1e-8 on an
evenly spaced subsample of the same initial conditions (one process), its time per trajectory,
the ratio, and the max abs difference of our trajectories from LSODA's.

    python bench/bench_dataset.py                  # 5000 x 8, 3 repeats, 40 LSODA trajectories
    python bench/bench_dataset.py --n 500 --repeats 1
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from twin.datasets.sampling import PAPER_ROTATIONS
from twin.datasets.synthetic import generate
from twin.state import wrap_angle
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import solve_reference

#: Target: the paper's 40,000 trajectories in at most 60 s on two cores; other sizes scale, plus
#: a fixed allowance for starting the worker processes.
TARGET_S_PER_40K = 60.0
STARTUP_ALLOWANCE_S = 2.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="base initial conditions (x8 rotations)")
    ap.add_argument("--repeats", type=int, default=3, help="timed generations (median)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes")
    ap.add_argument("--lsoda-n", type=int, default=40, help="trajectories solved by LSODA")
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
        f"ours: median {ours_s:.2f} s for {total} trajectories = {ours_us:.0f} us/traj "
        f"({args.workers} workers, RK4 dt = {m['dt_s'] * 1e3:g} ms, {m['n_samples']} samples)"
    )
    print(
        f"fit: MSE {m['fit_mse']:.2e} (median per trajectory {m['fit_mse_median']:.2e}, "
        f"{m['fit_mse_above_1e-8']} of {total} above 1e-8)"
    )

    loop = ClosedLoop.reference(m["preset"])
    rows = np.unique(np.linspace(0, total - 1, args.lsoda_n).round().astype(int))
    lsoda_s, errors = [], []
    for i in rows:
        t0 = time.perf_counter()
        ref = solve_reference(loop.rhs_cf, ds.x0[i], ds.times_s, "LSODA", 1e-8, 1e-8)
        lsoda_s.append(time.perf_counter() - t0)
        errors.append(float(np.abs(ds.trajectories[i] - ref).max()))
    lsoda_us = 1e6 * statistics.mean(lsoda_s)
    errors_arr = np.array(errors)
    yaw = wrap_angle(ds.trajectories[rows, :, 8].astype(float))
    crosses = np.abs(np.diff(yaw, axis=1)).max(axis=1) > np.pi  # yaw passes +-pi
    ratio = lsoda_us / ours_us
    print(
        f"LSODA(rtol=atol=1e-8), one process, {rows.size} trajectories: {lsoda_us:.0f} us/traj "
        f"(median {1e6 * statistics.median(lsoda_s):.0f})"
    )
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
        f"dataset: {total} traj in {ours_s:.1f} s ({ours_us:.0f} us/traj), "
        f"{ratio:.0f}x faster than LSODA(1e-8)"
    )
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
