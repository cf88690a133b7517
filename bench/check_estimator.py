"""Consistency and accuracy of the Kalman estimator on the built-in simulator's default flights.

For each seed, ``fly(default_mission(seed, duration), seed=seed)``'s delivered records go through
``KalmanEstimator`` in arrival order; every estimate is compared with the truth at its time:

- RMSE per group (position m, velocity m/s, attitude rad with yaw wrapped, rates rad/s);
- mean NIS per measurement type (accepted updates) and mean NEES (12-D, yaw error wrapped);
- gate rejections, re-initialisations, late and stale measurements.

The statistic reported is a time average of N values, so it is judged against the band of a
time average, not of one value. Three bands are printed for each mean (m degrees of freedom):

- one value: [chi2.ppf(.025, m), chi2.ppf(.975, m)] (for reference; far too wide for a mean);
- i.i.d. time average: [chi2.ppf(.025, N m) / N, chi2.ppf(.975, N m) / N], right when the N
  values are independent (innovations of a consistent filter are white), with its PASS/FAIL;
- correlated time average (the one judged): the same with N replaced by N_eff = N / tau, tau the
  integrated autocorrelation time of the series (Geyer's initial positive sequence), per seed
  (pooled: N_eff summed over the seeds). For a white series tau is near 1 and the band is the
  i.i.d. one; a correlated one (successive estimation errors; measurements that come out of the
  autopilot's own filter) has fewer independent values and a wider band.

PASS: every mean NIS (types with >= 30 updates) and the mean NEES within their correlated
time-average band, per seed and pooled, and the pooled RMSE within the targets (the raw sensors'
RMSE is 0.035 m, 0.052 m/s, 0.0052 rad, 0.017 rad/s).

    python bench/check_estimator.py                      # seeds 0 1 2, 60 s flights, ~10 s
    python bench/check_estimator.py --seeds 0 --duration 20
    python bench/check_estimator.py --fuse-gyro          # also fuse the HIGHRES_IMU gyro
    python bench/check_estimator.py --single-model       # one noise level instead of the IMM
    python bench/check_estimator.py --gps                # no LOCAL_POSITION_NED: GPS fallback
    python bench/check_estimator.py --single-model --set 'accel_psd_m2_s3=[1, 1, 1]'
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2

from twin.messages import GpsGlobalOrigin, LocalPositionNed
from twin.simulator import SensorModel, default_mission, fly
from twin.state import GROUPS, IYAW, STATE_DIM, STATE_NAMES, wrap_angle
from twin.stream.estimator import MEASUREMENT_TYPES, EstimatorConfig, KalmanEstimator

#: Pooled RMSE targets per group (units of the group); with --gps, position and velocity come
#: from the GPS fallback (raw RMSE 0.66 m, 0.17 m/s).
RMSE_TARGETS = {"position": 0.02, "velocity": 0.06, "attitude": 0.004, "rates": 0.06}
RMSE_TARGETS_GPS = {"position": 0.25, "velocity": 0.15, "attitude": 0.004, "rates": 0.06}
#: Fewest updates of a type for its NIS to count towards PASS.
MIN_UPDATES = 30


@dataclass(frozen=True)
class SeedResult:
    """What one flight gives: squared errors and variances (K, 12), NEES (K,), NIS by
    (type, dim), counts."""

    seed: int
    sq_err: np.ndarray
    var: np.ndarray
    nees: np.ndarray
    nis: dict[tuple[str, int], np.ndarray]
    rejected: dict[str, int]
    reinitialised: dict[str, int]
    late: int
    stale: int
    estimator_s: float
    n_records: int


def run_seed(args: tuple[int, float, EstimatorConfig, bool]) -> SeedResult:
    """Fly one default mission and filter it; the flight's errors and statistics."""
    seed, duration, config, gps = args
    flight = fly(default_mission(seed, duration), seed=seed)
    records = [e.msg for e in flight.delivered()]
    if gps:
        lat, lon, alt = SensorModel().origin
        t0 = records[0].t_ns
        records = [GpsGlobalOrigin(t0, lat, lon, alt)] + [
            r for r in records if not isinstance(r, LocalPositionNed)
        ]
    est = KalmanEstimator(config)
    start = time.perf_counter()
    state, estimates = est.run(records)
    elapsed = time.perf_counter() - start
    t = np.array([e.t_ns for e in estimates], dtype=np.int64)
    x = np.array([e.x for e in estimates])
    P = np.array([e.P for e in estimates])
    err = x - flight.truth_at(t)
    err[:, IYAW] = wrap_angle(err[:, IYAW])
    nees = np.einsum("ki,ki->k", err, np.linalg.solve(P, err[..., None])[..., 0])
    nis: dict[tuple[str, int], list[float]] = {}
    for e in estimates:
        if np.isfinite(e.nis):
            nis.setdefault((e.measurement, e.nis_dim), []).append(e.nis)
    c = state.counts
    return SeedResult(
        seed=seed,
        sq_err=err**2,
        var=np.diagonal(P, axis1=1, axis2=2).copy(),
        nees=nees,
        nis={k: np.array(v) for k, v in sorted(nis.items())},
        rejected={n: c.of(n).rejected for n in MEASUREMENT_TYPES if c.of(n).rejected},
        reinitialised={
            n: c.of(n).reinitialised for n in MEASUREMENT_TYPES if c.of(n).reinitialised
        },
        late=c.late,
        stale=c.stale,
        estimator_s=elapsed,
        n_records=len(records),
    )


