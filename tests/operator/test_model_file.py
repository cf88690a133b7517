"""Model files in the numpy-readable format (``twin-model/2``): the same forecasts as the torch
weights, old torch files still read (with a hint), ``twin model convert``, the torch fallback."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import twin.operator.fast_operator as fo
from twin.errors import DataError, TwinWarning
from twin.operator.architectures import ARCHITECTURES
from twin.operator.fast_operator import FastOperator, NoFastPathError, torch_agreement
from twin.operator.model_file import (
    DEFAULT_MODEL,
    FORMAT,
    LEGACY_FORMAT,
    LegacyModelWarning,
    ModelInfo,
    convert_model,
    load_model,
    read_model,
    save_checkpoint,
    save_model,
)
from twin.operator.training import TrainConfig, make_operator, split_groups, train
from twin.state import PAPER_BOX
from twin.stream.forecaster import ForecasterConfig, load_forecaster

SHIPPED = sorted((Path(DEFAULT_MODEL).parent).glob("*.twin"))
TINY = {
    "resmlp": {"width": 32, "blocks": 1},
    "fcnn": {"width": 32, "depth": 3},
    "gru": {"hidden": 16, "head": 16},
}
TOL = 1e-5  # float32 numpy vs float32 torch: rounding only


def states(n: int = 40, seed: int = 3) -> np.ndarray:
    """Initial states (n, 12) from the paper's box."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, 12)) * PAPER_BOX


def torch_trajectories(op, x0: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return op.trajectory(torch.as_tensor(x0, dtype=torch.float32)).double().numpy()


@pytest.fixture(scope="module", params=sorted(TINY))
def saved(request, tmp_path_factory):
    """(operator, info, path) of a tiny operator of each architecture, trained 2 epochs."""
    from twin.datasets.synthetic import generate

    arch = request.param
    data = generate(n=20, rotations=(), workers=1)
    config = TrainConfig(
        architecture=arch, options=TINY[arch], epochs=2, time_budget_s=None, batch_size=8, threads=1
    )
    op = make_operator(config, data.x0, data.control_points, data.knots, data.degree, 251)
    tr, va = split_groups(np.arange(len(data)), 0.2, 0)
    train(op, config, data.x0, data.control_points, tr, va)
    info = ModelInfo(arch, TINY[arch], 50, 3, list(data.knots), 251, "rigid-body", model_id="t")
    path = save_model(tmp_path_factory.mktemp(arch) / f"{arch}.twin", op.eval(), info)
    return op, info, path


def test_shipped_models_are_in_the_numpy_format():
    assert {p.name for p in SHIPPED} == {"default.twin", "paper-fcnn.twin", "paper-gru.twin"}
    for path in SHIPPED:
        model = read_model(path)
        assert not model.legacy and model.meta["format"] == FORMAT


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_models_forecast_in_numpy_as_in_torch(path):
    """Every shipped architecture (ResMLP, FCNN, GRU) runs in the numpy fast path, read without
    torch, with the forecasts of the torch model of the same file."""
    x0 = states()
    op, _ = load_model(path)
    fast = FastOperator.from_model(read_model(path))
    assert fast.architecture in ARCHITECTURES and not fast.has_source
    assert np.abs(fast.trajectory(x0) - torch_trajectories(op, x0)).max() <= TOL
    np.testing.assert_array_equal(  # the same weights: the same numpy arithmetic, bit for bit
        fast.trajectory(x0), FastOperator.from_operator(op).trajectory(x0)
    )
    assert torch_agreement(read_model(path)) <= TOL


def test_round_trip_keeps_the_weights_exactly(saved):
    op, info, path = saved
    model = read_model(path)
    assert model.info.architecture == info.architecture and model.info.model_id == "t"
    for name, value in op.state_dict().items():
        assert model.weights[name].dtype == np.float32
        np.testing.assert_array_equal(model.weights[name], value.numpy())
    x0 = states(7)
    for dtype in (np.float32, np.float64):
        np.testing.assert_array_equal(
            FastOperator.from_model(model, dtype).trajectory(x0),
            FastOperator.from_operator(op, dtype).trajectory(x0),
        )
    loaded, _ = load_model(path)
    with torch.no_grad():
        xt = torch.as_tensor(x0, dtype=torch.float32)
        assert torch.equal(loaded(xt), op(xt))


def test_numpy_alone_reads_the_file_and_the_forecaster_needs_no_torch(saved):
    _, _, path = saved
    with np.load(path) as npz:  # an .npz with a meta.json beside the arrays
        assert npz["in_std"].shape == (12,)
    with zipfile.ZipFile(path) as zf:
        meta = json.loads(zf.read("meta.json"))
    assert meta["format"] == FORMAT and set(meta["arrays"]) >= {"in_mean", "design"}
    code = (
        "import sys, numpy as np\n"
        "from twin.stream.forecaster import load_forecaster\n"
        f"f = load_forecaster({str(path)!r})\n"
        "assert f.operator.control_points(np.zeros(12)).shape == (50, 12)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr


def test_an_old_torch_file_still_loads_with_a_one_line_hint(saved, tmp_path):
    op, info, path = saved
    old = save_checkpoint(tmp_path / "old.pt", op, info, {})  # the twin-model/1 payload
    with pytest.warns(LegacyModelWarning, match=r"twin model convert .*old\.pt -o .*old\.twin"):
        f = load_forecaster(old, ForecasterConfig())
    with pytest.warns(LegacyModelWarning) as record:
        load_model(old)
    assert all("\n" not in str(w.message) for w in record)
    x0 = states(5)[0]
    new = FastOperator.from_model(read_model(path))
    np.testing.assert_array_equal(f.operator.control_points(x0), new.control_points(x0))


def test_convert_rewrites_an_old_file_exactly(saved, tmp_path):
    op, info, _ = saved
    old = save_checkpoint(tmp_path / "old.pt", op, info, {})
    written = convert_model(old, tmp_path / "new.twin")
    assert written.meta["converted_from"] == {"file": "old.pt", "format": LEGACY_FORMAT}
    assert not read_model(tmp_path / "new.twin").legacy
    for name, value in op.state_dict().items():
        np.testing.assert_array_equal(written.weights[name], value.numpy())
    with pytest.raises(DataError, match="is the input model"):
        convert_model(old, old)


def test_an_architecture_without_a_numpy_forward_falls_back_to_torch(saved, monkeypatch):
    op, info, path = saved
    monkeypatch.delitem(fo.FORWARDS, info.architecture)
    with pytest.raises(NoFastPathError):
        FastOperator.from_model(read_model(path))
    with pytest.warns(TwinWarning, match="through torch"):
        f = load_forecaster(path, ForecasterConfig())
    assert isinstance(f.operator, fo.TorchPointOperator)
    x0 = states(3)
    with torch.no_grad():
        ref = op(torch.as_tensor(x0, dtype=torch.float32)).double().numpy()
    assert np.abs(f.operator.control_points(x0) - ref).max() <= TOL


def test_a_gru_of_two_layers_has_no_fast_path():
    model = read_model(DEFAULT_MODEL.with_name("paper-gru.twin"))
    weights = {**model.weights, "net.gru.weight_ih_l1": model.weights["net.gru.weight_hh_l0"]}
    with pytest.raises(NoFastPathError, match="one unidirectional layer"):
        FastOperator.from_weights(weights, "gru", FastOperator.from_model(model).basis)
