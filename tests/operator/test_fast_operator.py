"""The numpy fast path equals the torch operator, for every architecture, batch 1 and batch N."""

import gc

import numpy as np
import pytest
import torch

import twin.operator.fast_operator as fo
from twin.datasets.synthetic import generate
from twin.errors import ConfigError
from twin.operator.architectures import ARCHITECTURES
from twin.operator.fast_operator import FORWARDS, FastOperator, predict_batch, predict_torch
from twin.operator.training import TrainConfig, make_operator, split_groups, train

TINY = {
    "resmlp": {"width": 32, "blocks": 1},
    "fcnn": {"width": 32, "depth": 3},
    "gru": {"hidden": 16, "head": 16},
}
TOL = 1e-5


@pytest.fixture(scope="module")
def data():
    return generate(n=30, rotations=(), workers=1)


@pytest.fixture(scope="module", params=sorted(TINY))
def op(request, data):
    """A tiny operator of each architecture, trained for 3 epochs (weights are not random)."""
    config = TrainConfig(
        architecture=request.param,
        options=TINY[request.param],
        epochs=3,
        time_budget_s=None,
        batch_size=8,
        threads=1,
    )
    x0, ctrl = data.x0, data.control_points
    op = make_operator(config, x0, ctrl, data.knots, data.degree, data.times_s.size)
    tr, va = split_groups(np.arange(len(data)), 0.1, 0)
    train(op, config, x0, ctrl, tr, va)
    return op.eval()


def torch_outputs(op, x0):
    with torch.no_grad():
        xt = torch.as_tensor(x0, dtype=torch.float32)
        return op(xt).double().numpy(), op.trajectory(xt).double().numpy()


def test_registry_matches_the_architectures():
    assert set(FORWARDS) == set(ARCHITECTURES)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_batch_n_equals_torch(op, data, dtype):
    fast = FastOperator.from_operator(op, dtype)
    ctrl_ref, traj_ref = torch_outputs(op, data.x0)
    ctrl, traj = fast.control_points(data.x0), fast.trajectory(data.x0)
    assert ctrl.shape == (len(data), op.n_ctrl, 12) and traj.shape == (len(data), 251, 12)
    assert ctrl.dtype == traj.dtype == np.float64
    assert np.abs(ctrl - ctrl_ref).max() <= TOL
    assert np.abs(traj - traj_ref).max() <= TOL
    np.testing.assert_array_equal(ctrl[:, 0], data.x0)  # pinned exactly
    np.testing.assert_array_equal(traj[:, 0], data.x0)  # the forecast starts at x0


def test_batch_1_equals_torch_and_batch_n(op, data):
    fast = FastOperator.from_operator(op)
    batch = fast.trajectory(data.x0)
    for i in (0, 7):
        x = data.x0[i]
        ctrl_ref, traj_ref = torch_outputs(op, x[None])
        ctrl, traj = fast.control_points(x), fast.trajectory(x)
        assert ctrl.shape == (op.n_ctrl, 12) and traj.shape == (251, 12)
        assert np.abs(ctrl - ctrl_ref[0]).max() <= TOL
        assert np.abs(traj - traj_ref[0]).max() <= TOL
        np.testing.assert_array_equal(ctrl[0], x)
        np.testing.assert_allclose(traj, batch[i], rtol=0, atol=1e-6)
        pred = fast.predict(x)
        np.testing.assert_array_equal(pred.trajectories, traj)
        np.testing.assert_array_equal(pred.control_points, ctrl)


def test_float32_in_float32_out(op, data):
    fast = FastOperator.from_operator(op)
    x = data.x0[:5].astype(np.float32)
    traj = fast.trajectory(x)
    assert traj.dtype == np.float32
    np.testing.assert_array_equal(fast.control_points(x)[:, 0], x)
    assert np.abs(traj - torch_outputs(op, x)[1]).max() <= TOL


def test_evaluate_on_the_grid_equals_the_trajectory(op, data):
    fast = FastOperator.from_operator(op)
    x = data.x0[:4]
    np.testing.assert_allclose(
        fast.evaluate(x, fast.times_s), fast.trajectory(x), rtol=0, atol=1e-12
    )
    # one state: trajectory samples in C where the forward is compiled (the 4 non-zero basis
    # terms summed in float64), evaluate in numpy (the dense product in float32)
    atol = 2e-6 if fast.compiled else 1e-12
    np.testing.assert_allclose(fast.evaluate(x[0], fast.times_s), fast.trajectory(x[0]), atol=atol)


