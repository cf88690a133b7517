"""``twin listen``: the streaming twin on a live MAVLink link.

twin listen udp:14550 -o live.mcap      # Ctrl-C or SIGTERM: close the file, print the summary
"""

from __future__ import annotations

import argparse
import sys
import threading

from twin.cli._args import positive_float, writable_path
from twin.cli._signals import stop_on_signals
from twin.cli._twin_run import (
    add_twin_options,
    default_output,
    print_config,
    require_viewer_sdk,
    run_twin,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "listen",
        help="run the twin live on a MAVLink link (udp:14550, tcp:HOST:PORT, ...)",
        description="Listens on a MAVLink link, runs the Kalman filter, forecasts and error "
        "tracking as messages arrive, and writes everything to an MCAP file with a live "
        "status line. Ctrl-C or SIGTERM closes the file with its summary and exits 0. "
        "Links: udp:PORT (= udpin:0.0.0.0:PORT), udpin:HOST:PORT, udpout:HOST:PORT, "
        "tcp:HOST:PORT, tcpin:HOST:PORT.",
    )
    p.add_argument("source", metavar="LINK", help="e.g. udp:14550")
    p.add_argument(
        "-o",
        "--output",
        type=writable_path,
        metavar="FILE",
        default=None,
        help="output MCAP (default: twin-live.mcap here)",
    )
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="stop after this many seconds (default: run until Ctrl-C)",
    )
    p.add_argument(
        "--idle-timeout",
        type=positive_float,
        default=None,
        metavar="S",
        help="stop when nothing has arrived for this many seconds (default: never)",
    )
    add_twin_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Listens until stopped; 0 when stopped by Ctrl-C, SIGTERM, --duration or --idle-timeout."""
    from twin.adapters.sources import open_source

    if args.print_config:
        return print_config(args)
    require_viewer_sdk(args)  # without the SDK: say so before anything starts
    output = args.output or default_output(args.source)
    stop = threading.Event()
    options = {"idle_timeout_s": args.idle_timeout, "keep_dropped": True, "sysid": args.sysid}
    with open_source(args.source, **options) as source:
        if not args.quiet:
            where = source.describe
            address = getattr(source, "address", None)
            if address is not None:
                where += f" (bound to {address[0]}:{address[1]})"
            print(f"listening on {where}; Ctrl-C to stop", file=sys.stderr, flush=True)
        timer = None
        if args.duration is not None:
            timer = threading.Timer(args.duration, lambda: (stop.set(), source.stop()))
            timer.daemon = True
            timer.start()
        try:
            with stop_on_signals(stop, on_stop=source.stop, sigterm=True):
                run_twin(source, args, output, live=True, stop=stop)
        finally:
            if timer is not None:
                timer.cancel()
    return 0
