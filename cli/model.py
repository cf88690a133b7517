"""``twin model``: model files.

twin model convert old.pt -o new.twin    # an old torch model file to the numpy-readable format
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twin.cli._args import writable_path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "model",
        help="model files: convert an old torch model file to the format numpy reads",
        description="Model files hold the operator's weights and metadata (twin-model/2: a zip "
        "of meta.json and .npy arrays, read without torch). Old files (twin-model/1, a "
        "torch.save) still load, through torch; `convert` rewrites one.",
    )
    commands = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    c = commands.add_parser(
        "convert",
        help="rewrite a model file (either format) as twin-model/2",
        description="Copies the weights exactly and checks that the numpy fast path's "
        "forecasts from the new file equal the torch model's (64 states from the paper's box).",
    )
    c.add_argument("input", type=Path, metavar="OLD", help="a model file (.pt)")
    c.add_argument(
        "-o",
        "--output",
        type=writable_path,
        default=None,
        metavar="NEW",
        help="the file to write (default: OLD with suffix .twin)",
    )
    c.set_defaults(run=run_convert)


def run_convert(args: argparse.Namespace) -> int:
    """Converts; prints one line with the check of the forecasts."""
    from twin.operator.fast_operator import NoFastPathError, torch_agreement
    from twin.operator.model_file import FORMAT, convert_model, converted_name

    output = args.output or converted_name(args.input)
    written = convert_model(args.input, output)
    try:
        check = f"numpy forecasts equal torch's to {torch_agreement(written):.1e}"
    except NoFastPathError as exc:
        check = f"{exc}: it loads through torch"
    print(
        f"converted {args.input} -> {output} ({FORMAT}, {len(written.weights)} arrays, model "
        f"{written.info.model_id or output.stem}); {check}"
    )
    return 0
