"""``twin predict`` end to end: a tiny model saved in tmp_path, initial states in, forecasts out."""

import numpy as np
import pytest
import torch

from twin.cli import main
from twin.datasets.synthetic import generate
from twin.operator.model_file import ModelInfo, save_model
from twin.operator.training import TrainConfig, make_operator
from twin.state import STATE_NAMES


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """(path, operator) of a tiny randomly initialised resmlp saved with save_model."""
    ds = generate(n=30, rotations=(), workers=1)
    config = TrainConfig(options={"width": 32, "blocks": 1}, epochs=1, time_budget_s=None)
    op = make_operator(config, ds.x0, ds.control_points, ds.knots, ds.degree, ds.times_s.size)
    info = ModelInfo(
        architecture="resmlp",
        options={"width": 32, "blocks": 1},
        n_ctrl=ds.basis.n_ctrl,
        degree=ds.degree,
        knots=[float(k) for k in ds.knots],
        n_samples=ds.times_s.size,
        preset="rigid-body",
        model_id="resmlp-tiny",
    )
    path = save_model(tmp_path_factory.mktemp("model") / "tiny.pt", op, info)
    return path, op.eval(), ds


def torch_forecast(op, x0):
    with torch.no_grad():
        xt = torch.as_tensor(np.atleast_2d(x0), dtype=torch.float32)
        return op(xt).double().numpy(), op.trajectory(xt).double().numpy()


def test_predict_writes_every_output(tmp_path, capsys, model):
    path, op, ds = model
    ics = tmp_path / "ics.npy"
    np.save(ics, ds.x0[:7])
    out = tmp_path / "forecast.npz"
    assert main(["predict", "--ic", str(ics), "-o", str(out), "--model", str(path)]) == 0
    assert "wrote" in one_line(capsys.readouterr().out)
    ctrl_ref, traj_ref = torch_forecast(op, ds.x0[:7])
    with np.load(out, allow_pickle=False) as z:
        assert z["trajectories"].shape == (7, 251, 12)
        assert z["control_points"].shape == (7, 50, 12)
        assert np.abs(z["trajectories"] - traj_ref).max() <= 1e-5
        assert np.abs(z["control_points"] - ctrl_ref).max() <= 1e-5
        np.testing.assert_array_equal(z["trajectories"][:, 0], ds.x0[:7])
        np.testing.assert_array_equal(z["knots"], ds.knots)
        np.testing.assert_allclose(z["times_s"], ds.times_s, atol=1e-12)
        assert int(z["degree"]) == 3
        assert str(z["model_id"]) == "resmlp-tiny"
        assert tuple(z["state_names"]) == STATE_NAMES
    assert not list(tmp_path.glob("*.part"))


def test_a_single_state_vector_and_an_output_without_suffix(tmp_path, model):
    path, op, ds = model
    ics = tmp_path / "one.npy"
    np.save(ics, ds.x0[3].astype(np.float32))
    out = tmp_path / "forecast"  # written as given: no .npz appended
    assert main(["predict", "--ic", str(ics), "-o", str(out), "--model", str(path)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert z["trajectories"].shape == (1, 251, 12)
        x = ds.x0[3].astype(np.float32).astype(np.float64)
        assert np.abs(z["trajectories"][0] - torch_forecast(op, x)[1][0]).max() <= 1e-5


def test_help_says_npy_only(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["predict", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert ".npy" in text and "CSV is not read" in text


def _bad(tmp_path, name, write):
    p = tmp_path / name
    write(p)
    return p


BAD_ICS = {
    "missing": (lambda p: None, "does not exist"),
    "text": (lambda p: p.write_text("0,0,0,0,0,0,0,0,0,0,0,0\n"), "not a .npy file"),
    "npz": (lambda p: np.savez(p.with_suffix(".npz"), x=np.zeros((2, 12))), "not a .npy file"),
    "shape": (lambda p: np.save(p, np.zeros((5, 11))), "shape (5, 11)"),
    "rank3": (lambda p: np.save(p, np.zeros((2, 3, 12))), "expected N x 12"),
    "empty": (lambda p: np.save(p, np.zeros((0, 12))), "N >= 1"),
    "nan": (lambda p: np.save(p, np.where(np.eye(3, 12) > 0, np.nan, 0.0)), "NaN or infinite"),
    "inf": (lambda p: np.save(p, np.full(12, np.inf)), "NaN or infinite"),
    "strings": (lambda p: np.save(p, np.array(["a"] * 12)), "real numbers"),
    "pickled": (lambda p: np.save(p, np.array([{}], dtype=object)), "not a readable .npy"),
}


@pytest.mark.parametrize("case", sorted(BAD_ICS))
def test_bad_initial_states_give_one_line(tmp_path, capsys, model, case):
    write, message = BAD_ICS[case]
    ics = tmp_path / "ics.npy"
    if case == "npz":  # an .npz archive renamed to .npy
        write(ics)
        ics.with_suffix(".npz").rename(ics)
    else:
        write(ics)
    out = tmp_path / "out.npz"
    rc = main(["predict", "--ic", str(ics), "-o", str(out), "--model", str(model[0])])
    assert rc != 0
    line = one_line(capsys.readouterr().err)
    assert message in line and line.startswith("twin predict: error:")
    assert not out.exists()


def test_a_model_file_that_is_not_a_model(tmp_path, capsys, model):
    ics = tmp_path / "ics.npy"
    np.save(ics, model[2].x0[:2])
    fake = tmp_path / "fake.pt"
    fake.write_bytes(b"not a model at all" * 10)
    npy_model = tmp_path / "weights.pt"
    np.save(npy_model, np.zeros(3))
    npy_model.with_suffix(".pt.npy").rename(npy_model)
    for bad in (fake, npy_model, tmp_path / "absent.pt"):
        rc = main(["predict", "--ic", str(ics), "-o", str(tmp_path / "o.npz"), "--model", str(bad)])
        assert rc != 0
        line = one_line(capsys.readouterr().err)
        assert str(bad) in line
    assert not (tmp_path / "o.npz").exists()


def test_an_output_in_a_missing_folder_is_a_usage_error(tmp_path, capsys, model):
    ics = tmp_path / "ics.npy"
    np.save(ics, model[2].x0[:2])
    with pytest.raises(SystemExit) as exc:
        main(["predict", "--ic", str(ics), "-o", str(tmp_path / "no" / "o.npz")])
    assert exc.value.code == 2
    assert "does not exist" in one_line(capsys.readouterr().err)
