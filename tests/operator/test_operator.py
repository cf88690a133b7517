"""The B-spline operator, its architectures, training and model files."""

import json
import zipfile

import numpy as np
import pytest
import torch

from twin.errors import ConfigError, DataError
from twin.operator.architectures import ARCHITECTURES, build, count_parameters
from twin.operator.bspline import SplineFitter
from twin.operator.model_file import (
    LEGACY_FORMAT,
    ModelInfo,
    load_model,
    read_checkpoint,
    read_model,
    save_checkpoint,
    save_model,
    write_model,
)
from twin.operator.training import (
    TrainConfig,
    TrainState,
    evaluate_mse,
    make_operator,
    split_groups,
    train,
)
from twin.state import PAPER_BOX
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import rk4

T = np.linspace(0.0, 2.5, 251)


@pytest.fixture(scope="module")
def data():
    """60 ICs from the box, their trajectories and pinned least-squares control points."""
    x0 = np.random.default_rng(0).uniform(-1, 1, (60, 12)) * PAPER_BOX
    y = rk4(ClosedLoop.reference().rhs_cf, x0, T)
    fitter = SplineFitter.paper()
    return x0, fitter.fit(y, initial=x0), fitter


def _tiny(arch="resmlp", **kw):
    options = {
        "resmlp": {"width": 32, "blocks": 1},
        "fcnn": {"width": 16, "depth": 3},
        "gru": {"hidden": 16, "head": 16},
    }[arch]
    kw = {"epochs": 3, "batch_size": 16, **kw}
    # one thread: tiny nets gain nothing from more, and a busy machine starves thread barriers
    return TrainConfig(
        architecture=arch, options=options, time_budget_s=None, lr=3e-3, threads=1, **kw
    )


def test_paper_parameter_counts():
    assert count_parameters(build("fcnn", 49, 50)) == 219_360
    assert count_parameters(build("gru", 49, 50)) == 78_732


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_first_control_point_is_pinned_and_shapes(arch, data):
    x0, ctrl, fitter = data
    op = make_operator(_tiny(arch), x0, ctrl, fitter.basis.knots, 3, 251)
    xt = torch.as_tensor(x0[:5], dtype=torch.float32)
    with torch.no_grad():
        c = op(xt)
        traj = op.trajectory(xt)
    assert c.shape == (5, 50, 12) and traj.shape == (5, 251, 12)
    assert torch.equal(c[:, 0], xt)
    torch.testing.assert_close(traj[:, 0], xt)


def test_gram_loss_equals_the_sampled_trajectory_mse(data):
    x0, ctrl, fitter = data
    op = make_operator(_tiny(), x0, ctrl, fitter.basis.knots, 3, 251)
    a = torch.as_tensor(ctrl[:10], dtype=torch.float64)
    b = a + torch.randn_like(a) * 0.01
    op = op.double()
    direct = torch.mean((op.design @ a - op.design @ b) ** 2)
    # the Gram matrix is stored in float32: agreement to its precision
    torch.testing.assert_close(op.trajectory_mse(a, b), direct, rtol=1e-6, atol=0)


def test_unknown_architecture_and_bad_options():
    with pytest.raises(ConfigError, match="resmlp"):
        build("transformer", 49, 50)
    with pytest.raises(ConfigError, match="bad options"):
        build("gru", 49, 50, blocks=3)


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_a_tiny_training_run_reduces_the_loss(arch, data):
    x0, ctrl, fitter = data
    config = _tiny(arch, epochs=30, batch_size=8)
    tr, va = split_groups(np.arange(60), 0.2, 0)
    op = make_operator(config, x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)
    xt, ct = torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(ctrl, dtype=torch.float32)
    before = evaluate_mse(op, xt[tr], ct[tr])
    state = train(op, config, x0, ctrl, tr, va)
    assert state.epoch == 30 and len(state.history) == 30
    assert evaluate_mse(op, xt[tr], ct[tr]) < 0.7 * before
    assert state.history[-1]["lr"] < config.lr


def test_target_loss_stops_early_and_says_so(data):
    x0, ctrl, fitter = data
    tr, va = split_groups(np.arange(60), 0.2, 0)
    config = _tiny(epochs=50, target_loss=1e9)
    op = make_operator(config, x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)
    state = train(op, config, x0, ctrl, tr, va)
    assert state.epoch == 1 and state.stopped_by == "target-loss"


