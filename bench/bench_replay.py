"""Replay throughput of the streaming twin on a long simulated flight, in one run.

Simulates a 10-minute flight of the default mission (to MAVLink-in-MCAP and to a tlog), then
times, per input format, (a) reading and decoding the log alone, in this process — the
baseline — and (b) the full twin as ``twin replay`` runs it (Kalman filter, forecasts at 10 Hz,
error tracking, MCAP output with passthrough and viewer channels; the log read and filtered in
one worker process and the output written in another, ``ProcessSource`` / ``ProcessSink``).
For information it also times, in the same run, the same work in one process
(``--single-process``), its lean output (``McapTwinSink(passthrough=False, viewer=False)``:
the twin's own channels only) and its core alone (a do-nothing ``Sink``), so the cost of each
part is visible. Prints items/s, x real time and the cost relative to reading alone; medians of
``--repeats``, the variants interleaved so that a change of machine load hits them alike. The
model is loaded once before any timing (imports and weights: a one-off cost, not replay
throughput; each run still assembles its twin and starts its workers). Target (on the full
configuration): >= 50x real time.

    python bench/bench_replay.py                  # 600 s flight, 3 repeats
    python bench/bench_replay.py --duration 120 --repeats 1
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from twin.adapters.mcap.twin_sink import McapTwinSink
from twin.adapters.sim_output import write_mcap, write_tlog
from twin.adapters.sources import open_source
from twin.adapters.workers._worker import pipe, relax_gc
from twin.adapters.workers.process_sink import ProcessSink
from twin.adapters.workers.process_source import ProcessSource
from twin.simulator import default_mission, fly
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.estimator import KalmanEstimator
from twin.stream.sink import Sink

TARGET_X_REALTIME = 50.0


def read_only(path: Path) -> tuple[float, int]:
    """Seconds to iterate the source (decode + sequencing) and the item count."""
    start = time.perf_counter()
    n = 0
    with open_source(path, keep_dropped=True) as source:
        for _ in source:
            n += 1
    return time.perf_counter() - start, n


def twin_run(path: Path, make_sink: Callable[[], Sink]) -> tuple[float, dict]:
    """Seconds for the whole twin in this process over ``path`` into the sink ``make_sink()``
    gives (opened and closed in the timing, when it is a context manager), and its summary."""
    start = time.perf_counter()
    with open_source(path, keep_dropped=True) as source:
        sink = make_sink()
        if hasattr(sink, "__enter__"):
            with sink:
                summary = assemble(TwinConfig(), sink).run(source)
        else:
            summary = assemble(TwinConfig(), sink).run(source)
    return time.perf_counter() - start, summary


def twin_run_workers(path: Path, output: Path) -> tuple[float, dict]:
    """``twin_run`` as ``twin replay`` does it by default: the reader and the Kalman filter in
    one worker process, the MCAP writer in another (the passthrough sent straight from the one
    to the other)."""
    start = time.perf_counter()
    config = TwinConfig()
    direct_r, direct_w = pipe(between_workers=True)  # the passthrough, reader -> writer
    source = ProcessSource(
        path,
        estimator=KalmanEstimator(config.estimator),
        passthrough_to=direct_w,
        keep_dropped=True,
    )
    writer = ProcessSink(functools.partial(McapTwinSink, output), passthrough_from=direct_r)
    with source, writer as sink:
        summary = assemble(config, sink, estimator=source.estimates()).run(source)
    return time.perf_counter() - start, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="flight time, s (default 600)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    assemble(TwinConfig(), Sink())  # warm-up: torch and the model load once, before timing
    relax_gc()  # as `twin replay` does
    flight = fly(default_mission(seed=args.seed, duration_s=args.duration), seed=args.seed)
    span_s = (int(flight.truth_t_ns[-1]) - int(flight.truth_t_ns[0])) / 1e9
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        logs = {".mcap": Path(tmp) / "flight.mcap", ".tlog": Path(tmp) / "flight.tlog"}
        write_mcap(flight, logs[".mcap"])
        write_tlog(flight, logs[".tlog"])
        print(f"flight: {span_s:.0f} s, {sum(1 for _ in flight.delivered())} messages delivered")
        full_out, lean_out = Path(tmp) / "out.mcap", Path(tmp) / "lean.mcap"
        single_out = Path(tmp) / "single.mcap"
        configs: dict[str, Callable[[Path], tuple[float, dict]]] = {
            "full": lambda log: twin_run_workers(log, full_out),
            "single": lambda log: twin_run(log, lambda: McapTwinSink(single_out)),
            "lean": lambda log: twin_run(
                log, lambda: McapTwinSink(lean_out, passthrough=False, viewer=False)
            ),
            "core": lambda log: twin_run(log, Sink),
        }
        for kind, log in logs.items():
            reads, runs = [], {name: [] for name in configs}
            for _ in range(args.repeats):  # interleaved: a load change hits every variant alike
                reads.append(read_only(log))
                for name, run in configs.items():
                    runs[name].append(run(log))
            t_read = statistics.median(t for t, _ in reads)
            items = reads[0][1]
            print(f"{kind}: read only {t_read:6.2f} s ({items / t_read:9,.0f} items/s)")
            for name, results in runs.items():
                t_twin = statistics.median(t for t, _ in results)
                summary = results[0][1]
                x_rt = span_s / t_twin
                if name == "full":
                    ok &= x_rt >= TARGET_X_REALTIME
                out = {"full": full_out, "single": single_out, "lean": lean_out}.get(name)
                size = f", output {out.stat().st_size / 1e6:.1f} MB" if out is not None else ""
                print(
                    f"  twin {name:6s} {t_twin:6.2f} s ({items / t_twin:9,.0f} items/s, "
                    f"{x_rt:6.1f}x real time, {t_twin / t_read:4.1f}x the read-only time); "
                    f"forecasts {summary['forecasts']:,}{size}"
                    + ("" if name == "full" else "  [information]")
                )
    print(f"target (full) >= {TARGET_X_REALTIME:g}x real time: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
