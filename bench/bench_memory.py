"""Peak memory and speed of ``twin replay`` over long flights, as ratios to the shortest one.

Simulates flights of the default mission (``twin simulate --duration``, MAVLink-in-MCAP, in a
temporary folder; the time each takes is printed), then replays each as a user would,
``twin replay LOG -o OUT`` in its own process (the reader and writer worker processes with it),
and measures the largest process's peak resident memory (``VmHWM`` of every process of the
tree, polled, and the kernel's ``ru_maxrss`` of the reaped tree: ``bench/_memory.py``) and the
replay's speed: the pipeline's own wall time per minute of flight (from its summary), and the
whole command's. Each output is checked fully indexed (the summary's chunk indexes, statistics
and channels present, as ``mcap``'s reader sees them). Targets: the longest flight's peak at
most 1.1x the shortest's, and its time per minute of flight at most 1.1x.

    python bench/bench_memory.py                      # 10, 60 and 180 minutes
    python bench/bench_memory.py --minutes 10 60
    python bench/bench_memory.py --quick              # 2 and 6 minutes
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _memory import run_measured

TARGET_PEAK_RATIO = 1.1
TARGET_SPEED_RATIO = 1.1
QUICK_MINUTES = (2.0, 6.0)


@dataclass(frozen=True)
class Flight:
    """A simulated log: its length (min), path, and the seconds ``twin simulate`` took."""

    minutes: float
    path: Path
    generation_s: float


@dataclass(frozen=True)
class Replay:
    """One ``twin replay``: peak MiB of the largest process, per-process peaks (text), the
    command's wall s, the pipeline's wall s and messages (its summary), index problems."""

    peak_mib: float
    processes: str
    wall_s: float
    pipeline_s: float
    messages: int
    forecasts: int
    index_problem: str | None


def twin_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "twin", *args]


def generate(minutes: float, folder: Path, seed: int) -> Flight:
    """``twin simulate`` of ``minutes`` of the default mission into ``folder`` (one already
    there, from ``--keep``, is used again: ``generation_s`` NaN)."""
    path = folder / f"flight-{minutes:g}min-seed{seed}.mcap"
    if path.exists():
        return Flight(minutes, path, float("nan"))
    start = time.perf_counter()
    cmd = twin_cmd("simulate", "--duration", f"{minutes * 60:g}", "--seed", str(seed))
    subprocess.run([*cmd, "-o", str(path), "--quiet"], check=True)
    return Flight(minutes, path, time.perf_counter() - start)


def index_problem(path: Path) -> str | None:
    """What is missing from an MCAP's summary section (None when it is fully indexed)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return "no summary section"
    stats = summary.statistics
    if not summary.chunk_indexes or len(summary.chunk_indexes) != stats.chunk_count:
        return f"{len(summary.chunk_indexes)} chunk indexes for {stats.chunk_count} chunks"
    if sum(stats.channel_message_counts.values()) != stats.message_count:
        return "per-channel counts do not add up to the message count"
    if set(stats.channel_message_counts) - set(summary.channels):
        return "a counted channel is not in the summary"
    return None


def replay(flight: Flight, folder: Path) -> Replay:
    """``twin replay`` of ``flight`` as a user runs it, measured."""
    out, js = folder / f"{flight.path.stem}.twin.mcap", folder / f"{flight.path.stem}.json"
    cmd = twin_cmd("replay", str(flight.path), "-o", str(out), "--quiet")
    measured = run_measured([*cmd, "--summary-json", str(js)])
    if measured.rc != 0:
        raise SystemExit(f"twin replay {flight.path.name} exited with {measured.rc}")
    summary: dict[str, Any] = json.loads(js.read_text())
    problem = index_problem(out)
    out.unlink()
    return Replay(
        measured.peak_mib,
        measured.sampler.describe(),
        measured.wall_s,
        float(summary["wall_s"]),
        int(summary["inputs"]["messages"]),
        int(summary["forecasts"]),
        problem,
    )


