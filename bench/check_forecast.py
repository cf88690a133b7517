"""Online forecast accuracy on the built-in simulator's default flights, against a baseline.

For each seed: ``fly(default_mission(seed, duration), seed=seed)``; the delivered telemetry (in
arrival order) goes through an estimator, the forecaster (shipped model, 10 Hz) and the error
tracker, with the simulator's truth beside it. Printed: position RMSE vs truth at tau = 1 s and
2.5 s of the twin's forecasts and of a constant-velocity extrapolation of the same estimates,
for forecasts without a setpoint change within their horizon (and, apart, those with one), the
ratio CV / twin at 2.5 s, and the forecaster's time per step. Target: the twin beats CV by at
least 3x at 2.5 s on forecasts without a setpoint change.

    python bench/check_forecast.py --seeds 0 1 2 --duration 60
    python bench/check_forecast.py --estimates truth     # truth at each LOCAL_POSITION_NED time

Estimates: ``kf`` (default) runs ``twin.stream.estimator.KalmanEstimator``; ``truth`` makes
Estimates
from ``flight.truth_at`` at each LocalPositionNed time (no estimation error: isolates the
forecaster). ``kf`` falls back to ``truth`` (and says so) when the estimator is not importable.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from twin.frames import to_setpoint_frame
from twin.messages import LocalPositionNed, PositionTarget, StreamRecord, TruthState
from twin.simulator import SimulatedFlight, default_mission, fly
from twin.state import PAPER_BOX
from twin.stream.error_tracker import ErrorSummary, ErrorTracker
from twin.stream.forecaster import Forecaster, ForecasterConfig, load_forecaster
from twin.stream.outputs import Estimate, Forecast, ForecastError

TARGET_RATIO = 3.0

EstimateFn = Callable[[StreamRecord], Estimate | None]


def truth_estimates(flight: SimulatedFlight) -> EstimateFn:
    """Estimates from the truth at each LocalPositionNed time (zero covariance)."""
    zero = np.zeros((12, 12))

    def step(record: StreamRecord) -> Estimate | None:
        if isinstance(record, LocalPositionNed):
            return Estimate(record.t_ns, flight.truth_at(record.t_ns), zero, measurement="truth")
        return None

    return step


def kf_estimates() -> EstimateFn:
    """Estimates from ``twin.stream.estimator.KalmanEstimator`` (default config); ImportError if
    absent."""
    from twin.stream.estimator import KalmanEstimator  # optional while it is written
    from twin.stream.estimator_config import EstimatorConfig

    kf = KalmanEstimator(EstimatorConfig())
    box: list[Any] = [kf.init()]

    def step(record: StreamRecord) -> Estimate | None:
        box[0], est = kf.step(box[0], record)
        return est

    return step


def stream(flight: SimulatedFlight, truth_every: int = 1) -> Iterator[StreamRecord]:
    """The delivered records in arrival order, with TruthState records merged in at their
    autopilot time (every ``truth_every``-th truth sample)."""
    delivered = [(e.arrival_ns - flight.boot_unix_ns, 1, e.msg) for e in flight.delivered()]
    truth = [
        (int(t), 0, TruthState(int(t), tuple(float(v) for v in x)))
        for t, x in zip(
            flight.truth_t_ns[::truth_every], flight.truth_x[::truth_every], strict=True
        )
    ]
    for _, _, record in sorted(delivered + truth, key=lambda r: (r[0], r[1])):
        yield record


def run_flight(
    forecaster: Forecaster, flight: SimulatedFlight, estimates: EstimateFn
) -> tuple[ErrorSummary, list[ForecastError], dict[int, Forecast], dict[str, Any]]:
    """Feed one flight through estimator -> forecaster -> tracker; the summary, the errors,
    the forecasts by t0, and counts and step times."""
    tracker = ErrorTracker()
    fs, ts = forecaster.init(), tracker.init()
    errors: list[ForecastError] = []
    forecasts: dict[int, Forecast] = {}
    step_ns: list[int] = []
    issue_ns: list[int] = []
    for record in stream(flight):
        if isinstance(record, TruthState):
            ts, out = tracker.step(ts, record)
            errors += out
            continue
        if isinstance(record, PositionTarget):
            fs, _ = forecaster.step(fs, record)
            ts, out = tracker.step(ts, record)
            errors += out
            continue
        est = estimates(record)
        if est is None:
            continue
        t0 = time.perf_counter_ns()
        fs, fc = forecaster.step(fs, est)
        dt = time.perf_counter_ns() - t0
        step_ns.append(dt)
        if fc is not None:
            issue_ns.append(dt)
            forecasts[fc.t0_ns] = fc
            ts, out = tracker.step(ts, fc)
            errors += out
        ts, out = tracker.step(ts, est)
        errors += out
    ts, out = tracker.finish(ts)
    errors += out
    info = {
        "forecaster": forecaster.counts(fs),
        "tracker": tracker.counts(ts),
        "step_ns": step_ns,
        "issue_ns": issue_ns,
    }
    return ts.summary, errors, forecasts, info


def split_steady(
    errors: list[ForecastError], forecasts: dict[int, Forecast], flight: SimulatedFlight
) -> dict[str, list[ForecastError]]:
    """Steady errors (no setpoint change) by what else happened: ``kicked`` (a disturbance of
    the mission within (t0, t0 + 2.5 s], which no forecast can know), else ``inside`` /
    ``outside`` (the setpoint-relative x0 within / outside the training box)."""
    kicks = [t for t, _ in flight.disturbances]
    out: dict[str, list[ForecastError]] = {"kicked": [], "inside": [], "outside": []}
    for e in errors:
        if e.setpoint_changed or e.setpoint_stale:
            continue
        f = forecasts[e.t0_ns]
        end = f.t0_ns + round(f.horizon_s * 1e9)
        if any(f.t0_ns < t <= end for t in kicks):
            out["kicked"].append(e)
            continue
        rel = to_setpoint_frame(f.x0, f.setpoint)
        out["outside" if np.any(np.abs(rel) > PAPER_BOX) else "inside"].append(e)
    return out


def _row(label: str, s: ErrorSummary, cat: str) -> str:
    n = s.count(cat, "truth")
    if n == 0:
        return f"  {label:36s} n={n:5d}  (none)"
    tw1, tw25 = s.value(1.0, category=cat), s.value(2.5, category=cat)
    cv1 = s.value(1.0, category=cat, predictor="cv")
    cv25 = s.value(2.5, category=cat, predictor="cv")
    return (
        f"  {label:36s} n={n:5d}  twin {tw1:7.4f} / {tw25:7.4f} m   "
        f"CV {cv1:7.4f} / {cv25:7.4f} m   CV/twin@2.5s {cv25 / tw25:6.2f}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--duration", type=float, default=60.0, help="flight length (s)")
    parser.add_argument("--estimates", choices=("kf", "truth"), default="kf")
    parser.add_argument("--model", default=None, help="model file (default: the shipped one)")
    parser.add_argument("--rate", type=float, default=10.0, help="forecasts per s (default 10)")
    args = parser.parse_args()

    forecaster = load_forecaster(args.model, ForecasterConfig(rate_hz=args.rate))
    mode = args.estimates
    if mode == "kf":
        try:
            kf_estimates()
        except Exception as exc:  # the estimator is optional here: fall back and say why
            print(f"estimator unavailable ({type(exc).__name__}: {exc}); using truth estimates")
            mode = "truth"
    print(
        f"model {forecaster.model_id}; estimates: {mode}; {args.rate:g} Hz; "
        f"{len(args.seeds)} flights x {args.duration:g} s; position RMSE vs truth at "
        "tau = 1 s / 2.5 s"
    )
    summaries: list[ErrorSummary] = []
    parts: dict[str, list[ForecastError]] = {"kicked": [], "inside": [], "outside": []}
    steps: list[int] = []
    issues: list[int] = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        flight = fly(default_mission(seed, args.duration), seed=seed)
        est_fn = kf_estimates() if mode == "kf" else truth_estimates(flight)
        summary, errors, forecasts, info = run_flight(forecaster, flight, est_fn)
        wall = time.perf_counter() - t0
        summaries.append(summary)
        for key, errs in split_steady(errors, forecasts, flight).items():
            parts[key] += errs
        steps += info["step_ns"]
        issues += info["issue_ns"]
        fc, tr = info["forecaster"], info["tracker"]
        stale = sum(e.setpoint_stale and not e.setpoint_changed for e in errors)
        print(
            f"seed {seed}: {fc['issued']} forecasts ({fc['issued'] / args.duration:.2f}/s), "
            f"{tr['evaluated']} evaluated, {tr['incomplete']} incomplete, "
            f"{fc['outside_box']} outside the box, {tr['setpoint_changes']} setpoint changes, "
            f"{stale} made with a stale setpoint only [{wall:.1f} s]"
        )
        print(_row("no setpoint change", summary, "steady"))
        print(_row("setpoint change within horizon", summary, "changed"))

    total = functools.reduce(ErrorSummary.merge, summaries)
    print("all flights:")
    print(_row("no setpoint change", total, "steady"))
    for key, label in (
        ("kicked", "  with a disturbance in the horizon"),
        ("inside", "  undisturbed, x0 inside the box"),
        ("outside", "  undisturbed, x0 outside the box"),
    ):
        print(_row(label, ErrorSummary().extend(parts[key]), "steady"))
    print(_row("setpoint change within horizon", total, "changed"))
    print(
        f"forecaster step: median {np.median(steps) / 1e3:.1f} us over {len(steps)} estimates; "
        f"median {np.median(issues) / 1e3:.1f} us per issued forecast "
        f"(p99 {np.percentile(issues, 99) / 1e3:.1f} us)"
    )
    ratio = total.value(2.5, predictor="cv") / total.value(2.5)
    passed = bool(ratio >= TARGET_RATIO)
    print(
        f"twin beats CV by {ratio:.2f}x at 2.5 s on forecasts without a setpoint change "
        f"(target >= {TARGET_RATIO:g}x)  [{'PASS' if passed else 'FAIL'}]"
    )
    return 0 if passed else 1


if __name__ == "__main__":
    raise SystemExit(main())
