"""Identifying a closed loop from windows: a known linear loop is recovered from its own
trajectories; the regenerated rows are that loop's trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from twin.datasets.identified import (
    FITTED_ROWS,
    IdentifiedLoop,
    identified_rows,
    identify_closed_loop,
    kinematic_rows,
)
from twin.errors import ConfigError
from twin.operator.bspline import BSplineBasis
from twin.vehicle.closed_loop import ClosedLoop

BASIS = BSplineBasis.clamped(50, 3, 2.5)


def _known_loop() -> np.ndarray:
    """The reference closed loop's linearisation with other gains: a loop to recover."""
    a = ClosedLoop.reference().linearised().copy()
    rows = list(FITTED_ROWS)
    a[rows] *= 0.6
    a[3, 3] = a[4, 4] = -0.4  # drag the reference vehicle does not have
    return a


def test_a_known_linear_loop_is_recovered_from_its_trajectories():
    truth = _known_loop()
    assert np.max(np.linalg.eigvals(truth).real) < 0
    loop = IdentifiedLoop(truth, {}, 0, 0.0, -1.0)
    _, ctrl = identified_rows(loop, 400, BASIS, 251, seed=1)
    prior = ClosedLoop.reference().linearised()
    got = identify_closed_loop(ctrl, BASIS, prior, ridge=1e-8)
    rows = list(FITTED_ROWS)
    assert np.abs(got.a[rows] - truth[rows]).max() < 0.02 * np.abs(truth[rows]).max()
    assert np.array_equal(np.delete(got.a, rows, axis=0), np.delete(kinematic_rows(), rows, axis=0))
    assert min(got.r2.values()) > 0.99 and got.slowest < 0
    assert not np.allclose(got.a[rows], prior[rows], atol=0.1)  # it moved off the prior


def test_without_information_the_fit_stays_at_the_prior():
    prior = ClosedLoop.reference().linearised()
    still = np.zeros((30, BASIS.n_ctrl, 12))  # a vehicle at rest at its setpoint says nothing
    got = identify_closed_loop(still, BASIS, prior)
    assert np.allclose(got.a[list(FITTED_ROWS)], prior[list(FITTED_ROWS)])


def test_regenerated_rows_are_the_loops_trajectories():
    a = _known_loop()
    x0, ctrl = identified_rows(IdentifiedLoop(a, {}, 0, 0.0, -1.0), 5, BASIS, 251, seed=2)
    assert np.array_equal(ctrl[:, 0], x0)
    t = np.array([0.7, 1.9])
    want = np.moveaxis(np.stack([expm(a * tk) @ x0.T for tk in t]), 2, 0)
    assert np.abs(BASIS.evaluate(ctrl, t) - want).max() < 1e-3


def test_bad_inputs_are_refused():
    prior = ClosedLoop.reference().linearised()
    with pytest.raises(ConfigError):
        identify_closed_loop(np.zeros((0, 50, 12)), BASIS, prior)
    with pytest.raises(ConfigError):
        identify_closed_loop(np.zeros((3, 50, 12)), BASIS, np.eye(3))
