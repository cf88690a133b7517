"""``twin evaluate``: a tiny model on a tiny test set, and one-line errors for bad inputs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _run import run_twin as _run

from twin.datasets.synthetic import generate, save
from twin.operator.model_file import ModelInfo, save_model
from twin.operator.training import TrainConfig, count_parameters, make_operator, split_groups, train


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(model file, test set file) in a temporary folder."""
    root = tmp_path_factory.mktemp("evaluate")
    ds = generate(n=24, rotations=(), workers=1, seed=5)
    test = save(ds, root / "test.npz")
    config = TrainConfig(options={"width": 32, "blocks": 1}, epochs=2, time_budget_s=None)
    tr, va = split_groups(np.arange(len(ds)), 0.2, 0)
    op = make_operator(config, ds.x0[tr], ds.control_points[tr], ds.knots, ds.degree, 251)
    state = train(op, config, ds.x0, ds.control_points, tr, va)
    info = ModelInfo(
        architecture=config.architecture, options=dict(config.options), n_ctrl=ds.basis.n_ctrl,
        degree=ds.degree, knots=ds.knots.tolist(), n_samples=251, preset=ds.metadata["preset"],
        metrics={"parameters": count_parameters(op.net), "epochs": state.epoch,
                 "train_time_s": state.elapsed_s},
        model_id="tiny-cli",
    )  # fmt: skip
    model = save_model(root / "tiny.pt", op, info)
    return model, test


FAST = ["--rotation-ics", "4", "--baseline-ics", "3", "--rk4-batch", "20", "--quiet"]
FAST += ["--workers", "1"]  # the reference solve in process (its pool: tests/evaluation)


def test_evaluate_writes_the_report(
    files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model, test = files
    out_dir = tmp_path / "report"
    code, out, err = _run(["evaluate", str(model), "--test", str(test), "-o", str(out_dir), *FAST],
                          capsys)  # fmt: skip
    assert code == 0, err
    assert "tiny-cli" in out and "scipy RK45" in out and "paper: RNN" in out
    assert "rotation test (4 ICs x 85 angles)" in out and "report.md" in out
    assert "truth of every accuracy row: scipy DOP853 rtol=1e-10 atol=1e-10" in out
    names = {p.name for p in out_dir.iterdir()}
    assert {"report.md", "report.json", "error_vs_radius.png", "rotation.png"} <= names
    assert "families.png" in names
    for png in out_dir.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out_dir / "report.json").read_text())
    row = report["table"][0]
    assert row["method"] == "tiny-cli" and row["n_eval"] == 24 and math.isfinite(row["mse"])
    assert row["truth"] == "DOP853 1e-10" and report["context"]["truth"]["n_ics"] == 24
    assert report["context"]["test_file"] == "test.npz"
    assert "## Rotation test" in (out_dir / "report.md").read_text()


def test_no_rotation(
    files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model, test = files
    argv = ["evaluate", str(model), "--test", str(test), "-o", str(tmp_path), "--no-rotation"]
    code, out, _ = _run([*argv, *FAST, "--truth-ics", "5"], capsys)
    assert code == 0 and "rotation test" not in out
    assert not (tmp_path / "rotation.png").exists()
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["rotation"] is None
    # a subset truth: every accuracy row is over (at most) those 5 ICs
    assert report["context"]["truth"]["n_ics"] == 5 and "first 5 test ICs" in out
    assert {r["n_eval"] for r in report["table"] if r["kind"] != "paper"} == {3, 5}


def _assert_one_line_error(code: int, err: str) -> None:
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], err


def test_garbage_model(
    files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model at all")
    code, _, err = _run(["evaluate", str(bad), "--test", str(files[1]), *FAST], capsys)
    _assert_one_line_error(code, err)
    assert "bad.pt" in err


def test_missing_test_file(
    files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = _run(["evaluate", str(files[0]), "--test", str(tmp_path / "no.npz")], capsys)
    _assert_one_line_error(code, err)


def test_mismatched_control_points(
    files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = save(generate(n=3, rotations=(), workers=1, n_ctrl=30), tmp_path / "l30.npz")
    code, _, err = _run(["evaluate", str(files[0]), "--test", str(other), *FAST], capsys)
    _assert_one_line_error(code, err)
    assert "control points" in err


def test_missing_default_model(
    files: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr("twin.operator.model_file.DEFAULT_MODEL", tmp_path / "absent.pt")
    code, _, err = _run(["evaluate", "--test", str(files[1]), *FAST], capsys)
    _assert_one_line_error(code, err)
    assert "default model" in err


def test_evaluate_logs_scores_a_flight_against_measurements_and_truth(tmp_path, capsys):
    log = tmp_path / "flight.tlog"
    code, _, err = _run(["simulate", "--duration", "15", "-o", str(log), "--quiet"], capsys)
    assert code == 0, err
    out = tmp_path / "report"
    code, stdout, err = _run(["evaluate", "--logs", str(log), "-o", str(out)], capsys)
    assert code == 0, err
    assert "vs measured, setpoint held" in stdout and "vs truth, setpoint held" in stdout
    assert (out / "flight_tlog.measured.png").stat().st_size > 10_000
    assert (out / "flight_tlog.truth.png").stat().st_size > 10_000
    (report,) = json.loads((out / "logs.json").read_text())
    assert report["counts"]["forecasts"] > 100
    held = report["scores"]["truth"]["tables"]["held/all"]
    assert held[-1]["n"] > 0 and held[-1]["rmse_m"]["twin"] < held[-1]["rmse_m"]["hold"]


def test_evaluate_needs_a_test_set_or_logs(tmp_path, capsys):
    code, _, err = _run(["evaluate", "-o", str(tmp_path / "r")], capsys)
    assert code == 1 and "--test" in err and "--logs" in err and len(err.strip().splitlines()) == 1
