"""``twin finetune``: fit the operator to a vehicle from its own logged flights.

twin finetune flights/ -o x500.pt --vehicle x500     # a folder; 1 in 4 held out to validate
twin finetune a.tlog b.tlog --val c.tlog -o x500.pt    # validation flights named
twin replay d.tlog --model x500.pt                     # the fitted twin
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
from pathlib import Path
from typing import Any


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "finetune",
        help="fit the twin to a vehicle from its own logged flights",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help="logs `twin replay` reads, or folders")
    p.add_argument("-o", "--output", required=True, help="the fine-tuned model file to write")
    p.add_argument("--val", nargs="+", default=None, metavar="LOG", help="validation flights")
    p.add_argument(
        "--val-fraction",
        type=float,
        default=0.25,
        help="without --val: the fraction of flights held out for validation (default 0.25)",
    )
    p.add_argument("--model", default=None, help="the base model (default: the shipped one)")
    p.add_argument("--vehicle", default="vehicle", help="the vehicle's name, for the model file")
    p.add_argument(
        "--time-budget", type=float, default=300.0, help="training seconds (default 300)"
    )
    p.add_argument(
        "--rehearsal",
        type=float,
        default=1.0,
        help="synthetic rows of the reference closed loop per log window (default 1; 0: none)",
    )
    p.add_argument(
        "--moving",
        action="store_true",
        help="also fit forecasts toward moving references and far waypoints (ArduPilot AUTO "
        "missions give few others)",
    )
    p.add_argument(
        "--max-gap",
        type=float,
        default=0.2,
        help="longest gap (s) between estimates inside a window (default 0.2; 1.1 for "
        "ground-station logs at 1 Hz, whose labels are then coarse)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="processes windowing the logs")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUTPUT.ckpt (written every 30 s of training, kept after Ctrl-C)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-report",
        action="store_true",
        help="skip the report (the validation flights replayed with both models; a PNG "
        "beside the model)",
    )
    p.set_defaults(run=run)


def _windows_of(job: tuple[str, str | None, int, bool, float]) -> Any:
    """One log's windows (runs in a worker process): the twin over the log, then the windows."""
    from twin.adapters.sources import open_source
    from twin.datasets.logged import windows_from_recording
    from twin.evaluation.log_evaluation import record_run
    from twin.operator.model_file import load_model, resolve_model

    path, model, flight, moving, max_gap_s = job
    op, info = load_model(resolve_model(model))
    with open_source(path, keep_dropped=False) as source:
        recording = record_run(source, model_path=model)
    return windows_from_recording(
        recording, op.basis, info.n_samples, flight, moving=moving, max_gap_s=max_gap_s
    )


