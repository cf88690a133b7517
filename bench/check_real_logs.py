"""The twin's forecasts on real logs, scored against each log's measured positions.

For every log in ``../shared/data/`` (tlog, MCAP; DataFlash ``.bin`` / ``.log`` and ULog
``.ulg`` once ``open_source`` reads them, else the row says "not readable yet"): the log goes
through the assembled twin (``twin.evaluation.log_evaluation``); every forecast is compared at
tau = 0.5 ... 2.5 s with the log's measured position there (LOCAL_POSITION_NED, else
GLOBAL_POSITION_INT through the estimator's origin; interpolated between measurements at most
1.5 s apart), beside the baselines from the same estimate: hold, constant velocity (cv),
already-at-the-setpoint and the model's closed loop rolled out (physics). Printed per log: the
counts and a table per split (all forecasts; setpoint held over the horizon; setpoint changed;
no setpoint known); then one summary row per log: messages, setpoints read, forecasts
(operator / fallback), the twin's position RMSE at each tau and the ratio
RMSE(best baseline) / RMSE(twin) (> 1: the twin is better) with its 95 % bootstrap band.

    .venv/bin/python bench/check_real_logs.py
    .venv/bin/python bench/check_real_logs.py --json real_logs.json   # or --json - (stdout)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from twin.adapters.sources import open_source
from twin.errors import ConfigError, TwinError
from twin.evaluation.log_evaluation import (
    EvaluationConfig,
    LogEvaluation,
    evaluate_log,
    format_table,
)
from twin.stream.config import TwinConfig
from twin.stream.forecaster import ForecasterConfig

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
#: Splits printed per log, with their labels.
SPLIT_LABELS = {
    "all": "all forecasts",
    "held": "setpoint held over the horizon",
    "changed": "setpoint changed within the horizon",
    "none": "no setpoint known (station-keeping)",
}


#: The guard's promise: the twin's RMSE at most this fraction above the better of constant
#: velocity and hold, at every horizon (issue: "never worse ... by more than 5 %").
GUARD_TOLERANCE = 0.05


def evaluate_file(
    path: Path, config: EvaluationConfig, model: str | None, guard: bool = False
) -> dict[str, Any]:
    """One log's result: ``status`` ("ok", "not readable yet", "error"), and the evaluation."""
    try:
        source = open_source(str(path))
    except ConfigError as exc:
        if "cannot tell what" in str(exc):
            return {"file": path.name, "status": "not readable yet", "error": str(exc)}
        return {"file": path.name, "status": "error", "error": str(exc)}
    except TwinError as exc:
        return {"file": path.name, "status": "error", "error": str(exc)}
    t0 = time.perf_counter()
    try:
        twin_config = TwinConfig(forecaster=ForecasterConfig(guard=guard))
        ev = evaluate_log(source, twin_config, model_path=model, config=config)
    except TwinError as exc:
        return {"file": path.name, "status": "error", "error": str(exc)}
    finally:
        source.close()
    return {
        "file": path.name,
        "status": "ok",
        "wall_s": round(time.perf_counter() - t0, 2),
        "evaluation": ev,
    }


def print_details(result: dict[str, Any]) -> None:
    """The counts and a table per split of one log."""
    print(f"== {result['file']}: {result['status']}", end="")
    if result["status"] != "ok":
        print(f" ({result['error']})")
        return
    ev: LogEvaluation = result["evaluation"]
    c = ev.counts
    print(
        f" [{result['wall_s']:.1f} s]\n   {c['messages']:,} messages, {c['setpoints_read']} "
        f"setpoints read ({c['setpoint_targets_used']} local targets), {c['forecasts']} forecasts "
        f"({c['operator']} operator / {c['fallback']} constant-velocity fallback / "
        f"{c.get('disarmed', 0)} disarmed on the ground), "
        f"{c['epochs']} clock epoch(s); measured: {c['measured_source'] or 'none'} "
        f"({c['local_positions']} local, {c['gps_positions']} GPS, "
        f"{c['gps_before_origin']} GPS before the origin)"
    )
    for note in ev.notes:
        print(f"   NOTE: {note}")
    if "measured" not in ev.scores:
        return
    sc = ev.scores["measured"]
    print(f"   pairs scored {sc.pairs}, skipped {sc.skips}")
    for split, label in SPLIT_LABELS.items():
        rows = sc.table(split)
        if not any(h.n for h in rows):
            continue
        print(f"   -- {label} (position RMSE m vs measured)")
        print("   " + format_table(rows).replace("\n", "\n   "))
    for method in ("operator", "constant-velocity"):
        rows = sc.table("all", method)
        if any(h.n for h in rows) and any(h.n for h in sc.table("all", "constant-velocity")):
            print(f"   -- {method} forecasts only")
            print("   " + format_table(rows).replace("\n", "\n   "))


