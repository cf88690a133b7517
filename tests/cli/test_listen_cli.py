"""``twin listen`` end to end on real UDP sockets on 127.0.0.1 (ephemeral ports): a simulated
flight streamed to it, Ctrl-C and SIGTERM in a real process, a busy port, an idle link, bad links.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from _run import run_twin
from mcap.reader import NonSeekingReader, make_reader

from twin.adapters.sim_output import OutputSummary, stream_udp
from twin.simulator import default_mission, fly


def strict_json(text: str | bytes) -> Any:
    """``json.loads`` that refuses NaN / Infinity tokens."""

    def refuse(token: str) -> None:
        raise ValueError(f"non-JSON constant {token} in the output")

    return json.loads(text, parse_constant=refuse)


def read_output(path: Path) -> tuple[Counter[str], dict[str, Any]]:
    """(messages per topic, the ``twin`` record's summary) of a valid MCAP: both of mcap's
    readers, CRCs validated, every message strict JSON."""
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = Counter()
        for _, channel, message in reader.iter_messages():
            topics[channel.topic] += 1
            strict_json(message.data)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    with path.open("rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == sum(
            topics.values()
        )
    return topics, strict_json(metadata["twin"]["summary"])


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_port_bound(port: int) -> bool:
    """Whether something listens on ``port`` (binding it fails with EADDRINUSE)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return True
            raise
    return False


@pytest.fixture(scope="module")
def flight3():
    """A 3 s default mission, flown once for the module."""
    return fly(default_mission(seed=0, duration_s=3.0), seed=0)


def test_listen_receives_a_streamed_flight(tmp_path, capsys, flight3):
    port = free_udp_port()
    out, js = tmp_path / "live.mcap", tmp_path / "live.json"
    sent: list[OutputSummary] = []
    failed: list[BaseException] = []

    def send() -> None:
        try:
            deadline = time.monotonic() + 20
            while not udp_port_bound(port):  # the listener has bound its socket
                assert time.monotonic() < deadline, "twin listen never bound its port"
                time.sleep(0.02)
            time.sleep(0.2)
            sent.append(stream_udp(flight3, f"127.0.0.1:{port}", 1.0))
        except BaseException as exc:  # reported in the test thread
            failed.append(exc)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    argv = ["listen", f"udp:{port}", "-o", str(out), "--duration", "4", "--summary-json", str(js)]
    code, _, err = run_twin(argv, capsys)
    sender.join(timeout=10)
    assert not failed, failed
    assert code == 0, err
    assert f"listening on udp:{port}" in err and "Traceback" not in err
    summary = strict_json(js.read_text())
    assert sent and sent[0].total > 600
    assert summary["inputs"]["messages"] == sent[0].total  # every datagram arrived and was read
    assert summary["live"] is True
    assert summary["forecasts"] > 15  # ~10 Hz over the 3 s flight
    assert summary["latency"]["n"] == summary["forecasts"]  # live: arrival -> forecast written
    topics, record = read_output(out)
    assert record == summary
    assert topics["/twin/forecast"] == summary["forecasts"]
    assert topics["/twin/estimate"] > 0 and topics["/twin/stats"] > 0
    passed = sum(n for t, n in topics.items() if t.startswith("/mavlink/"))
    assert passed == sent[0].total  # passthrough of everything received


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_closes_the_output_and_exits_0(tmp_path, signum):
    out = tmp_path / "live.mcap"
    port = free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "twin", "listen", f"udp:{port}", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "error"},
    )
    try:
        first = proc.stderr.readline()
        assert "listening" in first, first
        time.sleep(0.3)
        proc.send_signal(signum)
        stdout, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert f"wrote {out}" in err
    assert stdout == ""
    topics, summary = read_output(out)
    assert topics["/twin/stats"] >= 1  # the final snapshot
    assert summary["status"] in ("complete", "stopped")
    assert summary["live"] is True and summary["inputs"]["messages"] == 0


def test_a_busy_port_is_one_line(tmp_path, capsys):
    out = tmp_path / "live.mcap"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as blocker:
        blocker.bind(("0.0.0.0", 0))
        port = blocker.getsockname()[1]
        code, stdout, err = run_twin(["listen", f"udp:{port}", "-o", str(out)], capsys)
    assert code == 1 and stdout == ""
    line = one_line(err)
    assert line.startswith("twin listen: error:") and f"port {port} is in use" in line
    assert not out.exists()


def test_idle_timeout_ends_the_run(tmp_path, capsys):
    out, js = tmp_path / "live.mcap", tmp_path / "live.json"
    argv = ["listen", "udpin:127.0.0.1:0", "-o", str(out), "--idle-timeout", "1"]
    start = time.monotonic()
    code, _, err = run_twin([*argv, "--summary-json", str(js)], capsys)
    assert code == 0, err
    assert time.monotonic() - start < 15
    topics, summary = read_output(out)
    assert topics["/twin/stats"] >= 1
    assert summary == strict_json(js.read_text())
    assert summary["inputs"]["messages"] == 0 and summary["forecasts"] == 0
    assert "— complete" in err


@pytest.mark.parametrize(
    ("link", "says"),
    [
        ("udp:notaport", "is not a number"),
        ("bogus:1", "unknown link type 'bogus'"),
        ("udp:70000", "0..65535"),
        ("udpout:localhost", "give HOST:PORT"),
    ],
)
def test_a_bad_link_is_one_line(tmp_path, capsys, link, says):
    out = tmp_path / "live.mcap"
    code, stdout, err = run_twin(["listen", link, "-o", str(out)], capsys)
    assert code == 1 and stdout == ""
    line = one_line(err)
    assert line.startswith("twin listen: error:") and says in line
    assert not out.exists()
