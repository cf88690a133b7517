"""Windowing logs for ``twin finetune`` with 1 and 2 worker processes, in one run.

Simulates ``--logs`` flights of the PX4 x500 preset (held mission, rich telemetry) as tlogs,
then times ``twin.cli.finetune.window_logs`` over all of them with one worker (the baseline)
and with two, alternating, ``--repeats`` times; prints the medians, windows per second and the
speed-up (2 workers / 1 worker; ideal 2.0 on 2 free cores). Each worker process starts fresh
(spawned) and loads the model once per log: that start-up is part of the cost measured.

    python bench/bench_finetune.py                 # 8 logs of 60 s, 3 repeats
    python bench/bench_finetune.py --logs 4 --duration 30 --repeats 1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from twin.adapters.sim_output import write_tlog
from twin.cli.finetune import window_logs
from twin.simulator import fly
from twin.simulator.mission import make_mission


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", type=int, default=8, help="simulated logs (default 8)")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per flight (default 60)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for seed in range(args.logs):
            flight = fly(
                make_mission("held", 100 + seed, args.duration),
                sensors="rich",
                seed=100 + seed,
                vehicle="px4-x500",
            )
            path = Path(tmp) / f"x500_{seed}.tlog"
            write_tlog(flight, path)
            paths.append(path)
        times: dict[int, list[float]] = {1: [], 2: []}
        windows = 0
        for _ in range(args.repeats):
            for workers in (1, 2):
                t0 = time.perf_counter()
                got = window_logs(paths, None, workers)
                times[workers].append(time.perf_counter() - t0)
                windows = len(got)
    one, two = (statistics.median(times[w]) for w in (1, 2))
    flight_min = args.logs * args.duration / 60
    print(f"{args.logs} logs, {flight_min:.1f} min of flight, {windows:,} windows")
    for workers, t in ((1, one), (2, two)):
        print(f"  {workers} worker(s): {t:6.2f} s median ({windows / t:,.0f} windows/s)")
    print(f"speed-up with 2 workers: {one / two:.2f}x (ideal 2.0 on 2 free cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
