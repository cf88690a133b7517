"""Start-up of the ``twin`` command, whole process from a shell's point of view, in one run.

Times (wall, median of ``--repeats``), CPU time (user + system of the process and its workers)
and peak RSS (the largest process of the tree; both from ``os.wait4``) of

- ``python -c pass``: the baseline, an interpreter that does nothing;
- ``twin --help`` and ``twin replay --help``;
- ``twin replay`` of a ``--duration`` s simulated flight (a tlog written once, beforehand),
  with the time to its first record out (the first call into the output sinks: the
  passthrough, an estimate or a forecast) and to its first forecast out, measured by a
  launcher that marks those calls (``python -c``: the same process ``twin`` would be);

and prints each against the baseline as a ratio, and whether torch was imported by each
command (its own report at exit). Target: ``twin --help`` <= 0.3 s.

    python bench/bench_startup.py                 # 90 s flight, 5 repeats
    python bench/bench_startup.py --duration 30 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

TARGET_HELP_S = 0.3

#: Runs ``twin`` (argv from the command line) and reports, as JSON on the file descriptor
#: ``$BENCH_MARKS_FD`` at exit,
#: the wall-clock times (s since the epoch) of the first record and forecast out, and whether
#: torch was imported.
LAUNCHER = r"""
import atexit, json, os, runpy, sys, time
marks = {}
def report():
    marks["torch"] = "torch" in sys.modules
    with os.fdopen(int(os.environ["BENCH_MARKS_FD"]), "w") as f:
        f.write(json.dumps(marks))
atexit.register(report)
if sys.argv[1] == "replay" and "--help" not in sys.argv:  # (the marks import numpy)
    from twin.stream import sink
    def marked(name, key):
        orig = getattr(sink.FanOut, name)
        def call(self, *args):
            marks.setdefault(key, time.time())
            marks.setdefault("first_out", time.time())
            return orig(self, *args)
        setattr(sink.FanOut, name, call)
    for name in ("received", "estimate", "forecast"):
        marked(name, "first_" + name)
sys.argv = ["twin", *sys.argv[1:]]
runpy.run_module("twin", run_name="__main__")
"""


@dataclass
class Run:
    """One process: wall time (s), CPU time of its tree (user + system, s), peak RSS (MiB),
    exit code and the launcher's marks."""

    wall_s: float
    cpu_s: float
    rss_mib: float
    code: int
    marks: dict


def run_once(argv: list[str], cwd: Path, launcher: bool) -> Run:
    """Runs ``python -c pass`` (argv empty) or ``twin argv`` through the launcher."""
    if not launcher:
        cmd = [sys.executable, "-c", "pass"]
    else:
        cmd = [sys.executable, "-c", LAUNCHER, *argv]
    r, w = os.pipe()
    os.set_blocking(r, False)
    env = {**os.environ, "BENCH_MARKS_FD": str(w)}
    with tempfile.TemporaryFile() as err:
        start = time.time()
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err, pass_fds=(w,), env=env
        )
        os.close(w)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = code = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read().decode(errors="replace")
    try:
        raw = os.read(r, 1 << 16)
    except BlockingIOError:
        raw = b""
    os.close(r)
    if code != 0:
        raise SystemExit(f"{' '.join(argv) or 'python -c pass'} failed: {text.strip()[-500:]}")
    marks = json.loads(raw) if raw else {}
    for key in [k for k in marks if k.startswith("first_")]:
        marks[key] -= start
    cpu = usage.ru_utime + usage.ru_stime  # with its workers, reaped before it exited
    return Run(wall, cpu, usage.ru_maxrss / 1024, code, marks)


BASELINE = "python -c pass"


def simulate_log(path: Path, duration_s: float) -> None:
    """Writes a ``duration_s`` s simulated flight (default mission) to the tlog ``path``."""
    cmd = [sys.executable, "-m", "twin", "simulate", "-o", str(path), "--duration"]
    subprocess.run([*cmd, str(duration_s), "--quiet"], check=True, capture_output=True)


def measure(cases: dict[str, list[str] | None], cwd: Path, repeats: int) -> dict[str, list[Run]]:
    """Every case ``repeats`` times, interleaved, so that a change of load hits all alike."""
    runs: dict[str, list[Run]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, case in cases.items():
            runs[name].append(run_once(case or [], cwd, launcher=case is not None))
    return runs


def report(runs: dict[str, list[Run]], replay: str, duration_s: float) -> float:
    """Prints the table and the replay's first outputs; returns the median ``twin --help`` s."""
    base = statistics.median(r.wall_s for r in runs[BASELINE])
    base_rss = statistics.median(r.rss_mib for r in runs[BASELINE])
    head = f"{'wall s':>8s} {'x base':>7s} {'CPU s':>7s} {'RSS MiB':>8s} {'x base':>7s}"
    print(f"{'command':34s} {head}  torch")
    for name, rs in runs.items():
        wall = statistics.median(r.wall_s for r in rs)
        cpu = statistics.median(r.cpu_s for r in rs)
        rss = statistics.median(r.rss_mib for r in rs)
        torch = "-" if name == BASELINE else ("yes" if rs[0].marks.get("torch") else "no")
        row = f"{wall:8.3f} {wall / base:7.1f} {cpu:7.2f} {rss:8.0f} {rss / base_rss:7.1f}"
        print(f"{name:34s} {row}  {torch}")
    wall = statistics.median(r.wall_s for r in runs[replay])
    print(f"  replay: whole process {duration_s / wall:.1f}x real time")
    for key, label in (("first_out", "first record out"), ("first_forecast", "first forecast")):
        values = [r.marks[key] for r in runs[replay] if key in r.marks]
        if values:
            t = statistics.median(values)
            print(f"  replay: time to {label:17s} {t:6.3f} s ({t / base:.1f}x base)")
    return statistics.median(r.wall_s for r in runs["twin --help"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=90.0, help="flight, s (default 90)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per command (default 5)")
    args = parser.parse_args(argv)
    replay = f"twin replay ({args.duration:g} s flight)"
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as tmp:
        root = Path(tmp)
        simulate_log(root / "flight.tlog", args.duration)
        cases = {
            BASELINE: None,
            "twin --help": ["--help"],
            "twin replay --help": ["replay", "--help"],
            replay: ["replay", "flight.tlog", "-o", "out.mcap", "--quiet"],
        }
        runs = measure(cases, root, args.repeats)
    helps = report(runs, replay, args.duration)
    ok = helps <= TARGET_HELP_S
    print(f"twin --help {helps:.3f} s: {'meets' if ok else 'misses'} the {TARGET_HELP_S} s target")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
