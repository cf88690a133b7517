"""Accuracy figures of the foundation, measured in one run.

- batched RK4 (the dataset integrator: dt = 2.5 ms, 4 steps per 10 ms sample) against scipy
  ``solve_ivp`` (DOP853, rtol = atol = 1e-10: ``twin.evaluation.truth.DEFAULT_REFERENCE``, the
  same truth as Table I's accuracy rows) over N initial conditions from the paper's box:
  max abs error (target <= 1e-6);
- the least-squares B-spline fit (l = 50, cubic, clamped uniform) of the RK4 samples against the
  scipy samples: MSE over 12 components x 251 samples (target <= 1e-8; floor ~6e-10).

    python bench/check_accuracy.py            # 1000 ICs, both presets; ~1 min on 2 cores
    python bench/check_accuracy.py --n 100
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from twin.evaluation.truth import DEFAULT_REFERENCE
from twin.operator.bspline import SplineFitter
from twin.state import PAPER_BOX
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.dynamics import DYNAMICS
from twin.vehicle.integrate import rk4

T_EVAL = np.linspace(0.0, 2.5, 251)


def measure(preset: str, n: int, seed: int, workers: int) -> dict[str, float]:
    loop = ClosedLoop.reference(preset)
    x0 = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, 12)) * PAPER_BOX
    t0 = time.perf_counter()
    ours = rk4(loop.rhs_cf, x0, T_EVAL, substeps=4)
    t_rk4 = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = DEFAULT_REFERENCE.solve(loop.rhs_cf, x0, T_EVAL, workers)
    t_ref = time.perf_counter() - t0
    fitter = SplineFitter.paper()
    fit = fitter.reconstruct(fitter.fit(ours))
    return {
        "max_abs_err": float(np.abs(ours - ref).max()),
        "fit_mse": float(np.mean((fit - ref) ** 2)),
        "fit_max_err": float(np.abs(fit - ref).max()),
        "rk4_us_per_traj": 1e6 * t_rk4 / n,
        "dop853_ms_per_traj_wall": 1e3 * t_ref / n,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=1000, help="initial conditions (default 1000)")
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--preset", choices=sorted(DYNAMICS), action="append")
    args = parser.parse_args()
    ok = True
    for preset in args.preset or sorted(DYNAMICS):
        m = measure(preset, args.n, args.seed, args.workers)
        passed = m["max_abs_err"] <= 1e-6 and m["fit_mse"] <= 1e-8
        ok &= passed
        print(
            f"{preset:12s} N={args.n}: RK4 vs DOP853(1e-10) max |err| = {m['max_abs_err']:.2e} "
            f"(<= 1e-6); spline fit l=50 MSE = {m['fit_mse']:.2e} (<= 1e-8), "
            f"max {m['fit_max_err']:.1e}; RK4 {m['rk4_us_per_traj']:.0f} us/traj at batch "
            f"{args.n}, DOP853 {m['dop853_ms_per_traj_wall']:.1f} ms/traj wall on "
            f"{args.workers} workers  [{'PASS' if passed else 'FAIL'}]"
        )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