def summary_rows(results: list[dict[str, Any]], taus: tuple[float, ...]) -> list[str]:
    """One row per log: counts, the twin's RMSE and the ratio against the best baseline."""
    head = f"{'log':38s} {'msgs':>7s} {'setpts':>6s} {'fc op/cv/gnd':>15s}"
    head += "".join(f" {f'tau={t:g}s twin cv hold sp phys  best/twin':>51s}" for t in taus[-1:])
    lines = [head]
    for r in results:
        if r["status"] != "ok":
            lines.append(f"{r['file']:38s} {r['status']}")
            continue
        ev: LogEvaluation = r["evaluation"]
        c = ev.counts
        row = f"{r['file']:38s} {c['messages']:7d} {c['setpoints_read']:6d} "
        row += f"{c['operator']:5d}/{c['fallback']:<4d}/{c.get('disarmed', 0):<4d}"
        sc = ev.scores.get("measured")
        if sc is None or not any(h.n for h in sc.table()):
            lines.append(row + "  (no measured positions to score against)")
            continue
        h = sc.table()[-1]
        row += (
            f" {h.rmse['twin']:7.2f} {h.rmse['cv']:6.2f} {h.rmse['hold']:6.2f} "
            f"{h.rmse['setpoint']:6.2f} {h.rmse['physics']:6.2f}  {h.ratio:5.2f} "
            f"[{h.ratio_low:4.2f},{h.ratio_high:4.2f}] {h.best}"
        )
        lines.append(row)
    return lines


def rmse_rows(results: list[dict[str, Any]], split: str) -> list[str]:
    """Per log, twin / cv / hold / setpoint RMSE at every tau, and best/twin, for one split."""
    lines = []
    for r in results:
        if r["status"] != "ok" or "measured" not in r["evaluation"].scores:
            continue
        rows = r["evaluation"].scores["measured"].table(split)
        if not any(h.n for h in rows):
            lines.append(f"{r['file']:38s} (no pairs)")
            continue
        cells = " | ".join(
            f"{h.rmse['twin']:.2f}/{h.rmse['cv']:.2f}/{h.rmse['hold']:.2f}/{h.rmse['setpoint']:.2f}"
            f" x{h.ratio:.2f}"
            if h.n
            else "-"
            for h in rows
        )
        lines.append(f"{r['file']:38s} n={rows[0].n:<5d} {cells}")
    return lines


def guard_rows(results: list[dict[str, Any]]) -> tuple[list[str], bool]:
    """Per log and split, the worst ratio over the horizons of the twin's RMSE to the better of
    constant velocity and hold (the guard's promise: <= 1 + GUARD_TOLERANCE); and whether every
    log keeps it."""
    lines, ok = [], True
    for r in results:
        if r["status"] != "ok" or "measured" not in r["evaluation"].scores:
            continue
        cells = []
        for split in ("all", "held", "changed"):
            worst = r["evaluation"].scores["measured"].worst_vs_simple(split)
            if worst is None:
                cells.append(f"{split} -")
                continue
            ok &= worst <= 1 + GUARD_TOLERANCE
            cells.append(f"{split} {worst:.2f}")
        lines.append(f"{r['file']:38s} " + ", ".join(cells))
    return lines, ok


def to_json(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in results:
        item = {k: v for k, v in r.items() if k != "evaluation"}
        if "evaluation" in r:
            item.update(r["evaluation"].to_dict())
        out.append(item)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DATA, help=f"log folder (default {DATA})")
    parser.add_argument("--model", default=None, help="model file (default: the shipped one)")
    parser.add_argument(
        "--json", default=None, metavar="PATH", help="also write JSON ('-': stdout)"
    )
    parser.add_argument("--boot", type=int, default=1000, help="bootstrap resamples (0: none)")
    parser.add_argument("--max-gap", type=float, default=1.5, help="interpolation gap limit (s)")
    parser.add_argument(
        "--guard", action="store_true", help="guard the operator's forecasts (off by default)"
    )
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"no log folder {args.data}", file=sys.stderr)
        return 1
    config = EvaluationConfig(n_boot=args.boot, max_gap_s=args.max_gap)
    logs = sorted(p for p in args.data.iterdir() if p.is_file() and p.suffix.lower() != ".md")
    results = []
    for path in logs:
        result = evaluate_file(path, config, args.model, guard=args.guard)
        print_details(result)
        results.append(result)
    taus = config.horizons_s
    print(
        "\nsummary (position RMSE m vs the log's measured positions; ratio = best baseline / twin)"
    )
    print("\n".join(summary_rows(results, taus)))
    for split in ("all", "held", "changed"):
        print(
            f"\n{split}: twin/cv/hold/setpoint RMSE (m) x best/twin at tau = "
            + ", ".join(f"{t:g}" for t in taus)
            + " s"
        )
        print("\n".join(rmse_rows(results, split)))
    lines, kept = guard_rows(results)
    print(
        "\nworst twin / min(cv, hold) over tau, per split (guard "
        f"{'on' if args.guard else 'off'}; promise <= {1 + GUARD_TOLERANCE:.2f}): "
        + ("PASS" if kept else "FAIL")
    )
    print("\n".join(lines))
    if args.json:
        text = json.dumps(to_json(results), indent=1, allow_nan=False)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n")
            print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
