"""``twin train``: a tiny run end to end, checkpoints and resume, bad input."""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pytest
from _run import run_twin as _run

from twin.datasets.synthetic import generate, save
from twin.operator.model_file import load_model, read_model

TINY = ["--arch", "resmlp", "--width", "16", "--blocks", "1", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "train.npz"
    save(generate(12, rotations=(1.0,), workers=1), path)
    return path


def test_train_writes_a_model_and_resumes_from_its_checkpoint(dataset, tmp_path, capsys):
    model = tmp_path / "m.pt"
    code, out, _ = _run(["train", str(dataset), "-o", str(model), "--epochs", "2", *TINY], capsys)
    assert code == 0 and "validation MSE" in out
    _, info = load_model(model)
    assert info.metrics["epochs"] == 2 and info.architecture == "resmlp"
    assert info.recipe["dataset"]["counts"]["total"] == 24
    assert "twin train" in info.recipe["command"]
    assert Path(str(model) + ".ckpt").is_file()
    argv = ["train", str(dataset), "-o", str(model), "--epochs", "4", "--resume", *TINY]
    code, _, _ = _run(argv, capsys)
    assert code == 0
    assert load_model(model)[1].metrics["epochs"] == 4


@pytest.mark.parametrize(
    "extra",
    [
        ["--resume"],  # no checkpoint yet
        ["--arch", "fcnn", "--blocks", "2"],
        ["--arch", "bogus"],
        ["--epochs", "0"],
        ["--time-budget", "-3"],
    ],
)
def test_bad_arguments_are_one_line(extra, dataset, tmp_path, capsys):
    model = tmp_path / "bad.pt"
    code, _, err = _run(["train", str(dataset), "-o", str(model), "--quiet", *extra], capsys)
    assert code != 0
    assert len(err.strip().splitlines()) == 1 and "error" in err
    assert not model.exists()


def test_a_missing_or_broken_dataset_is_one_line(tmp_path, capsys):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a dataset")
    for path in (tmp_path / "missing.npz", broken):
        code, _, err = _run(["train", str(path), "-o", str(tmp_path / "m.pt"), "--quiet"], capsys)
        assert code == 1 and len(err.strip().splitlines()) == 1


def test_the_recorded_command_reproduces_the_weights_bit_for_bit(dataset, tmp_path, capsys):
    first = tmp_path / "first.twin"
    argv = ["train", str(dataset), "-o", str(first), "--epochs", "2", "--model-id", "tiny-v1"]
    code, _, _ = _run([*argv, *TINY], capsys)
    assert code == 0
    meta = read_model(first).meta
    assert meta["model_id"] == "tiny-v1" and meta["metrics"]["stopped_by"] == "epochs"
    command = shlex.split(meta["recipe"]["command"])
    assert command[:2] == ["twin", "train"]
    for flag in ("--threads", "--val-fraction", "--blocks", "--model-id", "--epochs"):
        assert flag in command
    second = tmp_path / "second.twin"
    command[command.index("-o") + 1] = str(second)
    code, _, _ = _run([*command[1:], "--quiet"], capsys)
    assert code == 0
    a, b = np.load(first), np.load(second)
    names = [n for n in a.files if n != "meta.json"]
    assert names and all(np.array_equal(a[n], b[n]) for n in names)
    assert (
        read_model(second).meta["recipe"]["command"].replace(str(second), str(first))
        == (meta["recipe"]["command"])
    )


def test_a_second_stage_starts_from_the_init_model_and_records_it(dataset, tmp_path, capsys):
    first = tmp_path / "first.twin"
    argv = ["train", str(dataset), "-o", str(first), "--epochs", "2", "--model-id", "stage-1"]
    assert _run([*argv, *TINY], capsys)[0] == 0
    # a learning rate of ~0: the second stage's weights are the first stage's, normalisation too
    second = tmp_path / "second.twin"
    argv = ["train", str(dataset), "-o", str(second), "--init", str(first), "--epochs", "1"]
    argv += ["--lr", "1e-30", "--lr-final", "0", "--threads", "1", "--quiet"]
    code, out, _ = _run(argv, capsys)
    assert code == 0 and "resmlp" in out
    a, b = read_model(first), read_model(second)
    assert b.info.architecture == a.info.architecture and b.info.options == a.info.options
    assert set(a.weights) == set(b.weights)
    assert all(np.allclose(a.weights[n], b.weights[n], rtol=0, atol=1e-9) for n in a.weights)
    init = b.info.recipe["init"]
    assert init["model_id"] == "stage-1" and init["file"] == "first.twin"
    assert "--model-id stage-1" in init["recipe"]["command"]
    assert f"--init {first}" in b.info.recipe["command"]
    # and a real second stage moves the weights
    third = tmp_path / "third.twin"
    argv = ["train", str(dataset), "-o", str(third), "--init", str(first), "--epochs", "1"]
    assert _run([*argv, "--threads", "1", "--quiet"], capsys)[0] == 0
    c = read_model(third)
    assert any(not np.allclose(a.weights[n], c.weights[n]) for n in a.weights)


def test_a_second_stage_refuses_another_shape_or_basis(dataset, tmp_path, capsys):
    first = tmp_path / "first.twin"
    argv = ["train", str(dataset), "-o", str(first), "--epochs", "1"]
    assert _run([*argv, *TINY], capsys)[0] == 0
    out = tmp_path / "second.twin"
    base = ["train", str(dataset), "-o", str(out), "--init", str(first), "--epochs", "1"]
    base.append("--quiet")
    for extra in (["--width", "32"], ["--arch", "fcnn"]):
        code, _, err = _run([*base, *extra], capsys)
        assert code != 0 and "--init" in err and len(err.strip().splitlines()) == 1
    other = tmp_path / "other.npz"  # 20 control points instead of 50: another spline
    save(generate(4, rotations=(), workers=1, n_ctrl=20), other)
    code, _, err = _run(["train", str(other), *base[2:], "--max-label-mse", "0"], capsys)
    assert code == 1 and "basis" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_several_datasets_are_joined_and_recorded(dataset, tmp_path, capsys):
    extra = tmp_path / "box.npz"
    save(generate(5, rotations=(), seed=3, workers=1), extra)
    model = tmp_path / "joined.twin"
    argv = ["train", str(dataset), str(extra), "-o", str(model), "--epochs", "1", *TINY]
    assert _run(argv, capsys)[0] == 0
    recipe = read_model(model).info.recipe
    assert recipe["dataset"]["counts"] == {"base": 12 + 5, "total": 24 + 5}
    assert [f["file"] for f in recipe["dataset"]["files"]] == ["train.npz", "box.npz"]
    assert recipe["command"].startswith(f"twin train {dataset} {extra} -o")
    other = tmp_path / "other.npz"  # another spline: not joinable
    save(generate(3, rotations=(), workers=1, n_ctrl=20), other)
    argv = ["train", str(dataset), str(other), "-o", str(tmp_path / "x.twin"), *TINY]
    code, _, err = _run(argv, capsys)
    assert code == 1 and "cannot be joined" in err and len(err.strip().splitlines()) == 1
