"""Setpoint-relative frame and rotations about z."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.frames import Setpoint, from_setpoint_frame, rotate_about_z, to_setpoint_frame
from twin.rotations import euler_to_matrix
from twin.state import PAPER_BOX, wrap_angle

finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(finite, finite, finite, st.floats(-np.pi, np.pi), st.integers(0, 2**31 - 1))
def test_round_trip(px, py, pz, yaw, seed):
    sp = Setpoint((px, py, pz), yaw)
    x = np.random.default_rng(seed).uniform(-1, 1, (5, 12)) * PAPER_BOX
    back = from_setpoint_frame(to_setpoint_frame(x, sp), sp)
    np.testing.assert_allclose(back[:, :8], x[:, :8], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 8] - x[:, 8]), 0.0, atol=1e-9)
    np.testing.assert_allclose(back[:, 9:], x[:, 9:])


def test_relative_state_is_in_the_heading_frame():
    sp = Setpoint((1.0, 2.0, -3.0), np.pi / 2)
    x = np.zeros(12)
    x[0:3] = (1.0, 3.0, -3.0)  # 1 m east of the setpoint = straight ahead when facing east
    x[3:5] = (0.0, 2.0)
    x[8] = np.pi / 2 + 0.1
    e = to_setpoint_frame(x, sp)
    np.testing.assert_allclose(e[0:3], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(e[3:5], [2.0, 0.0], atol=1e-12)
    assert e[8] == pytest.approx(0.1)


def _hand_state(yaw: float) -> np.ndarray:
    """1 m north, moving 1 m/s east, yaw ``yaw``, small roll/pitch, body rates (0.1, 0.2, 0.3)."""
    return np.array([1.0, 0.0, -2.0, 0.0, 1.0, 0.5, 0.05, -0.02, yaw, 0.1, 0.2, 0.3])


@pytest.mark.parametrize(
    ("angle", "pos", "vel", "yaw"),
    [
        # NED: +z is down, so a positive rotation about z turns north toward east (clockwise
        # seen from above), the same sense in which yaw grows: north -> east, east -> south
        (np.pi / 2, (0.0, 1.0), (-1.0, 0.0), 0.3 + np.pi / 2),
        (-np.pi / 2, (0.0, -1.0), (1.0, 0.0), 0.3 - np.pi / 2),
        (np.pi, (-1.0, 0.0), (0.0, -1.0), 0.3 - np.pi),  # 0.3 + pi wrapped to (-pi, pi]
        (np.pi / 6, (np.sqrt(3) / 2, 0.5), (-0.5, np.sqrt(3) / 2), 0.3 + np.pi / 6),
    ],
)
def test_rotation_direction_by_hand(angle, pos, vel, yaw):
    r = rotate_about_z(_hand_state(0.3), angle)
    np.testing.assert_allclose(r[0:2], pos, atol=1e-12)
    np.testing.assert_allclose(r[3:5], vel, atol=1e-12)
    assert r[8] == pytest.approx(yaw, abs=1e-12)
    # altitude, vertical speed, roll, pitch and the body (FRD) rates do not change: the body
    # turns with the frame, so its rates about its own axes are the same
    np.testing.assert_array_equal(
        r[[2, 5, 6, 7, 9, 10, 11]], _hand_state(0.3)[[2, 5, 6, 7, 9, 10, 11]]
    )


def test_rotation_turns_the_nose_with_the_velocity():
    """Yaw 0, flying north along the nose; rotated +90 deg: flying east with the nose east."""
    x = np.zeros(12)
    x[3] = 2.0
    r = rotate_about_z(x, np.pi / 2)
    np.testing.assert_allclose(r[3:6], [0.0, 2.0, 0.0], atol=1e-12)
    nose_ned = euler_to_matrix(r[6:9])[:, 0]  # body x (forward) in NED
    np.testing.assert_allclose(nose_ned, [0.0, 1.0, 0.0], atol=1e-12)
    assert wrap_angle(r[8] - np.pi / 2) == pytest.approx(0.0, abs=1e-12)
    # yaw wraps: 3.0 rad + 90 deg = 4.570796 rad = 4.570796 - 2 pi = -1.712389 rad
    assert rotate_about_z(_hand_state(3.0), np.pi / 2)[8] == pytest.approx(-1.712389, abs=1e-6)


def test_rotation_preserves_norms_and_wraps_yaw():
    x = np.random.default_rng(0).uniform(-1, 1, (10, 12)) * PAPER_BOX
    r = rotate_about_z(x, np.pi)
    np.testing.assert_allclose(np.linalg.norm(r[:, :2], axis=1), np.linalg.norm(x[:, :2], axis=1))
    assert np.all(r[:, 8] > -np.pi) and np.all(r[:, 8] <= np.pi)
    np.testing.assert_allclose(r[:, 9:], x[:, 9:])


def test_wrap_angle():
    np.testing.assert_allclose(
        wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.5])), [np.pi, np.pi, np.pi, 0.5]
    )
    assert isinstance(wrap_angle(4.0), float)


def test_invalid_setpoint():
    with pytest.raises(ValueError, match="finite"):
        Setpoint((0.0, np.nan, 0.0), 0.0)
