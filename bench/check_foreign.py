"""The twin's forecasts on simulated flights, scored against the truth (and the measurements),
for every vehicle and telemetry profile the simulator offers, on held-out seeds.

Each flight (``twin.simulator.fly``) goes through the assembled twin as a Source
(``twin.simulator.source.FlightSource``, truth on ``/truth/state``) and
``twin.evaluation.log_evaluation`` scores every forecast at tau = 0.5 ... 2.5 s against the true
position there, beside the baselines from the same estimate: hold, constant velocity (cv),
already-at-the-setpoint and the model's closed loop rolled out (physics); split into "setpoint
held over the horizon" and "setpoint changed", and operator forecasts vs constant-velocity
fallbacks. Printed per scenario (vehicle x telemetry profile, all its seeds pooled): a table per
split, with the ratio RMSE(best baseline) / RMSE(twin) (> 1: the twin is better) and its 95 %
bootstrap band.

    .venv/bin/python bench/check_foreign.py                      # every scenario, seeds 10-12
    .venv/bin/python bench/check_foreign.py --seeds 10 11 --duration 60 --json foreign.json

Scenarios: every vehicle of ``twin.vehicle.fleet.VEHICLES`` x every telemetry profile of
``twin.simulator.sensors.TELEMETRY_PROFILES`` x the missions asked for (``--missions``, default
held, moving, circle; ``twin.simulator.mission.MISSIONS``); ``--vehicles`` / ``--telemetry``
pick a subset.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from twin.evaluation.log_evaluation import (
    EvaluationConfig,
    Recording,
    evaluate_recording,
    format_table,
    record_run,
)
from twin.evaluation.physics_baseline import PhysicsBaseline
from twin.simulator import SimulatedFlight, default_mission, fly
from twin.simulator.source import FlightSource
from twin.stream.config import TwinConfig
from twin.stream.forecaster import ForecasterConfig

#: A scenario: (seed, duration s) -> a simulated flight.
FlightFn = Callable[[int, float], SimulatedFlight]


def _reference(seed: int, duration_s: float) -> SimulatedFlight:
    return fly(default_mission(seed, duration_s), seed=seed)


def _scenario(vehicle: str, telemetry: str, mission: str) -> FlightFn:
    from twin.simulator.mission import make_mission

    def make(seed: int, duration_s: float) -> SimulatedFlight:
        return fly(
            make_mission(mission, seed, duration_s), sensors=telemetry, seed=seed, vehicle=vehicle
        )

    return make


def scenarios(missions: list[str]) -> dict[str, FlightFn]:
    """name -> flight factory, ``"<vehicle>/<telemetry>/<mission>"``: every vehicle preset and
    telemetry profile the simulator offers, on ``missions``; the reference vehicle on its default
    mission with the default telemetry where the simulator has no presets."""
    try:
        from twin.simulator.sensors import TELEMETRY_PROFILES
        from twin.vehicle.fleet import VEHICLES
    except ImportError:
        return {"reference/rich/default": _reference}
    return {
        f"{v}/{t}/{m}": _scenario(v, t, m)
        for v in VEHICLES
        for t in TELEMETRY_PROFILES
        for m in missions
    }


SPLIT_LABELS = {
    "held": "setpoint held over the horizon",
    "changed": "setpoint changed within the horizon",
    "all": "all forecasts",
}


def merged(recordings: list[Recording]) -> Recording:
    """Several runs as one recording: each run's epochs stay apart (new epoch indices)."""
    out = Recording(local=[], gps=[], truth=[], targets=[])
    for rec in recordings:
        base = len(out.local)
        out.forecasts += [(base + e, fc) for e, fc in rec.forecasts]
        out.estimates += [(base + e, est) for e, est in rec.estimates]
        for name in ("local", "gps", "truth", "targets"):
            getattr(out, name).extend(getattr(rec, name))
        out.origins += rec.origins
        out.gps_before_origin += rec.gps_before_origin
    summaries = [r.summary for r in recordings]
    out.summary = {
        "inputs": {"messages": sum(s.get("inputs", {}).get("messages", 0) for s in summaries)},
        "forecaster": {
            "targets": sum(s.get("forecaster", {}).get("targets", 0) for s in summaries)
        },
        "status": ",".join(sorted({s.get("status", "") for s in summaries})),
    }
    return out


