"""``twin convert``: a telemetry log to MAVLink-in-MCAP, losslessly.

twin convert flight.tlog -o flight.mcap   # every frame (unknown types too) + truth if beside it
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from twin.cli import EXIT_INTERRUPTED
from twin.cli._args import writable_path
from twin.cli._signals import stop_on_signals
from twin.errors import ConfigError

if TYPE_CHECKING:
    from twin.adapters.mcap.convert import ConversionSummary

OUTPUT_SUFFIX = ".mcap"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="convert a .tlog (or .mcap) to MAVLink-in-MCAP, losslessly",
        description="Copies every MAVLink frame of a telemetry log (duplicates, reordered and "
        "unknown message types included) into an MCAP file with one JSON channel per message "
        "type, /mavlink/<sysid>/<compid>/<MSG>; a simulator truth file beside a tlog "
        "(<stem>.truth.npz) goes to /truth/state. Damaged input is skipped and counted; an MCAP "
        "damaged or cut off before its end is converted up to the damage, then the command "
        "exits 1.",
    )
    p.add_argument(
        "input", metavar="LOG", help="input log: .tlog, .mcap, DataFlash .bin/.log or ULog .ulg"
    )
    p.add_argument(
        "-o", "--output", type=writable_path, required=True, metavar="FILE", help="output .mcap"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(run=run)


def _print_summary(s: ConversionSummary) -> None:
    st = s.stats
    print(
        f"converted {s.source} -> {s.destination}: {s.total} messages of {len(s.written)} types "
        f"in {s.seconds:.2f} s; {st.unknown} of them without a twin decoder"
        + (f"; {s.truth_samples} truth samples" if s.truth_samples else "")
    )
    for name, count in s.written.items():
        print(f"  {name:<28} {count:>8}")
    damage = {
        "bad CRC": st.bad_crc,
        "bytes skipped": st.bad_bytes,
        "invalid": st.invalid,
        "lost (seq gaps)": st.seq_gaps,
        "clock resets": st.clock_resets,
    }
    print("  " + ", ".join(f"{label}: {n}" for label, n in damage.items()))
    for problem in s.problems:
        print(f"  note: {problem}")


def run(args: argparse.Namespace) -> int:
    """Converts; returns the exit code (130 when stopped by Ctrl-C, the output still valid)."""
    from tqdm import tqdm

    from twin.adapters.mcap.convert import convert_to_mcap
    from twin.adapters.sources import FILE_SOURCES, open_source

    source = Path(args.input)
    if source.suffix.lower() not in FILE_SOURCES:
        choices = " or ".join(sorted(FILE_SOURCES))
        raise ConfigError(
            f"cannot tell the format of {args.input}: give a file ending in {choices}"
        )
    if Path(args.output).suffix.lower() != OUTPUT_SUFFIX:
        raise ConfigError(f"the output must be an MCAP file ending in {OUTPUT_SUFFIX}")
    if source.exists() and Path(args.output).resolve() == source.resolve():
        raise ConfigError("the output would overwrite the input; give another -o")

    stop = threading.Event()
    with (
        open_source(source, keep_dropped=True) as opened,  # bad input fails here, before output
        tqdm(
            total=opened.size_bytes,
            unit="B",
            unit_scale=True,
            desc="converting",
            disable=args.quiet,
            leave=False,
            file=sys.stderr,
        ) as bar,
        stop_on_signals(stop),
    ):

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)

        summary = convert_to_mcap(opened, args.output, progress=progress, should_stop=stop.is_set)

    if summary.interrupted:
        print(
            f"twin convert: interrupted; {summary.destination} is a valid MCAP of the first "
            f"{summary.total} messages",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if not args.quiet:
        _print_summary(summary)
    from twin.cli._damage import report_stopped_early

    kept = f"{summary.destination} holds what was read before it"
    return report_stopped_early("convert", summary.problems, kept)
