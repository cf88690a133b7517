"""Each row of the "lean, fast and crash-safe" table, measured in one run with its baseline.

Rows (whole processes from the shell where the row says so, on this machine's cores):

1. ``twin --help``: wall (median of ``--repeats``) and peak RSS, against ``python -c pass``;
   target <= 0.3 s.
2. ``twin replay`` of a 90 s simulated flight (tlog), whole process: x real time, against the
   same twin's loop alone in this process (read + filter + forecasts, no output), and the
   read-only pass; target >= 60x whole process.
3. ``twin replay`` of a 10-minute flight (MCAP), whole process: x real time and CPU-s, with the
   read-only pass, the core (twin, no output) and the full in-process output in the same run,
   each as a ratio of the read-only time; target >= 100x whole process.
4. the estimator: median us per fused measurement on a 60 s flight (``bench_estimator``'s
   split), against one textbook 12-D filterpy ``KalmanFilter`` step per fused record; target
   <= 30 us.
5. the shipped operator's test MSE on ``--ics`` fresh box ICs against an independent DOP853
   solve (rtol = atol = 1e-10), beside the paper-shape FCNN and the free baselines
   (already at the setpoint, hold, constant velocity) on the same ICs in the same run and the
   paper's RNN figure (2.9e-6); target <= 2.9e-6.
6. batch-1 forecast (x0 -> 251 x 12, the fast path as shipped: its network compiled where the
   extension is built), median us, against the same path with its network in numpy and torch
   ``inference_mode`` on the same model in the same run; target <= 50 us.

    python bench/bench_lean.py                   # everything (about 5 min on 2 idle cores)
    python bench/bench_lean.py --rows 1 2 6      # some rows
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_startup  # noqa: E402  (this folder's own benchmarks, reused; stdlib only, so that

# row 1's child processes, forked from this one, do not inherit a large resident set)

TARGETS = {1: 0.3, 2: 60.0, 3: 100.0, 4: 30.0, 5: 2.9e-6, 6: 50.0}
PAPER_RNN_MSE = 2.9e-6  # the paper's Table I, RNN


def _verdict(row: int, value: float, lower_is_better: bool) -> str:
    target = TARGETS[row]
    ok = value <= target if lower_is_better else value >= target
    return f"target {'<=' if lower_is_better else '>='} {target:g}: {'met' if ok else 'NOT met'}"


def row_help(repeats: int) -> bool:
    runs = bench_startup.measure({"base": None, "help": ["--help"]}, HERE.parent, repeats)
    base = statistics.median(r.wall_s for r in runs["base"])
    wall = statistics.median(r.wall_s for r in runs["help"])
    rss = max(r.rss_mib for r in runs["help"])
    print(
        f"1. twin --help: {wall:.3f} s, {rss:.0f} MiB (python -c pass {base:.3f} s, "
        f"{max(r.rss_mib for r in runs['base']):.0f} MiB; x{wall / base:.1f}); "
        + _verdict(1, wall, True)
    )
    return wall <= TARGETS[1]


def _whole_replay(log: Path, out: Path, repeats: int) -> tuple[float, float]:
    """Median wall and CPU-s (the command and its workers) of ``twin replay LOG -o OUT``."""
    runs = [
        bench_startup.run_once(["replay", str(log), "-o", str(out), "--quiet"], HERE.parent, True)
        for _ in range(repeats)
    ]
    return statistics.median(r.wall_s for r in runs), statistics.median(r.cpu_s for r in runs)


def _simulate(path: Path, duration_s: float) -> None:
    from twin.adapters.sim_output import write_mcap, write_tlog
    from twin.simulator import default_mission, fly

    flight = fly(default_mission(seed=0, duration_s=duration_s), seed=0)
    (write_mcap if path.suffix == ".mcap" else write_tlog)(flight, path)


def row_replay(row: int, duration_s: float, suffix: str, repeats: int, tmp: Path) -> bool:
    import bench_replay

    from twin.adapters.mcap.twin_sink import McapTwinSink
    from twin.stream.sink import Sink

    log = tmp / f"flight{int(duration_s)}{suffix}"
    _simulate(log, duration_s)
    span = duration_s  # the simulated flight's length
    wall, cpu = _whole_replay(log, tmp / "whole.mcap", repeats)
    read = statistics.median(bench_replay.read_only(log)[0] for _ in range(repeats))
    core = statistics.median(bench_replay.twin_run(log, Sink)[0] for _ in range(repeats))
    parts = f"read-only {span / read:.0f}x, core {span / core:.0f}x"
    if row == 3:
        full = statistics.median(
            bench_replay.twin_run(log, lambda: McapTwinSink(tmp / "full.mcap"))[0]
            for _ in range(repeats)
        )
        parts += (
            f", full output in one process {span / full:.0f}x; as multiples of the read-only "
            f"time: core x{core / read:.2f}, full x{full / read:.2f}, "
            f"whole process x{wall / read:.2f}"
        )
    else:
        parts += f"; the whole process takes x{wall / core:.2f} the core's time"
    x_rt = span / wall
    print(
        f"{row}. twin replay of a {duration_s:.0f} s flight ({suffix[1:]}), whole process: "
        f"{wall:.2f} s = {x_rt:.0f}x real time, {cpu:.1f} CPU-s ({parts}); "
        + _verdict(row, x_rt, False)
    )
    return x_rt >= TARGETS[row]


def row_estimator(repeats: int) -> bool:
    import bench_estimator

    from twin.simulator import default_mission, fly
    from twin.stream.estimator import KalmanEstimator

    flight = fly(default_mission(seed=0, duration_s=60.0), seed=0)
    records = [e.msg for e in flight.delivered()]
    est = KalmanEstimator()
    fused = [
        t for _ in range(repeats) for t in bench_estimator.kinds_and_times(est, records)["fused"]
    ]
    ours = statistics.median(fused)
    textbook = statistics.median(bench_estimator.plain_filterpy(records, est))
    print(
        f"4. estimator: {ours:.1f} us per fused measurement (median of {len(fused):,}); one "
        f"12-D filterpy KalmanFilter predict + update {textbook:.1f} us (x{ours / textbook:.2f}); "
        + _verdict(4, ours, True)
    )
    return ours <= TARGETS[4]


def _truth(x0: np.ndarray, t_eval: np.ndarray) -> np.ndarray:
    import numpy as np

    from twin.vehicle.closed_loop import ClosedLoop
    from twin.vehicle.integrate import solve_reference

    loop = ClosedLoop.reference()
    return np.stack([solve_reference(loop.rhs_cf, x, t_eval, "DOP853", 1e-10, 1e-10) for x in x0])


def _free_baselines_mse(x0: np.ndarray, t_s: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Trajectory MSE against ``truth`` (N, K, 12) of what a user gets for free from x0 (N, 12)
    (setpoint-relative, so the setpoint is the origin) at times t_s (K,): already at the
    setpoint (zeros), hold (x0 throughout), constant velocity (position moved by x0's velocity,
    the rest held)."""
    import numpy as np

    hold = np.repeat(x0[:, None, :], t_s.size, axis=1)
    cv = hold.copy()
    cv[..., 0:3] += x0[:, None, 3:6] * t_s[None, :, None]
    guesses = {"at-the-setpoint": np.zeros_like(truth), "hold": hold, "constant velocity": cv}
    return {k: float(np.mean((g - truth) ** 2)) for k, g in guesses.items()}


