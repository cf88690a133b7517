"""Shared helpers of the command-line tests."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from twin.cli import main


def run_twin(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``twin ARGV`` (argparse errors raise SystemExit)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def assert_model_replays(
    log: Path, model: Path, model_id: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``twin replay LOG --model MODEL`` runs, and its summary names ``model_id`` and holds
    forecasts."""
    js = tmp_path / "s.json"
    code, _, err = run_twin(
        ["replay", str(log), "-o", str(tmp_path / "r.mcap"), "--model", str(model),
         "--summary-json", str(js), "--quiet"],
        capsys,
    )  # fmt: skip
    assert code == 0, err
    summary = json.loads(js.read_text())
    assert summary["model_id"] == model_id and summary["forecasts"] > 100
