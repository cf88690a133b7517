"""``twin layout``: the Foxglove layout for the twin's output channels, written to a file.

twin layout -o twin.json             # the shipped layout (one vehicle)
twin layout out.mcap -o twin.json    # with the other vehicles of that output, checked against it
"""

from __future__ import annotations

import argparse
import json
import sys

from twin.cli import EXIT_OK
from twin.cli._args import non_negative_int, writable_path


def _sysid(text: str) -> int:
    """A MAVLink system id, 0..255."""
    value = non_negative_int(text)
    if value > 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is 0..255, got {value}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "layout",
        help="write the Foxglove layout for the twin's output (3D view, forecast, error plots)",
        description="Writes a Foxglove layout (Layouts > Import from file; Lichtblick reads it "
        "too): a 3D view of the vehicle, its forecast path and line strip in the ENU world "
        "frame, plots of the forecast position error per horizon (/twin/forecast/error) and "
        "of the estimate against the truth, the twin's log and statistics, and a map of the "
        "vehicle and its forecast path (outputs of logs with a geodetic origin). Given a twin "
        "output, its other vehicles (/twin/<sysid>/...) are added and the topics the layout "
        "uses are checked against the file.",
    )
    p.add_argument("output_mcap", nargs="?", metavar="OUT.mcap", help="a twin output (optional)")
    p.add_argument(
        "-o", "--output", type=writable_path, required=True, metavar="FILE", help="layout .json"
    )
    p.add_argument(
        "--vehicle",
        type=_sysid,
        action="append",
        default=[],
        metavar="SYSID",
        help="also show this vehicle (a system id other than the primary's); repeatable",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from twin.adapters.mcap.foxglove_layout import (
        layout_for,
        layout_topics,
        other_vehicles,
        output_topics,
    )

    vehicles = list(args.vehicle)
    topics = None
    if args.output_mcap:
        topics = output_topics(args.output_mcap)
        vehicles += other_vehicles(topics)
    layout = layout_for(vehicles)
    args.output.write_text(json.dumps(layout, indent=2) + "\n", encoding="utf-8")
    shown = f" with vehicles {', '.join(map(str, sorted(set(vehicles))))}" if vehicles else ""
    print(f"wrote {args.output}{shown}: import it in Foxglove (Layouts > Import from file)")
    if topics is not None:
        absent = sorted(layout_topics(layout) - topics)
        if absent:
            print(
                f"twin layout: note: not in {args.output_mcap} (those panels stay empty): "
                + ", ".join(absent),
                file=sys.stderr,
            )
    return EXIT_OK
