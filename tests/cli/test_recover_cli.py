"""``twin recover``: a real ``twin listen`` killed with SIGKILL while a simulated flight streams
to it over UDP on 127.0.0.1, rebuilt into a readable, indexed file holding all but about the
last second; and its one-line errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _run import run_twin
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from test_listen_cli import free_udp_port, one_line

from twin.adapters.sim_output import stream_udp
from twin.simulator import default_mission, fly


def complete_chunks(path: Path) -> int:
    """Chunk records read whole from the start of a (cut-off) MCAP."""
    n = 0
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                n += isinstance(record, Chunk)
        except EndOfFile:
            pass
    return n


def read_indexed(path: Path) -> tuple[dict[str, int], int]:
    """(messages per topic, their latest log time ns) of an MCAP read through its summary's
    indexes, CRCs validated."""
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics: dict[str, int] = {}
        last = 0
        for _, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            last = max(last, message.log_time)
        assert summary.statistics.message_count == sum(topics.values())
        assert summary.chunk_indexes
    return topics, last


def test_a_killed_listen_loses_at_most_about_a_second(tmp_path, capsys):
    flight = fly(default_mission(seed=0, duration_s=8.0), seed=0)
    port = free_udp_port()
    out = tmp_path / "x.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "twin", "listen", f"udpin:127.0.0.1:{port}", "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    stop = threading.Event()
    sender = threading.Thread(
        target=stream_udp,
        args=(flight, f"127.0.0.1:{port}", 1.0),
        kwargs={"should_stop": stop.is_set},
        daemon=True,
    )
    try:
        first = proc.stderr.readline()
        assert "listening" in first, first
        sender.start()
        time.sleep(4.0)
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        stop.set()
        proc.kill()
        proc.wait()
        proc.stderr.close()
    sender.join(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert out.stat().st_size > 0  # chunks reached the disk as the run went
    with out.open("rb") as f, pytest.raises(McapError):  # no footer: read as garbage
        make_reader(f).get_summary()
    fixed = tmp_path / "fixed.mcap"
    code, stdout, err = run_twin(["recover", str(out), "-o", str(fixed)], capsys)
    assert code == 0, err
    line = one_line(stdout)
    assert line.startswith(f"recovered {out} -> {fixed}: kept ") and "dropped" in line
    assert complete_chunks(out) >= 3  # synced about every second: several chunks in 4 s
    topics, last_ns = read_indexed(fixed)
    assert topics.get("/twin/estimate", 0) > 0 and topics.get("/twin/forecast", 0) > 10
    assert sum(n for t, n in topics.items() if t.startswith("/mavlink/")) > 300
    lost_s = (killed_ns - last_ns) / 1e9
    assert 0 <= lost_s < 1.5, lost_s  # at most about the last second of input is lost


def test_recover_errors_are_one_line(tmp_path, capsys):
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(bytes(range(256)) * 10)
    code, stdout, err = run_twin(["recover", str(noise), "-o", str(tmp_path / "o.mcap")], capsys)
    assert code == 1 and stdout == ""
    assert one_line(err).startswith(f"twin recover: error: {noise} is not an MCAP file")
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(b"\x89MCAP0\r\n\x01\x20\x00\x00\x00")  # cut inside the header
    code, _, err = run_twin(["recover", str(header_only)], capsys)
    assert code == 1 and "nothing to recover" in one_line(err)
    assert not (tmp_path / "header.recovered.mcap").exists()
    code, _, err = run_twin(["recover", str(noise), "-o", str(tmp_path / "o.txt")], capsys)
    assert code == 1 and "must be an MCAP file" in one_line(err)
    assert not os.path.exists(tmp_path / "o.mcap")
