"""Live: the simulator streams over UDP at real-time pace into ``twin listen``, in one run.

Starts ``twin listen udp:PORT`` as its own process (as a user would), streams a simulated flight
to 127.0.0.1:PORT at real-time pace with every stream's rate scaled to ~2,000 messages/s, stops
the listener with SIGTERM, and reads its JSON summary and its output MCAP (CRCs validated).
Prints messages sent and received (target: zero loss), and the latency from packet arrival to
forecast written, p50 and p99 (target: p99 <= 5 ms). The baseline measured in the same run is
the forecaster's own compute time per step.

    python bench/bench_live.py                    # 60 s at ~2,000 msg/s
    python bench/bench_live.py --duration 10 --rate-scale 1
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from twin.adapters.sim_output import stream_udp
from twin.simulator import SensorModel, default_mission, fly

TARGET_P99_MS = 5.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    assert proc.stderr is not None
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                raise SystemExit(f"twin listen exited early with {proc.returncode}")
            continue
        if needle in line:
            return
    raise SystemExit(f"twin listen did not print {needle!r} within {timeout_s} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="flight time, s (default 60)")
    ap.add_argument(
        "--rate-scale", type=float, default=8.4, help="stream rate multiplier (8.4: ~2,000 msg/s)"
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    flight = fly(
        default_mission(seed=args.seed, duration_s=args.duration),
        sensors=SensorModel(rate_scale=args.rate_scale),
        seed=args.seed,
    )
    delivered = sum(1 for _ in flight.delivered())
    rate = delivered / args.duration
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        out, summary_path = Path(tmp) / "live.mcap", Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "twin", "listen", f"udp:{port}", "-o", str(out)]
        cmd += ["--summary-json", str(summary_path)]
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        try:
            wait_for_line(proc, "listening", 60.0)
            sent = stream_udp(flight, f"127.0.0.1:{port}", 1.0)
            time.sleep(1.0)  # let the last packets through
        finally:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=60)
        summary = json.loads(summary_path.read_text())
        with out.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)
            n_out = sum(1 for _ in reader.iter_messages())
    received = summary["inputs"]["messages"]
    lost = sent.total - received
    lat = summary["latency"]
    proc_us = summary["processing"]
    p99_ms = lat["p99_us"] / 1000 if lat["p99_us"] is not None else float("inf")
    print(
        f"streamed {sent.total:,} messages in {sent.seconds:.1f} s ({rate:,.0f} msg/s offered); "
        f"received {received:,}, lost {lost:,}; exit code {rc}; output {n_out:,} messages"
    )
    print(
        f"latency arrival -> forecast written over {lat['n']:,} forecasts: "
        f"p50 {lat['p50_us'] / 1000:.2f} ms, p99 {p99_ms:.2f} ms, max {lat['max_us'] / 1000:.2f} ms"
        f"; compute per forecast step p50 {proc_us['p50_us']:.0f} us "
        f"(latency/compute at p50: {lat['p50_us'] / proc_us['p50_us']:.1f}x)"
    )
    ok = lost == 0 and rc == 0 and p99_ms <= TARGET_P99_MS
    print(f"targets: zero loss, p99 <= {TARGET_P99_MS:g} ms: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
