"""``twin evaluate``: evaluate models on a test set as the paper does; writes a report folder."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from twin.cli._args import non_negative_int, positive_int

FIGURES = {"radius": "error_vs_radius.png", "rotation": "rotation.png", "families": "families.png"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate models on a test set (Table I, error vs radius, rotation test), or "
        "on logs against their measured positions (--logs)",
        description="Evaluates one or more model files on a test set made by `twin dataset "
        "generate --rotations none`: test MSE against an independent high-accuracy solve of "
        "each test IC (scipy DOP853 at rtol = atol = 1e-10; per group, max error), evaluation "
        "time, the ODE baselines measured in the same run (scipy RK45 at "
        "default tolerance, LSODA at 1e-8, batched RK4), error vs initial-condition radius, the "
        "rotation test against the system's own deviation, and the paper's hand-picked initial "
        "conditions. Writes report.md, report.json and PNG figures to the output folder.",
    )
    p.add_argument(
        "models",
        nargs="*",
        type=Path,
        metavar="MODEL",
        help="model files (.twin, or old torch .pt); none: the shipped default model",
    )
    p.add_argument("--test", type=Path, default=None, metavar="FILE", help="test set (.npz)")
    p.add_argument(
        "--logs",
        nargs="+",
        default=None,
        metavar="LOG",
        help="instead of a test set: logs (anything `twin replay` reads); the model's forecasts "
        "scored against each log's measured positions (and the truth of simulated ones) beside "
        "hold, constant velocity and already-at-the-setpoint, split by setpoint held / changed; "
        "a table per log, <log>.png and logs.json in the output folder",
    )
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("evaluation"),
        metavar="DIR",
        help="report folder, created if missing (default: %(default)s)",
    )
    p.add_argument("--no-rotation", action="store_true", help="skip the rotation test")
    p.add_argument(
        "--rotation-ics",
        type=positive_int,
        default=200,
        metavar="N",
        help="test ICs rotated to each of the 85 angles (default: %(default)s)",
    )
    p.add_argument(
        "--baseline-ics",
        type=positive_int,
        default=50,
        metavar="N",
        help="test ICs solved one by one with scipy RK45 and LSODA (default: %(default)s)",
    )
    p.add_argument(
        "--rk4-batch",
        type=positive_int,
        default=1000,
        metavar="N",
        help="batch size of the timed RK4 baseline and of model timing (default: %(default)s)",
    )
    p.add_argument(
        "--truth-ics",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="test ICs solved by the reference (scipy DOP853, rtol = atol = 1e-10) that every "
        "accuracy row is measured against; 0: all (default), else at least --baseline-ics",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=2,
        help="processes for the reference solve (default: %(default)s)",
    )
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=run)


def _output_dir(path: Path) -> Path:
    from twin.errors import ConfigError

    if path.exists() and not path.is_dir():
        raise ConfigError(f"{path} exists and is not a folder; give a folder for the report")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _load_models(paths: list[Path], times_s, n_ctrl: int) -> tuple[list, list[Path]]:
    """The models (``EvalModel``) of ``paths`` (or the shipped default) and their files."""
    from twin.evaluation.paper import EvalModel, check_compatible
    from twin.operator.model_file import load_model, resolve_model

    files = [resolve_model(p) for p in paths] or [resolve_model(None)]
    models, seen = [], set()
    for f in files:
        op, info = load_model(f)
        name = info.model_id or f.stem
        while name in seen:
            name += "'"
        seen.add(name)
        model = EvalModel(name, op, info)
        check_compatible(model, times_s, n_ctrl)
        models.append(model)
    return models, files


def _progress(quiet: bool):
    """(callback(stage, done, total), close()) drawing one tqdm bar per stage."""
    from tqdm import tqdm

    bars: dict[str, tqdm] = {}

    def update(stage: str, done: int, total: int) -> None:
        if quiet:
            return
        if stage not in bars:
            for bar in bars.values():
                bar.close()
            bars[stage] = tqdm(total=total, desc=stage, dynamic_ncols=True, leave=False)
        bars[stage].n = done
        bars[stage].refresh()

    def close() -> None:
        for bar in bars.values():
            bar.close()

    return update, close


def run(args: argparse.Namespace) -> int:
    from twin.errors import ConfigError

    if args.logs:
        return run_logs(args)
    if args.test is None:
        raise ConfigError("give a test set (--test FILE.npz) or logs to score (--logs LOG...)")
    return run_test_set(args)


def run_logs(args: argparse.Namespace) -> int:
    """``twin evaluate --logs``: each log's forecasts against its measured positions."""
    from twin.adapters.sources import open_source
    from twin.evaluation.log_evaluation import EvaluationConfig, evaluate_log, format_table
    from twin.evaluation.plots import _pyplot, log_error_figure
    from twin.operator.model_file import resolve_model

    if len(args.models) > 1:
        from twin.errors import ConfigError

        raise ConfigError("--logs scores one model at a time; give at most one MODEL")
    model = args.models[0] if args.models else None
    model_name = resolve_model(model).name
    out_dir = _output_dir(args.output)
    config = EvaluationConfig(seed=args.seed)
    results = []
    for log in args.logs:
        with open_source(log, keep_dropped=False) as source:
            ev = evaluate_log(source, model_path=model, config=config)
        c = ev.counts
        print(
            f"{log}: {c['messages']:,} messages, {c['setpoints_read']:,} setpoints read, "
            f"{c['forecasts']:,} forecasts ({c['operator']:,} operator, {c['fallback']:,} "
            f"constant velocity, {c.get('disarmed', 0):,} disarmed); model {model_name}"
        )
        for ref, scores in ev.scores.items():
            tables = {s: scores.table(s) for s in ("all", "held", "changed")}
            for split, rows in tables.items():
                if any(h.n for h in rows):
                    print(f"  position RMSE (m) vs {ref}, setpoint {split}:")
                    print("    " + format_table(rows).replace("\n", "\n    "))
            stem = Path(log).name.replace(".", "_")
            figure = log_error_figure(tables, f"{Path(log).name}: position RMSE vs {ref}")
            png = out_dir / f"{stem}.{ref}.png"
            figure.savefig(png, dpi=110)
            _pyplot().close(figure)
            print(f"  figure: {png}")
        results.append({"log": str(log), "model": model_name, **ev.to_dict()})
    report = out_dir / "logs.json"
    report.write_text(json.dumps(results, indent=1, allow_nan=False) + "\n")
    print(f"wrote {report}")
    return 0


