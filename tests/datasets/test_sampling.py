"""Initial-condition sampling, rotation augmentation and the --rotations parser."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.datasets.sampling import (
    PAPER_ROTATIONS,
    augment_rotations,
    parse_angle,
    parse_rotations,
    sample_initial_conditions,
)
from twin.errors import ConfigError
from twin.state import PAPER_BOX


def test_sampling_is_seeded_and_inside_the_box() -> None:
    a = sample_initial_conditions(500, seed=3)
    b = sample_initial_conditions(500, seed=3)
    c = sample_initial_conditions(500, seed=4)
    assert a.shape == (500, 12) and a.dtype == np.float64
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.abs(a) <= PAPER_BOX)
    # uniform over the whole box: each component reaches near both ends
    assert np.all(a.max(axis=0) > 0.9 * PAPER_BOX) and np.all(a.min(axis=0) < -0.9 * PAPER_BOX)


@pytest.mark.parametrize("n", [0, -1, 2.5])
def test_sampling_rejects_bad_counts(n: float) -> None:
    with pytest.raises(ConfigError):
        sample_initial_conditions(n)  # type: ignore[arg-type]


def test_paper_rotations() -> None:
    pi = math.pi
    assert (pi, -pi / 2, -pi / 4, -pi / 6, pi / 4, pi / 3, pi / 2) == PAPER_ROTATIONS


def test_augmentation_counts_layout_and_norms() -> None:
    base = sample_initial_conditions(7, seed=0)
    x0 = augment_rotations(base, PAPER_ROTATIONS)
    assert x0.shape == (7 * 8, 12)
    np.testing.assert_array_equal(x0[:7], base)
    for k, angle in enumerate(PAPER_ROTATIONS, start=1):
        block = x0[7 * k : 7 * (k + 1)]
        for sl in (slice(0, 2), slice(3, 5)):  # horizontal position and velocity
            np.testing.assert_allclose(
                np.linalg.norm(block[:, sl], axis=1), np.linalg.norm(base[:, sl], axis=1)
            )
        np.testing.assert_array_equal(
            block[:, [2, 5, 6, 7, 9, 10, 11]], base[:, [2, 5, 6, 7, 9, 10, 11]]
        )
        yaw_shift = np.angle(np.exp(1j * (block[:, 8] - base[:, 8] - angle)))
        np.testing.assert_allclose(yaw_shift, 0.0, atol=1e-12)
        assert np.all(np.abs(block[:, 8]) <= math.pi)
    assert augment_rotations(base, ()).shape == (7, 12)


def test_paper_rotations_turn_north_toward_east_by_hand() -> None:
    """Row k N + i is IC i rotated about +z (NED: down) by PAPER_ROTATIONS[k - 1], by hand."""
    base = np.zeros((1, 12))
    base[0, [0, 4, 8, 9, 10, 11]] = (1.0, 1.0, 0.3, 0.1, 0.2, 0.3)  # 1 m N, 1 m/s E, yaw 0.3
    x0 = augment_rotations(base, PAPER_ROTATIONS)
    r3 = math.sqrt(3) / 2
    expected = {  # angle: (x, y, vx, vy, yaw)
        math.pi: (-1.0, 0.0, 0.0, -1.0, 0.3 - math.pi),
        -math.pi / 2: (0.0, -1.0, 1.0, 0.0, 0.3 - math.pi / 2),
        -math.pi / 4: (math.sqrt(0.5), -math.sqrt(0.5), math.sqrt(0.5), math.sqrt(0.5),
                       0.3 - math.pi / 4),
        -math.pi / 6: (r3, -0.5, 0.5, r3, 0.3 - math.pi / 6),
        math.pi / 4: (math.sqrt(0.5), math.sqrt(0.5), -math.sqrt(0.5), math.sqrt(0.5),
                      0.3 + math.pi / 4),
        math.pi / 3: (0.5, r3, -r3, 0.5, 0.3 + math.pi / 3),
        math.pi / 2: (0.0, 1.0, -1.0, 0.0, 0.3 + math.pi / 2),
    }  # fmt: skip
    for k, angle in enumerate(PAPER_ROTATIONS, start=1):
        np.testing.assert_allclose(x0[k, [0, 1, 3, 4, 8]], expected[angle], atol=1e-12)
        np.testing.assert_array_equal(x0[k, 9:], [0.1, 0.2, 0.3])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("pi/4", math.pi / 4),
        ("-pi/2", -math.pi / 2),
        ("-3*pi/4", -3 * math.pi / 4),
        ("0.5", 0.5),
        ("(pi + 1) / 2", (math.pi + 1) / 2),
        (" 2 ", 2.0),
    ],
)
def test_parse_angle(text: str, expected: float) -> None:
    assert parse_angle(text) == pytest.approx(expected, rel=1e-15)


def test_parse_rotations_named_and_lists() -> None:
    assert parse_rotations("paper") == PAPER_ROTATIONS
    assert parse_rotations("none") == ()
    assert parse_rotations("pi/4, -pi/2,1.0") == pytest.approx((math.pi / 4, -math.pi / 2, 1.0))


@pytest.mark.parametrize(
    "text",
    ["", "foo", "pi/0", "__import__('os')", "pi**2", "1,,2", "0", "pi,-pi", "nan", "1e400", "True"],
)
def test_parse_rotations_rejects(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_rotations(text)
