"""``twin simulate`` end to end, with the real simulator, files in tmp_path and UDP on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from twin.adapters.mavlink._pymavlink import mavutil
from twin.cli import main
from twin.simulator import default_mission, fly


def read_tlog(path: Path):
    conn = mavutil.mavlink_connection(str(path))
    try:
        msgs = list(iter(lambda: conn.recv_match(blocking=False), None))
        return msgs, conn.mav.total_receive_errors
    finally:
        conn.close()


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def flight5():
    """The flight `twin simulate --duration 5` flies (same seed, same defaults)."""
    return fly(default_mission(seed=0, duration_s=5.0), seed=0)


def test_mcap_output(tmp_path, capsys, flight5):
    out = tmp_path / "f.mcap"
    assert main(["simulate", "--duration", "5", "-o", str(out)]) == 0
    with out.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = Counter(c.topic for _, c, _ in reader.iter_messages())
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert topics["/truth/state"] == len(flight5.truth_t_ns)
    mav = {t.rsplit("/", 1)[1]: n for t, n in topics.items() if t.startswith("/mavlink/1/1/")}
    assert sum(mav.values()) == flight5.counts()["delivered"]
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU", "GLOBAL_POSITION_INT"} <= set(mav)
    assert summary.statistics.message_count == sum(topics.values())
    assert json.loads(metadata["twin.simulate"]["seed"]) == 0
    assert json.loads(metadata["twin.simulate.summary"]["complete"]) is True
    printed = capsys.readouterr().out
    assert "dropped" in printed and "/truth/state" in printed and str(out) in printed


def test_tlog_output_and_truth_file(tmp_path, capsys, flight5):
    out = tmp_path / "f.tlog"
    assert main(["simulate", "--duration", "5", "--quiet", "-o", str(out)]) == 0
    assert capsys.readouterr().out == ""
    msgs, errors = read_tlog(out)
    assert errors == 0 and not any(m.get_type() == "BAD_DATA" for m in msgs)
    assert len(msgs) == flight5.counts()["delivered"]
    with np.load(tmp_path / "f.truth.npz") as z:
        np.testing.assert_array_equal(z["t_ns"], flight5.truth_t_ns)
        np.testing.assert_array_equal(z["x"], flight5.truth_x)


def test_preset_seed_and_rate_scale(tmp_path):
    base, fast = tmp_path / "a.tlog", tmp_path / "b.tlog"
    args = ["simulate", "--duration", "2", "--quiet", "--preset", "paper-plain", "--seed", "3"]
    assert main([*args, "-o", str(base)]) == 0
    assert main([*args, "--rate-scale", "2", "-o", str(fast)]) == 0
    n_base = Counter(m.get_type() for m in read_tlog(base)[0])
    n_fast = Counter(m.get_type() for m in read_tlog(fast)[0])
    assert n_fast["ATTITUDE"] > 1.8 * n_base["ATTITUDE"]


@pytest.mark.parametrize(
    ("argv", "exit_code", "says"),
    [
        (["-o", "{tmp}/f.csv"], 1, "give a file ending in .mcap or .tlog"),
        (["-o", "{tmp}/missing/f.mcap"], 2, "does not exist"),
        (["--duration", "-1", "-o", "{tmp}/f.mcap"], 2, "must be a positive number"),
        (["--speed", "2", "-o", "{tmp}/f.mcap"], 1, "use it with --udp"),
        (["--udp", "localhost"], 1, "give HOST:PORT"),
        (["--preset", "nope", "-o", "{tmp}/f.mcap"], 2, "invalid choice"),
        (["--vehicle", "nope", "-o", "{tmp}/f.mcap"], 2, "'px4-x500', 'arducopter-heavy'"),
        (["--mission", "nope", "-o", "{tmp}/f.mcap"], 2, "'held', 'moving', 'circle'"),
        (["--telemetry", "nope", "-o", "{tmp}/f.mcap"], 2, "'rich', 'radio'"),
        (
            ["--vehicle", "px4-x500", "--preset", "paper-plain", "-o", "{tmp}/f.mcap"],
            1,
            "applies to the reference vehicle only",
        ),
    ],
)
def test_bad_arguments_give_one_line(tmp_path, capsys, argv, exit_code, says):
    argv = ["simulate", *(a.format(tmp=tmp_path) for a in argv)]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse usage errors
        code = exc.code
    assert code == exit_code
    captured = capsys.readouterr()
    assert says in one_line(captured.err)
    assert list(tmp_path.iterdir()) == []  # nothing simulated, nothing written


def test_udp_output_is_received(capsys, flight5):
    rx = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    rx.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    port = rx.port.getsockname()[1]
    try:
        argv = ["simulate", "--duration", "5", "--udp", f"127.0.0.1:{port}", "--speed", "0"]
        assert main(argv) == 0
        msgs = list(iter(lambda: rx.recv_match(blocking=True, timeout=0.5), None))
    finally:
        rx.close()
    assert len(msgs) == flight5.counts()["delivered"]
    assert f"sent 127.0.0.1:{port}" in capsys.readouterr().out


def test_ctrl_c_while_streaming_exits_130_with_one_line(tmp_path):
    rx = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    port = rx.port.getsockname()[1]
    cmd = [sys.executable, "-m", "twin", "simulate", "--duration", "20", "--quiet"]
    proc = subprocess.Popen(
        [*cmd, "--udp", f"127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "error"},
    )
    try:
        first = rx.recv_match(blocking=True, timeout=60)  # streaming has begun
        assert first is not None
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        rx.close()
    assert proc.returncode == 130
    assert "interrupted" in one_line(err)
    assert out == ""


def test_default_choices_write_the_same_bytes_as_no_choices(tmp_path):
    plain, named = tmp_path / "a.tlog", tmp_path / "b.tlog"
    assert main(["simulate", "--duration", "3", "--quiet", "-o", str(plain)]) == 0
    argv = ["--vehicle", "reference", "--mission", "default", "--telemetry", "rich"]
    assert main(["simulate", "--duration", "3", "--quiet", *argv, "-o", str(named)]) == 0
    assert plain.read_bytes() == named.read_bytes()
    assert (tmp_path / "a.truth.npz").read_bytes() == (tmp_path / "b.truth.npz").read_bytes()


def test_foreign_vehicle_mission_and_radio_profile(tmp_path, capsys):
    out = tmp_path / "f.mcap"
    argv = ["--vehicle", "arducopter-heavy", "--mission", "moving", "--telemetry", "radio"]
    assert main(["simulate", "--duration", "6", *argv, "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "arducopter-heavy, moving, radio" in printed and "HIGHRES_IMU" not in printed
    with out.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = Counter(c.topic for _, c, _ in reader.iter_messages())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert topics["/truth/state"] == 601
    assert topics["/mavlink/1/1/POSITION_TARGET_LOCAL_NED"] > 0
    assert "/mavlink/1/1/HIGHRES_IMU" not in topics
    assert "arducopter-heavy" in metadata["twin.simulate"]["vehicle_name"]


def test_help_lists_the_choices(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for word in ("px4-x500", "arducopter-heavy", "radio", "circle", "disturbance"):
        assert word in text
