"""Cost per record of the Kalman estimator, by what the record does, on a simulated flight, with
each of its kernels side by side: the compiled ones, the hand-written numpy ones and filterpy's
``predict`` / ``update``.

Replays ``fly(default_mission(seed, duration), seed=seed)``'s delivered records through
``twin.stream.estimator.KalmanEstimator`` and times every ``step`` on its own (``perf_counter_ns``,
in stream order, so that each step runs as it does in the twin: after the other record types),
over ``--repeats`` replays. The same filter runs with each of its kernels (``KERNELS``), the
replays interleaved so that all see the same machine load:

- ``native`` (the default where it is built): the equations in C (``twin/stream/_kalman.c``), one
  call per bank for the IMM prediction, the innovation, the update and the mixture;
- ``numpy``: the same equations written out on the stacked arrays of the model banks;
- ``filterpy``: filterpy's own functional ``filterpy.kalman.predict`` / ``update``, called model
  by model in the product path (same records, same filter around them).

Medians per kind of record: fused (an accepted Kalman update: LOCAL_POSITION_NED, ATTITUDE),
split into those that also predict (the first record of a new time stamp) and those that do
not; superseded (a fallback source while its preferred one is live: ATTITUDE_QUATERNION,
GLOBAL_POSITION_INT); unused (HIGHRES_IMU with the gyro off); ignored (HEARTBEAT, SYSTEM_TIME,
POSITION_TARGET).

Baselines in the same run: the default kernels without the IMM (one model per half: what the
manoeuvre model costs; ``bench/check_estimator.py --single-model`` shows what it buys) and a
plain filterpy ``KalmanFilter`` over the 12-D state (constant-velocity F, one ``predict`` and one
``update`` of the record's six rows per fused record). It also checks that every kernel gives
filterpy's estimates (to 1e-9).

Target: median <= 30 us per fused record for the kernels that run by default.

    python bench/bench_estimator.py                  # 60 s flight, 3 replays each
    python bench/bench_estimator.py --duration 20 --repeats 1
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import replace

import numpy as np
from filterpy.kalman import KalmanFilter

from twin.simulator import default_mission, fly
from twin.state import IYAW, wrap_angle
from twin.stream.estimator import (
    IGNORED_TYPES,
    KERNELS,
    MEASUREMENT_TYPES,
    EstimatorConfig,
    KalmanEstimator,
)

#: Median cost per fused record the default kernels must meet (us).
TARGET_FUSED_US = 30.0
SKIPPED = ("superseded", "unused", "ignored")


def kinds_and_times(est: KalmanEstimator, records: list) -> dict[str, list[float]]:
    """us per step, by kind (see the module docstring), over one replay."""
    out: dict[str, list[float]] = {}
    clock = time.perf_counter_ns
    ignored = tuple(IGNORED_TYPES)
    state = est.init()
    for record in records:
        name = type(record).__name__
        c = state.counts.of(name) if name in MEASUREMENT_TYPES else None
        t_before = state.t_ns
        superseded, unused = (c.superseded, c.unused) if c is not None else (0, 0)
        start = clock()
        _, e = est.step(state, record)
        elapsed = (clock() - start) * 1e-3
        if e is not None and e.accepted and math.isfinite(e.nis):
            kind = "fused, predicting" if state.t_ns != t_before else "fused, same time"
        elif isinstance(record, ignored):
            kind = "ignored"
        elif c is not None and c.superseded > superseded:
            kind = "superseded"
        elif c is not None and c.unused > unused:
            kind = "unused"
        else:
            kind = "other"
        out.setdefault(kind, []).append(elapsed)
    out["fused"] = out.get("fused, predicting", []) + out.get("fused, same time", [])
    return out


def plain_filterpy(records: list, est: KalmanEstimator) -> list[float]:
    """us per fused record of a plain filterpy KalmanFilter (12-D, constant velocity and rates):
    predict over the record's gap, then update with its six rows."""
    _, estimates = est.run(records)
    fused = {(e.t_ns, e.measurement) for e in estimates if e.accepted and math.isfinite(e.nis)}
    kf = KalmanFilter(dim_x=12, dim_z=6)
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
    parser.add_argument("--repeats", type=int, default=3, help="replays per variant")
    args = parser.parse_args()

    flight = fly(default_mission(args.seed, args.duration), seed=args.seed)
    records = [e.msg for e in flight.delivered()]
    span_s = (records[-1].t_ns - records[0].t_ns) * 1e-9
    print(
        f"{len(records)} records over {span_s:.0f} s of flight ({len(records) / span_s:.0f}/s), "
        f"seed {args.seed}; medians of {args.repeats} replays per variant, interleaved, each "
        f"step timed in stream order"
    )
    default = KalmanEstimator().kernels_name
    no_imm = f"{default}, no IMM"
    single = replace(
        EstimatorConfig(), manoeuvre_accel_psd_m2_s3=None, manoeuvre_ang_accel_psd_rad2_s3=None
    )
    variants = {name: KalmanEstimator(kernels=name) for name in KERNELS}
    variants[no_imm] = KalmanEstimator(single)
    times: dict[str, dict[str, list[float]]] = {name: {} for name in variants}
    run_s: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, est in variants.items():
            for kind, v in kinds_and_times(est, records).items():
                times[name].setdefault(kind, []).extend(v)
            start = time.perf_counter()
            est.run(records)
            run_s[name].append(time.perf_counter() - start)
    baseline = plain_filterpy(records, variants[default])

    def med(v: list[float]) -> float:
        return statistics.median(v) if v else math.nan

    print(f"median us per record{'':8s}" + "".join(f"{name:>16s}" for name in variants))
    for kind in ("fused", "fused, predicting", "fused, same time", *SKIPPED, "other"):
        if any(times[name].get(kind) for name in variants):
            n = len(times[default].get(kind, [])) / args.repeats / span_s
            row = "".join(f"{med(times[name].get(kind, [])):16.1f}" for name in variants)
            print(f"  {kind:17s} {n:6.1f}/s{row}")
    row = "".join(f"{1e6 * min(run_s[name]) / len(records):16.1f}" for name in variants)
    print(f"  {'whole run, mean':26s}{row}")
    fused = {name: med(times[name]["fused"]) for name in variants}
    others = ", ".join(f"{n} x{fused[n] / fused[default]:.2f}" for n in KERNELS if n != default)
    print(
        f"per fused record, as multiples of the {default} kernels' {fused[default]:.1f} us: "
        f"{others} (filterpy: its predict / update in the product path, model by model); the "
        f"IMM (two models per half) costs x{fused[default] / fused[no_imm]:.2f} one model per "
        f"half; a plain filterpy KalmanFilter, 12-D predict + update: {med(baseline):.1f} us "
        f"(x{med(baseline) / fused[default]:.2f})"
    )
    x_rt = span_s / min(run_s[default])
    print(f"whole replay with the {default} kernels: {x_rt:.0f}x real time for the estimator alone")
    _, oracle = variants["filterpy"].run(records)
    agree = True
    for name in KERNELS:
        if name != "filterpy":
            same = same_estimates(oracle, variants[name].run(records)[1])
            agree = agree and same
            print(f"{name} and filterpy kernels agree to 1e-9: {'yes' if same else 'NO'}")
    ok = {name: fused[name] <= TARGET_FUSED_US for name in KERNELS}
    print(
        f"target: median <= {TARGET_FUSED_US:.0f} us per fused record: "
        + ", ".join(f"{n} {fused[n]:.1f} us [{'PASS' if ok[n] else 'FAIL'}]" for n in KERNELS)
        + f"; runs by default: {default}"
    )
    return 0 if ok[default] and agree else 1


if __name__ == "__main__":
    sys.exit(main())