def window_logs(
    paths: list[Path],
    model: str | None,
    workers: int,
    progress: bool = False,
    moving: bool = False,
    max_gap_s: float = 0.2,
) -> Any:
    """The windows of every log (``LogWindows``, flight i = ``paths[i]``), windowed in a pool
    of ``workers`` spawned processes (a fresh interpreter each: no fork of torch's threads);
    ``moving``, ``max_gap_s``: as ``windows_from_recording`` takes them."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from twin.datasets.logged import LogWindows

    jobs = [(str(p), model, i, moving, max_gap_s) for i, p in enumerate(paths)]
    bar = tqdm(total=len(jobs), desc="windowing logs", unit="log") if progress else None
    parts = []
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=spawn) as pool:
        for part in pool.map(_windows_of, jobs):
            parts.append(part)
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return LogWindows.concat(parts)


def print_report(val_logs: list[Path], base: str | None, tuned: str | Path) -> Path:
    """The fit's report on the validation flights: per flight and split, the base and the
    fine-tuned model beside hold, constant velocity and the setpoint (against the truth where
    the log has it, else its measured positions); a PNG beside the model. Returns its path."""
    from twin.adapters.sources import open_source
    from twin.evaluation.fit_report import SPLITS, fit_figure, fit_table
    from twin.evaluation.log_evaluation import EvaluationConfig, evaluate_log
    from twin.evaluation.plots import _pyplot

    config = EvaluationConfig(n_boot=300)
    panels = {}
    for log in val_logs:
        evals = []
        for model in (base, str(tuned)):
            with open_source(str(log), keep_dropped=False) as source:
                evals.append(evaluate_log(source, model_path=model, config=config))
        reference = "truth" if "truth" in evals[1].scores else "measured"
        if reference not in evals[1].scores:
            print(f"{log.name}: no positions to score against", file=sys.stderr)
            continue
        b, t = evals[0].scores[reference], evals[1].scores[reference]
        for split in SPLITS:
            if not any(h.n for h in t.table(split)):
                continue
            print(f"{log.name}: position RMSE (m) vs {reference}, setpoint {split}")
            print("  " + fit_table(b.table(split), t.table(split)).replace("\n", "\n  "))
        if not panels:  # the figure: the first validation flight with scores
            panels = {s: (b.table(s), t.table(s)) for s in SPLITS}
            title = f"{log.name}: base vs fine-tuned, position RMSE vs {reference}"
    png = Path(str(tuned) + ".png")
    if panels:
        figure = fit_figure(panels, title)
        figure.savefig(png, dpi=110)
        _pyplot().close(figure)
        print(f"figure: {png}", file=sys.stderr)
    return png


def _resume_state(ckpt: Path, n_train: int, n_val: int) -> dict[str, Any] | None:
    """The checkpoint to continue (``--resume``), checked against these windows; None (and a
    line saying so) when there is none."""
    import torch

    from twin.errors import ConfigError, DataError

    if not ckpt.is_file():
        print(f"no checkpoint {ckpt} to resume: starting afresh", file=sys.stderr)
        return None
    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torn or foreign file: said in one line
        reason = (str(exc).splitlines() or [type(exc).__name__])[0][:120]
        raise DataError(f"{ckpt} is not a readable fine-tuning checkpoint ({reason})") from None
    if list(state.get("windows", [])) != [n_train, n_val]:
        raise ConfigError(
            f"{ckpt} was made from other windows ({state.get('windows')} training/validation, "
            f"now {[n_train, n_val]}): give the same logs and options, or drop --resume"
        )
    print(f"resuming {ckpt} after epoch {state['epoch']}", file=sys.stderr)
    return state


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def split_flights(
    logs: list[Path], val: list[Path] | None, fraction: float, seed: int
) -> tuple[list[Path], list[Path]]:
    """Training and validation flights: ``val`` as given, else every flight in a seeded
    shuffle's last ``fraction`` (at least one each way)."""
    import numpy as np

    from twin.errors import ConfigError

    if val is not None:
        train = [p for p in logs if p not in val]
        if not train:
            raise ConfigError("every log is a validation flight: give others to train on")
        return train, val
    if not 0 < fraction < 1:
        raise ConfigError(f"--val-fraction must be in (0, 1), got {fraction}")
    if len(logs) < 2:
        raise ConfigError("one flight cannot be split by flight: give two or more, or --val LOG")
    order = np.random.default_rng(seed).permutation(len(logs))
    n_val = min(len(logs) - 1, max(1, math.ceil(fraction * len(logs))))
    val_idx = set(order[-n_val:].tolist())
    return (
        [p for i, p in enumerate(logs) if i not in val_idx],
        [p for i, p in enumerate(logs) if i in val_idx],
    )


