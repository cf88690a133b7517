"""Live viewing: how soon a Foxglove WebSocket client gets each forecast of ``twin listen
--serve``.

Starts ``twin listen udp:PORT --serve 127.0.0.1:0`` as its own process, connects a WebSocket
client (``twin.adapters.mcap.live_client``) that subscribes to ``/twin/forecast``, and streams a
simulated flight to the listener over UDP at real-time pace. Each forecast's MCAP log time is
the wall time (``time.time_ns()``) its input packet arrived, and the client stamps each frame
with ``time.time_ns()`` as it receives it: same machine, same clock. So receive - log time is
the time from packet arrival to the viewer, which bounds the time from the MCAP write to the
viewer from above (the write comes after the arrival; the twin's own arrival -> written latency,
from the run's summary, is printed beside it). Target: p99 <= 10 ms. Also checks that the
client got every forecast from its subscription on, byte for byte as the MCAP has it, and that
the MCAP holds every datagram sent.

    python bench/bench_serve.py                   # a 30 s flight
    python bench/bench_serve.py --duration 10
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from twin.adapters.mcap.live_client import FoxgloveClient
from twin.adapters.sim_output import OutputSummary, stream_udp
from twin.simulator import default_mission, fly

TARGET_P99_MS = 10.0
URL = re.compile(r"serving Foxglove WebSocket on (ws://\S+)")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_listener(port: int, out: Path, js: Path) -> tuple[subprocess.Popen, str, list[str]]:
    """``twin listen --serve`` in its own process; (process, server url, its stderr lines)."""
    argv = [sys.executable, "-m", "twin", "listen", f"udp:{port}", "-o", str(out)]
    argv += ["--serve", "127.0.0.1:0", "--idle-timeout", "2", "--summary-json", str(js)]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines: list[str] = []
    found = threading.Event()
    url: list[str] = []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if (m := URL.search(line)) is not None:
                url.append(m.group(1))
                found.set()
        found.set()

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(120) or not url:
        proc.kill()
        raise SystemExit("twin listen --serve did not start:\n" + "".join(lines))
    return proc, url[0], lines


def read_mcap(path: Path) -> tuple[list[tuple[int, bytes]], int]:
    """(log time, payload) of every ``/twin/forecast`` message, and the passthrough count."""
    written, passed = [], 0
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic == "/twin/forecast":
                written.append((message.log_time, message.data))
            passed += channel.topic.startswith("/mavlink/")
    return written, passed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="flight time, s")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    flight = fly(default_mission(seed=args.seed, duration_s=args.duration), seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        out, js = Path(tmp) / "live.mcap", Path(tmp) / "live.json"
        port = free_udp_port()
        proc, url, lines = start_listener(port, out, js)
        sent: list[OutputSummary] = []
        sender = threading.Thread(
            target=lambda: sent.append(stream_udp(flight, f"127.0.0.1:{port}", 1.0)), daemon=True
        )
        with FoxgloveClient(url) as client:
            client.subscribe("/twin/forecast")
            client.receive(0.5)  # serverInfo
            sender.start()
            got = []
            wait_s = 60.0  # the first: once the sender has encoded the flight and started
            while (message := client.receive(wait_s)) is not None:
                got.append(message)
                wait_s = 5.0
        sender.join(30)
        code = proc.wait(60)
        if code != 0:
            print("".join(lines), file=sys.stderr)
            return 1
        summary = json.loads(js.read_text())
        written, passed = read_mcap(out)
    delays_ms = np.array([(m.received_ns - m.log_time_ns) / 1e6 for m in got])
    same = [(m.log_time_ns, m.payload) for m in got] == written[len(written) - len(got) :]
    p50, p99 = np.percentile(delays_ms, [50, 99]) if len(got) else (np.nan, np.nan)
    twin_latency = summary["latency"]
    total = sent[0].total if sent else 0
    print(f"flight {args.duration:.0f} s; sent {total} datagrams; MCAP passthrough {passed}")
    print(f"forecasts: MCAP {len(written)} (summary {summary['forecasts']}), client {len(got)}")
    print(f"client copies byte for byte the MCAP's (from the subscription on): {same}")
    print(
        f"packet arrival -> client receive: p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
        f"max {delays_ms.max() if len(got) else np.nan:.2f} ms"
    )
    print(
        f"(the twin's arrival -> forecast written: p50 {twin_latency['p50_us'] / 1e3:.2f} ms, "
        f"p99 {twin_latency['p99_us'] / 1e3:.2f} ms)"
    )
    ok = p99 <= TARGET_P99_MS and same and passed == total and len(written) - len(got) <= 3
    print(f"target p99 <= {TARGET_P99_MS:.0f} ms, nothing lost: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
