"""``twin demo`` end to end, and the top-level command line."""

import json
import subprocess
import sys
from collections import Counter

from mcap.reader import make_reader

from twin.cli import COMMANDS, main


def test_demo_simulates_then_replays(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--duration", "10", "-o", str(out)]) == 0
    captured = capsys.readouterr()
    printed = captured.out + captured.err
    assert sorted(p.name for p in out.iterdir()) == [
        "demo.mcap",
        "demo.png",
        "flight.mcap",
        "summary.json",
    ]
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (out / "demo.mcap").open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = Counter(channel.topic for _, channel, _ in reader.iter_messages())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(metadata["twin"]["summary"]) == summary
    assert summary["status"] == "complete" and 9.5 < summary["autopilot_span_s"] < 10.5
    assert topics["/twin/forecast"] == summary["forecasts"] > 50
    assert topics["/twin/forecast/error"] > 0 and topics["/truth/state"] > 0
    with (out / "flight.mcap").open("rb") as f:
        assert make_reader(f, validate_crcs=True).get_summary().statistics.message_count > 0
    # each step as the command a user would type, then the summary table and the end line
    assert "$ twin simulate" in printed and "$ twin replay" in printed
    assert "forecast RMSE, no setpoint change" in printed and "truth    twin   position" in printed
    assert "demo done" in captured.out and f"wrote {out / 'demo.png'}" in captured.out
    assert "Traceback" not in printed


def test_python_dash_m_twin_lists_the_commands():
    res = subprocess.run(
        [sys.executable, "-m", "twin", "--help"], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0
    for name in COMMANDS:
        assert name in res.stdout


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "usage: twin" in capsys.readouterr().out


def test_unknown_command_is_one_line(capsys):
    import pytest

    with pytest.raises(SystemExit) as exc:
        main(["bogus"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "invalid choice" in err[0]
