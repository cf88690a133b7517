"""``twin dataset generate`` and ``twin dataset info``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from _run import run_twin as _run

from twin.datasets.synthetic import load


def test_generate_writes_a_loadable_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "x.npz"
    code, out, _ = _run(["dataset", "generate", "--n", "20", "-o", str(path)], capsys)
    assert code == 0
    ds = load(path)
    assert len(ds) == 160 and ds.metadata["counts"] == {"base": 20, "rotations": 7, "total": 160}
    assert "160 trajectories" in out and "fit MSE" in out and "MB" in out


def test_test_set_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "test.npz"
    argv = ["dataset", "generate", "--n", "5", "--rotations", "none", "--seed", "1"]
    argv += ["--preset", "paper-plain", "--workers", "1", "--quiet", "-o", str(path)]
    code, out, err = _run(argv, capsys)
    assert code == 0 and out == "" and err == ""
    meta = load(path).metadata
    assert meta["counts"]["total"] == 5 and meta["seed"] == 1 and meta["preset"] == "paper-plain"

    code, out, _ = _run(["dataset", "info", str(path)], capsys)
    assert code == 0 and "preset: paper-plain" in out and "counts.total: 5" in out
    code, out, _ = _run(["dataset", "info", "--json", "--check", str(path)], capsys)
    assert code == 0 and json.loads(out) == meta


def test_rotation_list(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.npz"
    argv = ["dataset", "generate", "--n", "3", "--rotations=-pi/2,pi/4", "--quiet", "-o", str(path)]
    assert _run(argv, capsys)[0] == 0
    assert load(path).metadata["counts"]["total"] == 9


def _assert_one_line_error(code: int, err: str) -> None:
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], err


@pytest.mark.parametrize(
    "args",
    [
        ["--n", "-5"],
        ["--n", "0"],
        ["--n", "many"],
        ["--preset", "bogus"],
        ["--rotations", "pi/x"],
        ["--workers", "0"],
        ["--seed", "-1"],
        ["--n-ctrl", "3"],
        ["--horizon", "-1"],
    ],
)
def test_bad_options(args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "x.npz"
    code, _, err = _run(["dataset", "generate", *args, "-o", str(path)], capsys)
    _assert_one_line_error(code, err)
    assert not path.exists()


def test_bad_output_paths(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for target in (tmp_path / "missing" / "x.npz", tmp_path):
        code, _, err = _run(["dataset", "generate", "--n", "2", "-o", str(target)], capsys)
        _assert_one_line_error(code, err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root may write anywhere")
def test_unwritable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        code, _, err = _run(
            ["dataset", "generate", "--n", "2", "-o", str(folder / "x.npz")], capsys
        )
    finally:
        folder.chmod(0o700)
    _assert_one_line_error(code, err)


def test_info_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all" * 10)
    for target in (junk, tmp_path / "absent.npz"):
        code, _, err = _run(["dataset", "info", str(target)], capsys)
        assert code == 1
        _assert_one_line_error(code, err)


def test_missing_action(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(["dataset"], capsys)
    _assert_one_line_error(code, err)


def test_help_describes_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["dataset", "generate", "--help"], capsys)
    assert code == 0
    for option in ("--n", "--rotations", "--seed", "--preset", "--workers", "--quiet", "--output"):
        assert option in out
    assert "rigid-body" in out and "paper" in out


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux sysfs")
def test_output_on_a_filesystem_that_refuses_writes(capsys: pytest.CaptureFixture[str]) -> None:
    """sysfs refuses new files even to root, so this runs where the chmod test cannot."""
    argv = ["dataset", "generate", "--n", "2", "--quiet", "-o", "/sys/twin-test.npz"]
    code, _, err = _run(argv, capsys)
    _assert_one_line_error(code, err)
