"""``twin train``: train an operator on a dataset file; writes a model file and checkpoints."""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path
from typing import Any

import numpy as np

from twin.cli._args import non_negative_int, positive_float, positive_int, writable_path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a B-spline operator on a dataset file",
        description="Trains a network that maps an initial state to B-spline control points, "
        "with the paper's loss (MSE of the sampled trajectory through the basis), Adam and a "
        "cosine learning-rate decay over the run. The run ends after --epochs, or when "
        "--time-budget runs out, or when the validation MSE reaches --target-loss. With --epochs "
        "the schedule runs over the epochs (a time budget may only stop it early, which the model "
        "file records), so the same command reproduces the same weights; without it the schedule "
        "follows the clock. A checkpoint (OUTPUT.ckpt) is written every minute; --resume "
        "continues from it and ends where an uninterrupted run would. --init MODEL makes the run "
        "a second stage: it starts from that model's weights and normalisation (its "
        "architecture and basis, a fresh optimiser and schedule), and the new model file "
        "records the first stage's recipe beside its own.",
    )
    p.add_argument(
        "dataset",
        type=Path,
        nargs="+",
        help="training set (.npz from `twin dataset generate`); several are joined (the same "
        "vehicle preset and spline)",
    )
    p.add_argument(
        "-o",
        "--output",
        type=writable_path,
        required=True,
        metavar="MODEL",
        help="output model file (twin-model/2, read without torch; suffix .twin by convention)",
    )
    from twin.operator.architectures import ARCHITECTURES, DEFAULT_ARCHITECTURE

    p.add_argument(
        "--arch",
        choices=sorted(ARCHITECTURES),
        help=f"architecture (default: {DEFAULT_ARCHITECTURE}, or --init's)",
    )
    p.add_argument(
        "--init",
        type=Path,
        metavar="MODEL",
        help="start from this model file's weights and normalisation (a second stage)",
    )
    p.add_argument("--width", type=positive_int, help="layer width (architecture default)")
    p.add_argument("--blocks", type=positive_int, help="resmlp: residual blocks (default 4)")
    p.add_argument("--epochs", type=positive_int, help="number of epochs")
    p.add_argument(
        "--time-budget",
        type=positive_float,
        metavar="SECONDS",
        help="wall-clock budget in s (default 600 when --epochs is not given)",
    )
    p.add_argument(
        "--target-loss",
        type=positive_float,
        metavar="MSE",
        help="stop once the validation MSE is at or below this",
    )
    p.add_argument("--batch-size", type=positive_int, default=256, help="(default: %(default)s)")
    p.add_argument("--lr", type=positive_float, default=1e-3, help="initial learning rate")
    p.add_argument("--lr-final", type=float, default=1e-6, help="final learning rate")
    p.add_argument(
        "--val-fraction",
        type=float,
        default=0.05,
        help="share of initial conditions held out for validation (default 0.05)",
    )
    p.add_argument(
        "--max-label-mse",
        type=float,
        default=1e-8,
        help="drop trajectories whose spline labels fit their samples worse than "
        "this (near gimbal lock); 0 keeps all (default: %(default)s)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="(default: %(default)s)")
    p.add_argument(
        "--threads",
        type=positive_int,
        default=2,
        help="torch threads (default 2); a run with --epochs is reproduced bit for bit only "
        "with the same number",
    )
    p.add_argument(
        "--model-id",
        metavar="ID",
        help="the model's id in its metadata and model card (default: ARCH-OUTPUT_STEM)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUTPUT.ckpt")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from twin.datasets.synthetic import load
    from twin.errors import ConfigError, DataError
    from twin.operator.model_file import ModelInfo, read_checkpoint, save_checkpoint, save_model
    from twin.operator.training import (
        TrainConfig,
        TrainState,
        count_parameters,
        make_operator,
        recipe,
        split_groups,
        train,
    )  # fmt: skip

    options = {k: v for k, v in (("width", args.width), ("blocks", args.blocks)) if v}
    base = None
    if args.init is not None:
        from twin.operator.model_file import read_model

        base = read_model(args.init)  # one-line DataError when it is not a model
    if base is not None:
        if options or (args.arch is not None and args.arch != base.info.architecture):
            raise ConfigError(
                "--arch, --width and --blocks come from the --init model "
                f"({base.info.architecture}, {base.info.options}); drop them"
            )
        arch, options = base.info.architecture, dict(base.info.options)
    else:
        from twin.operator.architectures import DEFAULT_ARCHITECTURE

        arch = args.arch or DEFAULT_ARCHITECTURE
    if "blocks" in options and arch != "resmlp":
        raise ConfigError("--blocks applies to --arch resmlp only")
    config = TrainConfig(
        architecture=arch, options=options, epochs=args.epochs,
        time_budget_s=args.time_budget if args.time_budget or args.epochs else 600.0,
        target_loss=args.target_loss, batch_size=args.batch_size, lr=args.lr,
        lr_final=args.lr_final, val_fraction=args.val_fraction, seed=args.seed,
        threads=args.threads,
    )  # fmt: skip
    parts = [load(path) for path in args.dataset]
    ds, meta = parts[0], parts[0].metadata
    _check_joinable(args.dataset, parts)
    x0 = np.concatenate([part.x0 for part in parts])
    ctrl = np.concatenate([part.control_points for part in parts])
    groups, label_mse, offset = [], [], 0
    for part in parts:  # rotated copies share their base IC, in each file
        base_count = part.metadata["counts"]["base"]
        groups.append(offset + np.arange(len(part)) % base_count)
        offset += base_count
        fit = part.fitter.reconstruct(part.control_points) - part.trajectories
        label_mse.append(np.mean(fit**2, axis=(1, 2)))
    groups, label_mse = np.concatenate(groups), np.concatenate(label_mse)
    keep = label_mse <= args.max_label_mse if args.max_label_mse > 0 else np.ones(len(x0), bool)
    if not keep.any():
        names = ", ".join(map(str, args.dataset))
        raise DataError(f"no trajectory of {names} fits within --max-label-mse")
    x0, ctrl, groups = x0[keep], ctrl[keep], groups[keep]
    train_idx, val_idx = split_groups(groups, config.val_fraction, config.seed)
    if base is None:
        op = make_operator(
            config, x0[train_idx], ctrl[train_idx], ds.knots, ds.degree, ds.times_s.size
        )
    else:
        op = _operator_from(base, ds)
    ckpt_path = Path(str(args.output) + ".ckpt")
    state = None
    if args.resume:
        if not ckpt_path.exists():
            raise ConfigError(f"no checkpoint {ckpt_path} to resume from; drop --resume")
        payload = read_checkpoint(ckpt_path)
        op.load_state_dict(payload["state_dict"])
        state = TrainState(**payload["train_state"])
    files = [
        {"file": path.name, "seed": part.metadata.get("seed"), "counts": part.metadata["counts"]}
        for path, part in zip(args.dataset, parts, strict=True)
    ]
    dataset_info = {
        "file": " + ".join(f["file"] for f in files),
        "format": meta.get("format"),
        "seed": files[0]["seed"] if len(files) == 1 else [f["seed"] for f in files],
        "counts": meta.get("counts") if len(files) == 1 else _summed_counts(files),
        **({} if len(files) == 1 else {"files": files}),
        "kept": int(keep.sum()),
        "dropped_labels": int((~keep).sum()),
        "max_label_mse": args.max_label_mse,
    }

    def info(state: TrainState) -> ModelInfo:
        last = state.history[-1] if state.history else {}
        return ModelInfo(
            architecture=config.architecture,
            options=options,
            n_ctrl=ds.basis.n_ctrl,
            degree=ds.degree,
            knots=[float(k) for k in ds.knots],
            n_samples=ds.times_s.size,
            preset=meta["preset"],
            recipe=recipe(
                config,
                dataset=dataset_info,
                command=shlex.join(_argv_of(args)),
                **({} if base is None else {"init": _stage_of(base)}),
            ),
            metrics={
                "parameters": count_parameters(op.net),
                "epochs": state.epoch,
                "train_time_s": round(state.elapsed_s, 1),
                "stopped_by": state.stopped_by,
                "val_mse": last.get("val_mse"),
                "train_mse": last.get("train_mse"),
                "history": state.history[-400:],
            },
            model_id=args.model_id or f"{config.architecture}-{Path(args.output).stem}",
            # a second stage from a model with an expert trains both (each on its own states)
            expert=None if base is None else base.info.expert,
        )

    def checkpoint(op, state: TrainState) -> None:
        extra = {
            "train_state": {
                "epoch": state.epoch,
                "elapsed_s": state.elapsed_s,
                "history": state.history,
                "best_val": state.best_val,
                "optimizer": state.optimizer,
                "rng": state.rng,
            }
        }
        save_checkpoint(ckpt_path, op, info(state), extra)

    bar = None if args.quiet else tqdm(total=1000, desc=f"training {arch}", unit="‰")

    def progress(state: TrainState, fraction: float) -> None:
        h = state.history[-1]
        bar.n = int(1000 * fraction)
        bar.set_postfix_str(
            f"epoch {state.epoch} train {h['train_mse']:.2e} val {h['val_mse']:.2e}", refresh=False
        )
        bar.refresh()

    t0 = time.perf_counter()
    try:
        state = train(
            op, config, x0, ctrl, train_idx, val_idx, state, progress if bar else None, checkpoint
        )
    finally:
        if bar:
            bar.close()
    path = save_model(args.output, op, info(state))
    last = state.history[-1]
    print(
        f"wrote {path}: {arch}, {count_parameters(op.net):,} parameters, "
        f"{state.epoch} epochs in {state.elapsed_s:.0f} s ({time.perf_counter() - t0:.0f} s "
        f"this run); validation MSE {last['val_mse']:.2e} on {val_idx.size} trajectories"
    )
    if state.stopped_by == "time-budget" and config.epochs is not None:
        print(f"note: the time budget stopped the run before its {config.epochs} epochs")
    print(
        json.dumps(
            {"val_mse": last["val_mse"], "epochs": state.epoch, "stopped_by": state.stopped_by}
        )
    )
    return 0


def _argv_of(args: argparse.Namespace) -> list[str]:
    """The whole command line that reproduces this run: every option that shapes the weights,
    defaults included (paths as given; --resume, --quiet left out: they do not)."""
    out = ["twin", "train", *map(str, args.dataset), "-o", str(args.output)]
    for flag, value in (
        ("--arch", args.arch),
        ("--init", args.init),
        ("--width", args.width),
        ("--blocks", args.blocks),
        ("--epochs", args.epochs),
        ("--time-budget", args.time_budget),
        ("--target-loss", args.target_loss),
        ("--batch-size", args.batch_size),
        ("--lr", args.lr),
        ("--lr-final", args.lr_final),
        ("--val-fraction", args.val_fraction),
        ("--max-label-mse", args.max_label_mse),
        ("--seed", args.seed),
        ("--threads", args.threads),
        ("--model-id", args.model_id),
    ):
        if value is not None:
            out += [flag, str(value)]
    return out


def _operator_from(base: Any, ds: Any) -> Any:
    """A torch operator with the --init model's weights and normalisation, checked against the
    dataset's basis (the labels must be the same spline)."""
    from twin.errors import DataError
    from twin.operator.model_file import to_torch_operator

    info = base.info
    same = info.n_ctrl == ds.basis.n_ctrl and info.n_samples == ds.times_s.size
    if not (same and _same_spline(np.asarray(info.knots), info.degree, ds.knots, ds.degree)):
        raise DataError(
            f"{base.path}: its basis ({info.n_ctrl} control points, degree {info.degree}, "
            f"{info.n_samples} samples) is not the dataset's ({ds.basis.n_ctrl}, {ds.degree}, "
            f"{ds.times_s.size}); --init needs a model trained on the same spline"
        )
    op = to_torch_operator(base)
    op.train()
    return op


def _stage_of(base: Any) -> dict[str, Any]:
    """What the new model file records of the --init model: its file, id, recipe and
    figures (its own first stage, if it had one, inside its recipe)."""
    metrics = {k: v for k, v in base.info.metrics.items() if k != "history"}
    return {
        "file": Path(base.path).name,
        "model_id": base.info.model_id,
        "recipe": base.info.recipe,
        "metrics": metrics,
    }


def _check_joinable(paths: list[Path], parts: list[Any]) -> None:
    """Several datasets join only when their vehicle and spline agree (one-line DataError)."""
    from twin.errors import DataError

    first = parts[0]
    for path, part in zip(paths[1:], parts[1:], strict=True):
        same = (
            part.metadata.get("preset") == first.metadata.get("preset")
            and _same_spline(part.knots, part.degree, first.knots, first.degree)
            and _same_values(part.times_s, first.times_s)
        )
        if not same:
            raise DataError(
                f"{path} cannot be joined with {paths[0]}: another vehicle preset or spline "
                "(knots, degree or sample times)"
            )


def _summed_counts(files: list[dict[str, Any]]) -> dict[str, int]:
    """The trajectory counts of several datasets, added up."""
    keys = ("base", "total")
    return {k: sum(int(f["counts"].get(k, 0)) for f in files) for k in keys}


def _same_values(a: np.ndarray, b: np.ndarray) -> bool:
    """Two arrays of the same shape and values (to 1e-12)."""
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=0, atol=1e-12))


def _same_spline(knots_a: np.ndarray, degree_a: int, knots_b: np.ndarray, degree_b: int) -> bool:
    """The same B-spline basis: degree and knot vector."""
    return degree_a == degree_b and _same_values(knots_a, knots_b)
