"""``twin report``: one flight's twin output as a self-contained HTML page.

twin report out.mcap -o report.html              # the primary vehicle
twin report out.mcap -o v2.html --sysid 2        # another vehicle of the run
"""

from __future__ import annotations

import argparse

from twin.cli._args import positive_int, writable_path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="write a twin output MCAP's flight as one self-contained HTML report page",
        description="Reads what `twin replay` or `twin listen` wrote and writes one HTML page "
        "(inline CSS, figures embedded as PNG, no script or external resource): the "
        "trajectory with a sample of forecast splines, the error vs horizon of the twin and "
        "the constant-velocity and hold baselines, the estimator's NIS against its chi-square "
        "band, counts and rates, and the model card.",
    )
    p.add_argument("input", metavar="OUT.mcap", help="a twin output MCAP")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        type=writable_path,
        metavar="REPORT.html",
        help="the page to write (replaced if it exists)",
    )
    p.add_argument(
        "--sysid",
        type=positive_int,
        default=None,
        metavar="N",
        help="the vehicle to report on (default: the run's primary vehicle)",
    )
    p.add_argument(
        "--forecasts",
        type=positive_int,
        default=8,
        metavar="N",
        help="forecast splines drawn on the trajectory (default 8)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Writes the report; returns the exit code (errors are raised as ``TwinError``)."""
    from twin.adapters.export.flight import read_flight
    from twin.evaluation.flight_report import write_report

    out = write_report(read_flight(args.input, args.sysid), args.output, args.forecasts)
    if not args.quiet:
        print(f"wrote {out} ({out.stat().st_size / 1024:.0f} kB)")
    return 0
