"""A model with a box expert (``twin model combine``): each state answered by one network (the
expert's inside its box, the operator's own outside), alike in numpy and torch, in one file that
reads back exactly; training the pair trains each network on its own states only."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

from twin.errors import ConfigError, DataError
from twin.operator.fast_operator import FastOperator, predict_torch, torch_agreement
from twin.operator.model_file import (
    EXPERT_BOX,
    ModelInfo,
    combine_models,
    read_model,
    save_model,
    to_torch_operator,
    write_model,
)
from twin.operator.training import TrainConfig, make_operator, split_groups, train
from twin.state import PAPER_BOX

TOL = 1e-5  # float32 numpy vs float32 torch: rounding only


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(general path, expert path): two tiny ResMLPs on the same spline, trained apart."""
    from twin.datasets.synthetic import generate

    data = generate(n=20, rotations=(), workers=1)
    tmp = tmp_path_factory.mktemp("pair")
    paths = []
    for seed, name in ((0, "general"), (1, "expert")):
        config = TrainConfig(
            architecture="resmlp",
            options={"width": 32, "blocks": 1},
            epochs=2,
            time_budget_s=None,
            batch_size=8,
            threads=1,
            seed=seed,
        )
        op = make_operator(config, data.x0, data.control_points, data.knots, data.degree, 251)
        tr, va = split_groups(np.arange(len(data)), 0.2, seed)
        train(op, config, data.x0, data.control_points, tr, va)
        info = ModelInfo(
            "resmlp", {"width": 32, "blocks": 1}, 50, 3, list(data.knots), 251, "rigid-body",
            model_id=name,
        )  # fmt: skip
        paths.append(save_model(tmp / f"{name}.twin", op.eval(), info))
    return tuple(paths)


@pytest.fixture(scope="module")
def combined(pair, tmp_path_factory):
    general, expert = pair
    out = tmp_path_factory.mktemp("both") / "both.twin"
    return combine_models(
        read_model(general),
        read_model(expert),
        PAPER_BOX,
        out,
        model_id="both",
        domain="the paper's training box",
        command="twin model combine ...",
    )


def mixed_states(n: int = 40, seed: int = 5) -> np.ndarray:
    """Initial states (n, 12): the even rows inside the paper's box, the odd ones outside."""
    x0 = np.random.default_rng(seed).uniform(-0.9, 0.9, (n, 12)) * PAPER_BOX
    x0[1::2, 0] = 2.5  # 2.5 m > 2 m: outside in one component only
    return x0


def test_the_file_holds_both_networks_and_reads_back_exactly(pair, combined):
    general, expert = (read_model(p) for p in pair)
    assert combined.info.has_expert and combined.info.model_id == "both"
    assert combined.info.expert["model_id"] == "expert"
    assert combined.info.expert["domain"] == "the paper's training box"
    assert combined.info.recipe["combine"] == "twin model combine ..."
    np.testing.assert_array_equal(combined.weights[EXPERT_BOX], PAPER_BOX)
    for name, value in expert.weights.items():
        np.testing.assert_array_equal(combined.weights["expert." + name], value)
    for name, value in general.weights.items():
        np.testing.assert_array_equal(combined.weights[name], value)
    with zipfile.ZipFile(combined.path) as zf:  # an older reader sees the general's arrays
        meta = json.loads(zf.read("meta.json"))
    assert set(meta["arrays"]) == set(combined.weights)


def test_each_state_is_answered_by_one_network(pair, combined):
    general, expert = (FastOperator.from_model(read_model(p)) for p in pair)
    both = FastOperator.from_model(combined)
    x0 = mixed_states()
    inside = both.inside_expert(x0)
    assert inside[0::2].all() and not inside[1::2].any()
    traj = both.trajectory(x0)  # (a batch's BLAS kernels may round apart from a smaller one's)
    assert np.abs(traj[inside] - expert.trajectory(x0[inside])).max() <= TOL
    assert np.abs(traj[~inside] - general.trajectory(x0[~inside])).max() <= TOL
    ctrl = both.control_points(x0)
    assert np.abs(ctrl[~inside] - general.control_points(x0[~inside])).max() <= TOL
    # the two networks differ, so the routing is visible
    assert np.abs(expert.trajectory(x0[inside]) - general.trajectory(x0[inside])).max() > 1e-3
    # one state at a time (the compiled streaming path where it is built) routes alike
    for i in (0, 1):
        one = both.trajectory(x0[i])
        ref = (expert if inside[i] else general).trajectory(x0[i])
        np.testing.assert_array_equal(one, ref)
        assert np.abs(one - traj[i]).max() <= TOL


def test_the_box_edge_belongs_to_the_expert(combined, pair):
    expert = FastOperator.from_model(read_model(pair[1]))
    both = FastOperator.from_model(combined)
    edge = PAPER_BOX.copy()  # every component exactly on the edge
    assert both.inside_expert(edge[None])[0]
    np.testing.assert_array_equal(both.trajectory(edge), expert.trajectory(edge))
    beyond = edge.copy()
    beyond[8] = np.nextafter(beyond[8], np.inf)
    assert not both.inside_expert(beyond[None])[0]


