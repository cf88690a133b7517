"""``twin.evaluation.paper``: Table I, error vs radius, rotation test and IC families on a tiny
model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from twin.datasets.synthetic import TrajectoryDataset, generate
from twin.errors import ConfigError, DataError
from twin.evaluation.paper import (
    PAPER_ROTATION_ANGLES,
    EvalModel,
    EvalSettings,
    Evaluation,
    accuracy,
    binned_profile,
    check_compatible,
    evaluate,
    ic_radius,
    ode_baselines,
    paper_ic_families,
    predict,
    training_budget,
)
from twin.evaluation.report import TABLE_COLUMNS, format_table, report_markdown
from twin.evaluation.truth import ReferenceSolver
from twin.operator.model_file import ModelInfo
from twin.operator.training import TrainConfig, count_parameters, make_operator, split_groups, train
from twin.state import GROUPS, PAPER_BOX
from twin.vehicle.closed_loop import ClosedLoop

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def data() -> TrajectoryDataset:
    return generate(n=30, rotations=(), workers=1, seed=3)


@pytest.fixture(scope="module")
def model(data: TrajectoryDataset) -> EvalModel:
    config = TrainConfig(
        architecture="resmlp", options={"width": 32, "blocks": 1}, epochs=3, time_budget_s=None
    )
    x0, ctrl = data.x0, data.control_points
    tr, va = split_groups(np.arange(len(data)), 0.2, 0)
    op = make_operator(config, x0[tr], ctrl[tr], data.knots, data.degree, data.times_s.size)
    state = train(op, config, x0, ctrl, tr, va)
    info = ModelInfo(
        architecture="resmlp", options=dict(config.options), n_ctrl=data.basis.n_ctrl,
        degree=data.degree, knots=data.knots.tolist(), n_samples=data.times_s.size,
        preset=data.metadata["preset"], recipe={"threads": 2, "dataset": {"kept": tr.size}},
        metrics={"parameters": count_parameters(op.net), "epochs": state.epoch,
                 "train_time_s": state.elapsed_s},
        model_id="tiny",
    )  # fmt: skip
    return EvalModel("tiny", op, info)


SMALL = EvalSettings(
    baseline_ics=4,
    rk4_batch=20,
    timing_batch=50,
    timing_repeats=2,
    latency_calls=5,
    rotation_ics=6,
    family_size=3,
    radius_bins=4,
    bootstrap=200,
)


@pytest.fixture(scope="module")
def result(model: EvalModel, data: TrajectoryDataset) -> Evaluation:
    loop = ClosedLoop.reference(data.metadata["preset"])
    return evaluate([model], data.x0, data.trajectories, data.times_s, loop.rhs_cf, SMALL)


def test_accuracy_matches_numpy(model: EvalModel, data: TrajectoryDataset) -> None:
    pred = predict(model.operator, data.x0)
    assert pred.shape == data.trajectories.shape
    acc = accuracy(pred, data.trajectories)
    direct = np.mean((pred - data.trajectories.astype(float)) ** 2)
    assert acc.mse == pytest.approx(direct, rel=1e-12)
    assert np.mean(list(acc.group_mse.values())) == pytest.approx(acc.mse, rel=1e-12)
    assert list(acc.group_mse) == list(GROUPS)
    assert acc.max_abs == pytest.approx(np.abs(pred - data.trajectories).max())
    assert acc.mse_ci95[0] <= acc.mse <= acc.mse_ci95[1]
    per = np.mean((pred - data.trajectories) ** 2, axis=(1, 2))
    assert acc.mse_std == pytest.approx(per.std(), rel=1e-6)


def test_table_rows_and_baselines(result: Evaluation, model: EvalModel) -> None:
    rows = {r.method: r for r in result.rows}
    assert [r.kind for r in result.rows] == ["model"] + ["ode"] * 4 + ["paper"] * 3
    tiny = rows["tiny"]
    assert tiny.parameters == count_parameters(model.operator.net)
    assert tiny.n_eval == 30 and tiny.batch == 50
    assert tiny.time_ms > 0 and tiny.latency_ms > 0 and "3 ep" in tiny.budget
    rk45, lsoda = rows["scipy RK45 (default tol)"], rows["scipy LSODA 1e-8"]
    for r in (rk45, lsoda, rows["numpy RK4 dt=2.5 ms"], rows["numpy RK4 dt=10 ms"]):
        assert r.time_ms > 0 and r.latency_ms > 0 and math.isfinite(r.mse)
    assert rk45.n_eval == 4 and rk45.mse > lsoda.mse
    # against the independent DOP853 solve, not the labels RK4 made: a real, small error
    assert 0 < rows["numpy RK4 dt=2.5 ms"].mse < 1e-14
    assert all(r.truth == "DOP853 1e-10" for r in result.rows if r.kind != "paper")
    assert rows["paper: FCNN"].mse == 1.4e-5 and rows["paper: ODE solver"].time_ms == 4.9
    text = format_table(result.rows).splitlines()
    assert all(c in text[0] for c in TABLE_COLUMNS) and len(text) == 2 + len(result.rows)


def test_truth_is_an_independent_solve(result: Evaluation) -> None:
    t = result.context["truth"]
    assert t["solver"] == "scipy DOP853 rtol=1e-10 atol=1e-10, per IC" and t["n_ics"] == 30
    # the test set's samples (RK4, stored as float32) are near the truth but not it
    assert 0 < t["samples_vs_truth"]["mse"] < 1e-13
    model_mse = result.rows[0].mse
    assert t["models_mse_vs_samples"]["tiny"] == pytest.approx(model_mse, rel=1e-3)
    assert "DOP853" in result.context["notes"][0]


def test_rk4_error_has_the_integrators_order(data: TrajectoryDataset) -> None:
    """RK4's global error is O(h^4), so its MSE against the truth is O(h^8): 4x the step gives
    about 4^8 = 65536x the MSE. Against its own (float32) labels, dt 2.5 ms measured only their
    rounding (4e-16)."""
    loop = ClosedLoop.reference(data.metadata["preset"])
    truth = ReferenceSolver().truth(loop.rhs_cf, data.x0[:8], data.times_s)
    rows = {r.method: r for r in ode_baselines(loop.rhs_cf, truth, n_scipy=2, rk4_batch=8)}
    fine, coarse = rows["numpy RK4 dt=2.5 ms"], rows["numpy RK4 dt=10 ms"]
    assert fine.n_eval == coarse.n_eval == 8
    assert 1e-20 < fine.mse < 1e-14 and 0 < fine.max_abs < 1e-6
    assert 4**7 < coarse.mse / fine.mse < 4**9


def test_a_row_cannot_use_its_own_labels(data: TrajectoryDataset) -> None:
    loop = ClosedLoop.reference(data.metadata["preset"])
    with pytest.raises(ConfigError, match="ReferenceSolver"):
        ode_baselines(loop.rhs_cf, data.trajectories, n_scipy=2, rk4_batch=4)  # type: ignore[arg-type]
    for loose in ({"rtol": 1e-8, "atol": 1e-8}, {"rtol": 1e-10, "atol": 1e-6}):
        with pytest.raises(ConfigError, match="tighter than every compared method"):
            ReferenceSolver("LSODA", **loose)
    with pytest.raises(ConfigError, match="unknown reference method"):
        ReferenceSolver("RK4")


def test_reference_solve_does_not_depend_on_workers(data: TrajectoryDataset) -> None:
    loop = ClosedLoop.reference(data.metadata["preset"])
    ref = ReferenceSolver()
    one = ref.solve(loop.rhs_cf, data.x0[:4], data.times_s)
    two = ref.solve(loop.rhs_cf, data.x0[:4], data.times_s, workers=2)
    np.testing.assert_array_equal(one, two)


def test_rotation_is_not_a_symmetry(result: Evaluation) -> None:
    r = result.rotation
    assert r is not None and r.angles_rad.size == 85 and r.system_dev.shape == (85, 6)
    np.testing.assert_allclose(r.angles_rad, PAPER_ROTATION_ANGLES)
    assert r.angles_rad[0] == pytest.approx(np.pi / 8) and r.angles_rad[-1] == pytest.approx(
        15 * np.pi / 8
    )
    assert np.all(r.system_dev > 0) and r.system_dev.mean() > 1e-3
    assert r.model_dev["tiny"].shape == (85, 6) and np.all(np.isfinite(r.model_err["tiny"]))


def test_radius_and_profile() -> None:
    x = np.zeros((2, 12))
    x[1] = PAPER_BOX
    np.testing.assert_allclose(ic_radius(x), [0.0, np.sqrt(12)])
    prof = binned_profile(np.array([0.1, 0.2, 0.9]), np.array([1.0, 3.0, 5.0]), n_bins=2)
    assert prof["count"] == [2, 1] and prof["mean"] == [2.0, 5.0] and prof["std"][0] == 1.0


def test_ic_families() -> None:
    fams = paper_ic_families(4)
    assert [f.name for f in fams] == ["y", "vy", "q", "pitch", "half"]
    assert all(f.x0.shape == (4, 12) for f in fams)
    np.testing.assert_allclose(fams[0].x0[:, 1], [0.8, 0.8 + 0.4 / 3, 0.8 + 0.8 / 3, 1.2])
    assert fams[3].x0[-1, 7] == pytest.approx(5 * np.pi / 16) and fams[3].x0[0, 10] == 5.0
    half = fams[4].x0[2 - 1 : 3].mean(axis=0)  # around the centre value
    assert half[2] < 0 < half[0]


def test_report_is_finite_json(result: Evaluation) -> None:
    report = json.loads(json.dumps(result.to_dict(), allow_nan=False))
    assert report["table"][0]["method"] == "tiny"
    assert len(report["rotation"]["angles_rad"]) == 85
    assert set(report["families"]["rmse"]["tiny"]) == {"y", "vy", "q", "pitch", "half"}

    def numbers(obj):
        if isinstance(obj, dict):
            for v in obj.values():
                yield from numbers(v)
        elif isinstance(obj, list):
            for v in obj:
                yield from numbers(v)
        elif isinstance(obj, float):
            yield obj

    assert all(math.isfinite(v) for v in numbers(report))
    md = report_markdown(result, {"radius": "r.png"})
    assert "## Table I" in md and "![error vs radius](r.png)" in md and "| tiny |" in md


def test_figures_are_png(result: Evaluation, data: TrajectoryDataset, tmp_path) -> None:
    from twin.evaluation.plots import (
        _pyplot,
        ic_family_figure,
        radius_error_figure,
        rotation_figure,
    )

    r, fam = result.rotation, result.families
    figs = [
        radius_error_figure(result.radius, result.rmse, result.profiles),
        rotation_figure(r.angles_rad, r.system_dev, r.model_dev, r.model_err, r.radius),
        ic_family_figure(
            data.times_s, [f.label for f in fam.families], [f.colour for f in fam.families],
            fam.truths, fam.preds, (1, 4, 7, 10),
        ),
    ]  # fmt: skip
    plt = _pyplot()
    for i, fig in enumerate(figs):
        path = tmp_path / f"{i}.png"
        fig.savefig(path, dpi=40)
        plt.close(fig)
        assert path.read_bytes()[:8] == PNG


def test_incompatible_model_is_one_line(model: EvalModel, data: TrajectoryDataset) -> None:
    check_compatible(model, data.times_s, data.basis.n_ctrl)
    with pytest.raises(DataError, match="control points") as exc:
        check_compatible(model, data.times_s, 30)
    assert "\n" not in str(exc.value)
    with pytest.raises(DataError, match="samples"):
        check_compatible(model, data.times_s[:100], data.basis.n_ctrl)


def _info(metrics, recipe):
    return ModelInfo("resmlp", {}, 50, 3, [0.0] * 54, 251, "rigid-body", recipe, metrics)


def test_training_budget_gives_every_stage_oldest_first():
    stage1 = {
        "metrics": {"train_time_s": 4788.0, "epochs": 1100},
        "recipe": {"dataset": {"kept": 78929}, "threads": 2},
    }
    info = _info(
        {"train_time_s": 1230.0, "epochs": 300},
        {"dataset": {"kept": 63602}, "threads": 2, "init": stage1},
    )
    assert training_budget(info) == "79.8 + 20.5 min, 1100 + 300 ep, 78929 + 63602 ICs, 2 thr"
    one = _info({"train_time_s": 42.0, "epochs": 3}, {"dataset": {"kept": 10}, "threads": 1})
    assert training_budget(one) == "42 s, 3 ep, 10 ICs, 1 thr"
    assert training_budget(_info({}, {})) == "unknown"


def test_training_budget_of_a_model_with_an_expert_counts_the_expert_stage_too():
    stage1 = {
        "metrics": {"train_time_s": 4788.0, "epochs": 1100},
        "recipe": {"dataset": {"kept": 78929}, "threads": 2},
    }
    general_metrics = {"train_time_s": 1806.0, "epochs": 500}
    general_recipe = {"dataset": {"kept": 63602}, "threads": 2, "init": stage1}
    expert = {
        "metrics": {"train_time_s": 300.0, "epochs": 150},
        "recipe": {
            "dataset": {"kept": 39972},
            "threads": 2,
            "init": {"metrics": general_metrics, "recipe": general_recipe},
        },
    }
    info = ModelInfo(
        "resmlp", {}, 50, 3, [0.0] * 54, 251, "rigid-body", general_recipe, general_metrics,
        expert=expert,
    )  # fmt: skip
    assert training_budget(info) == (
        "79.8 + 30.1 + 5.0 min, 1100 + 500 + 150 ep, 78929 + 63602 + 39972 ICs, 2 thr"
    )
