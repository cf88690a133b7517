"""Setpoint-relative frame and rotations about z."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin.frames import Setpoint, from_setpoint_frame, rotate_about_z, to_setpoint_frame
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
