"""``twin finetune``: fit the operator to a vehicle from its own logged flights.

twin finetune flights/ -o x500.pt --vehicle x500     # a folder; 1 in 4 held out to validate
twin finetune a.tlog b.tlog --val c.tlog -o x500.pt    # validation flights named
twin replay d.tlog --model x500.pt                     # the fitted twin

Windowing on a Ray cluster (pip install 'twin[ray]'): --ray auto (a running cluster),
--ray ray://HOST:10001, or --ray local (a local instance of --workers CPUs); every worker must
read the logs by the paths given (a shared filesystem) and have twin installed.
Data-parallel training: torchrun --nproc-per-node 2 -m twin finetune ... (gloo, CPU): the
ranks window a share of the logs each and train DistributedDataParallel; rank 0 prints and
writes. --workers and the threads are per node, shared by its ranks.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from twin.operator.distributed import World

T = TypeVar("T")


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
        "--max-epochs",
        type=int,
        default=200,
        help="at most this many epochs (default 200); with a --time-budget the machine never "
        "reaches, the run no longer depends on the machine's speed",
    )
    p.add_argument(
        "--rehearsal",
        type=float,
        default=1.0,
        help="synthetic rows (of the --route closed loop) per log window (default 1; 0: none)",
    )
    p.add_argument(
        "--route",
        choices=("rehearsal", "graybox"),
        default="graybox",
        help="what the synthetic rows come from: the vehicle's own closed loop identified "
        "from the training windows (graybox, the default: a linear closed loop, kinematics "
        "fixed, accelerations fitted by output error), or the reference closed loop "
        "(rehearsal)",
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
    p.add_argument(
        "--labels",
        choices=("smoothed", "filtered"),
        default="smoothed",
        help="what a window's label is made of: the filter's estimates over the horizon "
        "smoothed (a Rauch-Tung-Striebel pass, also using later measurements; the default) or "
        "as they are; the inputs are the causal estimates either way",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="processes windowing the logs (default 2; under torchrun, per node)",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="window the logs as Ray tasks instead: `auto`, `ray://HOST:10001` or `local` "
        "(needs pip install 'twin[ray]'; a cluster must read the logs at the paths given)",
    )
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


def _windows_of(job: tuple[str, str | None, int, bool, float, str]) -> Any:
    """One log's windows (runs in a worker process): the twin over the log, then the windows."""
    from twin.adapters.sources import open_source
    from twin.datasets.logged import windows_from_recording
    from twin.evaluation.log_evaluation import record_run
    from twin.operator.model_file import load_model, resolve_model

    path, model, flight, moving, max_gap_s, labels = job
    op, info = load_model(resolve_model(model))
    with open_source(path, keep_dropped=False) as source:
        recording = record_run(source, model_path=model)
    return windows_from_recording(
        recording,
        op.basis,
        info.n_samples,
        flight,
        moving=moving,
        max_gap_s=max_gap_s,
        labels=labels,
    )


#: (path, model, flight, moving, max_gap_s, labels)
Job = tuple[str, str | None, int, bool, float, str]


def window_logs(
    paths: list[Path],
    model: str | None,
    workers: int,
    progress: bool = False,
    moving: bool = False,
    max_gap_s: float = 0.2,
    ray: str | None = None,
    labels: str = "smoothed",
) -> Any:
    """The windows of every log (``LogWindows``, flight i = ``paths[i]``), windowed in a pool
    of ``workers`` spawned processes (a fresh interpreter each: no fork of torch's threads), or
    as tasks on the Ray cluster at address ``ray``; ``moving``, ``max_gap_s``, ``labels``: as
    ``windows_from_recording`` takes them."""
    from twin.datasets.logged import LogWindows

    jobs = [(str(p), model, i, moving, max_gap_s, labels) for i, p in enumerate(paths)]
    return LogWindows.concat(window_parts(jobs, workers, progress, ray))


def window_parts(jobs: list[Job], workers: int, progress: bool, ray: str | None) -> list[Any]:
    """``_windows_of`` each job, in the jobs' order: in a spawned pool of ``workers``, or as
    Ray tasks (``ray``: the address); a bar of logs done when ``progress``."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="windowing logs", unit="log") if progress else None
    tick = (lambda: None) if bar is None else bar.update
    try:
        if not jobs:
            return []
        if ray is not None:
            return _ray_parts(jobs, ray, workers, tick)
        return _pool_parts(jobs, workers, tick)
    finally:
        if bar is not None:
            bar.close()


def _pool_parts(jobs: list[Job], workers: int, tick: Any) -> list[Any]:
    """The jobs in a pool of ``workers`` spawned processes; ``tick()`` after each."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    parts = []
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=spawn) as pool:
        for part in pool.map(_windows_of, jobs):
            parts.append(part)
            tick()
    return parts


