"""``twin demo``: the built-in defaults end to end, saying what each step did.

Until the streaming twin exists this simulates a flight (MCAP and tlog, with ground truth),
builds a small training and test set, evaluates the shipped operator on the test set, and saves
figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the built-in defaults end to end (simulate, datasets, operator, figures)",
        description="Simulates the default 60 s mission of the reference quadrotor to MCAP and "
        "tlog (with ground truth), generates a small training set (with the paper's rotations) "
        "and a test set, evaluates the shipped operator on the test set (Table I, figures), "
        "and saves a plot of the flight and of one spline fit.",
    )
    p.add_argument(
        "-o", "--out-dir", type=Path, default=Path("demo"), help="output folder (default: demo)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run each step as its own command; returns the first non-zero exit code, else 0."""
    from twin.cli import main

    out: Path = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    seed, test_seed = str(args.seed), str(args.seed + 1)  # fresh ICs for the test set
    test_set = ["dataset", "generate", "--n", "100", "--rotations", "none", "-o", out / "test.npz"]
    evaluation = ["evaluate", "--test", out / "test.npz", "-o", out / "evaluation"]
    evaluation += ["--no-rotation", "--baseline-ics", "10", "--quiet"]
    steps = [
        ("fly the default mission to MAVLink-in-MCAP", ["simulate", "-o", out / "flight.mcap"]),
        ("the same flight as a tlog (+ truth)", ["simulate", "-o", out / "flight.tlog"]),
        (
            "a small training set: 250 ICs x 8 (paper's rotations)",
            ["dataset", "generate", "--n", "250", "-o", out / "train.npz", "--seed", seed],
        ),
        ("a test set: 100 fresh ICs", [*test_set, "--seed", test_seed]),
        (
            "the shipped operator on that test set (Table I, error vs radius, IC families)",
            evaluation,
        ),
    ]
    for what, argv in steps:
        argv = [str(a) for a in argv]
        if argv[0] != "evaluate" and "--seed" not in argv:
            argv += ["--seed", seed]
        print(f"\n== {what}\n$ twin {' '.join(argv)}", flush=True)
        rc = main(argv)
        if rc:
            return rc
    print("\n== figures", flush=True)
    for path in _figures(out):
        print(f"wrote {path}")
    print(f"\ndemo done: outputs in {out}/ (open flight.mcap in Foxglove; see flight.png)")
    return 0


def _figures(out: Path) -> list[Path]:
    from twin.datasets.synthetic import load
    from twin.plotting import flight_figure, spline_fit_figure

    with np.load(out / "flight.truth.npz") as truth:
        t0 = truth["t_ns"][0]
        fig = flight_figure(
            (truth["t_ns"] - t0) / 1e9,
            truth["x"],
            (truth["setpoint_t_ns"] - t0) / 1e9,
            truth["setpoints"],
        )
    flight_png = out / "flight.png"
    fig.savefig(flight_png, dpi=110)
    ds = load(out / "test.npz")
    i = int(np.argmax(np.linalg.norm(ds.x0, axis=1)))  # the most demanding IC of the set
    fig = spline_fit_figure(ds.times_s, ds.trajectories[i], ds.basis, ds.control_points[i])
    fit_png = out / "spline_fit.png"
    fig.savefig(fit_png, dpi=110)
    return [flight_png, fit_png]
