"""The ``twin`` command line: one module per command, each a typed function returning an exit code.

The CLI catches the project's own errors (``twin.errors.TwinError``) and prints them as one line,
and the project's notices (``twin.errors.TwinWarning``) as one ``note:`` line. Anything else is
a bug: one ``internal error:`` line naming its type, where, and the file holding its traceback
(``twin.errors.internal_error``), exit code 70.

Start-up is kept cheap: only the command named on the command line is imported and built in
full; the others are listed by their summary (``SUMMARIES``), and each command imports what it
needs when it runs (``twin --help`` imports neither numpy nor torch).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from twin import __version__
from twin.errors import InternalError, TwinError, TwinWarning, internal_error

#: command name -> module under twin.cli exposing ``add_parser(subparsers)`` and ``run(args)``.
COMMANDS: dict[str, str] = {
    "demo": "twin.cli.demo",
    "simulate": "twin.cli.simulate",
    "dataset": "twin.cli.dataset",
    "train": "twin.cli.train",
    "predict": "twin.cli.predict",
    "evaluate": "twin.cli.evaluate",
    "finetune": "twin.cli.finetune",
    "model": "twin.cli.model",
    "convert": "twin.cli.convert",
    "recover": "twin.cli.recover",
    "replay": "twin.cli.replay",
    "listen": "twin.cli.listen",
    "export": "twin.cli.export",
    "layout": "twin.cli.layout",
    "report": "twin.cli.report",
}

#: command name -> its one-line help in ``twin --help`` (the ``help=`` its ``add_parser`` gives;
#: a test checks they agree), so that listing the commands imports none of them.
SUMMARIES: dict[str, str] = {
    "demo": "simulate a flight, replay it through the twin, print the summary, save a plot",
    "simulate": "fly the built-in quadrotor; write MAVLink telemetry to .mcap/.tlog or send it "
    "by UDP",
    "dataset": "generate or inspect synthetic trajectory datasets",
    "train": "train a B-spline operator on a dataset file",
    "predict": "forecast 2.5 s trajectories for initial states (.npy) with a trained model",
    "evaluate": "evaluate models on a test set (Table I, error vs radius, rotation test), or "
    "on logs against their measured positions (--logs)",
    "finetune": "fit the twin to a vehicle from its own logged flights",
    "model": "model files: convert an old torch model file; give a model a box expert",
    "convert": "convert a .tlog (or .mcap) to MAVLink-in-MCAP, losslessly",
    "recover": "rebuild a readable, indexed MCAP from a truncated or damaged one (a killed "
    "recording)",
    "replay": "run the twin over a log (.tlog, .mcap, .bin, .log, .ulg) into an output MCAP",
    "listen": "run the twin live on a MAVLink link (udp:14550, tcp:HOST:PORT, ...)",
    "export": "write a twin output MCAP's estimates, forecasts, errors and stats as tables",
    "layout": "write the Foxglove layout for the twin's output (3D view, forecast, error plots)",
    "report": "write a twin output MCAP's flight as one self-contained HTML report page",
}

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
#: A bug (an ``InternalError``, or any other unexpected exception): sysexits' EX_SOFTWARE.
EXIT_INTERNAL = 70


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (and exit code 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def named_command(argv: Sequence[str]) -> str | None:
    """The command ``argv`` names: its first word that is not an option (the top-level options
    take no value), or None."""
    return next((word for word in argv if not word.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The top-level parser. Every command is built in full when ``argv`` is None; else only
    the one ``argv`` names, the others listed by their ``SUMMARIES`` line without importing
    them."""
    parser = OneLineParser(
        prog="twin",
        description="A digital twin for quadrotors: simulate, build datasets, forecast "
        "trajectories with a hybrid B-spline / neural-network operator.",
    )
    parser.add_argument("--version", action="version", version=f"twin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = None if argv is None else named_command(argv)
    for name, module in COMMANDS.items():
        if argv is None or name == chosen or name not in SUMMARIES:
            importlib.import_module(module).add_parser(sub)
        else:
            sub.add_parser(name, help=SUMMARIES[name], add_help=False)
    return parser


def _notes(command: str, default: Callable[..., Any]) -> Callable[..., None]:
    """A ``warnings.showwarning`` that prints the project's notices as one line."""

    def show(message: Warning | str, category: type[Warning], *args: Any, **kw: Any) -> None:
        if issubclass(category, TwinWarning):
            print(f"twin {command}: note: {message}", file=sys.stderr)
        else:
            default(message, category, *args, **kw)

    return show


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always", TwinWarning)
            warnings.showwarning = _notes(args.command, warnings.showwarning)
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
    except InternalError as exc:  # a worker's bug, its traceback already in a file
        print(f"twin {args.command}: {exc}", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as exc:  # a bug in this process: one line, the traceback in a file
        error = internal_error(exc, f"twin {args.command}")
        print(f"twin {args.command}: {error}", file=sys.stderr)
        return EXIT_INTERNAL
