"""B-spline basis: invariants as properties, and agreement with scipy."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from twin.errors import ConfigError
from twin.operator.bspline import (
    BSplineBasis,
    SplineFitter,
    clamped_uniform_knots,
    control_point_bounds,
    cox_de_boor,
)


@st.composite
def bases(draw):
    """Clamped bases with random degree, count and (non-uniform) interior knots."""
    degree = draw(st.integers(1, 5))
    n_ctrl = draw(st.integers(degree + 1, 30))
    horizon = draw(st.floats(0.1, 10.0))
    n_inner = n_ctrl - degree - 1
    inner = np.sort(draw(st.lists(st.floats(0.01, 0.99), min_size=n_inner, max_size=n_inner)))
    inner = np.unique(np.round(inner, 6)) * horizon
    knots = np.concatenate([np.zeros(degree + 1), inner, np.full(degree + 1, horizon)])
    return BSplineBasis(knots, degree)


def _times(basis, n=97):
    lo, hi = basis.domain
    return np.linspace(lo, hi, n)


@settings(max_examples=60, deadline=None)
@given(bases())
def test_partition_of_unity(basis):
    b = basis.design_matrix(_times(basis))
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(b >= -1e-15)


@settings(max_examples=60, deadline=None)
@given(bases())
def test_matches_scipy(basis):
    t = _times(basis)
    ours = basis.design_matrix(t)
    ref = BSpline.design_matrix(t, basis.knots, basis.degree).toarray()
    np.testing.assert_allclose(ours, ref, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(bases(), st.integers(0, 2**31 - 1))
def test_derivative_matches_scipy_and_finite_differences(basis, seed):
    ctrl = np.random.default_rng(seed).normal(size=(basis.n_ctrl, 2))
    lo, hi = basis.domain
    # away from knots, where the derivative of a low-degree spline may jump
    t = np.linspace(lo, hi, 53)[1:-1]
    t = t[np.min(np.abs(t[:, None] - basis.knots[None, :]), axis=1) > 1e-4 * (hi - lo)]
    ours = basis.evaluate_derivative(ctrl, t)
    ref = BSpline(basis.knots, ctrl, basis.degree).derivative()(t)
    np.testing.assert_allclose(ours, ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
    h = 1e-6 * (hi - lo)
    fd = (basis.evaluate(ctrl, t + h) - basis.evaluate(ctrl, t - h)) / (2 * h)
    np.testing.assert_allclose(ours, fd, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(ours).max()))


@settings(max_examples=40, deadline=None)
@given(bases())
def test_derivative_of_the_sum_is_zero(basis):
    d = basis.derivative_matrix(_times(basis))
    np.testing.assert_allclose(d.sum(axis=1), 0.0, atol=1e-9 * max(1.0, np.abs(d).max()))


@settings(max_examples=40, deadline=None)
@given(st.integers(4, 60), st.floats(0.5, 5.0), st.integers(0, 2**31 - 1))
def test_cubic_polynomial_is_reproduced_exactly(n_ctrl, horizon, seed):
    coeffs = np.random.default_rng(seed).uniform(-2, 2, size=(4, 3))
    t_fit = np.linspace(0, horizon, 4 * n_ctrl + 1)
    fitter = SplineFitter(BSplineBasis.clamped(n_ctrl, 3, horizon), t_fit)

    def poly(t):
        return np.stack([np.polyval(coeffs[:, j], t) for j in range(3)], axis=-1)

    ctrl = fitter.fit(poly(t_fit))
    t_new = np.random.default_rng(seed + 1).uniform(0, horizon, 50)
    np.testing.assert_allclose(fitter.basis.evaluate(ctrl, t_new), poly(t_new), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(bases(), st.integers(0, 2**31 - 1))
def test_bounds_contain_the_curve(basis, seed):
    ctrl = np.random.default_rng(seed).normal(size=(3, basis.n_ctrl, 4))
    lo, hi = control_point_bounds(ctrl)
    curve = basis.evaluate(ctrl, np.linspace(*basis.domain, 301))
    assert lo.shape == hi.shape == (3, 4)
    assert np.all(curve >= lo[:, None, :] - 1e-12)
    assert np.all(curve <= hi[:, None, :] + 1e-12)


def test_paper_knots_and_end_values():
    knots = clamped_uniform_knots(50, 3, 2.5)
    assert knots.shape == (54,)
    np.testing.assert_allclose(knots[3:-3], np.linspace(0, 2.5, 48))
    assert np.all(knots[:3] == 0) and np.all(knots[-3:] == 2.5)
    basis = BSplineBasis(knots, 3)
    ctrl = np.random.default_rng(0).normal(size=(50, 12))
    ends = basis.evaluate(ctrl, np.array([0.0, 2.5]))
    np.testing.assert_allclose(ends[0], ctrl[0], atol=1e-14)
    np.testing.assert_allclose(ends[1], ctrl[-1], atol=1e-14)


def test_batched_fit_is_one_matmul_per_batch():
    fitter = SplineFitter.paper()
    assert fitter.design.shape == (251, 50) and fitter.pinv.shape == (50, 251)
    y = np.random.default_rng(1).normal(size=(7, 251, 12))
    batched = fitter.fit(y)
    single = np.stack([fitter.fit(y[i]) for i in range(7)])
    np.testing.assert_allclose(batched, single, atol=1e-12)
    # least squares: the residual is orthogonal to the columns of the design matrix
    resid = y - fitter.reconstruct(batched)
    np.testing.assert_allclose(fitter.design.T @ resid, 0.0, atol=1e-10)


def test_cox_de_boor_degree_zero_is_the_indicator():
    knots = np.array([0.0, 1.0, 2.0, 3.0])
    b = cox_de_boor(knots, 0, np.array([0.0, 0.5, 1.0, 2.9, 3.0]))
    expected = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]], dtype=float)
    np.testing.assert_array_equal(b, expected)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: BSplineBasis.clamped(3, 3, 2.5), "at least 4 control points"),
        (lambda: BSplineBasis.clamped(10, -1, 2.5), "non-negative integer"),
        (lambda: BSplineBasis.clamped(10, 3, 0.0), "positive number of seconds"),
        (lambda: BSplineBasis(np.array([0, 0, 0, 0, 2, 1, 3, 3, 3, 3.0]), 3), "non-decreasing"),
        (lambda: BSplineBasis(np.array([0, 0, 0, 0, np.nan, 3, 3, 3, 3.0]), 3), "finite"),
        (lambda: BSplineBasis(np.zeros(8), 3), "non-empty interval"),
        (lambda: BSplineBasis(np.array([0, 0, 0, 0, 0, 1, 1, 1, 1.0]), 3), "repeat more"),
        (lambda: BSplineBasis(np.array([0, 1, 2.0]), 3), "at least 8 knots"),
    ],
)
def test_invalid_bases_are_refused_at_construction(make, match):
    with pytest.raises(ConfigError, match=match):
        make()


def test_invalid_evaluation_arguments():
    basis = BSplineBasis.clamped(10, 3, 1.0)
    with pytest.raises(ConfigError, match="lie in"):
        basis.design_matrix(np.array([1.5]))
    with pytest.raises(ConfigError, match="control points must be"):
        basis.evaluate(np.zeros((9, 2)), np.array([0.5]))
    with pytest.raises(ConfigError, match="do not determine"):
        SplineFitter(basis, np.linspace(0, 1, 5))
    with pytest.raises(ConfigError, match="samples must be"):
        SplineFitter(basis, np.linspace(0, 1, 50)).fit(np.zeros((49, 2)))


def test_pinned_fit_starts_exactly_at_the_initial_value():
    fitter = SplineFitter.paper()
    rng = np.random.default_rng(2)
    y = np.cumsum(rng.normal(size=(4, 251, 3)), axis=1) * 0.01
    x0 = y[:, 0] + 1e-3
    ctrl = fitter.fit(y, initial=x0)
    np.testing.assert_array_equal(ctrl[:, 0], x0)
    np.testing.assert_allclose(fitter.basis.evaluate(ctrl, np.array([0.0]))[:, 0], x0)
    # the rest is the least-squares solution given c_0: residual orthogonal to columns 1..l-1
    resid = y - fitter.reconstruct(ctrl)
    np.testing.assert_allclose(fitter.design[:, 1:].T @ resid, 0.0, atol=1e-10)
    with pytest.raises(ConfigError, match="initial must be"):
        fitter.fit(y, initial=x0[:2])
