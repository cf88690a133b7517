"""Replay throughput of the streaming twin on a long simulated flight, in one run.

Simulates a 10-minute flight of the default mission (to MAVLink-in-MCAP and to a tlog), then
times, per input format, (a) reading and decoding the log alone — the baseline — and (b) the
full twin (Kalman filter, forecasts at 10 Hz, error tracking, MCAP output with passthrough and
viewer channels). Prints messages/s, x real time and the cost relative to reading alone; medians
of ``--repeats``. Target: >= 50x real time.

    python bench/bench_replay.py                  # 600 s flight, 3 repeats
    python bench/bench_replay.py --duration 120 --repeats 1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from twin.adapters.mcap_twin import McapTwinSink
from twin.adapters.sim_output import write_mcap, write_tlog
from twin.adapters.sources import open_source
from twin.assemble import assemble
from twin.simulator import default_mission, fly
from twin.twin_config import TwinConfig

TARGET_X_REALTIME = 50.0


def read_only(path: Path) -> tuple[float, int]:
    """Seconds to iterate the source (decode + sequencing) and the item count."""
    start = time.perf_counter()
    n = 0
    with open_source(path) as source:
        for _ in source:
            n += 1
    return time.perf_counter() - start, n


def full_twin(path: Path, out: Path) -> tuple[float, dict]:
    """Seconds for the whole twin over ``path`` into ``out``, and its summary."""
    start = time.perf_counter()
    with open_source(path) as source, McapTwinSink(out) as sink:
        summary = assemble(TwinConfig(), sink).run(source)
    return time.perf_counter() - start, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="flight time, s (default 600)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    flight = fly(default_mission(seed=args.seed, duration_s=args.duration), seed=args.seed)
    span_s = (int(flight.truth_t_ns[-1]) - int(flight.truth_t_ns[0])) / 1e9
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        logs = {".mcap": Path(tmp) / "flight.mcap", ".tlog": Path(tmp) / "flight.tlog"}
        write_mcap(flight, logs[".mcap"])
        write_tlog(flight, logs[".tlog"])
        print(f"flight: {span_s:.0f} s, {sum(1 for _ in flight.delivered())} messages delivered")
        for kind, log in logs.items():
            reads = [read_only(log) for _ in range(args.repeats)]
            runs = [full_twin(log, Path(tmp) / "out.mcap") for _ in range(args.repeats)]
            t_read = statistics.median(t for t, _ in reads)
            t_twin = statistics.median(t for t, _ in runs)
            items = reads[0][1]
            summary = runs[0][1]
            x_rt = span_s / t_twin
            ok &= x_rt >= TARGET_X_REALTIME
            out_mb = (Path(tmp) / "out.mcap").stat().st_size / 1e6
            print(
                f"{kind}: read only {t_read:6.2f} s ({items / t_read:9,.0f} items/s); "
                f"twin {t_twin:6.2f} s ({items / t_twin:9,.0f} items/s, {x_rt:6.1f}x real time, "
                f"{t_twin / t_read:4.1f}x the read-only time); forecasts {summary['forecasts']:,}, "
                f"output {out_mb:.0f} MB"
            )
    print(f"target >= {TARGET_X_REALTIME:g}x real time: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
