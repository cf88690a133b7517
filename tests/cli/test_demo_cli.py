"""``twin demo`` end to end, and the top-level command line."""

import subprocess
import sys

import numpy as np

from twin.cli import COMMANDS, main
from twin.datasets.synthetic import load


def test_demo_writes_every_output(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    for name in ("flight.mcap", "flight.tlog", "flight.truth.npz", "train.npz", "test.npz"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "evaluation" / "report.md").read_text().count("twin-resmlp") >= 1
    for name in ("flight.png", "spline_fit.png", "evaluation/error_vs_radius.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "demo done" in text and "$ twin simulate" in text
    train, test = load(out / "train.npz"), load(out / "test.npz")
    assert len(train) == 250 * 8 and len(test) == 100
    # the test set's ICs are fresh: none equals a training IC
    assert not np.any(np.all(np.isclose(test.x0[:, None], train.x0[None]), axis=-1))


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