def run(args: argparse.Namespace) -> int:
    """Windows, fine-tunes, checks against the base on the validation flights, writes."""
    from tqdm import tqdm

    from twin.datasets.logged import window_counts
    from twin.datasets.sampling import PAPER_ROTATIONS
    from twin.datasets.synthetic import generate
    from twin.errors import ConfigError, DataError
    from twin.operator.finetune import FinetuneConfig, finetune
    from twin.operator.model_file import ModelInfo, load_model, resolve_model, save_model

    config = FinetuneConfig(
        time_budget_s=args.time_budget, rehearsal=args.rehearsal, seed=args.seed
    )
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    from twin.cli._twin_run import expand_logs

    logs = expand_logs(args.logs)
    val_logs = expand_logs(args.val) if args.val else None
    train_logs, val_logs = split_flights(logs, val_logs, args.val_fraction, args.seed)
    base_path = resolve_model(args.model)
    op, info = load_model(base_path)  # a bad base model fails here, before any log is read
    flights = [*train_logs, *val_logs]
    if not args.max_gap > 0:
        raise ConfigError(f"--max-gap must be a positive number of seconds, got {args.max_gap}")
    windows = window_logs(
        flights, args.model, args.workers, not args.quiet, args.moving, args.max_gap
    )
    is_val = windows.flight >= len(train_logs)
    train, val = windows.subset(~is_val), windows.subset(is_val)
    if len(train) == 0 or len(val) == 0:
        c = windows.counts
        raise DataError(
            f"the logs gave {len(train)} training and {len(val)} validation windows (operator "
            "forecasts whose setpoint held over the horizon); of the other forecasts "
            f"{c.get('changed', 0)} were across a setpoint change, {c.get('not_operator', 0)} "
            f"not the operator's (fallback, disarmed), {c.get('gap', 0)} over a gap in the "
            f"estimates, {c.get('moving_skipped', 0)} toward a moving reference (--moving fits "
            "them): "
            "fine-tuning needs flights holding setpoints (GUIDED, LOITER, position hold)"
        )
    ckpt = Path(str(args.output) + ".ckpt")
    resume = _resume_state(ckpt, len(train), len(val)) if args.resume else None
    rehearsal = None
    if config.rehearsal > 0:
        per_ic = 1 + len(PAPER_ROTATIONS)  # each IC and its rotated copies
        n = max(1, math.ceil(config.rehearsal * len(train) / per_ic))
        ds = generate(n, seed=args.seed + 1, preset=info.preset, n_ctrl=info.n_ctrl)
        rehearsal = (ds.x0, ds.control_points)
    print(
        f"fine-tuning {info.model_id} on {len(train):,} windows of {len(train_logs)} flight(s) "
        f"(+{0 if rehearsal is None else len(rehearsal[0]):,} rehearsal rows), validating on "
        f"{len(val):,} windows of {len(val_logs)}",
        file=sys.stderr,
    )
    bar = None if args.quiet else tqdm(total=1000, desc="fine-tuning", unit="‰")

    def progress(epoch: int, val_mse: float, fraction: float) -> None:
        if bar is not None:
            bar.n = round(1000 * fraction)
            bar.set_postfix(epoch=epoch, val_mse=f"{val_mse:.3g}")
            bar.refresh()

    def checkpoint(state: dict[str, Any]) -> None:
        import os

        import torch

        tmp = ckpt.with_name(ckpt.name + ".part")
        torch.save({**state, "windows": [len(train), len(val)]}, tmp)
        os.replace(tmp, ckpt)

    result = finetune(
        op,
        (train.x0, train.ctrl),
        (val.x0, val.ctrl),
        config,
        rehearsal,
        progress,
        checkpoint=checkpoint,
        resume=resume,
    )
    if bar is not None:
        bar.close()
    print(
        f"validation trajectory MSE: base {result.base_val_mse:.4g}, fine-tuned "
        f"{result.val_mse:.4g} (epoch {result.best_epoch} of {result.epochs}, {result.stopped})",
        file=sys.stderr,
    )
    if not result.improved:
        raise DataError(
            "the fine-tuned model is no better than its base on the validation flights; "
            "nothing written (more or other flights, or a longer --time-budget, may help)"
        )
    recipe = {
        **info.recipe,
        "finetune": {
            **config.__dict__,
            "base_model": info.model_id,
            "base_file": base_path.name,
            "base_sha256": _sha256(base_path),
            "vehicle": args.vehicle,
            "train_logs": [{"name": p.name, "sha256": _sha256(p)} for p in train_logs],
            "val_logs": [{"name": p.name, "sha256": _sha256(p)} for p in val_logs],
            "windows": {"train": window_counts(train), "val": window_counts(val)},
            "rehearsal_rows": 0 if rehearsal is None else len(rehearsal[0]),
            "moving_windows": bool(args.moving),
            "max_gap_s": args.max_gap,
        },
    }
    metrics = {**info.metrics, "finetune": result.as_dict()}
    new_info = ModelInfo(
        **{
            **info.__dict__,
            "recipe": recipe,
            "metrics": metrics,
            "model_id": f"{info.model_id}+{args.vehicle}",
        }
    )
    save_model(args.output, op, new_info)
    ckpt.unlink(missing_ok=True)  # the model is written: nothing to resume
    if not args.no_report:
        print_report(val_logs, args.model, args.output)
    print(f"wrote {args.output} ({new_info.model_id}); score it: twin evaluate {args.output} "
          f"--logs {' '.join(str(p) for p in val_logs)}", file=sys.stderr)  # fmt: skip
    return 0