def row_operator(n_ics: int, seed: int) -> bool:
    import numpy as np

    from twin.operator.fast_operator import FastOperator
    from twin.operator.model_file import read_model, resolve_model, without_expert
    from twin.state import PAPER_BOX

    shipped = resolve_model(None)
    models = {"shipped": shipped, "paper-shape FCNN": shipped.with_name("paper-fcnn.twin")}
    x0 = np.random.default_rng(1000 + seed).uniform(-PAPER_BOX, PAPER_BOX, (n_ics, 12))
    fasts = {name: FastOperator.from_model(read_model(p)) for name, p in models.items()}
    shipped_model = read_model(shipped)
    if shipped_model.info.has_expert:  # what the general network alone would score here
        fasts["its general network alone"] = FastOperator.from_model(without_expert(shipped_model))
    t_eval = next(iter(fasts.values())).times_s
    truth = _truth(x0, t_eval)
    mse: dict[str, tuple[float, float]] = {}
    for name, fast in fasts.items():
        per = np.mean((fast.trajectory(x0) - truth) ** 2, axis=(1, 2))
        boot = np.random.default_rng(0).choice(per, (1000, per.size)).mean(axis=1)
        mse[name] = (float(per.mean()), float(np.std(boot)))
    ours, spread = mse["shipped"]
    fcnn = mse["paper-shape FCNN"][0]
    expert = ""
    if "its general network alone" in mse:
        inside = int(fasts["shipped"].inside_expert(x0).sum())
        general, general_spread = mse["its general network alone"]
        expert = (
            f"; its box expert answered {inside} of the {n_ics} (its general network alone: "
            f"{general:.2e} +- {general_spread:.1e})"
        )
    free = _free_baselines_mse(x0, t_eval, truth)
    best = min(free, key=free.get)
    print(
        f"5. shipped operator: test MSE {ours:.2e} (+- {spread:.1e}) on {n_ics} fresh box ICs "
        f"against DOP853 1e-10{expert}; paper-shape FCNN {fcnn:.2e} (x{fcnn / ours:.0f}); "
        f"the paper's RNN {PAPER_RNN_MSE:.1e} (x{ours / PAPER_RNN_MSE:.2f} of it); "
        "free baselines on the same ICs: "
        + ", ".join(f"{k} {v:.3g}" for k, v in free.items())
        + f" (best, {best}, x{free[best] / ours:.2g} the operator's); "
        + _verdict(5, ours, True)
    )
    return ours <= TARGETS[5]


