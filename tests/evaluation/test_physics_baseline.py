"""The physics baseline: rollouts checked against an independent integrator and closed forms,
mapped back to the local frame as the forecaster maps its own forecasts."""

from __future__ import annotations

import numpy as np
import pytest

from twin.evaluation.physics_baseline import MAX_ERROR_M, PhysicsBaseline
from twin.frames import ORIGIN, Setpoint
from twin.operator.model_file import DEFAULT_MODEL, ModelInfo, load_model, save_model
from twin.stream.forecaster import operator_input, reference_motion
from twin.stream.outputs import Forecast
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import solve_reference

TAUS = np.array([0.5, 1.0, 1.5, 2.0, 2.5])


def _forecast(x0: np.ndarray, sp: Setpoint) -> Forecast:
    knots = np.concatenate([np.zeros(3), np.linspace(0.0, 2.5, 6), np.full(3, 2.5)])
    return Forecast(
        t0_ns=0, horizon_s=2.5, degree=3, knots=knots, control_points=np.tile(x0, (8, 1)),
        x0=x0, setpoint=sp, model_id="test", method="operator",
    )  # fmt: skip


def test_reference_rollout_matches_an_adaptive_integrator():
    rng = np.random.default_rng(3)
    e0 = rng.uniform(-1, 1, (4, 12)) * np.array([2, 2, 2, 1, 1, 1, 0.3, 0.3, 0.5, 1, 1, 1])
    physics = PhysicsBaseline.reference()
    rolled = physics.rollout(e0, TAUS)
    loop = ClosedLoop.reference()
    for i in range(len(e0)):
        t = np.concatenate([[0.0], TAUS])
        ref = solve_reference(lambda s: loop.rhs_cf(s, ORIGIN), e0[i], t)[1:]
        assert np.abs(rolled[i] - ref).max() < 1e-6


def test_linear_rollout_is_the_matrix_exponential():
    a = -np.diag(np.arange(1.0, 13.0)) / 4
    e0 = np.ones((2, 12))
    rolled = PhysicsBaseline.linear(a).rollout(e0, TAUS)
    want = np.exp(np.outer(TAUS, np.diag(a)))
    assert np.allclose(rolled[0], want, atol=1e-12)
    with pytest.raises(ValueError):
        PhysicsBaseline.linear(np.eye(3))


def test_positions_are_mapped_back_like_the_forecasters():
    physics = PhysicsBaseline.reference()
    sp = Setpoint((5.0, -3.0, -10.0), 1.2)
    at_rest = np.zeros(12)
    at_rest[0:3], at_rest[8] = sp.pos_ned_m, sp.yaw_rad
    held = physics.positions([_forecast(at_rest, sp)], TAUS)[0]
    assert np.allclose(held, sp.pos_ned_m, atol=1e-9)  # hover at the setpoint is an equilibrium
    # one metre off along the setpoint's heading: the same rollout, rotated back
    off = at_rest.copy()
    off[0:2] += np.array([np.cos(1.2), np.sin(1.2)])
    e0 = operator_input(off, sp)
    assert np.allclose(e0[0:3], [1.0, 0.0, 0.0], atol=1e-12)
    rel = physics.rollout(e0[None], TAUS)[0]
    got = physics.positions([_forecast(off, sp)], TAUS)[0]
    c, s = np.cos(1.2), np.sin(1.2)
    want = np.array(sp.pos_ned_m) + np.stack(
        [c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1
    )
    assert np.allclose(got, want, atol=1e-12)
    assert np.linalg.norm(got[-1] - sp.pos_ned_m) < 0.9  # it closes on the setpoint


def test_a_moving_reference_adds_its_own_motion():
    physics = PhysicsBaseline.reference()
    sp = Setpoint((0.0, 0.0, -5.0), 0.0, vel_ned_mps=(2.0, 0.0, 0.0))
    on_it = np.zeros(12)
    on_it[2], on_it[3] = -5.0, 2.0  # on the reference, at its speed
    got = physics.positions([_forecast(on_it, sp)], TAUS)[0]
    want = np.array(sp.pos_ned_m) + reference_motion(sp, TAUS)[:, 0:3]
    assert np.allclose(got, want, atol=1e-9)
    assert np.allclose(got[:, 0], 2.0 * TAUS, atol=1e-9)


def test_a_diverging_rollout_is_the_hold_position_and_counted():
    physics = PhysicsBaseline.linear(np.eye(12) * 10.0)  # unstable: e^(25) after 2.5 s
    x0 = np.zeros(12)
    x0[0:3] = (1.0, 2.0, -3.0)
    got = physics.positions([_forecast(x0, Setpoint()), _forecast(np.zeros(12), Setpoint())], TAUS)
    assert physics.diverged == 1
    assert np.allclose(got[0], x0[0:3]) and np.allclose(got[1], 0.0)
    assert MAX_ERROR_M > 10


def test_for_model_reads_an_identified_closed_loop(tmp_path):
    op, info = load_model(DEFAULT_MODEL)
    assert PhysicsBaseline.for_model(None).name.startswith("reference LQR closed loop")
    a = -np.eye(12) * 0.5
    recipe = {**info.recipe, "finetune": {"identified": {"a": a.tolist()}}}
    path = save_model(tmp_path / "v.pt", op, ModelInfo(**{**info.__dict__, "recipe": recipe}))
    physics = PhysicsBaseline.for_model(str(path))
    assert physics.name == "identified linear closed loop"
    assert np.allclose(physics.rollout(np.ones((1, 12)), TAUS)[0, :, 0], np.exp(-0.5 * TAUS))
