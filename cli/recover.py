"""``twin recover``: a readable, indexed MCAP rebuilt from a truncated or damaged one.

twin recover live.mcap -o live.fixed.mcap   # a killed `twin listen`: every complete chunk kept
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twin.cli._args import writable_path
from twin.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover",
        help="rebuild a readable, indexed MCAP from a truncated or damaged one (a killed "
        "recording)",
        description="Reads an MCAP from its start and keeps every record read whole (schemas, "
        "channels, metadata, messages; chunks whose CRC checks) up to the first damaged or "
        "cut-off one, and writes them as a complete MCAP with its summary and indexes. "
        "`twin listen` syncs its output every second, so a killed, out-of-memory or "
        "powered-off run loses at most about the last second.",
    )
    p.add_argument("input", metavar="IN.mcap", help="the damaged or truncated MCAP")
    p.add_argument(
        "-o",
        "--output",
        type=writable_path,
        metavar="OUT.mcap",
        default=None,
        help="the rebuilt MCAP (default: IN.recovered.mcap beside the input)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(run=run)


def default_output(source: Path) -> Path:
    """``x.mcap`` -> ``x.recovered.mcap`` in the same folder."""
    return source.with_name(source.stem + ".recovered.mcap")


def run(args: argparse.Namespace) -> int:
    """Rebuilds the file; 0 when something was kept (said in one line), else a DataError."""
    from twin.adapters.mcap.recover import recover_mcap

    source = Path(args.input)
    output = Path(args.output) if args.output is not None else default_output(source)
    if output.suffix.lower() != ".mcap":
        raise ConfigError("the output must be an MCAP file ending in .mcap")
    recovery = recover_mcap(source, output)
    if not args.quiet:
        print(f"recovered {source} -> {output}: {recovery.describe()}")
    return 0
