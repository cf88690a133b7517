"""Simulator output, read back by independent readers, in one run.

- ``twin simulate -o flight.tlog``: read back by pymavlink (``blocking=False``), bad frames and
  parser errors counted (target: zero), message counts;
- ``twin simulate -o flight.mcap``: read by the ``mcap`` reader with CRCs validated, every
  message's JSON decoded;
- ``twin simulate --udp 127.0.0.1:PORT --speed S``: decoded by a pymavlink ``udpin:`` receiver on
  127.0.0.1 (target: every delivered message decoded).

    python bench/check_simulate.py                  # 60 s flight; UDP at 20x real time
    python bench/check_simulate.py --duration 30 --speed 10
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from mcap.reader import make_reader
from pymavlink import mavutil


def _simulate(*args: str) -> None:
    cmd = [sys.executable, "-m", "twin", "simulate", "--quiet", *args]
    subprocess.run(cmd, check=True)


def check_tlog(path: Path) -> tuple[Counter, int, int]:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    counts: Counter = Counter()
    while (msg := conn.recv_match(blocking=False)) is not None:
        counts[msg.get_type()] += 1
    bad = counts.pop("BAD_DATA", 0)
    errors = conn.mav.total_receive_errors
    conn.close()
    return counts, bad, errors


def check_mcap(path: Path) -> tuple[Counter, int]:
    counts: Counter = Counter()
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _schema, channel, message in reader.iter_messages():
            json.loads(message.data)
            counts[channel.topic.rsplit("/", 1)[-1]] += 1
        n_chunks = len(reader.get_summary().chunk_indexes)
    return counts, n_chunks


def check_udp(duration: float, speed: float) -> tuple[int, int, float]:
    rx = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="common")
    rx.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    port = rx.port.getsockname()[1]
    received: list = []
    done = threading.Event()

    def receive() -> None:
        idle = None
        while True:
            msg = rx.recv_match(blocking=True, timeout=0.05)
            if msg is not None:
                received.append(msg)
                idle = None
            elif done.is_set():
                idle = idle or time.monotonic()
                if time.monotonic() - idle > 0.5:
                    return

    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    _simulate("--duration", str(duration), "--udp", f"127.0.0.1:{port}", "--speed", str(speed))
    wall = time.perf_counter() - t0
    done.set()
    thread.join()
    rx.close()
    bad = sum(1 for m in received if m.get_type() == "BAD_DATA")
    return len(received) - bad, bad, wall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="flight length (s)")
    parser.add_argument("--speed", type=float, default=20.0, help="UDP pace (x real time)")
    args = parser.parse_args()
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tlog, mcap = Path(tmp) / "flight.tlog", Path(tmp) / "flight.mcap"
        _simulate("--duration", str(args.duration), "-o", str(tlog))
        _simulate("--duration", str(args.duration), "-o", str(mcap))
        counts, bad, errors = check_tlog(tlog)
        ok &= bad == 0 and errors == 0
        total = sum(counts.values())
        print(
            f"tlog: {total} messages of {len(counts)} types read back by pymavlink, "
            f"{bad} bad frames, {errors} parser errors ({tlog.stat().st_size / 1e6:.2f} MB)"
        )
        mcounts, chunks = check_mcap(mcap)
        truth = mcounts.pop("state", 0)
        ok &= dict(mcounts) == dict(counts)
        print(
            f"mcap: {sum(mcounts.values())} MAVLink messages + {truth} truth samples read with "
            f"CRCs validated in {chunks} chunks; per-type counts equal the tlog's: "
            f"{dict(mcounts) == dict(counts)} ({mcap.stat().st_size / 1e6:.2f} MB)"
        )
    n_udp, bad_udp, wall = check_udp(args.duration, args.speed)
    ok &= n_udp == total and bad_udp == 0
    print(
        f"udp:  {n_udp} of {total} delivered messages decoded by a pymavlink receiver on "
        f"127.0.0.1 at {args.speed:g}x real time ({wall:.1f} s), {bad_udp} bad frames"
    )
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
