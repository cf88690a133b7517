"""``twin dataset``: generate synthetic trajectory datasets and inspect dataset files."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from twin.cli._args import non_negative_int, positive_float, positive_int, writable_path
from twin.errors import ConfigError
from twin.vehicle.dynamics import DEFAULT_PRESET, DYNAMICS


def _rotations(text: str) -> tuple[float, ...]:
    """argparse type for --rotations: 'paper', 'none' or a comma list of angles (rad)."""
    from twin.datasets.sampling import parse_rotations

    try:
        return parse_rotations(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dataset",
        help="generate or inspect synthetic trajectory datasets",
        description="Synthetic datasets for the operator: random initial conditions in the "
        "paper's box (plus rotated copies), simulated closed-loop trajectories and their "
        "least-squares B-spline control points, in one .npz file with metadata.",
    )
    actions = p.add_subparsers(dest="dataset_action", metavar="ACTION", required=True)

    gen = actions.add_parser(
        "generate",
        help="simulate a dataset and save it",
        description="Samples N initial conditions uniformly in the paper's box (position +-2 m, "
        "velocity +-2 m/s, angles +-pi/4 rad, rates +-5 rad/s), adds each one's copies rotated "
        "about z, simulates every one (T = 2.5 s, 251 samples, RK4 at dt = 2.5 ms), fits 50 "
        "cubic B-spline control points per trajectory and writes one .npz file. "
        "Training set: --n 5000 --rotations paper (40,000 trajectories); "
        "test set: --n 1000 --rotations none --seed 1.",
    )
    gen.add_argument(
        "-o",
        "--output",
        type=writable_path,
        required=True,
        metavar="FILE",
        help="output .npz file (its folder must exist; an existing file is replaced)",
    )
    gen.add_argument(
        "--n",
        type=positive_int,
        default=5000,
        help="number of base initial conditions (default: %(default)s)",
    )
    gen.add_argument(
        "--rotations",
        type=_rotations,
        default="paper",
        metavar="ANGLES",
        help="rotated copies of each initial condition: 'paper' (pi, -pi/2, -pi/4, -pi/6, pi/4, "
        "pi/3, pi/2), 'none', or a comma list of radians such as pi/4,1.2 (write "
        "--rotations=-pi/2,pi/2 when the list starts with a minus sign; default: paper)",
    )
    gen.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="random seed of the initial conditions (default: %(default)s)",
    )
    gen.add_argument(
        "--preset",
        choices=sorted(DYNAMICS),
        default=DEFAULT_PRESET,
        help="vehicle dynamics preset (default: %(default)s)",
    )
    gen.add_argument(
        "--workers",
        type=positive_int,
        default=2,
        help="worker processes; results do not depend on it (default: %(default)s)",
    )
    gen.add_argument(
        "--n-ctrl",
        type=int,
        default=50,
        metavar="L",
        help="B-spline control points per component, at least 4 for the cubic "
        "(default: %(default)s)",
    )
    gen.add_argument(
        "--horizon",
        type=positive_float,
        default=2.5,
        metavar="SECONDS",
        help="trajectory length T in s, sampled every 0.01 s (default: %(default)s)",
    )
    gen.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    gen.set_defaults(dataset_run=_generate)

    info = actions.add_parser(
        "info",
        help="print a dataset file's metadata",
        description="Prints the metadata of a dataset file (without loading its arrays).",
    )
    info.add_argument("file", metavar="FILE", help="a .npz dataset file")
    info.add_argument("--json", action="store_true", help="print the full metadata as JSON")
    info.add_argument(
        "--check", action="store_true", help="also load and validate every array (slower)"
    )
    info.set_defaults(dataset_run=_info)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run ``twin dataset ACTION``; returns the exit code."""
    return int(args.dataset_run(args))


def _generate(args: argparse.Namespace) -> int:
    from twin.datasets.synthetic import generate, save

    start = time.perf_counter()
    ds = generate(
        args.n,
        rotations=args.rotations,
        seed=args.seed,
        preset=args.preset,
        n_ctrl=args.n_ctrl,
        horizon_s=args.horizon,
        workers=args.workers,
        progress=not args.quiet,
    )
    elapsed_gen = time.perf_counter() - start
    path = save(ds, args.output)
    elapsed = time.perf_counter() - start
    if not args.quiet:
        m = ds.metadata
        c = m["counts"]
        print(
            f"wrote {path}: {c['total']} trajectories ({c['base']} initial conditions x "
            f"{1 + c['rotations']}), preset {m['preset']}, seed {m['seed']}"
        )
        print(
            f"  simulated in {elapsed_gen:.1f} s ({1e6 * elapsed_gen / c['total']:.0f} us/traj, "
            f"{args.workers} workers), {elapsed:.1f} s with saving; "
            f"file {_size(path.stat().st_size)}"
        )
        print(
            f"  fit MSE {m['fit_mse']:.2e} (median {m['fit_mse_median']:.2e}, "
            f"{m['fit_mse_above_1e-8']} trajectories above 1e-8), "
            f"max abs fit error {m['fit_max_abs_error']:.2e}"
        )
    return 0


def _info(args: argparse.Namespace) -> int:
    from pathlib import Path

    from twin.datasets.synthetic import load, read_metadata

    meta = load(args.file).metadata if args.check else read_metadata(args.file)
    if args.json:
        print(json.dumps(meta, indent=2, sort_keys=True))
        return 0
    status = ", all arrays valid" if args.check else ""
    print(f"{args.file}: {_size(Path(args.file).stat().st_size)}{status}")
    for key, value in _flatten(meta):
        print(f"  {key}: {value}")
    return 0


def _flatten(meta: dict[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    """(dotted key, short text) pairs; long numeric lists are summarised."""
    out: list[tuple[str, str]] = []
    for key, value in meta.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.extend(_flatten(value, f"{name}."))
        elif isinstance(value, list) and (
            len(value) > 8 or any(isinstance(v, list) for v in value)
        ):
            out.append((name, _summarise(value)))
        else:
            out.append((name, json.dumps(value) if isinstance(value, list) else str(value)))
    return out


def _summarise(values: list[Any]) -> str:
    if all(isinstance(v, list) for v in values):
        return f"{len(values)} x {len(values[0]) if values else 0} matrix"
    if all(isinstance(v, int | float) for v in values):
        return f"{len(values)} values in [{min(values):.6g}, {max(values):.6g}]"
    return f"{len(values)} items"


def _size(n_bytes: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n_bytes < 1000 or unit == "GB":
            return f"{n_bytes:.0f} {unit}" if unit == "B" else f"{n_bytes:.1f} {unit}"
        n_bytes /= 1000
    return ""
