"""``twin predict``: forecast trajectories for initial states with a trained operator.

twin predict --ic ics.npy -o forecast.npz                 # the shipped model
twin predict --ic ics.npy -o forecast.npz --model run.twin
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from twin.cli._args import writable_path
from twin.errors import DataError
from twin.state import STATE_DIM, STATE_NAMES

NPY_MAGIC = b"\x93NUMPY"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict",
        help="forecast 2.5 s trajectories for initial states (.npy) with a trained model",
        description="Reads initial states from a .npy file (N x 12, or one 12-vector, in the "
        "state order " + ", ".join(STATE_NAMES) + "; SI units, local NED, ZYX Euler angles, "
        "FRD body rates) and writes their forecasts to an .npz: trajectories (N x M x 12 on "
        "the model's sample grid), control_points (N x l x 12), knots, times_s, degree, "
        "model_id and state_names. Only .npy is read (not CSV): save the array with numpy.save.",
    )
    p.add_argument(
        "--ic",
        required=True,
        type=Path,
        metavar="ICS.npy",
        help="initial states, a .npy array of shape N x 12 or 12 (CSV is not read)",
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        type=writable_path,
        metavar="OUT.npz",
        help="output .npz (written as given, atomically)",
    )
    p.add_argument(
        "--model", default=None, metavar="MODEL", help="model file (default: the shipped model)"
    )
    p.set_defaults(run=run)


def read_initial_states(path: Path) -> np.ndarray:
    """Initial states (N, 12) float64 from a .npy file; DataError (one line) for a bad file."""
    if not path.is_file():
        raise DataError(
            f"initial-state file {path} does not exist"
            if not path.exists()
            else f"{path} is a directory, not a .npy file"
        )
    with path.open("rb") as f:
        magic = f.read(len(NPY_MAGIC))
    if magic != NPY_MAGIC:
        raise DataError(f"{path} is not a .npy file; save the N x 12 array with numpy.save")
    try:
        x = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DataError(f"{path} is not a readable .npy file ({reason[:120]})") from None
    if x.dtype.kind not in "fiu":
        raise DataError(f"{path} holds {x.dtype} values; initial states must be real numbers")
    shape = x.shape
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != STATE_DIM or x.shape[0] == 0:
        raise DataError(
            f"{path} has shape {shape}; "
            f"expected N x {STATE_DIM} initial states with N >= 1 (or one {STATE_DIM}-vector)"
        )
    x = x.astype(np.float64)
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise DataError(
            f"{path}: {rows.size} initial state(s) contain NaN or infinite values "
            f"(first at row {rows[0]})"
        )
    return x


def run(args: argparse.Namespace) -> int:
    from twin.operator.fast_operator import predict_batch
    from twin.operator.model_file import load_model, resolve_model

    x0 = read_initial_states(args.ic)
    model_path = resolve_model(args.model)
    op, info = load_model(model_path)
    pred = predict_batch(op, x0)
    times_s = np.linspace(*op.basis.domain, op.design.shape[0])
    model_id = info.model_id or f"{info.architecture}-{model_path.stem}"
    out = Path(args.output)
    tmp = out.with_name(out.name + ".part")
    try:
        with tmp.open("wb") as f:  # a file object: numpy appends no suffix
            np.savez(
                f,
                trajectories=pred.trajectories,
                control_points=pred.control_points,
                knots=np.asarray(info.knots, dtype=np.float64),
                times_s=times_s,
                degree=np.int64(info.degree),
                model_id=np.str_(model_id),
                state_names=np.array(STATE_NAMES),
            )
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    n, m, _ = pred.trajectories.shape
    print(f"wrote {out}: {n} forecast(s) of {m} x {STATE_DIM} over {times_s[-1]:g} s ({model_id})")
    return 0
