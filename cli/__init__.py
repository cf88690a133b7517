"""The ``twin`` command line: one module per command, each a typed function returning an exit code.

The CLI catches the project's own errors (``twin.errors.TwinError``) and prints them as one line.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from twin import __version__
from twin.errors import TwinError

#: command name -> module under twin.cli exposing ``add_parser(subparsers)`` and ``run(args)``.
COMMANDS: dict[str, str] = {
    "demo": "twin.cli.demo",
    "simulate": "twin.cli.simulate",
    "dataset": "twin.cli.dataset",
    "train": "twin.cli.train",
    "predict": "twin.cli.predict",
    "evaluate": "twin.cli.evaluate",
    "finetune": "twin.cli.finetune",
    "convert": "twin.cli.convert",
    "replay": "twin.cli.replay",
    "listen": "twin.cli.listen",
}

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (and exit code 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every registered command."""
    parser = OneLineParser(
        prog="twin",
        description="A digital twin for quadrotors: simulate, build datasets, forecast "
        "trajectories with a hybrid B-spline / neural-network operator.",
    )
    parser.add_argument("--version", action="version", version=f"twin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS.values():
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.run(args))
    except TwinError as exc:
        print(f"twin {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:  # a file or socket the command could not use
        where = f": {exc.filename}" if exc.filename else ""
        print(f"twin {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"twin {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