def import_ray() -> Any:
    """The ``ray`` module, or the one-line error saying how to install it."""
    from twin.errors import MissingExtraError

    try:
        import ray
    except ImportError:
        raise MissingExtraError("ray", "--ray", "pip install 'twin[ray]'") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A ``ConfigError`` when nothing answers at a ``HOST:PORT`` (or ``ray://HOST:PORT``)
    address within ``timeout_s`` (Ray itself retries for minutes); other forms pass."""
    import socket

    from twin.errors import ConfigError

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError(f"--ray {address}: no Ray cluster answers there ({reason})") from None


def _ray_parts(jobs: list[Job], address: str, workers: int, tick: Any) -> list[Any]:
    """The jobs as Ray tasks (one CPU each) on the cluster at ``address`` (``local``: a new
    local instance of ``workers`` CPUs, shut down after), in the jobs' order; ``tick()`` as each
    comes back. A task's own error (a log it cannot read) is raised as it is."""
    from twin.errors import ConfigError, TwinError

    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        _check_reachable(address)
        options: dict[str, Any] = {"logging_level": "WARNING"}
        if address == "local":
            options |= {"num_cpus": workers, "include_dashboard": False}
        try:
            ray.init(address=address, **options)
        except Exception as exc:  # an unreachable or malformed address: one line
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
            raise ConfigError(f"--ray {address}: no Ray cluster there ({reason})") from None
    try:
        task = ray.remote(_windows_of)
        pending = {task.remote(job): i for i, job in enumerate(jobs)}
        parts: list[Any] = [None] * len(jobs)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                try:
                    parts[pending.pop(ref)] = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    if isinstance(exc.cause, (TwinError, OSError)):
                        raise exc.cause from None
                    raise
                tick()
        return parts
    finally:
        if started:
            ray.shutdown()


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


def _resume_state(
    ckpt: Path, n_train: int, n_val: int, world_size: int = 1
) -> dict[str, Any] | None:
    """The checkpoint to continue (``--resume``), checked against these windows and number of
    ranks; None (and a line saying so) when there is none."""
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
    if int(state.get("world_size", 1)) != world_size:
        raise ConfigError(
            f"{ckpt} was written by {state.get('world_size', 1)} process(es), now {world_size}: "
            "resume with as many (torchrun --nproc-per-node), or drop --resume"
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
    """Windows, fine-tunes, checks against the base on the validation flights, writes; under
    torchrun (RANK and WORLD_SIZE set) as one rank of a data-parallel run (see the module doc)."""
    from twin.operator.distributed import joined, world_from_env

    if args.ray is not None:
        import_ray()  # a missing extra is said before any work
    world = world_from_env()
    if world is None:
        return _run(args, None)
    with joined(world):
        return _run(args, world)


def _together(world: World | None, fn: Callable[[], T]) -> T:
    """``fn()``; in a world, on every rank, an error on any said once (by rank 0)."""
    if world is None:
        return fn()
    from twin.operator.distributed import agree

    return agree(world, fn)


def _on_main(world: World | None, fn: Callable[[], T]) -> T:
    """``fn()``; in a world, rank 0's alone, its value sent to every rank."""
    if world is None:
        return fn()
    from twin.operator.distributed import from_main

    return from_main(world, fn)


def _setup(args: argparse.Namespace) -> tuple[Any, ...]:
    """The checked recipe, flights and base model: (config, train_logs, val_logs, base_path,
    op, info)."""
    from twin.cli._twin_run import expand_logs
    from twin.errors import ConfigError
    from twin.operator.finetune import FinetuneConfig
    from twin.operator.model_file import load_model, resolve_model

    config = FinetuneConfig(
        time_budget_s=args.time_budget,
        max_epochs=args.max_epochs,
        rehearsal=args.rehearsal,
        seed=args.seed,
    )
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    logs = expand_logs(args.logs)
    val_logs = expand_logs(args.val) if args.val else None
    train_logs, val_logs = split_flights(logs, val_logs, args.val_fraction, args.seed)
    base_path = resolve_model(args.model)
    op, info = load_model(base_path)  # a bad base model fails here, before any log is read
    if not args.max_gap > 0:
        raise ConfigError(f"--max-gap must be a positive number of seconds, got {args.max_gap}")
    return config, train_logs, val_logs, base_path, op, info


def _windows(args: argparse.Namespace, flights: list[Path], world: World | None) -> Any:
    """Every flight's windows (flight i = ``flights[i]``); in a world, rank r windows flights
    r::size (with its share of the node's --workers) and the ranks exchange them."""
    from twin.datasets.logged import LogWindows

    progress = not args.quiet and (world is None or world.is_main)
    if world is None:
        return window_logs(
            flights,
            args.model,
            args.workers,
            progress,
            args.moving,
            args.max_gap,
            args.ray,
            args.labels,
        )
    from twin.operator.distributed import gather

    jobs = [
        (str(p), args.model, i, args.moving, args.max_gap, args.labels)
        for i, p in enumerate(flights)
    ]
    mine = jobs[world.rank :: world.size]
    workers = world.per_rank(args.workers)
    parts = _together(world, lambda: window_parts(mine, workers, progress, args.ray))
    by_flight: dict[int, Any] = {}
    for share, done in zip(gather(world, [j[2] for j in mine]), gather(world, parts), strict=True):
        by_flight.update(zip(share, done, strict=True))
    return LogWindows.concat([by_flight[i] for i in range(len(flights))])


def _split(windows: Any, n_train_logs: int) -> tuple[Any, Any]:
    """The training and validation windows (flights before ``n_train_logs``, after); a
    ``DataError`` saying why when either is empty."""
    from twin.errors import DataError

    is_val = windows.flight >= n_train_logs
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
    return train, val


def _identify(train: Any, op: Any, info: Any) -> Any:
    """The vehicle's linear closed loop identified from the training windows
    (``twin.datasets.identified``), shrunk toward the reference closed loop's."""
    from twin.datasets.identified import identify_closed_loop
    from twin.vehicle.closed_loop import ClosedLoop

    prior = ClosedLoop.reference(info.preset).linearised()
    return identify_closed_loop(train.ctrl, op.basis, prior)


def _rehearsal(
    config: Any,
    n_train: int,
    seed: int,
    info: Any,
    route: str = "rehearsal",
    loop: Any = None,
    basis: Any = None,
) -> Any:
    """Synthetic rows, (x0, ctrl), or None (``--rehearsal 0``): of the reference closed loop
    (``route`` "rehearsal"), or of the identified one ``loop`` ("graybox") on ``basis``."""
    from twin.datasets.sampling import PAPER_ROTATIONS
    from twin.datasets.synthetic import generate

    if config.rehearsal <= 0:
        return None
    if route == "graybox":
        from twin.datasets.identified import identified_rows

        n = max(1, math.ceil(config.rehearsal * n_train))
        return identified_rows(loop, n, basis, info.n_samples, seed + 1)
    per_ic = 1 + len(PAPER_ROTATIONS)  # each IC and its rotated copies
    n = max(1, math.ceil(config.rehearsal * n_train / per_ic))
    ds = generate(n, seed=seed + 1, preset=info.preset, n_ctrl=info.n_ctrl)
    return ds.x0, ds.control_points


def _run(args: argparse.Namespace, world: World | None) -> int:
    """``run`` in one process (``world`` None) or as one rank of ``world``."""
    from tqdm import tqdm

    from twin.datasets.logged import window_counts
    from twin.errors import DataError
    from twin.operator.finetune import finetune
    from twin.operator.model_file import ModelInfo, save_model

    config, train_logs, val_logs, base_path, op, info = _together(world, lambda: _setup(args))
    main = world is None or world.is_main
    size = 1 if world is None else world.size
    windows = _windows(args, [*train_logs, *val_logs], world)
    train, val = _together(world, lambda: _split(windows, len(train_logs)))
    ckpt = Path(str(args.output) + ".ckpt")
    resume = (
        _on_main(world, lambda: _resume_state(ckpt, len(train), len(val), size))
        if args.resume
        else None
    )
    loop = _on_main(world, lambda: _identify(train, op, info))
    rehearsal = _on_main(
        world,
        lambda: _rehearsal(config, len(train), args.seed, info, args.route, loop, op.basis),
    )
    if main:
        ranks = "" if world is None else f" on {size} ranks"
        print(
            f"fine-tuning {info.model_id} on {len(train):,} windows of {len(train_logs)} "
            f"flight(s) (+{0 if rehearsal is None else len(rehearsal[0]):,} rehearsal rows), "
            f"validating on {len(val):,} windows of {len(val_logs)}{ranks}",
            file=sys.stderr,
        )
    bar = None if args.quiet or not main else tqdm(total=1000, desc="fine-tuning", unit="‰")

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
        checkpoint=checkpoint if main else None,
        resume=resume,
        world=world,
    )
    if bar is not None:
        bar.close()
    if not main:
        return 0  # rank 0 reports and writes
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
            "labels": args.labels,
            "world_size": size,
            "route": args.route,
            "identified": loop.as_dict(),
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
