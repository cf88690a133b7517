"""Euler / quaternion / matrix conversions: known rotations, round trips, the dynamics' R."""

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.rotations import euler_to_matrix, euler_to_quat, quat_to_euler, quat_to_matrix
from twin.vehicle.dynamics import rigid_body
from twin.vehicle.presets import REFERENCE_VEHICLE


def _random_euler(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_identity():
    np.testing.assert_allclose(euler_to_quat([0.0, 0.0, 0.0]), [1, 0, 0, 0])
    np.testing.assert_allclose(euler_to_matrix([0.0, 0.0, 0.0]), np.eye(3))


def test_known_yaw_quaternion_and_heading():
    q = euler_to_quat([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-15)
    # body x (forward) points east when heading 90 deg
    np.testing.assert_allclose(
        euler_to_matrix([0.0, 0.0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-15
    )


def test_matrix_is_rz_ry_rx():
    for r, p, y in _random_euler(20):
        np.testing.assert_allclose(euler_to_matrix([r, p, y]), _rz(y) @ _ry(p) @ _rx(r), atol=1e-14)


def test_round_trip_and_unit_norm():
    rpy = _random_euler(1000)
    q = euler_to_quat(rpy)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(quat_to_euler(q), rpy, atol=1e-9)
    np.testing.assert_allclose(quat_to_euler(-q), rpy, atol=1e-9)  # q and -q: same rotation


def test_quaternion_and_euler_give_the_same_matrix():
    rpy = _random_euler(200, seed=1)
    r_e = euler_to_matrix(rpy)
    np.testing.assert_allclose(quat_to_matrix(euler_to_quat(rpy)), r_e, atol=1e-14)
    eye = np.broadcast_to(np.eye(3), r_e.shape)
    np.testing.assert_allclose(r_e @ np.swapaxes(r_e, -1, -2), eye, atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(r_e), 1.0, atol=1e-13)


def test_unnormalised_quaternion_is_normalised():
    q = 3.0 * euler_to_quat([0.1, -0.2, 0.3])
    np.testing.assert_allclose(quat_to_euler(q), [0.1, -0.2, 0.3], atol=1e-12)


def test_matrix_agrees_with_rigid_body_thrust_direction():
    """The dynamics' thrust direction R e3 is the matrix's third column."""
    rpy = _random_euler(50, seed=2)
    s = np.zeros((12, rpy.shape[0]))
    s[6:9] = rpy.T
    thrust = 2.0
    u = np.zeros((4, rpy.shape[0]))
    u[0] = thrust
    vdot = rigid_body(s, u, REFERENCE_VEHICLE)[3:6].T
    expected = -thrust / REFERENCE_VEHICLE.mass_kg * euler_to_matrix(rpy)[:, :, 2]
    expected[:, 2] += REFERENCE_VEHICLE.gravity_mps2
    np.testing.assert_allclose(vdot, expected, atol=1e-12)


def test_shapes_are_validated():
    with pytest.raises(ConfigError, match="last dimension of 3"):
        euler_to_quat([0.0, 1.0])
    with pytest.raises(ConfigError, match="last dimension of 4"):
        quat_to_euler([1.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="non-zero"):
        quat_to_euler([0.0, 0.0, 0.0, 0.0])
    assert euler_to_quat(np.zeros((2, 5, 3))).shape == (2, 5, 4)