def row_batch1(repeats: int) -> bool:
    import bench_inference
    import numpy as np
    import torch

    from twin.operator.fast_operator import FastOperator
    from twin.operator.model_file import load_model, read_model, resolve_model
    from twin.state import PAPER_BOX

    op, _ = load_model(resolve_model(None))
    fast = FastOperator.from_operator(op)
    model = read_model(resolve_model(None))
    plain = FastOperator.from_model(model, compiled=False)  # the network in numpy
    xs = np.random.default_rng(0).uniform(-PAPER_BOX, PAPER_BOX, (256, 12))

    def torch_path(i: int) -> object:
        with torch.inference_mode():
            return op.trajectory(torch.as_tensor(xs[i % 256], dtype=torch.float32)[None])

    warm = min(500, repeats)
    ours = bench_inference._us(
        bench_inference._times_ns(lambda i: fast.trajectory(xs[i % 256]), repeats, warm)
    )
    theirs = bench_inference._us(bench_inference._times_ns(torch_path, repeats, warm))
    numpy_net = bench_inference._us(
        bench_inference._times_ns(lambda i: plain.trajectory(xs[i % 256]), repeats, warm)
    )
    route = "network in C" if fast.compiled else "network in numpy: the extension is not built"
    print(
        f"6. batch-1 forecast: {ours:.1f} us median (fast path, {route}); the network in numpy "
        f"{numpy_net:.1f} us (x{numpy_net / ours:.2f}); torch inference_mode "
        f"{theirs:.1f} us (x{theirs / ours:.1f}); " + _verdict(6, ours, True)
    )
    return ours <= TARGETS[6]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rows", type=int, nargs="+", default=sorted(TARGETS), choices=sorted(TARGETS))
    ap.add_argument("--repeats", type=int, default=3, help="whole-process runs per row")
    ap.add_argument("--ics", type=int, default=300, help="fresh test ICs for row 5")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    met = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for row in args.rows:
            if row == 1:
                met[row] = row_help(max(args.repeats, 5))
            elif row == 2:
                met[row] = row_replay(2, 90.0, ".tlog", args.repeats, tmp)
            elif row == 3:
                met[row] = row_replay(3, 600.0, ".mcap", args.repeats, tmp)
            elif row == 4:
                met[row] = row_estimator(1)
            elif row == 5:
                met[row] = row_operator(args.ics, args.seed)
            else:
                met[row] = row_batch1(5000)
            sys.stdout.flush()
    missed = [r for r, ok in met.items() if not ok]
    print("all targets met" if not missed else f"targets not met: rows {missed}")
    return 0 if not missed else 1


if __name__ == "__main__":
    sys.exit(main())
