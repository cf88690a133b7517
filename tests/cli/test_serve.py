"""``twin listen --serve`` and ``twin replay --serve`` end to end: the real CLI in its own
process, a simulated flight over real UDP, and a real Foxglove WebSocket client (``websockets``)
that subscribes, decodes ``messageData`` frames and compares them with the output MCAP.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from _run import run_twin
from mcap.reader import make_reader
from test_listen_cli import free_udp_port, read_output, strict_json, udp_port_bound

from twin.adapters.mcap.live_server import DEFAULT_HOST, DEFAULT_PORT, parse_address
from twin.adapters.sim_output import OutputSummary, stream_udp
from twin.simulator import default_mission, fly

pytest.importorskip("foxglove", reason="the viewer extra: pip install 'twin[viewer]'")
pytest.importorskip("websockets", reason="the test extra")

from twin.adapters.mcap.live_client import FoxgloveClient, Received

FORECAST = "/twin/forecast"
URL = re.compile(r"serving Foxglove WebSocket on (ws://\S+)")


class Twin:
    """``twin ARGS`` in its own process; ``url`` once it serves."""

    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "twin", *args],
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._url: str | None = None
        self._ready = threading.Event()
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            if (m := URL.search(line)) is not None:
                self._url = m.group(1)
                self._ready.set()
        self._ready.set()

    def url(self, timeout_s: float = 60) -> str:
        assert self._ready.wait(timeout_s), "twin never said where it serves"
        assert self._url is not None, "".join(self.lines)
        return self._url

    def wait(self, timeout_s: float = 60) -> int:
        code = self.proc.wait(timeout_s)
        self._reader.join(5)  # the last lines
        return code

    def kill(self) -> None:
        """Ends the process if it still runs, and closes its pipe."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stderr is not None:
            self.proc.stderr.close()


def collect(client: FoxgloveClient, until_silent_s: float) -> list[Received]:
    """Every subscribed message until none came for ``until_silent_s`` (or the server closed)."""
    got = []
    while (message := client.receive(until_silent_s)) is not None:
        got.append(message)
    return got


def connect_and_leave(url: str, errors: list[BaseException]) -> None:
    """A viewer that subscribes to everything, takes a few messages and disconnects."""
    try:
        with FoxgloveClient(url) as client:
            client.subscribe(FORECAST, "/viewer/pose", "/viewer/forecast/scene", "/twin/estimate")
            for _ in range(5):
                client.receive(5.0)
    except BaseException as exc:  # reported in the test thread
        errors.append(exc)


def mcap_messages(path: Path, topic: str) -> list[tuple[int, bytes]]:
    with path.open("rb") as f:
        return [
            (m.log_time, m.data)
            for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)
        ]


