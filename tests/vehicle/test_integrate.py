"""Integrators: exact answers on a linear system, and batched RK4 against scipy."""

import numpy as np
import pytest
from scipy.linalg import expm

from twin.errors import ConfigError
from twin.state import PAPER_BOX
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import rk4, solve_reference


def test_rk4_on_a_linear_system_matches_the_matrix_exponential():
    loop = ClosedLoop.reference()
    a = loop.linearised()
    x0 = np.random.default_rng(0).uniform(-1, 1, (5, 12)) * PAPER_BOX
    t = np.linspace(0.0, 2.5, 251)
    exact = np.stack([x0 @ expm(a * tk).T for tk in t], axis=1)
    err4 = np.abs(rk4(lambda s: a @ s, x0, t, substeps=4) - exact).max()
    err8 = np.abs(rk4(lambda s: a @ s, x0, t, substeps=8) - exact).max()
    assert err8 < 1e-9
    assert 10 < err4 / err8 < 22  # fourth order: halving the step divides the error by ~16


def test_batched_rk4_matches_scipy_at_tight_tolerance():
    """8 ICs: dt 2.5 ms is within 1e-7 of DOP853 (1e-10) (the 1000-IC figure: the slow test), and
    the error is fourth order on the nonlinear closed loop too."""
    loop = ClosedLoop.reference()
    x0 = np.random.default_rng(1).uniform(-1, 1, (8, 12)) * PAPER_BOX
    t = np.linspace(0.0, 2.5, 251)
    ref = np.stack([solve_reference(loop.rhs_cf, x, t, rtol=1e-10, atol=1e-10) for x in x0])
    err4 = np.abs(rk4(loop.rhs_cf, x0, t, substeps=4) - ref).max()
    err2 = np.abs(rk4(loop.rhs_cf, x0, t, substeps=2) - ref).max()
    assert 0 < err4 <= 1e-7
    assert 10 < err2 / err4 < 22  # dt 5 ms -> 2.5 ms divides the error by ~16


@pytest.mark.slow  # ~1-2 min: 2 x 1000 DOP853 solves at 1e-10
@pytest.mark.parametrize("preset", ["rigid-body", "paper-plain"])
def test_rk4_and_fit_figures_of_the_readme(preset):
    """The README's measured figures (``bench/check_accuracy.py``, its 1000 ICs): RK4 at dt 2.5 ms
    within 3.2e-8 / 3.7e-8 of DOP853, the l = 50 fit's MSE 6.3e-10 / 5.9e-10 against it."""
    from twin.evaluation.truth import DEFAULT_REFERENCE
    from twin.operator.bspline import SplineFitter

    loop = ClosedLoop.reference(preset)
    x0 = np.random.default_rng(12345).uniform(-1.0, 1.0, (1000, 12)) * PAPER_BOX
    t = np.linspace(0.0, 2.5, 251)
    ref = DEFAULT_REFERENCE.solve(loop.rhs_cf, x0, t, workers=2)
    ours = rk4(loop.rhs_cf, x0, t, substeps=4)
    assert np.abs(ours - ref).max() <= 5e-8
    fitter = SplineFitter.paper()
    assert np.mean((fitter.reconstruct(fitter.fit(ours)) - ref) ** 2) <= 1e-9


def test_batch_rows_are_independent():
    loop = ClosedLoop.reference()
    x0 = np.random.default_rng(2).uniform(-1, 1, (6, 12)) * PAPER_BOX
    t = np.linspace(0.0, 1.0, 11)
    batched = rk4(loop.rhs_cf, x0, t)
    single = np.concatenate([rk4(loop.rhs_cf, x0[i : i + 1], t) for i in range(6)])
    np.testing.assert_allclose(batched, single, atol=1e-13)


def test_invalid_arguments():
    rhs = ClosedLoop.reference().rhs_cf
    with pytest.raises(ConfigError, match="strictly increasing"):
        rk4(rhs, np.zeros((1, 12)), np.array([0.0, 1.0, 0.5]))
    with pytest.raises(ConfigError, match="substeps"):
        rk4(rhs, np.zeros((1, 12)), np.array([0.0, 1.0]), substeps=0)
    with pytest.raises(ConfigError, match="x0 must be"):
        rk4(rhs, np.zeros(12), np.array([0.0, 1.0]))
