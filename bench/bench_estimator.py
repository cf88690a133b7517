"""Cost per record of the Kalman estimator, by what the record does, on a simulated flight.

Replays ``fly(default_mission(seed, duration), seed=seed)``'s delivered records through
``twin.stream.estimator.KalmanEstimator`` and times every ``step`` on its own (``perf_counter_ns``,
in
stream order, so that each step runs as it does in the twin: after the other record types), over
``--repeats`` replays. Medians per kind of record:

- fused: an accepted Kalman update (LOCAL_POSITION_NED, ATTITUDE); split into those that also
  predict (the first record of a new time stamp) and those that do not;
- superseded: a fallback source while its preferred one is live (ATTITUDE_QUATERNION,
  GLOBAL_POSITION_INT); unused: HIGHRES_IMU with the gyro off; ignored: HEARTBEAT, SYSTEM_TIME,
  POSITION_TARGET (the records the filter skips or reads past).

Baselines in the same run: the same filter with ``reference=True`` (its arithmetic model by model
through filterpy's ``predict`` / ``update``; fused records only) and a plain filterpy
``KalmanFilter`` over the 12-D state (constant-velocity F, one ``predict`` and one ``update`` of
the record's six rows per fused record): what one textbook 12-D filter step costs here, against
the two halves' two-model IMM (four models predicted, mixed and combined per step). It also
checks that the fast path and the reference give the same estimates (to 1e-9).

Targets (the estimator's share of a 50x-real-time replay on two cores): median <= 60 us per
fused record and <= 3 us per record skipped (superseded, unused or ignored).

    python bench/bench_estimator.py                  # 60 s flight, 3 replays
    python bench/bench_estimator.py --duration 20 --repeats 1
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np
from filterpy.kalman import KalmanFilter

from twin.simulator import default_mission, fly
from twin.state import IYAW, wrap_angle
from twin.stream.estimator import IGNORED_TYPES, MEASUREMENT_TYPES, KalmanEstimator

#: The estimator's share of the replay target (>= 50x real time for the whole twin): it alone
#: must run >= 100x real time, i.e. use at most half of the budget.
TARGET_X_REALTIME = 100.0
SKIPPED = ("superseded", "unused", "ignored")


def kinds_and_times(est: KalmanEstimator, records: list, repeats: int) -> dict[str, list[float]]:
    """us per step, by kind (see the module docstring), over ``repeats`` replays."""
    out: dict[str, list[float]] = {}
    clock = time.perf_counter_ns
    ignored = tuple(IGNORED_TYPES)
    for _ in range(repeats):
        state = est.init()
        for record in records:
            start = clock()
            new, e = est.step(state, record)
            elapsed = (clock() - start) * 1e-3
            if e is not None and e.accepted and math.isfinite(e.nis):
                kind = "fused, predicting" if new.t_ns != state.t_ns else "fused, same time"
            elif isinstance(record, ignored):
                kind = "ignored"
            else:
                name = type(record).__name__
                before = state.counts.of(name) if name in MEASUREMENT_TYPES else None
                after = new.counts.of(name) if before is not None else None
                if before is not None and after.superseded > before.superseded:
                    kind = "superseded"
                elif before is not None and after.unused > before.unused:
                    kind = "unused"
                else:
                    kind = "other"
            out.setdefault(kind, []).append(elapsed)
            state = new
    out["fused"] = out.get("fused, predicting", []) + out.get("fused, same time", [])
    return out


def plain_filterpy(records: list, est: KalmanEstimator) -> list[float]:
    """us per fused record of a plain filterpy KalmanFilter (12-D, constant velocity and rates):
    predict over the record's gap, then update with its six rows."""
    _, estimates = est.run(records)
    fused = {(e.t_ns, e.measurement) for e in estimates if e.accepted and math.isfinite(e.nis)}
    kf = KalmanFilter(dim_x=12, dim_z=6)
    kf.P *= 1.0
    kf.R = np.eye(6) * 1e-4
    h_rows = {"LocalPositionNed": slice(0, 6), "Attitude": slice(6, 12)}
    t_last = None
    out = []
    clock = time.perf_counter_ns
    for r in records:
        name = type(r).__name__
        if (r.t_ns, name) not in fused or name not in h_rows:
            continue
        dt = 0.0 if t_last is None else (r.t_ns - t_last) * 1e-9
        F = np.eye(12)
        F[0:3, 3:6] = F[6:9, 9:12] = np.eye(3) * dt
        H = np.zeros((6, 12))
        H[:, h_rows[name]] = np.eye(6)
        z = np.array(
            (*r.pos_ned_m, *r.vel_ned_mps)
            if name == "LocalPositionNed"
            else (*r.rpy_rad, *r.rates_frd_rps)
        )
        start = clock()
        kf.predict(F=F, Q=np.eye(12) * (1e-3 * dt + 1e-12))
        kf.update(z, H=H)
        out.append((clock() - start) * 1e-3)
        t_last = r.t_ns
    return out