def run_scenario(
    name: str,
    make: FlightFn,
    seeds: list[int],
    duration_s: float,
    config: EvaluationConfig,
    guard: bool = False,
    model: str | None = None,
) -> dict[str, Any]:
    """Every seed of one scenario flown, run and pooled; the evaluation and timings."""
    t0 = time.perf_counter()
    twin_config = TwinConfig(forecaster=ForecasterConfig(guard=guard))
    recordings = [
        record_run(FlightSource(make(seed, duration_s)), twin_config, model) for seed in seeds
    ]
    ev = evaluate_recording(merged(recordings), config, PhysicsBaseline.for_model(model))
    return {"scenario": name, "seeds": seeds, "wall_s": time.perf_counter() - t0, "evaluation": ev}


def print_scenario(result: dict[str, Any]) -> None:
    ev = result["evaluation"]
    c = ev.counts
    print(
        f"== {result['scenario']}: seeds {result['seeds']} [{result['wall_s']:.1f} s]\n"
        f"   {c['messages']:,} messages, {c['setpoints_read']} setpoints read, "
        f"{c['forecasts']} forecasts ({c['operator']} operator / {c['fallback']} fallback)"
    )
    for note in ev.notes:
        print(f"   NOTE: {note}")
    for reference in ("truth", "measured"):
        sc = ev.scores.get(reference)
        if sc is None:
            continue
        splits = SPLIT_LABELS if reference == "truth" else {"held": SPLIT_LABELS["held"]}
        for split, label in splits.items():
            print(f"   -- {label}: position RMSE (m) vs {reference}")
            print("   " + format_table(sc.table(split)).replace("\n", "\n   "))
        if reference == "truth" and c["fallback"]:
            for method in ("operator", "constant-velocity"):
                print(f"   -- held, {method} forecasts only: vs truth")
                rows = sc.table("held", method)
                print("   " + format_table(rows).replace("\n", "\n   "))


def summary_lines(results: list[dict[str, Any]], taus: tuple[float, ...]) -> list[str]:
    """One row per scenario and split: the twin's RMSE vs truth and best/twin per tau."""
    head = f"{'scenario':34s} {'split':8s} {'n@2.5':>6s} " + " ".join(
        f"{f'{t:g}s twin (x best/twin)':>22s}" for t in taus
    )
    lines = [head]
    for r in results:
        sc = r["evaluation"].scores["truth"]
        for split in ("held", "changed"):
            rows = sc.table(split)
            cells = " ".join(
                f"{h.rmse['twin']:9.3f} (x{h.ratio:5.2f} {h.best:>4.4s})" if h.n else f"{'-':>22s}"
                for h in rows
            )
            worst = sc.worst_vs_simple(split)
            guard = "-" if worst is None else f"{worst:.2f}"
            lines.append(
                f"{r['scenario']:34s} {split:8s} {rows[-1].n:6d} {cells}  worst/simple {guard}"
            )
    return lines


def _cell(h: Any) -> str:
    """twin / hold / cv / setpoint / physics (x best/twin [95 %] best) of one horizon."""
    if not h.n:
        return "-"
    r = h.rmse
    values = " / ".join(f"{r[p]:.3f}" for p in ("twin", "hold", "cv", "setpoint", "physics"))
    return f"{values} (x{h.ratio:.2f} [{h.ratio_low:.2f}, {h.ratio_high:.2f}] {h.best})"