def _weights(op) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in op.state_dict().items()}


def test_an_epoch_run_is_reproduced_bit_for_bit(data):
    x0, ctrl, fitter = data
    tr, va = split_groups(np.arange(60), 0.2, 0)
    runs = []
    for _ in range(2):
        config = _tiny(epochs=3)
        op = make_operator(config, x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)
        state = train(op, config, x0, ctrl, tr, va)
        runs.append((_weights(op), [h["train_mse"] for h in state.history]))
    (w1, h1), (w2, h2) = runs
    assert h1 == h2 and state.stopped_by == "epochs"
    assert all(np.array_equal(w1[k], w2[k]) for k in w1)
    # another seed gives other weights: the comparison can fail
    config = _tiny(epochs=3, seed=1)
    op = make_operator(config, x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)
    train(op, config, x0, ctrl, tr, va)
    assert not all(np.array_equal(w1[k], v) for k, v in _weights(op).items())


def test_a_time_budget_stops_an_epoch_run_but_does_not_bend_its_schedule(data):
    x0, ctrl, fitter = data
    tr, va = split_groups(np.arange(60), 0.2, 0)
    lrs = []
    for budget in (None, 1e-9):
        config = _tiny(epochs=4)
        config = TrainConfig(**{**config.__dict__, "time_budget_s": budget})
        op = make_operator(config, x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)
        state = train(op, config, x0, ctrl, tr, va)
        lrs.append([h["lr"] for h in state.history])
    assert state.stopped_by == "time-budget" and state.epoch == 0
    assert len(lrs[0]) == 4 and lrs[0][-1] < lrs[0][0]


def test_resume_restores_weights_optimiser_and_rng_and_continues_the_curve(data, tmp_path):
    """Stopped after 2 of 4 epochs, checkpointed to a real file and resumed in a fresh
    operator: the same weights, Adam moments, generator state and loss curve as 4 epochs
    without a stop."""
    x0, ctrl, fitter = data
    tr, va = split_groups(np.arange(60), 0.2, 0)
    config = _tiny(epochs=4)

    def fresh():
        return make_operator(config, x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)

    whole_op = fresh()
    whole = train(whole_op, config, x0, ctrl, tr, va)

    path = tmp_path / "half.ckpt"
    info = ModelInfo("resmlp", config.options, 50, 3, list(fitter.basis.knots), 251,
                     "rigid-body", {}, {}, "half")  # fmt: skip

    def checkpoint(op, state):
        extra = {"train_state": {k: getattr(state, k) for k in
                 ("epoch", "elapsed_s", "history", "best_val", "optimizer", "rng")}}  # fmt: skip
        save_checkpoint(path, op, info, extra)

    half_op = fresh()
    epochs_done: list[int] = []
    half = train(half_op, config, x0, ctrl, tr, va, checkpoint=checkpoint,
                 progress=lambda state, _f: epochs_done.append(state.epoch),
                 stop=lambda: len(epochs_done) >= 2)  # fmt: skip
    assert half.epoch == 2 and half.stopped_by == "stopped"
    payload = read_checkpoint(path)
    # other initial weights, which the checkpoint must replace
    resumed_op = make_operator(_tiny(seed=7), x0[tr], ctrl[tr], fitter.basis.knots, 3, 251)
    resumed_op.load_state_dict(payload["state_dict"])
    resumed = train(
        resumed_op, config, x0, ctrl, tr, va, state=TrainState(**payload["train_state"])
    )
    assert resumed.epoch == 4 and resumed.stopped_by == "epochs"
    w_whole, w_resumed = _weights(whole_op), _weights(resumed_op)
    assert all(np.array_equal(w_whole[k], w_resumed[k]) for k in w_whole)
    assert torch.equal(whole.rng, resumed.rng)
    moments = zip(
        whole.optimizer["state"].values(), resumed.optimizer["state"].values(), strict=True
    )
    for a, b in moments:
        assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(
            a["exp_avg_sq"], b["exp_avg_sq"]
        )
    curve = [(h["epoch"], h["train_mse"], h["val_mse"], h["lr"]) for h in whole.history]
    assert curve == [(h["epoch"], h["train_mse"], h["val_mse"], h["lr"]) for h in resumed.history]