def test_evaluate_at_arbitrary_times(op, data):
    fast = FastOperator.from_operator(op)
    t = np.array([0.0, 0.004, 0.123, 1.0, 2.4999, 2.5])
    x = data.x0[:3]
    ctrl_ref, _ = torch_outputs(op, x)
    expected = op.basis.evaluate(ctrl_ref, t)
    got = fast.evaluate(x, t)
    assert got.shape == (3, t.size, 12)
    assert np.abs(got - expected).max() <= TOL
    np.testing.assert_array_equal(got[:, 0], x)
    np.testing.assert_array_equal(fast.evaluate_with(x, fast.design_rest(t)), got)
    with pytest.raises(ConfigError):
        fast.evaluate(x, np.array([3.0]))


def test_predict_batch_takes_either_route(op, data, monkeypatch):
    _, traj_ref = torch_outputs(op, data.x0)
    small = predict_batch(op, data.x0)  # 30 < TORCH_MIN_BATCH: numpy
    monkeypatch.setattr(fo, "TORCH_MIN_BATCH", 10)
    big = predict_batch(op, data.x0)  # torch
    via_fast = predict_batch(FastOperator.from_operator(op), data.x0)
    for pred in (small, big, via_fast, predict_torch(op, data.x0)):
        assert pred.trajectories.shape == (len(data), 251, 12)
        assert pred.control_points.shape == (len(data), op.n_ctrl, 12)
        assert pred.trajectories.dtype == np.float64
        assert np.abs(pred.trajectories - traj_ref).max() <= TOL
        np.testing.assert_array_equal(pred.control_points[:, 0], data.x0)
        np.testing.assert_array_equal(pred.trajectories[:, 0], data.x0)


def test_the_cached_export_follows_weight_changes(data):
    config = TrainConfig(options=TINY["resmlp"], epochs=1, time_budget_s=None)
    op = make_operator(config, data.x0, data.control_points, data.knots, data.degree, 251).eval()
    x = data.x0[:3]
    first = fo.fast_operator_for(op)
    assert fo.fast_operator_for(op) is first  # cached
    with torch.no_grad():
        op.net.out.bias.add_(0.01)
    after = predict_batch(op, x).trajectories
    assert fo.fast_operator_for(op) is not first
    assert np.abs(after - torch_outputs(op, x)[1]).max() <= TOL
    assert fo.fast_operator_for(op).source is op
    n = len(fo._CACHE)
    del op
    gc.collect()
    assert len(fo._CACHE) == n - 1  # the cache does not keep operators alive


@pytest.mark.parametrize(
    "shape", [(11,), (3, 11), (2, 3, 12), ()], ids=["11", "3x11", "2x3x12", "scalar"]
)
def test_bad_shapes_are_refused(op, shape):
    fast = FastOperator.from_operator(op)
    with pytest.raises(ConfigError, match="initial states"):
        fast.trajectory(np.zeros(shape))
    if len(shape) != 2 or shape[1] != 12:
        with pytest.raises(ConfigError, match="initial states"):
            predict_batch(op, np.zeros(shape))


def test_unsupported_network_or_dtype(op):
    with pytest.raises(ConfigError, match="float32 or float64"):
        FastOperator.from_operator(op, np.float16)
    saved = op.net
    try:
        op.net = torch.nn.Identity()
        with pytest.raises(ConfigError, match="no fast forward"):
            FastOperator.from_operator(op)
    finally:
        op.net = saved


def test_the_compiled_resmlp_forward_is_built_and_runs_batch_1():
    """setup.py builds twin/operator/_resmlp.c at install; without it batch 1 runs in numpy,
    about twice as slow (bench/bench_inference.py)."""
    assert fo._resmlp is not None, "twin.operator._resmlp is not built: pip install -e ."
    from twin.operator.model_file import DEFAULT_MODEL, read_model

    model = read_model(DEFAULT_MODEL)
    assert FastOperator.from_model(model).compiled
    assert not FastOperator.from_model(model, compiled=False).compiled
    assert not FastOperator.from_model(model, np.float64).compiled  # float32 only


def test_the_compiled_forward_equals_the_numpy_one_on_the_shipped_model():
    """The real trained network, batch 1 in C against the numpy forward, to float32 rounding,
    over the paper's box and far outside it (saturated SiLUs)."""
    from twin.operator.model_file import DEFAULT_MODEL, read_model
    from twin.state import PAPER_BOX

    model = read_model(DEFAULT_MODEL)
    c, py = FastOperator.from_model(model), FastOperator.from_model(model, compiled=False)
    rng = np.random.default_rng(3)
    x0 = np.vstack([rng.uniform(-1, 1, (64, 12)) * PAPER_BOX, rng.normal(0, 1e3, (8, 12))])
    ref = py.offsets(x0)  # batch N: numpy
    got = np.concatenate([c.offsets(x) for x in x0])  # batch 1: C
    assert np.isfinite(got).all()
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
    assert np.abs(got - ref).max() > 0  # a different summation order: not the same code path
    assert (np.abs(got - ref) / scale).max() < 2e-5
    traj = c.trajectory(x0[0])
    np.testing.assert_array_equal(traj[0], x0[0])
    assert np.abs(traj - py.trajectory(x0[0])).max() < 1e-4


