"""Fine-tuning routes side by side on a foreign vehicle, scored on held-out flights.

Simulates ten minutes of training flights of a foreign preset (default the PX4 x500: held and
disturbance missions, rich and radio telemetry, written as real tlogs) and two validation
flights, fine-tunes the shipped model with each route through the product's own command
(``twin finetune``), then scores the shipped model and every fine-tuned one on the held-out
seeds (default 10-12, the foreign-vehicle table's) against the truth, for every scenario
(``bench/check_foreign.py``'s, each model with its own physics baseline: the reference closed
loop for the shipped model, the identified one for a fine-tuned model).

    .venv/bin/python bench/check_finetune.py                       # rehearsal vs graybox
    .venv/bin/python bench/check_finetune.py --routes rehearsal --time-budget 120
    .venv/bin/python bench/check_finetune.py --time-budget 3600 --max-epochs 150   # by epochs

Printed: per route, the fine-tuning's wall time; per scenario and model, the position RMSE at
2.5 s for held setpoints with the best baseline over the twin and its 95 % band, the baselines,
and the issue's checks (held <= 0.5 x shipped and <= 0.5 x hold; disturbance <= hold; no
horizon worse than constant velocity over all forecasts).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from check_foreign import run_scenario, scenarios

from twin.adapters.sim_output import write_tlog
from twin.evaluation.log_evaluation import EvaluationConfig
from twin.simulator import fly
from twin.simulator.mission import make_mission

#: Route name -> extra ``twin finetune`` arguments.
ROUTES: dict[str, list[str]] = {
    "rehearsal": ["--route", "rehearsal"],
    "graybox": ["--route", "graybox"],
    "windows": ["--rehearsal", "0"],
}
#: Training flights: (mission, telemetry, seed); 8 x 75 s = 10 minutes.
TRAIN = [
    (m, t, 40 + 2 * i + j)
    for i, (m, t) in enumerate(
        [("held", "rich"), ("held", "radio"), ("disturbance", "rich"), ("disturbance", "radio")]
    )
    for j in range(2)
]
VAL = [("held", "rich", 60), ("disturbance", "rich", 61)]


def write_flights(root: Path, vehicle: str, duration_s: float) -> tuple[list[Path], list[Path]]:
    """The training and validation tlogs in ``root``."""
    out = []
    for group, flights, length in (("train", TRAIN, duration_s), ("val", VAL, 60.0)):
        paths = []
        for mission, telemetry, seed in flights:
            path = root / f"{group}_{mission}_{telemetry}_{seed}.tlog"
            flight = fly(
                make_mission(mission, seed, length), sensors=telemetry, seed=seed, vehicle=vehicle
            )
            write_tlog(flight, path)
            paths.append(path)
        out.append(paths)
    return out[0], out[1]


def finetune(route: str, train: list[Path], val: list[Path], out: Path, args: Any) -> float:
    """Runs ``twin finetune`` for one route; its wall time (s)."""
    cmd = [
        sys.executable, "-m", "twin", "finetune", *map(str, train), "--val", *map(str, val),
        "-o", str(out), "--vehicle", args.vehicle, "--time-budget", str(args.time_budget),
        "--max-epochs", str(args.max_epochs),
        "--no-report", "--quiet", *ROUTES[route],
    ]  # fmt: skip
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    print(done.stderr.strip().replace("\n", "\n   "))
    if done.returncode != 0:
        raise SystemExit(f"twin finetune --route {route} failed ({done.returncode})")
    return wall


def row(name: str, ev: Any) -> tuple[str, dict[str, Any]]:
    """One model's cells of one scenario: held at 2.5 s, and the all-forecasts cv check."""
    sc = ev.scores["truth"]
    held = sc.table("held")[-1]
    worst_cv = max(
        (h.rmse["twin"] / h.rmse["cv"] for h in sc.table() if h.n and h.rmse["cv"] > 0),
        default=float("nan"),
    )
    text = (
        f"{name:10s} {held.rmse['twin']:7.3f} x{held.ratio:5.2f} [{held.ratio_low:4.2f}, "
        f"{held.ratio_high:4.2f}] {held.best:>8s}  hold {held.rmse['hold']:6.3f} "
        f"cv {held.rmse['cv']:6.3f} setpoint {held.rmse['setpoint']:6.3f} "
        f"physics {held.rmse['physics']:6.3f}  worst twin/cv {worst_cv:4.2f}"
    )
    return text, {"twin": held.rmse["twin"], "hold": held.rmse["hold"], "worst_cv": worst_cv}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--routes", nargs="+", default=["rehearsal", "graybox"], choices=ROUTES)
    parser.add_argument("--vehicle", default="px4-x500")
    parser.add_argument("--duration", type=float, default=75.0, help="per training flight (s)")
    parser.add_argument("--time-budget", type=float, default=300.0, help="training seconds")
    parser.add_argument(
        "--max-epochs", type=int, default=200, help="epoch cap per route (twin finetune's)"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[10, 11, 12], help="held-out")
    parser.add_argument("--missions", nargs="+", default=["held", "disturbance", "moving"])
    parser.add_argument("--boot", type=int, default=300, help="bootstrap resamples")
    parser.add_argument("--keep", default=None, help="folder for the logs and models (kept)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep or tmp)
        root.mkdir(parents=True, exist_ok=True)
        train, val = write_flights(root, args.vehicle, args.duration)
        print(f"{len(train)} training flights ({len(train) * args.duration / 60:.1f} min), "
              f"{len(val)} validation flights, in {root}")  # fmt: skip
        models: dict[str, str | None] = {"shipped": None}
        for route in args.routes:
            print(f"== twin finetune, route {route}")
            path = root / f"{route}.pt"
            wall = finetune(route, train, val, path, args)
            print(f"   {route}: {wall:.0f} s wall, windowing and training included")
            models[route] = str(path)
        config = EvaluationConfig(n_boot=args.boot)
        failed = []
        for name, make in scenarios(args.missions).items():
            vehicle, _telemetry, mission = name.split("/")
            if vehicle != args.vehicle:
                continue
            print(f"== {name}: held setpoints, position RMSE (m) at 2.5 s vs truth; "
                  "x best baseline / twin [95 %]")  # fmt: skip
            cells = {}
            for label, model in models.items():
                ev = run_scenario(name, make, args.seeds, 60.0, config, model=model)["evaluation"]
                text, cells[label] = row(label, ev)
                print("   " + text)
            shipped = cells["shipped"]
            for label in args.routes:
                c = cells[label]
                checks = []
                if mission == "held":
                    checks.append(("<= 0.5 x shipped", c["twin"] <= 0.5 * shipped["twin"]))
                    checks.append(("<= 0.5 x hold", c["twin"] <= 0.5 * c["hold"]))
                if mission == "disturbance":
                    checks.append(("<= hold", c["twin"] <= c["hold"]))
                checks.append(("no horizon worse than cv", c["worst_cv"] <= 1.0))
                said = ", ".join(f"{what} {'PASS' if ok else 'FAIL'}" for what, ok in checks)
                print(f"   {label}: {said}")
                failed += [f"{name} {label} {what}" for what, ok in checks if not ok]
    print(f"\n{len(failed)} check(s) failed" + ("".join(f"\n  {f}" for f in failed)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
