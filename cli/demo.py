"""``twin demo``: runs the built-in defaults end to end and says what it did."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="simulate a flight and build a small dataset on built-in defaults",
        description="Simulates a short closed-loop flight of the reference quadrotor (MCAP and "
        "tlog), and generates a small synthetic dataset, in an output folder.",
    )
    p.add_argument("-o", "--out-dir", type=Path, default=Path("demo"), help="output folder")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    raise NotImplementedError  # filled in once simulate and dataset exist