def test_parse_address():
    assert parse_address("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_address(":0") == (DEFAULT_HOST, 0)
    assert parse_address(str(DEFAULT_PORT)) == (DEFAULT_HOST, DEFAULT_PORT)
    assert parse_address("[::1]:8765") == ("::1", 8765)


def test_a_bad_address_is_one_line(tmp_path, capsys):
    argv = ["replay", "x.tlog", "-o", str(tmp_path / "o.mcap"), "--serve", "here:port"]
    code, _, err = run_twin(argv, capsys)
    assert code == 2 and "--serve takes HOST:PORT" in err and "Traceback" not in err


def test_without_the_sdk_serve_is_one_line_naming_the_extra(tmp_path):
    # foxglove-sdk absent: None in sys.modules makes `import foxglove` raise ImportError
    code = (
        "import sys; sys.modules['foxglove'] = None; from twin.cli import main; "
        f"sys.exit(main(['listen', 'udp:0', '-o', {str(tmp_path / 'x.mcap')!r}, '--serve']))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1
    assert len(lines) == 1 and "pip install 'twin[viewer]'" in lines[0], proc.stderr


def test_listen_serves_every_forecast_and_the_mcap_loses_nothing(tmp_path):
    flight = fly(default_mission(seed=0, duration_s=4.0), seed=0)
    port = free_udp_port()
    out, js = tmp_path / "live.mcap", tmp_path / "live.json"
    args = ["--serve", "127.0.0.1:0", "--idle-timeout", "2", "--summary-json", str(js)]
    twin = Twin(["listen", f"udp:{port}", "-o", str(out), *args])
    try:
        url = twin.url()
        viewer = FoxgloveClient(url)
        viewer.subscribe(FORECAST)
        assert viewer.receive(0.5) is None and viewer.server_info is not None
        deadline = time.monotonic() + 20
        while not udp_port_bound(port):
            assert time.monotonic() < deadline, "twin listen never bound its port"
            time.sleep(0.02)
        sent: list[OutputSummary] = []
        sender = threading.Thread(
            target=lambda: sent.append(stream_udp(flight, f"127.0.0.1:{port}", 1.0)), daemon=True
        )
        sender.start()
        errors: list[BaseException] = []
        first_message = viewer.receive(30.0)  # the first forecast...
        assert first_message is not None, (viewer.channels.keys(), viewer._pending, viewer._topics)
        got = [first_message]
        visitor = threading.Thread(target=connect_and_leave, args=(url, errors))
        visitor.start()  # ...then another viewer comes and goes while the flight streams
        got += collect(viewer, until_silent_s=4.0)
        visitor.join(30)
        sender.join(30)
        viewer.close()
        assert twin.wait() == 0, "".join(twin.lines)
    finally:
        twin.kill()
    assert not errors, errors
    assert sent and "Traceback" not in "".join(twin.lines)
    summary = strict_json(js.read_text())
    topics, record = read_output(out)
    assert record == summary
    # nothing lost in the MCAP: every datagram passed through, every forecast written
    assert summary["inputs"]["messages"] == sent[0].total
    assert sum(n for t, n in topics.items() if t.startswith("/mavlink/")) == sent[0].total
    assert topics[FORECAST] == summary["forecasts"] > 20
    # the viewer got the MCAP's forecasts (same log times, same bytes, same fields), every one
    # from its subscription on: the channel is advertised with its first message, so the one
    # or two sent before the subscription arrived are the viewer's only gap
    written = mcap_messages(out, FORECAST)
    assert [(m.log_time_ns, m.payload) for m in got] == written[len(written) - len(got) :]
    assert len(got) >= len(written) - 3
    first = got[0].json()
    assert first == strict_json(written[len(written) - len(got)][1])
    assert {"t0_ns", "control_points", "knots"} <= set(first)


def test_replay_serve_is_paced_and_writes_what_a_plain_replay_writes(tmp_path, capsys):
    log = tmp_path / "f.tlog"
    code, _, err = run_twin(["simulate", "-o", str(log), "--duration", "3"], capsys)
    assert code == 0, err
    plain, served = tmp_path / "plain.mcap", tmp_path / "served.mcap"
    code, _, err = run_twin(["replay", str(log), "-o", str(plain), "--quiet"], capsys)
    assert code == 0, err
    start = time.monotonic()
    twin = Twin(["replay", str(log), "-o", str(served), "--serve", "127.0.0.1:0"])
    try:
        url = twin.url()
        errors: list[BaseException] = []
        with FoxgloveClient(url) as viewer:
            viewer.subscribe(FORECAST)
            first = viewer.receive(10.0)
            connect_and_leave(url, errors)
            rest = collect(viewer, until_silent_s=3.0)
        assert twin.wait() == 0, "".join(twin.lines)
    finally:
        twin.kill()
    assert not errors, errors
    assert time.monotonic() - start > 2.5  # paced: a 3 s flight takes about 3 s
    assert first is not None and first.topic == FORECAST
    written = dict(mcap_messages(served, FORECAST))
    assert written[first.log_time_ns] == first.payload
    assert all(written[m.log_time_ns] == m.payload for m in rest)
    plain_topics, _ = read_output(plain)
    served_topics, served_summary = read_output(served)
    assert served_topics == plain_topics  # a viewer coming and going costs the file nothing
    assert Counter(served_topics)[FORECAST] == served_summary["forecasts"] > 20
