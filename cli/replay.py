"""``twin replay``: run the streaming twin over a log (.tlog or MAVLink-in-MCAP).

twin replay flight.tlog -o flight.twin.mcap     # Kalman filter -> forecasts -> realised errors
twin replay flight.mcap --realtime               # paced as recorded
"""

from __future__ import annotations

import argparse
import threading

from twin.cli import EXIT_INTERRUPTED
from twin.cli._args import positive_float, writable_path
from twin.cli._signals import stop_on_signals
from twin.cli._twin_run import (
    Paced,
    add_twin_options,
    default_output,
    load_twin_config,
    print_config,
    run_twin,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="run the twin over a log (.tlog, .mcap, .bin, .log, .ulg) into an output MCAP",
        description="Reads a MAVLink log (a .tlog, or MAVLink in MCAP as `twin simulate` and "
        "`twin convert` write), estimates the 12-D state with a Kalman filter, forecasts the "
        "next 2.5 s with the B-spline operator at 10 Hz, measures each forecast's realised "
        "error, and writes inputs, estimates, forecasts, errors, stats and Foxglove viewer "
        "channels to an MCAP file. Prints a summary table.",
    )
    p.add_argument(
        "source",
        metavar="LOG",
        help="the log to replay: .tlog, .mcap, DataFlash .bin/.log, ULog .ulg",
    )
    p.add_argument(
        "-o",
        "--output",
        type=writable_path,
        metavar="FILE",
        default=None,
        help="output MCAP (default: <log stem>.twin.mcap here)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace the replay at the log's own speed (see --speed)",
    )
    p.add_argument(
        "--speed",
        type=positive_float,
        default=None,
        help="with --realtime: pace multiplier (default 1 = as recorded)",
    )
    p.add_argument(
        "--single-process",
        action="store_true",
        help="read, filter, forecast and write in this one process (by default one worker "
        "process reads the log and runs the Kalman filter, another writes the output and "
        "this one forecasts: a replay uses two cores)",
    )
    add_twin_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Replays; 0 on success, 130 when stopped by Ctrl-C or SIGTERM (the output is still
    valid, with its summary)."""
    from twin.adapters.sources import open_source
    from twin.adapters.workers import _worker
    from twin.adapters.workers.process_source import ProcessSource
    from twin.errors import ConfigError
    from twin.stream.estimator import KalmanEstimator

    if args.print_config:
        return print_config(args)
    if args.speed is not None and not args.realtime:
        raise ConfigError("--speed paces a replay; use it with --realtime")
    output = args.output or default_output(args.source)
    config = load_twin_config(args)
    stop = threading.Event()
    workers = not args.single_process
    _worker.relax_gc()  # this process streams short-lived records (see _worker.relax_gc)
    direct = None  # the reader's passthrough pipe to the writer
    if workers:  # read and filter in one worker, write in another (see --single-process)
        if not args.no_passthrough:
            direct = _worker.pipe(between_workers=True)
        source = ProcessSource(
            args.source,
            estimator=KalmanEstimator(config.estimator),
            passthrough_to=None if direct is None else direct[1],
            keep_dropped=True,
            sysid=args.sysid,
        )
    else:
        source = open_source(args.source, keep_dropped=True, sysid=args.sysid)
    try:
        with source, stop_on_signals(stop, sigterm=True):
            paced = Paced(source, args.speed or 1.0, stop) if args.realtime else source
            summary = run_twin(
                paced,
                args,
                output,
                live=False,
                stop=stop,
                config=config,
                estimator=source.estimates() if workers else None,
                writer_process=workers,
                passthrough_from=None if direct is None else direct[0],
            )
    finally:
        if direct is not None:
            _worker.release(*direct)  # (the workers' copies are theirs)
    return EXIT_INTERRUPTED if summary["status"] == "stopped" else 0
