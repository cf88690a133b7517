"""``twin demo``: the built-in defaults end to end — simulate a flight, replay it through the
twin with the shipped model, print the error summary, save a plot."""

from __future__ import annotations

import argparse
from pathlib import Path

from twin.cli._args import positive_float


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="simulate a flight, replay it through the twin, print the summary, save a plot",
        description="Simulates the default mission of the built-in quadrotor to MAVLink-in-MCAP "
        "(with ground truth), replays it through the streaming twin with the shipped model "
        "(Kalman filter, forecasts at 10 Hz, realised errors), writes demo.mcap with inputs, "
        "estimates, forecasts, errors and Foxglove viewer channels, prints the error summary "
        "(twin vs a constant-velocity extrapolation) and saves demo.png.",
    )
    p.add_argument(
        "-o", "--out-dir", type=Path, default=Path("demo"), help="output folder (default: demo)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the flight (default 0)")
    p.add_argument(
        "--duration", type=positive_float, default=60.0, help="flight time, s (default 60)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Runs each step as its own command; returns the first non-zero exit code, else 0."""
    from twin.cli import main

    out: Path = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    flight, result = out / "flight.mcap", out / "demo.mcap"
    simulate = ["simulate", "-o", flight, "--seed", args.seed, "--duration", args.duration]
    replay = ["replay", flight, "-o", result, "--summary-json", out / "summary.json"]
    steps = [
        (f"fly the default mission for {args.duration:g} s to MAVLink-in-MCAP", simulate),
        ("replay it through the twin with the shipped model", replay),
    ]
    for what, argv in steps:
        argv = [str(a) for a in argv]
        print(f"\n== {what}\n$ twin {' '.join(argv)}", flush=True)
        rc = main(argv)
        if rc:
            return rc
    from twin.adapters.mcap.twin_output import read_twin_output, run_figure

    figure = out / "demo.png"
    run_figure(read_twin_output(result)).savefig(figure, dpi=110)
    print(f"\n== plot\nwrote {figure}")
    print(f"\ndemo done: open {result} in Foxglove (or any MCAP viewer); see {figure}")
    return 0
