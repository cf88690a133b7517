"""Soak: ``twin listen`` against the simulator over UDP for half an hour, memory sampled.

Builds a simulated flight of ``--minutes`` (default 30) of the default mission with every
stream's rate scaled to ~2,000 messages/s (``bench_live.py``'s flight), starts
``twin listen udp:PORT`` as its own process, streams the flight to 127.0.0.1:PORT at real-time
pace, and samples the listener's resident memory (VmRSS) every ``--period`` s (10) from the
first packet on (``bench/_memory.py``); then stops it with SIGTERM and reads its summary and
its output MCAP's ``/twin/stats`` snapshots (through the file's indexes). Prints the samples,
messages sent and received, and the latency from packet arrival to forecast written (p99) over
the first minute and over the whole run. Targets: memory flat after the first minute (the last
sample <= 1.05x the sample at 1 minute), zero loss, p99 over the run within the first minute's
p99 + 1 ms (whether it is <= 5 ms, ``bench_live.py``'s target, is printed beside).

    python bench/soak_live.py                  # 30 minutes
    python bench/soak_live.py --quick          # 2 minutes
    python bench/soak_live.py --minutes 5
"""

from __future__ import annotations

import argparse
import collections
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _memory import TreeSampler
from bench_live import VehicleSpec, free_udp_port, make_flight, wait_for_line

from twin.adapters.sim_output import stream_udp

TARGET_FLAT = 1.05  # the last sample over the one at 1 minute
TARGET_P99_MS = 5.0
P99_MARGIN_MS = 1.0
FIRST_MINUTE_S = 60.0
SETTLE_S = 1.0  # after the last packet, before SIGTERM
STATS_TOPIC = "/twin/stats"


def drain(stream: Any, tail: collections.deque[str]) -> None:
    """Reads the listener's stderr to its end (a full pipe would block it); keeps the tail."""
    for line in stream:
        if line.strip():
            tail.append(line.rstrip())


def start_listener(port: int, out: Path, summary: Path) -> tuple[subprocess.Popen, Any]:
    """``twin listen udp:PORT`` writing ``out`` and ``summary``, once it is listening; and the
    deque its stderr's last lines go to."""
    cmd = [sys.executable, "-m", "twin", "listen", f"udp:{port}", "-o", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--summary-json", str(summary)], stderr=subprocess.PIPE, text=True
    )
    wait_for_line(proc, "listening", 60.0)
    tail: collections.deque[str] = collections.deque(maxlen=20)
    threading.Thread(target=drain, args=(proc.stderr, tail), daemon=True).start()
    return proc, tail


def stats_latency(out: Path) -> list[tuple[int, dict[str, Any]]]:
    """(log time ns, latency dict) of every ``/twin/stats`` snapshot, read through the indexes
    with CRCs validated."""
    rows = []
    with out.open("rb") as f:
        for _, _, message in make_reader(f, validate_crcs=True).iter_messages(topics=[STATS_TOPIC]):
            rows.append((message.log_time, json.loads(message.data).get("latency") or {}))
    return rows


def sample_at(samples: list[tuple[float, float]], t_s: float) -> float:
    """The sample (MiB) taken nearest ``t_s``."""
    return min(samples, key=lambda s: abs(s[0] - t_s))[1]


def print_samples(samples: list[tuple[float, float]]) -> None:
    """Every sample, ten to a line: 't=10s 61.2' (MiB)."""
    cells = [f"t={t:5.0f}s {mib:6.1f}" for t, mib in samples]
    for k in range(0, len(cells), 10):
        print("  " + "  ".join(cells[k : k + 10]))


def p99_ms(latency: dict[str, Any]) -> float:
    value = latency.get("p99_us")
    return float(value) / 1000 if isinstance(value, int | float) else float("inf")


def verdict(name: str, ok: bool) -> bool:
    print(f"target {name}: {'PASS' if ok else 'FAIL'}")
    return ok


def soak(args: argparse.Namespace, folder: Path) -> int:
    """The run and its report; 0 when every target holds."""
    duration_s = args.minutes * 60.0
    built = time.perf_counter()
    flight = make_flight(VehicleSpec(1, args.seed), duration_s, args.rate_scale)
    print(f"flight: {args.minutes:g} min built in {time.perf_counter() - built:.1f} s", flush=True)
    out, summary_path = folder / "soak.mcap", folder / "soak.summary.json"
    port = free_udp_port()
    proc, tail = start_listener(port, out, summary_path)
    sampler = TreeSampler(proc.pid, args.period).start()
    started_ns = time.time_ns()
    try:
        sent = stream_udp(flight, f"127.0.0.1:{port}", 1.0)
        time.sleep(SETTLE_S)
    finally:
        sampler.poll()  # the last sample, just before the stop
        sampler.stop()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=120)
    if not summary_path.exists():
        raise SystemExit(f"twin listen (exit {rc}) wrote no summary:\n" + "\n".join(tail))
    summary = json.loads(summary_path.read_text())
    received = int(summary.get("inputs", {}).get("messages", 0))
    rows = stats_latency(out)
    first = next((lat for t, lat in rows if t >= started_ns + FIRST_MINUTE_S * 1e9), {})
    samples = sampler.samples
    print(f"listener RSS (MiB) every {args.period:g} s from the first packet:")
    print_samples(samples)
    at_1min, last = sample_at(samples, FIRST_MINUTE_S), samples[-1][1]
    rate = sent.total / sent.seconds if sent.seconds > 0 else float("nan")
    lat = summary.get("latency") or {}
    print(
        f"sent {sent.total:,} in {sent.seconds:.0f} s ({rate:,.0f} msg/s), received {received:,}, "
        f"lost {sent.total - received:,}; listener exit {rc}; peak {sampler.largest_mib():.1f} MiB"
    )
    print(
        f"memory: at 1 min {at_1min:.1f} MiB, last {last:.1f} MiB (x{last / at_1min:.3f}); "
        f"latency p99 first minute {p99_ms(first):.2f} ms over {first.get('n', 0):,} forecasts, "
        f"whole run {p99_ms(lat):.2f} ms over {lat.get('n', 0):,} (p50 "
        f"{float(lat.get('p50_us') or 0) / 1000:.2f} ms); {len(rows):,} stats snapshots read back"
    )
    ok = verdict(
        f"memory flat (last <= {TARGET_FLAT:g}x the 1-minute sample)", last <= TARGET_FLAT * at_1min
    )
    ok &= verdict("zero loss", received == sent.total and rc == 0)
    bound = p99_ms(first) + P99_MARGIN_MS
    ok &= verdict(
        f"p99 over the run <= the first minute's + {P99_MARGIN_MS:g} ms", p99_ms(lat) <= bound
    )
    live = "yes" if p99_ms(lat) <= TARGET_P99_MS else "no"
    print(f"for information: p99 over the run <= {TARGET_P99_MS:g} ms (the live target): {live}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="soak length (default 30)")
    ap.add_argument("--quick", action="store_true", help="2 minutes")
    ap.add_argument("--period", type=float, default=10.0, help="seconds between samples")
    ap.add_argument(
        "--rate-scale", type=float, default=8.4, help="stream rate multiplier (~2,000 msg/s)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep the output in DIR")
    args = ap.parse_args(argv)
    if args.quick:
        args.minutes = 2.0
    if args.minutes * 60 <= FIRST_MINUTE_S:
        ap.error("--minutes must be more than 1")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        return soak(args, folder)


if __name__ == "__main__":
    sys.exit(main())
