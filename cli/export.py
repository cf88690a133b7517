"""``twin export``: a twin output MCAP as tables for notebooks and PlotJuggler.

twin export out.mcap -o tables/                  # estimates/forecasts/errors/stats .parquet
twin export out.mcap -o tables/ --format csv     # the same as .csv
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from twin.cli._args import positive_float

if TYPE_CHECKING:
    from twin.adapters.export.tables import ExportSummary

FORMATS = ("parquet", "csv")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="write a twin output MCAP's estimates, forecasts, errors and stats as tables",
        description="Reads what `twin replay` or `twin listen` wrote and writes four tables "
        "into a folder, Parquet (default) or CSV: estimates (one row per estimate), forecasts "
        "(each forecast sampled on a tau grid beside the realised estimate, constant velocity "
        "and hold), errors (the realised-error records) and stats (the run statistics). "
        "Every vehicle of the run is in the same tables with its sysid. Columns carry their "
        "units in their names; docs/export.md lists them all.",
    )
    p.add_argument("input", metavar="OUT.mcap", help="a twin output MCAP")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="DIR",
        help="folder for the tables (created if missing; tables in it are replaced)",
    )
    p.add_argument(
        "--format", choices=FORMATS, default="parquet", help="table format (default: parquet)"
    )
    p.add_argument(
        "--tau-step",
        type=positive_float,
        default=0.1,
        metavar="S",
        help="spacing of the forecasts' tau grid, s (default 0.1: 0, 0.1, ..., 2.5)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(run=run)


def _print_summary(s: ExportSummary) -> None:
    vehicles = ", ".join("?" if v is None else str(v) for v in s.vehicles) or "none"
    print(f"exported {s.source} -> {s.directory} ({s.format}) in {s.seconds:.2f} s; vehicles: "
          f"{vehicles}")  # fmt: skip
    for name, path in s.files.items():
        print(f"  {name:<10} {s.rows[name]:>9,} rows  {path}")


def run(args: argparse.Namespace) -> int:
    """Exports; returns the exit code (errors are raised as ``TwinError``, one line each)."""
    from tqdm import tqdm

    from twin.adapters.export.tables import export_tables

    with tqdm(
        total=0,
        unit="B",
        unit_scale=True,
        desc="reading",
        disable=args.quiet,
        leave=False,
        delay=0.5,  # nothing drawn for a quick export, or before a quick error
        file=sys.stderr,
    ) as bar:

        def progress(stage: str, done: int, total: int) -> None:
            if stage == "read":
                bar.total = total
                bar.update(done - bar.n)
            else:  # the tables, built and written: a label on the full bar
                bar.set_description(f"tables {done}/{total}", refresh=False)

        summary = export_tables(
            args.input, args.output, args.format, args.tau_step, progress=progress
        )
    if not args.quiet:
        _print_summary(summary)
    return 0
