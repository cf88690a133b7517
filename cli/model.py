"""``twin model``: model files.

twin model convert old.pt -o new.twin    # an old torch model file to the numpy-readable format
twin model combine general.twin --expert box.twin -o both.twin   # an expert inside the box
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from twin.cli._args import writable_path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "model",
        help="model files: convert an old torch model file; give a model a box expert",
        description="Model files hold the operator's weights and metadata (twin-model/2: a zip "
        "of meta.json and .npy arrays, read without torch). Old files (twin-model/1, a "
        "torch.save) still load, through torch; `convert` rewrites one. `combine` gives a "
        "model an expert that answers for the initial states inside a box.",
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
    k = commands.add_parser(
        "combine",
        help="a model whose expert answers for the initial states inside a box",
        description="Writes GENERAL's weights and EXPERT's in one file: each forecast runs "
        "one network, the expert's when the setpoint-relative initial state lies inside the "
        "box in every component, GENERAL's otherwise. The expert must share GENERAL's "
        "architecture and spline (train it from GENERAL with `twin train --init`). Training or "
        "fine-tuning the combined file trains each network on its own initial states.",
    )
    k.add_argument(
        "general", type=Path, metavar="GENERAL", help="the model for the states outside the box"
    )
    k.add_argument(
        "--expert", type=Path, required=True, metavar="EXPERT", help="the model inside the box"
    )
    k.add_argument(
        "--box",
        default="paper",
        metavar="BOX",
        help="'paper' (the paper's training box: 2 m, 2 m/s, pi/4 rad, 5 rad/s; the default) "
        "or 12 comma-separated half-widths in state units",
    )
    k.add_argument(
        "-o", "--output", type=writable_path, required=True, metavar="FILE", help="model to write"
    )
    k.add_argument(
        "--model-id", default=None, metavar="ID", help="its id (default: the output's stem)"
    )
    k.set_defaults(run=run_combine)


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


def _box(text: str) -> tuple[Any, str]:
    """The box --box names, and its name in words."""
    import numpy as np

    from twin.errors import ConfigError
    from twin.state import PAPER_BOX

    if text == "paper":
        return PAPER_BOX, "the paper's training box"
    try:
        box = np.array([float(v) for v in text.split(",")])
    except ValueError:
        box = np.array([])
    if box.shape != (12,) or not np.all(np.isfinite(box) & (box > 0)):
        raise ConfigError(f"--box: 'paper' or 12 positive comma-separated numbers, got {text!r}")
    return box, f"the box {','.join(f'{v:g}' for v in box)}"


def run_combine(args: argparse.Namespace) -> int:
    """Combines; prints one line with the check of the forecasts."""
    from twin.operator.fast_operator import torch_agreement
    from twin.operator.model_file import combine_models, read_model

    box, domain = _box(args.box)
    model_id = args.model_id or args.output.stem
    command = (
        f"twin model combine {args.general} --expert {args.expert} --box {args.box} "
        f"-o {args.output} --model-id {model_id}"
    )
    general, expert = read_model(args.general), read_model(args.expert)
    written = combine_models(
        general, expert, box, args.output, model_id=model_id, domain=domain, command=command
    )
    print(
        f"wrote {args.output} ({model_id}): {expert.info.model_id or args.expert.stem} inside "
        f"{domain}, {general.info.model_id or args.general.stem} elsewhere; numpy forecasts "
        f"equal torch's to {torch_agreement(written):.1e}"
    )
    return 0
