"""How close ``twin finetune``'s labels are to the truth: the filter's estimates vs the same
smoothed (``twin.datasets.logged.windows_from_recording(..., labels=...)``).

Simulated flights of the PX4 x500 preset (held mission) go through the assembled twin
(``record_run``); every window's label (its fitted B-spline evaluated on the model's sample
grid, setpoint frame) is compared with the simulator's true state at the same times in the same
frame. Printed per telemetry profile (all seeds pooled): the RMSE over every window and sample
of position (m), velocity (m/s), attitude (rad, yaw wrapped) and body rates (rad/s), each a
3-vector norm, for filtered and smoothed labels, and their ratio (smoothed / filtered; < 1:
smoothing helps). Both label kinds come from the same windows (same forecasts, same inputs).

    .venv/bin/python bench/check_labels.py                        # seeds 10-12, 120 s, ~1 min
    .venv/bin/python bench/check_labels.py --seeds 1 2 --weights 1,0.03 0.1 1   # a sweep
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from twin.datasets.logged import OPERATOR_METHOD, windows_from_recording
from twin.datasets.smoothing import ROTATION_WEIGHT, TRANSLATION_WEIGHT, SmootherModel
from twin.evaluation.log_evaluation import Recording, record_run
from twin.frames import to_setpoint_frame_cf
from twin.operator.model_file import DEFAULT_MODEL, load_model
from twin.simulator import SimulatedFlight, fly
from twin.simulator.mission import make_mission
from twin.simulator.source import FlightSource
from twin.state import IYAW, wrap_angle

#: Component groups scored, name -> rows.
GROUPS: dict[str, slice] = {
    "pos m": slice(0, 3),
    "vel m/s": slice(3, 6),
    "att rad": slice(6, 9),
    "rates rad/s": slice(9, 12),
}


def truth_labels(
    flight: SimulatedFlight, recording: Recording, t0_ns: np.ndarray, times_s: np.ndarray
) -> np.ndarray:
    """(N, M, 12) the true states at t0 + times_s of each window (forecast times ``t0_ns``
    (N,), clock epoch 0), in its forecast's setpoint frame, yaw continuous along the horizon."""
    setpoints = {
        int(fc.t0_ns): fc.setpoint
        for epoch, fc in recording.forecasts
        if epoch == 0 and fc.method == OPERATOR_METHOD
    }
    at = t0_ns[:, None] + np.round(times_s * 1e9).astype(np.int64)[None, :]
    states = flight.truth_at(at)  # (N, M, 12), yaw wrapped
    states[..., IYAW] = np.unwrap(states[..., IYAW], axis=1)
    out = np.empty_like(states)
    for i, t0 in enumerate(t0_ns.tolist()):
        out[i] = to_setpoint_frame_cf(states[i].T, setpoints[t0], wrap_yaw=False).T
    return out


def label_rmse(labels: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """RMSE per component group of label trajectories vs truth (N, M, 12) each, over every
    window and sample: sqrt(mean |error|^2) of each 3-vector, yaw error wrapped."""
    err = labels - truth
    err[..., IYAW] = wrap_angle(err[..., IYAW])
    sq = {k: np.sum(err[..., r] ** 2, axis=-1) for k, r in GROUPS.items()}
    return {k: float(np.sqrt(np.mean(v))) for k, v in sq.items()}


def run_profile(
    telemetry: str,
    seeds: list[int],
    duration_s: float,
    max_gap_s: float,
    weights: list[tuple[float, float]],
) -> tuple[int, dict[str, dict[str, float]]]:
    """Windows pooled over ``seeds`` of one telemetry profile, and the RMSE of each label kind
    (``"filtered"``, ``"smoothed w=..."``) against the truth."""
    op, info = load_model(DEFAULT_MODEL)
    lo, hi = op.basis.domain
    times_s = np.linspace(lo, hi, info.n_samples)
    design = op.basis.design_matrix(times_s)
    kinds = {"filtered": ("filtered", None)}
    for wt, wr in weights:
        model = SmootherModel.from_estimator(translation=wt, rotation=wr)
        kinds[f"smoothed {wt:g},{wr:g}"] = ("smoothed", model)
    curves: dict[str, list[np.ndarray]] = {k: [] for k in kinds}
    truths: list[np.ndarray] = []
    for seed in seeds:
        mission = make_mission("held", seed, duration_s)
        flight = fly(mission, sensors=telemetry, seed=seed, vehicle="px4-x500")
        recording = record_run(FlightSource(flight))
        t0_ns = None
        for name, (labels, model) in kinds.items():
            w = windows_from_recording(
                recording,
                op.basis,
                info.n_samples,
                max_gap_s=max_gap_s,
                labels=labels,
                smoother=model,
            )
            assert w.t0_ns is not None
            if t0_ns is None:
                t0_ns = w.t0_ns
            assert np.array_equal(w.t0_ns, t0_ns), "label kinds must share their windows"
            curves[name].append(design @ w.ctrl)  # (N, M, 12)
        assert t0_ns is not None
        truths.append(truth_labels(flight, recording, t0_ns, times_s))
    truth = np.concatenate(truths)
    return len(truth), {k: label_rmse(np.concatenate(v), truth) for k, v in curves.items()}


def _weights(text: str) -> tuple[float, float]:
    """``"T,R"`` (or one number for both) -> (translation, rotation) weights."""
    parts = [float(p) for p in text.split(",")]
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected T,R or one number, got {text!r}")
    return (parts[0], parts[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 11, 12])
    ap.add_argument("--duration", type=float, default=120.0, help="s per flight (default 120)")
    ap.add_argument("--telemetry", nargs="+", default=["rich", "radio"])
    ap.add_argument("--max-gap", type=float, default=0.2, help="as twin finetune (default 0.2)")
    ap.add_argument(
        "--weights",
        type=_weights,
        nargs="+",
        default=[(TRANSLATION_WEIGHT, ROTATION_WEIGHT)],
        metavar="T,R",
        help="smoothers to compare: manoeuvre weights of the translation and rotation halves "
        f"(SmootherModel.from_estimator; default {TRANSLATION_WEIGHT:g},{ROTATION_WEIGHT:g})",
    )
    args = ap.parse_args(argv)
    start = time.perf_counter()
    print(f"x500 preset, held mission, seeds {args.seeds}, {args.duration:g} s each")
    print("label RMSE vs truth over the 2.5 s horizon (setpoint frame, model grid)")
    header = f"{'telemetry':<10}{'labels':<18}{'windows':>8}" + "".join(f"{g:>13}" for g in GROUPS)
    print(header)
    for telemetry in args.telemetry:
        n, rows = run_profile(telemetry, args.seeds, args.duration, args.max_gap, args.weights)
        base = rows["filtered"]
        for name, r in rows.items():
            print(f"{telemetry:<10}{name:<18}{n:>8}" + "".join(f"{r[g]:>13.4f}" for g in GROUPS))
        for name, r in rows.items():
            if name != "filtered":
                ratio = "".join(f"{r[g] / base[g]:>13.2f}" for g in GROUPS)
                print(f"{telemetry:<10}{'ratio ' + name[9:]:<18}{'':>8}" + ratio)
    print(f"({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