def markdown_rows(results: list[dict[str, Any]]) -> list[str]:
    """The README's foreign-vehicle table: per scenario, all forecasts at 1 s and 2.5 s and
    the held setpoints at 2.5 s, each twin / hold / cv / setpoint / physics with the best
    baseline over the twin, vs truth."""
    lines = [
        "| vehicle / telemetry / mission | n | all, tau = 1 s: twin / hold / cv / setpoint / "
        "physics (best/twin [95 %] best) | all, tau = 2.5 s | n held | setpoint held, "
        "tau = 2.5 s |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        sc = r["evaluation"].scores["truth"]
        every, held = sc.table("all"), sc.table("held")
        one = next(h for h in every if abs(h.tau_s - 1.0) < 1e-9)
        lines.append(
            f"| `{r['scenario']}` | {every[-1].n} | {_cell(one)} | {_cell(every[-1])} | "
            f"{held[-1].n} | {_cell(held[-1])} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[10, 11, 12], help="held-out")
    parser.add_argument("--duration", type=float, default=60.0, help="flight length (s)")
    parser.add_argument("--missions", nargs="+", default=["held", "moving", "circle"])
    parser.add_argument(
        "--guard", action="store_true", help="guard the operator's forecasts (off by default)"
    )
    parser.add_argument("--vehicles", nargs="+", default=None, help="default: all presets")
    parser.add_argument("--model", default=None, help="model file (default: the shipped one)")
    parser.add_argument("--telemetry", nargs="+", default=None, help="default: all profiles")
    parser.add_argument("--boot", type=int, default=1000, help="bootstrap resamples (0: none)")
    parser.add_argument(
        "--json", default=None, metavar="PATH", help="also write JSON ('-': stdout)"
    )
    parser.add_argument("--markdown", action="store_true", help="also print the README table")
    args = parser.parse_args(argv)
    config = EvaluationConfig(n_boot=args.boot)
    results = []
    chosen = scenarios(args.missions)
    for name, make in chosen.items():
        vehicle, telemetry = name.split("/")[:2]
        if args.vehicles and vehicle not in args.vehicles:
            continue
        if args.telemetry and telemetry not in args.telemetry:
            continue
        result = run_scenario(name, make, args.seeds, args.duration, config, args.guard, args.model)
        print_scenario(result)
        results.append(result)
    print("\nsummary: position RMSE (m) vs truth; x best baseline / twin (> 1: twin better)")
    print("\n".join(summary_lines(results, config.horizons_s)))
    if args.markdown:
        print("\n" + "\n".join(markdown_rows(results)))
    failed = moving_reference_check(results)
    if args.json:
        data = [
            {
                "scenario": r["scenario"],
                "seeds": r["seeds"],
                "duration_s": args.duration,
                **r["evaluation"].to_dict(),
            }
            for r in results
        ]
        text = json.dumps(data, indent=1, allow_nan=False)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n")
            print(f"wrote {args.json}")
    return 1 if failed else 0


#: Missions whose setpoint moves (velocity feed-forward): there the twin must not be worse than
#: constant velocity at any horizon (the target of the real-vehicles issue).
MOVING_MISSIONS = ("moving", "circle")


def moving_reference_check(results: list[dict[str, Any]]) -> list[str]:
    """Prints, for every scenario with a moving reference, whether the twin's position RMSE vs
    truth (all forecasts) is at most constant velocity's at every horizon; returns the failed
    scenarios."""
    failed = []
    for r in results:
        if r["scenario"].split("/")[2] not in MOVING_MISSIONS:
            continue
        rows = r["evaluation"].scores["truth"].table()
        worse = [h.tau_s for h in rows if h.n and h.rmse["twin"] > h.rmse["cv"]]
        verdict = "FAIL" if worse else "PASS"
        ratios = " ".join(f"{h.rmse['cv'] / h.rmse['twin']:.2f}" for h in rows if h.n)
        print(f"{r['scenario']:36s} cv/twin per horizon {ratios}  (target >= 1)  [{verdict}]")
        if worse:
            failed.append(r["scenario"])
    return failed


if __name__ == "__main__":
    raise SystemExit(main())
