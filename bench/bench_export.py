"""``twin export`` of a 10-minute flight, against reading the same MCAP, in one run.

Simulates a flight of the default mission (``fly`` + ``write_mcap``, as ``twin simulate -o
x.mcap`` does), replays it with ``twin replay`` into a twin output MCAP (passthrough and viewer
channels included, as by default), then times, interleaved over ``--repeats``:

- the baseline: every message of the output read with the mcap package's reader (CRCs
  validated, file order), nothing decoded;
- ``export_tables`` to Parquet and to CSV (all four tables, default tau grid), in this process;
- for information, ``twin export`` as a command (a fresh interpreter: start-up and imports
  included), once per format and repeat.

Prints medians, the ratio of each to the baseline, the process CPU time of the in-process
exports (on a shared machine, wall above CPU is time spent waiting for a core), the row counts
and file sizes. Target: the in-process export <= 2 s for both formats.

    python bench/bench_export.py                  # 600 s flight, 3 repeats
    python bench/bench_export.py --duration 60 --repeats 1
    python bench/bench_export.py --twin-output out.mcap   # an existing output instead
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from twin.adapters.export.tables import FORMATS, export_tables
from twin.adapters.sim_output import write_mcap
from twin.cli import main as twin_main
from twin.simulator import default_mission, fly

TARGET_S = 2.0


def read_messages(path: Path) -> tuple[float, int]:
    """Seconds to iterate every message of ``path`` with mcap's reader, and the count."""
    start = time.perf_counter()
    n = 0
    with path.open("rb") as f:
        for _, _, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
            n += len(message.data) >= 0
    return time.perf_counter() - start, n


def export_once(path: Path, out: Path, fmt: str) -> tuple[float, float, dict[str, int]]:
    """(wall s, process CPU s, rows per table) of one in-process export."""
    wall, cpu = time.perf_counter(), time.process_time()
    summary = export_tables(path, out, fmt)
    return time.perf_counter() - wall, time.process_time() - cpu, summary.rows


def command_once(path: Path, out: Path, fmt: str) -> float:
    """Wall seconds of ``twin export`` run as a fresh process."""
    argv = [sys.executable, "-m", "twin", "export", str(path), "-o", str(out), "--quiet"]
    start = time.perf_counter()
    subprocess.run([*argv, "--format", fmt], check=True)
    return time.perf_counter() - start


def _simulated_output(d: Path, duration_s: float, seed: int) -> Path | None:
    """A flight simulated to ``d/x.mcap`` and replayed to ``d/x.twin.mcap`` (None on failure)."""
    flight_path, out = d / "x.mcap", d / "x.twin.mcap"
    start = time.perf_counter()
    write_mcap(fly(default_mission(seed, duration_s), seed=seed), flight_path)
    code = twin_main(["replay", str(flight_path), "-o", str(out), "--quiet"])
    if code != 0:
        print(f"twin replay failed with exit code {code}", file=sys.stderr)
        return None
    print(
        f"flight: {duration_s:.0f} s simulated and replayed in {time.perf_counter() - start:.1f} s"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="flight time, s (600)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats (3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--twin-output", type=Path, default=None, help="time this twin output MCAP instead"
    )
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        d = Path(tmp)
        out = args.twin_output or _simulated_output(d, args.duration, args.seed)
        if out is None:
            return 1
        print(f"twin output: {out.stat().st_size / 1e6:.1f} MB")

        reads: list[float] = []
        exports: dict[str, list[float]] = {f: [] for f in FORMATS}
        cpus: dict[str, list[float]] = {f: [] for f in FORMATS}
        commands: dict[str, list[float]] = {f: [] for f in FORMATS}
        rows: dict[str, int] = {}
        sizes: dict[str, dict[str, int]] = {}
        for _ in range(args.repeats):  # interleaved: a change of machine load hits all alike
            seconds, n_messages = read_messages(out)
            reads.append(seconds)
            for fmt in FORMATS:
                folder = d / f"tables_{fmt}"
                wall, cpu, rows = export_once(out, folder, fmt)
                exports[fmt].append(wall)
                cpus[fmt].append(cpu)
                sizes[fmt] = {p.name: p.stat().st_size for p in folder.iterdir()}
                commands[fmt].append(command_once(out, d / f"cmd_{fmt}", fmt))

        base = statistics.median(reads)
        print(f"baseline: mcap reader over all {n_messages:,} messages {base:.2f} s")
        ok = True
        for fmt in FORMATS:
            t = statistics.median(exports[fmt])
            ok &= t <= TARGET_S
            print(
                f"export {fmt:<8} {t:5.2f} s ({t / base:4.2f}x the baseline; cpu "
                f"{statistics.median(cpus[fmt]):.2f} s); as a command "
                f"{statistics.median(commands[fmt]):5.2f} s "
                f"({statistics.median(commands[fmt]) / base:4.2f}x)"
            )
            files = ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in sorted(sizes[fmt].items()))
            print(f"  files: {files}")
        print("rows: " + ", ".join(f"{k} {v:,}" for k, v in rows.items()))
        print(f"medians of {args.repeats}; target export <= {TARGET_S:g} s: "
              f"{'PASS' if ok else 'FAIL'}")  # fmt: skip
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
