"""Missions: the default schedule's shape, its scaling with duration, and validation."""

import json
import math

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.frames import Setpoint, to_setpoint_frame
from twin.simulator import Mission, default_mission
from twin.simulator.mission import (
    HOLD_S,
    KICK_RATE_RPS,
    KICK_VELOCITY_MPS,
    LARGE_HORIZONTAL_STEP_M,
    LARGE_YAW_STEP_RAD,
    MISSION_GRID_HZ,
    SMALL_HORIZONTAL_STEP_M,
    SMALL_VERTICAL_STEP_M,
    SMALL_YAW_STEP_RAD,
)
from twin.state import PAPER_BOX, wrap_angle


def _steps(m):
    """Per setpoint change: (horizontal m, vertical m, |yaw| rad)."""
    out = []
    for (_, a), (_, b) in zip(m.setpoints[:-1], m.setpoints[1:], strict=True):
        d = np.subtract(b.pos_ned_m, a.pos_ned_m)
        out.append((math.hypot(d[0], d[1]), abs(d[2]), abs(wrap_angle(b.yaw_rad - a.yaw_rad))))
    return np.array(out)


def test_default_mission_starts_with_station_keeping_inside_half_the_box():
    for seed in range(5):
        m = default_mission(seed)
        t0, sp0 = m.setpoints[0]
        assert t0 == 0.0
        e0 = to_setpoint_frame(m.initial_state, sp0)
        assert np.all(np.abs(e0) <= 0.5 * PAPER_BOX + 1e-12)
        assert np.any(np.abs(e0) > 0.1 * PAPER_BOX)  # perturbed, not at rest
        assert -np.pi < m.initial_state[8] <= np.pi


def test_default_mission_schedule_for_one_minute():
    m = default_mission(seed=3, duration_s=60.0)
    times = np.array([t for t, _ in m.setpoints])
    holds = np.diff(times)
    assert np.all(holds >= HOLD_S[0] - 0.01) and np.all(holds <= HOLD_S[1] + 0.01)
    assert 60.0 - times[-1] <= HOLD_S[1]
    on_grid = np.abs(times * MISSION_GRID_HZ - np.round(times * MISSION_GRID_HZ))
    assert np.all(on_grid < 1e-6)
    steps = _steps(m)
    large_pos = np.isclose(steps[:, 0], LARGE_HORIZONTAL_STEP_M)
    large_yaw = np.isclose(steps[:, 2], LARGE_YAW_STEP_RAD)
    assert large_pos.sum() == 1 and large_yaw.sum() == 1
    small = ~(large_pos | large_yaw)
    assert np.all(steps[small, 0] <= SMALL_HORIZONTAL_STEP_M[1] + 1e-9)
    assert np.all(steps[small, 0] >= SMALL_HORIZONTAL_STEP_M[0] - 1e-9)
    assert np.all(steps[small, 1] <= SMALL_VERTICAL_STEP_M + 1e-9)
    assert np.all(steps[small, 2] <= SMALL_YAW_STEP_RAD + 1e-9)
    assert len(m.disturbances) == 1
    _, dx = m.disturbances[0]
    assert np.linalg.norm(dx[3:5]) == pytest.approx(KICK_VELOCITY_MPS)
    assert np.linalg.norm(dx[9:12]) == pytest.approx(KICK_RATE_RPS)
    assert np.all(dx[[0, 1, 2, 6, 7, 8]] == 0.0)


def test_default_mission_scales_to_ten_minutes():
    m = default_mission(seed=1, duration_s=600.0)
    times = np.array([t for t, _ in m.setpoints])
    assert 600.0 - times[-1] <= HOLD_S[1]  # waypoints keep coming
    assert len(m.setpoints) - 1 >= 600.0 / HOLD_S[1]
    steps = _steps(m)
    assert np.isclose(steps[:, 0], LARGE_HORIZONTAL_STEP_M).sum() == 10
    assert np.isclose(steps[:, 2], LARGE_YAW_STEP_RAD).sum() == 10
    kicks = np.array([t for t, _ in m.disturbances])
    assert len(kicks) == 10 and np.all(np.diff(kicks) > 0)
    for b in range(10):
        assert np.any((kicks >= 60 * b) & (kicks < 60 * (b + 1)))
    pos = np.array([sp.pos_ned_m for _, sp in m.setpoints])
    assert np.all((-pos[:, 2] >= 5.0 - 1e-9) & (-pos[:, 2] <= 20.0 + 1e-9))
    assert np.all(np.hypot(pos[:, 0], pos[:, 1]) <= 25.0 + LARGE_HORIZONTAL_STEP_M)


def test_short_missions_still_get_a_disturbance():
    m = default_mission(seed=0, duration_s=4.0)
    assert len(m.setpoints) == 1 and len(m.disturbances) == 1
    assert 0.0 < m.disturbances[0][0] < 4.0


def test_default_mission_is_deterministic_and_seed_dependent():
    a, b, c = default_mission(7), default_mission(7), default_mission(8)
    assert a.summary() == b.summary()
    assert a.summary() != c.summary()


def test_summary_is_json():
    text = json.dumps(default_mission(0).summary(), allow_nan=False)
    assert "setpoints" in text


def test_setpoint_at():
    m = default_mission(0)
    (_, sp0), (t1, sp1) = m.setpoints[0], m.setpoints[1]
    assert m.setpoint_at(0.0) == sp0
    assert m.setpoint_at(t1 - 1e-6) == sp0
    assert m.setpoint_at(t1) == sp1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"duration_s": 0.0}, "positive"),
        ({"duration_s": float("nan")}, "positive"),
        ({"initial_state": np.zeros(11)}, "12 finite"),
        ({"initial_state": np.full(12, np.inf)}, "12 finite"),
        ({"setpoints": ()}, "at least one setpoint"),
        ({"setpoints": ((1.0, Setpoint()),)}, "t = 0"),
        ({"setpoints": ((0.0, Setpoint()), (2.0, Setpoint()), (2.0, Setpoint()))}, "increasing"),
        ({"setpoints": ((0.0, Setpoint()), (12.0, Setpoint()))}, r"\[0, 10.0\)"),
        ({"setpoints": ((0.0, (0.0, 0.0, 0.0)),)}, "Setpoint"),
        ({"disturbances": ((1.0, np.eye(12)[0]),)}, "only change velocity"),
        ({"disturbances": ((11.0, np.eye(12)[3]),)}, r"\[0, 10.0\)"),
        ({"disturbances": ((2.0, np.eye(12)[3]), (1.0, np.eye(12)[3]))}, "non-decreasing"),
    ],
)
def test_mission_validation(kwargs, match):
    base = {
        "duration_s": 10.0,
        "initial_state": np.zeros(12),
        "setpoints": ((0.0, Setpoint()),),
        "disturbances": (),
    }
    with pytest.raises(ConfigError, match=match):
        Mission(**{**base, **kwargs})


def test_default_mission_validates_duration():
    with pytest.raises(ConfigError, match="positive"):
        default_mission(0, duration_s=-1.0)
    with pytest.raises(ConfigError, match="non-negative integer"):
        default_mission(-3)


def test_mission_arrays_are_read_only():
    m = default_mission(0)
    with pytest.raises(ValueError, match="read-only"):
        m.initial_state[0] = 1.0