def test_the_compiled_forward_passes_nan_through_and_rejects_wrong_buffers():
    from twin.operator import _resmlp
    from twin.operator.model_file import DEFAULT_MODEL, read_model

    c = FastOperator.from_model(read_model(DEFAULT_MODEL))
    x = np.zeros(12)
    x[4] = np.nan
    assert np.isnan(c.offsets(x)).all()
    packed, out = np.zeros(64, np.float32), np.zeros(24, np.float32)
    with pytest.raises(ValueError):  # 2 x 1 block of width 2 needs more than 64 floats
        _resmlp.resmlp(packed, 2, 1, 24, np.zeros(12, np.float32), out)
    with pytest.raises(ValueError):  # float64 state
        _resmlp.resmlp(np.zeros(13 * 8 + 2 * 24, np.float32), 2, 0, 24, np.zeros(12), out)
    with pytest.raises(ValueError):
        _resmlp.resmlp(packed, 0, 1, 24, np.zeros(12, np.float32), out)
    with pytest.raises(TypeError):
        _resmlp.resmlp(packed, 2, 1)
    # the banded sampling by hand: 6 offset rows d[k] = k + 1, sample m reads rows m .. m + 3
    d = np.repeat(np.arange(1.0, 7.0, dtype=np.float32)[:, None], 12, axis=1)
    band = np.array([[1.0, 0.0, 0.0, 0.0], [0.25, 0.25, 0.25, 0.25], [0.0, 0.0, 0.0, 2.0]])
    start, x0, traj = np.array([0, 1, 2], np.int32), np.full(12, 0.5), np.zeros((3, 12))
    _resmlp.sample(band, start, d, x0, traj)
    np.testing.assert_array_equal(traj, np.broadcast_to([[1.5], [4.0], [12.5]], (3, 12)))
    for bad_start in (np.array([0, 1, 3], np.int32), np.array([0, -1, 2], np.int32)):
        with pytest.raises(ValueError, match="leaves"):  # a window past the 6 rows
            _resmlp.sample(band, bad_start, d, x0, traj)
    with pytest.raises(ValueError):  # int64 start
        _resmlp.sample(band, start.astype(np.int64), d, x0, traj)
    with pytest.raises(ValueError):  # float32 band
        _resmlp.sample(band.astype(np.float32), start, d, x0, traj)
    with pytest.raises(ValueError):  # fewer than 4 offset rows
        _resmlp.sample(band, np.zeros(3, np.int32), d[:3], x0, traj)
    with pytest.raises(ValueError):  # float32 x0
        _resmlp.sample(band, start, d, x0.astype(np.float32), traj)
    with pytest.raises(ValueError):  # float32 out
        _resmlp.sample(band, start, d, x0, traj.astype(np.float32))


def test_design_band_rebuilds_the_design_and_refuses_a_dense_one():
    from twin.operator.fast_operator import _design_band
    from twin.operator.model_file import DEFAULT_MODEL, read_model

    fast = FastOperator.from_model(read_model(DEFAULT_MODEL))
    rest = fast.basis.design_matrix(fast.times_s)[:, 1:]
    band, start = _design_band(rest)
    rebuilt = np.zeros_like(rest)
    np.put_along_axis(rebuilt, start[:, None] + np.arange(4), band, axis=1)
    np.testing.assert_array_equal(rebuilt, rest)  # every non-zero is in the band, exactly
    assert start.min() == 0 and start.max() == rest.shape[1] - 4
    dense = rest.copy()
    dense[100, 0] = 1e-3  # a term 5 columns before the band
    assert _design_band(dense) is None
    assert _design_band(rest[:, :3]) is None


def test_aligned_copies_onto_the_boundary_and_keeps_the_values():
    from twin.operator.fast_operator import _aligned

    a = np.arange(1001, dtype=np.float64)
    for _ in range(8):  # several allocations: the offset the allocator gives varies
        out = _aligned(a, 64)
        assert out.ctypes.data % 64 == 0 and out.dtype == np.float32
        np.testing.assert_array_equal(out, a.astype(np.float32))