def test_torch_routes_like_numpy(combined, pair):
    x0 = mixed_states()
    op = to_torch_operator(combined)
    assert op.expert is not None
    fast = FastOperator.from_model(combined)
    ref = predict_torch(op, x0).trajectories
    assert np.abs(fast.trajectory(x0) - ref).max() <= TOL
    inside = fast.inside_expert(x0)
    np.testing.assert_array_equal(
        op.inside_expert(torch.as_tensor(x0, dtype=torch.float32)).numpy(), inside
    )
    expert_op = to_torch_operator(read_model(pair[1]))
    with torch.no_grad():
        xt = torch.as_tensor(x0[inside], dtype=torch.float32)
        torch.testing.assert_close(op(xt), expert_op(xt), rtol=0, atol=0)
    assert torch_agreement(combined) <= TOL


def test_training_the_pair_trains_each_network_on_its_own_states(combined):
    op = to_torch_operator(combined).train()
    x0 = torch.as_tensor(mixed_states(), dtype=torch.float32)
    inside = op.inside_expert(x0)
    for rows, moved, still in ((inside, op.expert.net, op.net), (~inside, op.net, op.expert.net)):
        op.zero_grad(set_to_none=True)
        op.trajectory(x0[rows]).square().mean().backward()
        assert any(p.grad is not None and p.grad.abs().max() > 0 for p in moved.parameters())
        assert all(p.grad is None for p in still.parameters())


def test_a_saved_pair_keeps_its_expert(combined, tmp_path):
    op = to_torch_operator(combined)
    path = save_model(tmp_path / "again.twin", op, combined.info)
    again = read_model(path)
    assert again.info.expert == combined.info.expert
    x0 = mixed_states(8)
    np.testing.assert_array_equal(
        FastOperator.from_model(again).trajectory(x0),
        FastOperator.from_model(combined).trajectory(x0),
    )


def test_combine_refuses_what_cannot_pair(pair, combined, tmp_path):
    general, expert = (read_model(p) for p in pair)
    with pytest.raises(DataError, match="already has an expert"):
        combine_models(combined, expert, PAPER_BOX, tmp_path / "x.twin", model_id="x", domain="")
    other = ModelInfo(**{**expert.info.__dict__, "knots": [k * 2 for k in expert.info.knots]})
    odd = read_model(write_model(tmp_path / "odd.twin", other, expert.weights))
    with pytest.raises(DataError, match="knots differ"):
        combine_models(general, odd, PAPER_BOX, tmp_path / "x.twin", model_id="x", domain="")
    with pytest.raises(DataError, match="positive"):
        combine_models(general, expert, -PAPER_BOX, tmp_path / "x.twin", model_id="x", domain="")
    with pytest.raises(DataError, match="one of the inputs"):
        combine_models(general, expert, PAPER_BOX, general.path, model_id="x", domain="")


def test_metadata_and_weights_must_agree(combined, tmp_path):
    no_weights = {k: v for k, v in combined.weights.items() if k != EXPERT_BOX}
    path = write_model(tmp_path / "a.twin", combined.info, no_weights)
    with pytest.raises(DataError, match="disagree"):
        read_model(path)
    plain = ModelInfo(**{**combined.info.__dict__, "expert": None})
    path = write_model(tmp_path / "b.twin", plain, combined.weights)
    with pytest.raises(DataError, match="disagree"):
        read_model(path)


def test_an_expert_needs_the_same_basis(pair):
    general = FastOperator.from_model(read_model(pair[0]))
    expert = FastOperator.from_model(read_model(pair[1]), np.float64)
    with pytest.raises(ConfigError, match="precision"):
        general.with_expert(expert, PAPER_BOX)


def test_twin_model_combine_writes_and_says_what(pair, tmp_path):
    general, expert = pair
    out = tmp_path / "both.twin"
    cmd = [sys.executable, "-m", "twin", "model", "combine", str(general), "--expert", str(expert)]
    done = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "expert inside the paper's training box, general elsewhere" in done.stdout
    written = read_model(out)
    assert written.info.model_id == "both" and written.info.recipe["combine"].startswith(
        "twin model combine"
    )
    bad = subprocess.run([*cmd, "--box", "1,2", "-o", str(out)], capture_output=True, text=True)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert "12 positive" in bad.stderr


def test_the_forecaster_runs_the_expert_inside_the_box(pair, combined):
    """The streaming forecaster, given the combined file, forecasts with the expert where the
    setpoint-relative state is inside the box and with the general network elsewhere."""
    from twin.frames import ORIGIN
    from twin.stream.forecaster import load_forecaster

    both = load_forecaster(combined.path)
    alone = [load_forecaster(p) for p in pair]  # general, expert
    near, far = np.full(12, 0.1), np.full(12, 0.1)
    far[0] = 3.0  # 3 m from the setpoint: outside the box, inside the trusted domain
    for x0, which in ((near, 1), (far, 0)):
        fc, outside = both.forecast(x0, 0, ORIGIN)
        ref, _ = alone[which].forecast(x0, 0, ORIGIN)
        assert outside == (which == 0) and fc.method == ref.method == "operator"
        np.testing.assert_array_equal(fc.control_points, ref.control_points)


def test_without_expert_is_the_general_network(pair, combined):
    from twin.operator.model_file import without_expert

    general = without_expert(combined)
    assert not general.info.has_expert and EXPERT_BOX not in general.weights
    x0 = mixed_states(6)
    np.testing.assert_array_equal(
        FastOperator.from_model(general).trajectory(x0),
        FastOperator.from_model(read_model(pair[0])).trajectory(x0),
    )
    plain = read_model(pair[0])
    assert without_expert(plain) is plain