def median_replay(runs: list[Replay]) -> Replay:
    """Medians of the figures over repeats (the first run's texts)."""
    first = runs[0]
    return Replay(
        statistics.median(r.peak_mib for r in runs),
        first.processes,
        statistics.median(r.wall_s for r in runs),
        statistics.median(r.pipeline_s for r in runs),
        first.messages,
        first.forecasts,
        next((r.index_problem for r in runs if r.index_problem), None),
    )


def report(flights: list[Flight], results: list[Replay]) -> bool:
    """Prints a line per flight with its ratios to the first; True when the targets hold."""
    base_f, base = flights[0], results[0]
    base_per_min = base.pipeline_s / base_f.minutes
    base_cmd_per_min = base.wall_s / base_f.minutes
    ok = True
    for flight, r in zip(flights, results, strict=True):
        peak_ratio = r.peak_mib / base.peak_mib
        speed_ratio = (r.pipeline_s / flight.minutes) / base_per_min
        cmd_ratio = (r.wall_s / flight.minutes) / base_cmd_per_min
        x_rt = flight.minutes * 60 / r.pipeline_s
        print(
            f"{flight.minutes:6g} min: {r.messages:>10,} messages, {r.forecasts:>7,} forecasts; "
            f"peak {r.peak_mib:6.1f} MiB (x{peak_ratio:.3f}; by process: {r.processes}); "
            f"replay {r.pipeline_s:7.1f} s ({x_rt:5.1f}x real time), per minute of flight "
            f"x{speed_ratio:.3f}; whole command {r.wall_s:7.1f} s (x{cmd_ratio:.3f}); "
            f"output indexed: {r.index_problem or 'yes'}"
        )
        ok &= r.index_problem is None
    longest, last = flights[-1], results[-1]
    peak_ratio = last.peak_mib / base.peak_mib
    speed_ratio = (last.pipeline_s / longest.minutes) / base_per_min
    span = f"{longest.minutes:g} min vs {base_f.minutes:g} min"
    ok &= verdict(f"peak memory {span}", peak_ratio, TARGET_PEAK_RATIO)
    ok &= verdict(f"time per minute of flight {span}", speed_ratio, TARGET_SPEED_RATIO)
    return ok


def verdict(name: str, ratio: float, target: float) -> bool:
    """Prints 'target NAME <= T x: xR PASS|FAIL'; whether it passed."""
    passed = ratio <= target
    print(f"target {name} <= {target:g}x: x{ratio:.3f} {'PASS' if passed else 'FAIL'}")
    return passed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--minutes", type=float, nargs="+", default=[10.0, 60.0, 180.0], metavar="MIN",
        help="flight lengths (default 10 60 180); ratios are to the shortest",
    )  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="2 and 6 minutes")
    ap.add_argument("--repeats", type=int, default=1, help="replays per flight (medians)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--keep", type=Path, default=None, metavar="DIR",
        help="keep the flights in DIR (and use those already there)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    minutes = sorted(QUICK_MINUTES if args.quick else args.minutes)
    if len(minutes) < 2 or minutes[0] <= 0:
        ap.error("give at least two positive lengths")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        flights = []
        for m in minutes:
            flights.append(generate(m, folder, args.seed))
            took = flights[-1].generation_s
            print(f"generated {m:g} min in {took:.1f} s" if took == took else
                  f"{m:g} min: {flights[-1].path} (kept from before)", flush=True)  # fmt: skip
        runs: list[list[Replay]] = [[] for _ in flights]
        for _ in range(args.repeats):  # interleaved: a load change hits every length alike
            for k, flight in enumerate(flights):
                runs[k].append(replay(flight, Path(tmp)))
                print(f"replayed {flight.minutes:g} min in {runs[k][-1].wall_s:.1f} s", flush=True)
        ok = report(flights, [median_replay(r) for r in runs])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
