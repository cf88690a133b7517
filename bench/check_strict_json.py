"""Strict JSON of ``twin replay`` outputs: per log, the JSON texts a strict reader refuses.

Every log in ``../shared/data`` (tlog, DataFlash ``.bin`` / ``.log``, ULog ``.ulg``) is replayed
with the default output (passthrough, twin and viewer channels) into a temporary folder, and
every message, jsonschema record and JSON metadata value of the output is parsed with NaN /
Infinity refused (``twin.adapters.mcap.twin_output.non_strict_json``). Prints one row per log:
messages in the output, non-strict texts (target: 0) and where they are. A log that ``twin
replay`` cannot read is listed as skipped, with its error. Exit 1 when any count is not 0.

    .venv/bin/python bench/check_strict_json.py
    .venv/bin/python bench/check_strict_json.py --logs some.tlog other.ulg
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from twin.adapters.mcap.twin_output import non_strict_json
from twin.cli import main as twin

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
SUFFIXES = {".tlog", ".mcap", ".bin", ".log", ".ulg"}


def check(log: Path, folder: Path) -> tuple[str, int, dict[str, int], float]:
    """(status, messages in the output, non-strict texts by where, replay seconds)."""
    out = folder / f"{log.stem}.out.mcap"
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = twin(["replay", str(log), "-o", str(out)])
    wall = time.perf_counter() - t0
    if code != 0 or not out.exists():
        lines = [line for line in err.getvalue().splitlines() if line.strip()]
        return f"skipped: {lines[-1] if lines else f'exit {code}'}", 0, {}, wall
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    messages = summary.statistics.message_count if summary and summary.statistics else 0
    return "ok", messages, non_strict_json(out), wall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--logs", nargs="*", type=Path, help="logs to check (default: ../shared/data)"
    )
    args = parser.parse_args()
    logs = args.logs or sorted(p for p in DATA.glob("*") if p.suffix in SUFFIXES)
    if not logs:
        print(f"no logs in {DATA}")
        return 1
    failed = 0
    print(f"{'log':40s} {'messages':>9s} {'non-strict':>10s} {'replay s':>9s}  where")
    with tempfile.TemporaryDirectory() as tmp:
        for log in logs:
            status, messages, bad, wall = check(log, Path(tmp))
            if status != "ok":
                print(f"{log.name:40s} {status}")
                continue
            count = sum(bad.values())
            failed += count > 0
            where = ", ".join(f"{k} {v}" for k, v in sorted(bad.items(), key=lambda kv: -kv[1]))
            print(f"{log.name:40s} {messages:9d} {count:10d} {wall:9.1f}  {where or '-'}")
    print("every JSON text is strict" if not failed else f"FAILED: {failed} log(s) not strict")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