def test_split_keeps_groups_together():
    groups = np.tile(np.arange(20), 8)  # 8 rotated copies of 20 base ICs
    tr, va = split_groups(groups, 0.25, 1)
    assert set(groups[tr]).isdisjoint(groups[va]) and len(tr) + len(va) == 160
    assert len(set(groups[va])) == 5


def _saved(tmp_path, data, arch="resmlp"):
    x0, ctrl, fitter = data
    op = make_operator(_tiny(arch), x0, ctrl, fitter.basis.knots, 3, 251)
    info = ModelInfo(
        arch,
        _tiny(arch).options,
        50,
        3,
        list(fitter.basis.knots),
        251,
        "rigid-body",
        {"epochs": 3},
        {"val_mse": 1.0},
        "tiny",
    )
    return op, save_model(tmp_path / f"{arch}.pt", op, info)


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_save_load_round_trip_gives_identical_outputs(arch, data, tmp_path):
    op, path = _saved(tmp_path, data, arch)
    loaded, info = load_model(path)
    xt = torch.as_tensor(data[0][:7], dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(op.eval()(xt), loaded(xt))
    assert info.architecture == arch and info.model_id == "tiny" and info.n_ctrl == 50


def _legacy(path, meta, state):
    """A model file in the old torch format (``twin-model/1``), as the old ``save_model`` wrote."""
    torch.save({"meta": json.dumps(meta), "state_dict": state}, path)
    return path


def test_bad_model_files_are_refused_with_one_line(data, tmp_path):
    op, good = _saved(tmp_path, data)
    raw = good.read_bytes()
    model = read_model(good)
    meta = dict(model.meta, format=LEGACY_FORMAT)
    state = {k: v.detach().clone() for k, v in op.state_dict().items()}
    weights = dict(model.weights)
    cases = {
        "missing": tmp_path / "nope.pt",
        "directory": tmp_path,
        "random": tmp_path / "random.pt",
        "truncated": tmp_path / "truncated.twin",
        "other": tmp_path / "other.pt",
        "zip-without-meta": tmp_path / "plain.npz",
        "version": tmp_path / "version.twin",
        "nan": tmp_path / "nan.twin",
        "keys": tmp_path / "keys.twin",
        "shapes": tmp_path / "shapes.twin",
        "legacy-version": tmp_path / "version.pt",
        "legacy-nan": tmp_path / "nan.pt",
        "legacy-keys": tmp_path / "keys.pt",
    }
    cases["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    cases["truncated"].write_bytes(raw[: len(raw) // 2])
    torch.save({"weights": torch.zeros(3)}, cases["other"])
    np.savez(cases["zip-without-meta"], w=np.zeros(3))
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(cases["version"], "w") as dst:
        for name in src.namelist():
            body = src.read(name)
            if name == "meta.json":
                body = json.dumps(dict(json.loads(body), format="twin-model/9")).encode()
            dst.writestr(name, body)
    first = next(k for k in weights if k.endswith("weight"))
    write_model(cases["nan"], model.info, {**weights, first: np.full_like(weights[first], np.nan)})
    write_model(cases["keys"], model.info, dict(list(weights.items())[:-1]))
    write_model(cases["shapes"], model.info, {**weights, first: weights[first][:, :-1]})
    _legacy(cases["legacy-version"], dict(meta, format="twin-model/0"), state)
    bad_state = {k: v.clone() for k, v in state.items()}
    next(v for k, v in bad_state.items() if k.endswith("weight")).fill_(float("nan"))
    _legacy(cases["legacy-nan"], meta, bad_state)
    _legacy(cases["legacy-keys"], meta, dict(list(state.items())[:-1]))
    for name, path in cases.items():
        with pytest.raises(DataError) as exc:
            load_model(path)
        assert "\n" not in str(exc.value), name
        assert "not a usable twin model" in str(exc.value) or name in ("missing", "directory")
    with pytest.raises(DataError, match="control points"):
        load_model(good, expect_n_ctrl=30)