def same_estimates(a: list, b: list, rtol: float = 1e-9) -> bool:
    """Both lists of estimates agree to round-off (x and P relative to their scale, NIS)."""
    if len(a) != len(b):
        return False
    for ea, eb in zip(a, b, strict=True):
        sigma = np.sqrt(np.diag(ea.P))
        dx = eb.x - ea.x
        dx[IYAW] = wrap_angle(dx[IYAW])
        if not (
            np.all(np.abs(dx) <= rtol * (np.abs(ea.x) + sigma))
            and np.all(np.abs(eb.P - ea.P) <= rtol * (np.abs(ea.P) + np.outer(sigma, sigma)))
            and (
                (math.isnan(ea.nis) and math.isnan(eb.nis))
                or abs(ea.nis - eb.nis) <= rtol * abs(ea.nis) + 1e-12
            )
        ):
            return False
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=60.0, help="flight length (s)")
    parser.add_argument("--repeats", type=int, default=3, help="replays of the fast path")
    args = parser.parse_args()

    flight = fly(default_mission(args.seed, args.duration), seed=args.seed)
    records = [e.msg for e in flight.delivered()]
    span_s = (records[-1].t_ns - records[0].t_ns) * 1e-9
    print(
        f"{len(records)} records over {span_s:.0f} s of flight ({len(records) / span_s:.0f}/s), "
        f"seed {args.seed}; medians of {args.repeats} replays, each step timed in stream order"
    )

    fast = KalmanEstimator()
    times = kinds_and_times(fast, records, args.repeats)
    start = time.perf_counter()
    _, fast_estimates = fast.run(records)
    run_s = time.perf_counter() - start

    ref = KalmanEstimator(reference=True)
    ref_times = kinds_and_times(ref, records, 1)
    _, ref_estimates = ref.run(records)
    baseline = plain_filterpy(records, fast)

    def med(v: list[float]) -> float:
        return statistics.median(v) if v else math.nan

    print(f"{'kind':20s} {'per flight s':>12s} {'median us':>10s} {'mean us':>9s}")
    for kind in ("fused", "fused, predicting", "fused, same time", *SKIPPED, "other"):
        v = times.get(kind, [])
        if v:
            n = len(v) / args.repeats / span_s
            print(f"{kind:20s} {n:12.1f} {med(v):10.1f} {statistics.mean(v):9.1f}")
    fused = med(times["fused"])
    skipped = {k: med(times.get(k, [])) for k in SKIPPED}
    ref_fused = med(ref_times["fused"])
    base = med(baseline)
    print(
        f"baselines, same run: the same filter through filterpy model by model (reference=True) "
        f"{ref_fused:.1f} us per fused record ({ref_fused / fused:.1f}x the fast path); a plain "
        f"filterpy KalmanFilter, 12-D predict + update, {base:.1f} us "
        f"(the fast IMM step costs {fused / base:.1f}x that)"
    )
    print(
        f"whole replay (run): {1e6 * run_s / len(records):.1f} us per record, "
        f"{span_s / run_s:.0f}x real time for the estimator alone"
    )
    agree = same_estimates(ref_estimates, fast_estimates)
    print(f"fast path and filterpy reference agree to 1e-9: {'yes' if agree else 'NO'}")
    x_rt = span_s / run_s
    fast_ok = x_rt >= TARGET_X_REALTIME
    print(
        f"target: the estimator alone >= {TARGET_X_REALTIME:.0f}x real time: {x_rt:.0f}x "
        f"[{'PASS' if fast_ok else 'FAIL'}]; skipped records "
        f"{', '.join(f'{k} {v:.1f} us' for k, v in skipped.items())}"
    )
    return 0 if fast_ok and agree else 1


if __name__ == "__main__":
    sys.exit(main())
