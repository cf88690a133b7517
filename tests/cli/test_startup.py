"""Start-up: the commands that train nothing run without torch, in a real process.

Each command runs as ``python -X importtime -m twin ...`` in a subprocess: the importtime
report (one line per module first imported, by any process of the tree: the workers are
forked with the flag and report their own imports) must name no torch module, and the
command's own process must not hold torch at exit (``sys.modules``, through a launcher).
"""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from twin.adapters.sim_output import write_mcap, write_tlog
from twin.cli import COMMANDS, SUMMARIES, build_parser
from twin.simulator import default_mission, fly

#: Reports, at exit, the heavy packages the command's own process imported.
LAUNCHER = """
import atexit, runpy, sys
HEAVY = ("torch", "matplotlib", "scipy", "pymavlink", "numpy")
atexit.register(lambda: print("LOADED", *[m for m in HEAVY if m in sys.modules], file=sys.stderr))
sys.argv = ["twin", *sys.argv[1:]]
runpy.run_module("twin", run_name="__main__")
"""
IMPORTED = re.compile(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)\s*$", re.M)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A folder with a 4 s simulated flight as f.tlog and f.mcap."""
    folder = tmp_path_factory.mktemp("startup")
    flight = fly(default_mission(seed=0, duration_s=4.0), seed=0)
    write_tlog(flight, folder / "f.tlog")
    write_mcap(flight, folder / "f.mcap")
    return folder


def run(argv: list[str], cwd: Path) -> tuple[set[str], set[str], str]:
    """(modules any process imported, heavy packages in the command's process at exit,
    stderr without the importtime lines) of ``twin ARGV``; asserts exit code 0."""
    cmd = [sys.executable, "-X", "importtime", "-c", LAUNCHER, *argv]
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300, check=False)
    rest = IMPORTED.sub("", done.stderr)
    assert done.returncode == 0, rest[-2000:]
    loaded = re.findall(r"^LOADED(.*)$", done.stderr, re.M)
    assert len(loaded) == 1, rest[-2000:]
    return set(IMPORTED.findall(done.stderr)), set(loaded[0].split()), rest


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_help_imports_no_numpy_torch_matplotlib_scipy_or_pymavlink(logs):
    for argv in (["--help"], ["replay", "--help"], ["listen", "--help"], ["model", "--help"]):
        modules, held, _ = run(argv, logs)
        assert not held, (argv, held)
        assert not {m.split(".")[0] for m in modules} & {"torch", "numpy", "scipy", "pymavlink"}


NO_TRAINING = {
    "replay": ["replay", "f.tlog", "-o", "r1.mcap", "--quiet"],  # reader and writer workers
    "replay-single": ["replay", "f.mcap", "-o", "r2.mcap", "--quiet", "--single-process"],
    "convert": ["convert", "f.tlog", "-o", "c.mcap", "--quiet"],
    "simulate": ["simulate", "-o", "s.mcap", "--duration", "2", "--quiet"],
    "export": ["export", "r1.mcap", "-o", "tables"],  # after "replay" wrote r1.mcap
    "listen": ["listen", "udp:127.0.0.1:{port}", "--duration", "1", "-o", "l.mcap", "--quiet"],
}


def test_commands_that_train_nothing_never_import_torch(logs):
    for name, argv in NO_TRAINING.items():
        argv = [a.format(port=_free_udp_port()) for a in argv]
        modules, held, _ = run(argv, logs)
        assert "torch" not in held, name
        assert not [m for m in modules if m.split(".")[0] == "torch"], name
    assert (logs / "r1.mcap").stat().st_size > 0 and (logs / "tables").is_dir()


def test_replay_imports_neither_scipy_nor_the_mavlink_link_layer(logs):
    for name in ("replay", "replay-single"):
        modules, _, _ = run(NO_TRAINING[name], logs)
        tops = {m.split(".")[0] for m in modules}
        assert not tops & {"scipy", "filterpy", "matplotlib"}, name  # filterpy: the test oracle
        assert "pymavlink.mavutil" not in modules, name  # DataFlash logs and live links need it


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def test_the_listed_summaries_are_the_commands_own_help():
    full = _subparsers(build_parser())
    assert {a.dest: a.help for a in full._choices_actions} == SUMMARIES
    assert list(SUMMARIES) == list(COMMANDS)
    lazy = build_parser(["replay"])
    assert lazy.format_help() == build_parser().format_help()


@pytest.mark.parametrize("name", sorted(SUMMARIES))
def test_a_command_built_alone_is_the_command_built_with_all(name):
    alone = _subparsers(build_parser([name, "--help"])).choices[name]
    assert alone.format_help() == _subparsers(build_parser()).choices[name].format_help()