def band(m: int, n: float) -> tuple[float, float]:
    """The chi-square 95% band of the mean of n independent m-dimensional NIS / NEES values
    (n = 1: one value)."""
    return float(chi2.ppf(0.025, n * m)) / n, float(chi2.ppf(0.975, n * m)) / n


def correlation_time(v: np.ndarray) -> float:
    """The integrated autocorrelation time tau >= 1 of a series (K,), tau = 1 + 2 sum_k rho_k,
    by Geyer's initial positive sequence: the sums of pairs rho_2k + rho_2k+1 added while they
    are positive. The mean of K values has the variance of K / tau independent ones."""
    x = v - v.mean()
    n = x.size
    if n < 4 or not np.any(x):
        return 1.0
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf = acf / acf[0]
    pairs = acf[0 : n - 1 : 2][: (n - 1) // 2] + acf[1:n:2][: (n - 1) // 2]
    stop = int(np.argmax(pairs <= 0.0)) if np.any(pairs <= 0.0) else pairs.size
    return max(1.0, float(2.0 * pairs[:stop].sum() - 1.0))


def _inside(v: float, b: tuple[float, float]) -> bool:
    return b[0] <= v <= b[1]


def _verdict(v: float, b: tuple[float, float]) -> str:
    return f"[{b[0]:.2f}, {b[1]:.2f}] {'PASS' if _inside(v, b) else 'FAIL'}"


def judge(name: str, m: int, series: list[np.ndarray]) -> bool:
    """Print the mean of the series (one per seed, in time order) against its bands; True when
    it lies in the correlated time-average band."""
    values = np.concatenate(series)
    n, mean = values.size, float(values.mean())
    n_eff = sum(s.size / correlation_time(s) for s in series if s.size)
    correlated = band(m, n_eff)
    print(
        f"  {name:24s} m={m:2d} N={n:5d} mean {mean:6.2f}  one value {_verdict(mean, band(m, 1))}"
        f"  i.i.d. mean {_verdict(mean, band(m, n))}  correlated mean (N_eff {n_eff:.0f}, "
        f"tau {n / n_eff:.1f}) {_verdict(mean, correlated)}"
    )
    return _inside(mean, correlated)


def report(
    label: str,
    sq_err: np.ndarray,
    var: np.ndarray,
    nees: list[np.ndarray],
    nis: dict[tuple[str, int], list[np.ndarray]],
    extra: str,
) -> bool:
    """Print one block of figures (nees, nis: one series per seed); True when its consistency
    checks pass."""
    rmse = {g: float(np.sqrt(np.mean(np.sum(sq_err[:, s], axis=1)))) for g, s in GROUPS.items()}
    print(
        f"{label}: RMSE position {rmse['position']:.4f} m, velocity {rmse['velocity']:.4f} m/s, "
        f"attitude {rmse['attitude']:.4f} rad, rates {rmse['rates']:.4f} rad/s "
        f"({sq_err.shape[0]} estimates)"
    )
    ok = True
    for (name, m), series in nis.items():
        inside = judge(f"NIS {name}", m, series)
        counted = sum(s.size for s in series) >= MIN_UPDATES
        ok &= inside or not counted
        if not counted:
            print("    (too few updates to count)")
    ok &= judge("NEES", STATE_DIM, nees)
    per_component = np.mean(sq_err / var, axis=0)
    print(
        "  e_i^2 / P_ii per component (1 when consistent): "
        + " ".join(f"{n} {v:.2f}" for n, v in zip(STATE_NAMES, per_component, strict=True))
    )
    print(f"  {extra}")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--duration", type=float, default=60.0, help="flight length (s)")
    parser.add_argument("--fuse-gyro", action="store_true", help="fuse the HIGHRES_IMU gyro")
    parser.add_argument(
        "--single-model", action="store_true", help="one noise level (no manoeuvre model)"
    )
    parser.add_argument(
        "--gps", action="store_true", help="drop LOCAL_POSITION_NED: position from GPS only"
    )
    parser.add_argument(
        "--set",
        metavar="KEY=JSON",
        action="append",
        default=[],
        help="override an EstimatorConfig field, e.g. --set 'accel_psd_m2_s3=[1, 1, 1]'",
    )
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    settings = EstimatorConfig(fuse_gyro=args.fuse_gyro).to_dict()
    for item in args.set:
        key, _, value = item.partition("=")
        settings[key.strip()] = json.loads(value)
    config = EstimatorConfig.from_mapping(settings)
    if args.single_model:
        config = replace(
            config, manoeuvre_accel_psd_m2_s3=None, manoeuvre_ang_accel_psd_rad2_s3=None
        )
    jobs = [(s, args.duration, config, args.gps) for s in args.seeds]
    with ProcessPoolExecutor(max(1, min(args.workers, len(jobs)))) as pool:
        results = list(pool.map(run_seed, jobs))

    ok = True
    for r in results:
        extra = (
            f"rejected {r.rejected or 0}, re-initialised {r.reinitialised or 0}, late {r.late}, "
            f"stale {r.stale}; {1e6 * r.estimator_s / r.n_records:.0f} us per record "
            f"({r.n_records} records, {r.estimator_s:.2f} s)"
        )
        nis = {k: [v] for k, v in r.nis.items()}
        ok &= report(f"seed {r.seed}", r.sq_err, r.var, [r.nees], nis, extra)
    pooled_nis: dict[tuple[str, int], list[np.ndarray]] = {}
    for r in results:
        for k, v in r.nis.items():
            pooled_nis.setdefault(k, []).append(v)
    sq_err = np.concatenate([r.sq_err for r in results])
    var = np.concatenate([r.var for r in results])
    nees = [r.nees for r in results]
    rejected = {n: sum(r.rejected.get(n, 0) for r in results) for n in MEASUREMENT_TYPES}
    extra = f"rejected {({k: v for k, v in rejected.items() if v}) or 0}"
    pooled_nis = dict(sorted(pooled_nis.items()))
    ok &= report(f"all {len(results)} seeds", sq_err, var, nees, pooled_nis, extra)
    rmse = {g: float(np.sqrt(np.mean(np.sum(sq_err[:, s], axis=1)))) for g, s in GROUPS.items()}
    goal = RMSE_TARGETS_GPS if args.gps else RMSE_TARGETS
    rmse_ok = all(rmse[g] <= goal[g] for g in goal)
    targets = ", ".join(f"{g} {rmse[g]:.4f} <= {goal[g]}" for g in goal)
    print(f"RMSE targets: {targets}  [{'PASS' if rmse_ok else 'FAIL'}]")
    passed = ok and rmse_ok
    print(
        f"estimator consistency (mean NIS per type and mean NEES in the 95% band of a time "
        f"average of correlated values) and accuracy  [{'PASS' if passed else 'FAIL'}]"
    )
    return 0 if passed else 1


if __name__ == "__main__":
    raise SystemExit(main())