def run_test_set(args: argparse.Namespace) -> int:
    import torch

    from twin.datasets.synthetic import load
    from twin.evaluation.paper import FAMILY_COMPONENTS, EvalSettings, evaluate
    from twin.evaluation.plots import (
        _pyplot,
        ic_family_figure,
        radius_error_figure,
        rotation_figure,
    )
    from twin.evaluation.report import format_table
    from twin.evaluation.report import report_markdown as markdown
    from twin.vehicle.closed_loop import ClosedLoop

    ds = load(args.test)
    models, files = _load_models(list(args.models), ds.times_s, ds.basis.n_ctrl)
    out_dir = _output_dir(args.output)
    preset = ds.metadata.get("preset")
    for m in models:
        if m.info.preset != preset:
            print(
                f"twin evaluate: note: {m.name} was trained on preset {m.info.preset!r}, "
                f"the test set is {preset!r}",
                file=sys.stderr,
            )
    torch.set_num_threads(args.threads)
    loop = ClosedLoop.reference(preset)
    settings = EvalSettings(
        baseline_ics=args.baseline_ics,
        rk4_batch=args.rk4_batch,
        timing_batch=args.rk4_batch,
        rotation_ics=0 if args.no_rotation else args.rotation_ics,
        seed=args.seed,
        truth_ics=args.truth_ics,
        workers=args.workers,
    )
    update, close = _progress(args.quiet)
    try:
        ev = evaluate(models, ds.x0, ds.trajectories, ds.times_s, loop.rhs_cf, settings, update)
    finally:
        close()
    ev.context["test_file"] = args.test.name
    ev.context["preset"] = preset
    ev.context["model_files"] = {m.name: f.name for m, f in zip(models, files, strict=True)}

    plt = _pyplot()
    figs = {"radius": radius_error_figure(ev.radius, ev.rmse, ev.profiles)}
    if ev.rotation is not None:
        r = ev.rotation
        figs["rotation"] = rotation_figure(
            r.angles_rad, r.system_dev, r.model_dev, r.model_err, r.radius
        )
    fam = ev.families
    figs["families"] = ic_family_figure(
        ds.times_s,
        [f.label for f in fam.families],
        [f.colour for f in fam.families],
        fam.truths,
        fam.preds,
        FAMILY_COMPONENTS,
    )
    written = {}
    for role, fig in figs.items():
        fig.savefig(out_dir / FIGURES[role], dpi=110)
        plt.close(fig)
        written[role] = FIGURES[role]
    (out_dir / "report.md").write_text(markdown(ev, written), encoding="utf-8")
    report = json.dumps(ev.to_dict(), allow_nan=False, indent=1)
    (out_dir / "report.json").write_text(report + "\n", encoding="utf-8")

    print(format_table(ev.rows))
    t = ev.context["truth"]
    vs = ", ".join(f"{k} {v:.2e}" for k, v in t["models_mse_vs_samples"].items())
    print(
        f"truth of every accuracy row: {t['solver']}, first {t['n_ics']} test ICs "
        f"({t['seconds']:.0f} s, {t['workers']} worker(s)); the test set's samples vs it: MSE "
        f"{t['samples_vs_truth']['mse']:.1e}, max |err| {t['samples_vs_truth']['max_abs']:.1e}; "
        f"models' MSE vs the samples instead: {vs}"
    )
    if ev.rotation is not None:
        r = ev.rotation
        devs = ", ".join(f"{k} {v.mean():.2e}" for k, v in r.model_dev.items())
        print(
            f"rotation test ({r.radius.size} ICs x {r.angles_rad.size} angles): mean deviation "
            f"system {r.system_dev.mean():.2e}, {devs}"
        )
    print(f"wrote {out_dir / 'report.md'}, report.json and {', '.join(written.values())}")
    return 0
