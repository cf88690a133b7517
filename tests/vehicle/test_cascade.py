"""Foreign vehicles' controllers: the PX4-style and ArduPilot-style cascades, the jerk-limited
shaping, the vehicle registry."""

import dataclasses
import math

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.frames import Setpoint
from twin.simulator.characterise import step_response
from twin.simulator.mission import Mission
from twin.simulator.truth import simulate_truth_ticks
from twin.vehicle import fleet
from twin.vehicle.cascade import (
    REF_DIM,
    ArduCopterCascade,
    ArduCopterGains,
    Px4Cascade,
    Px4Gains,
    q_dcm_z,
    rigid_body_py,
)
from twin.vehicle.dynamics import rigid_body
from twin.vehicle.fleet import VEHICLES, ForeignVehicle, get_vehicle
from twin.vehicle.shaping import JerkLimitedGenerator, MotionLimits, sqrt_controller

FOREIGN = ("px4-x500", "arducopter-heavy")


def _hover(pos=(0.0, 0.0, -10.0), yaw=0.0):
    x = np.zeros(12)
    x[0:3], x[8] = pos, yaw
    return x


def _held_ref(pos=(0.0, 0.0, -10.0), yaw=0.0):
    return [*pos, *[math.nan] * 6, yaw, math.nan]


def _fly(vehicle, setpoints, duration=12.0, x0=None, kicks=(), rate=100):
    x0 = _hover(setpoints[0][1].pos_ned_m, setpoints[0][1].yaw_rad) if x0 is None else x0
    m = Mission(duration, x0, tuple(setpoints), tuple(kicks))
    return simulate_truth_ticks(m, vehicle, rate)


# --- plain-float helpers agree with the core -------------------------------------------------


def test_rigid_body_py_matches_the_core_dynamics():
    rng = np.random.default_rng(0)
    v = fleet.X500
    for _ in range(20):
        x, u = rng.normal(size=12), rng.normal(size=4) + np.array([20.0, 0, 0, 0])
        got = rigid_body_py(x.tolist(), u.tolist(), v.mass_kg, v.gravity_mps2, v.inertia_kgm2)
        want = rigid_body(x[:, None], u[:, None], v)[:, 0]
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)


# --- hover, steps, limits -------------------------------------------------------------------


@pytest.mark.parametrize("name", FOREIGN)
def test_cascade_hovers_at_its_setpoint_with_thrust_mg(name):
    v = get_vehicle(name)
    x, ref = _hover(yaw=0.7), _held_ref(yaw=0.7)
    st = v.controller.init(x.tolist(), ref)
    for _ in range(5):
        u = v.controller.step(st, x.tolist(), ref, 1.0 / v.controller_rate_hz)
        assert u[0] == pytest.approx(v.vehicle.mass_kg * v.vehicle.gravity_mps2, rel=1e-12)
        np.testing.assert_allclose(u[1:], 0.0, atol=1e-12)
    truth = _fly(v, [(0.0, Setpoint((0, 0, -10), 0.7))], duration=5.0)
    np.testing.assert_allclose(truth.x, np.broadcast_to(_hover(yaw=0.7), truth.x.shape), atol=1e-9)


@pytest.mark.parametrize("name", FOREIGN)
def test_two_metre_step_settles_with_limited_tilt(name):
    r = step_response(name, 2.0)
    print(r)
    assert r.settling_s < 10.0
    assert r.overshoot_pct < 25.0
    assert r.peak_tilt_deg < 30.0


def test_px4_large_step_respects_velocity_and_tilt_limits():
    v = get_vehicle("px4-x500")
    gains = v.controller.gains
    t = _fly(v, [(0.0, Setpoint((0, 0, -10), 0.0)), (1.0, Setpoint((25, 10, -14), 0.0))], 20.0)
    speed_xy = np.hypot(t.x[:, 3], t.x[:, 4])
    tilt = np.arccos(np.cos(t.x[:, 6]) * np.cos(t.x[:, 7]))
    assert speed_xy.max() <= 1.1 * gains.vel_max_xy  # the setpoint is limited; PID overshoot
    assert (-t.x[:, 5]).max() <= 1.05 * gains.vel_max_up
    assert tilt.max() <= gains.tilt_max_rad + 0.05
    np.testing.assert_allclose(t.x[-1, 0:3], (25, 10, -14), atol=0.05)
    thrust = t.controls[:, 0]
    t_max = gains.thrust_to_weight * v.vehicle.mass_kg * v.vehicle.gravity_mps2
    assert thrust.max() <= t_max + 1e-9 and thrust.min() >= gains.thrust_min_frac * t_max - 1e-9


def test_arducopter_shapes_a_jump_within_its_limits():
    v = get_vehicle("arducopter-heavy")
    lim = v.controller.gains.shaping
    t = _fly(v, [(0.0, Setpoint((0, 0, -10), 0.0)), (1.0, Setpoint((20, -8, -12), 0.0))], 20.0)
    speed_xy = np.hypot(t.x[:, 3], t.x[:, 4])
    tilt = np.arccos(np.cos(t.x[:, 6]) * np.cos(t.x[:, 7]))
    assert speed_xy.max() <= 1.1 * lim.vel_xy  # the shaped target's limit, plus tracking error
    assert tilt.max() <= v.controller.gains.angle_max_rad + 0.02
    np.testing.assert_allclose(t.x[-1, 0:3], (20, -8, -12), atol=0.05)


@pytest.mark.parametrize("name", FOREIGN)
def test_heading_change_turns_the_short_way_across_pi(name):
    v = get_vehicle(name)
    sp0, sp1 = Setpoint((0, 0, -10), 3.0), Setpoint((0, 0, -10), -3.0)  # 0.28 rad apart
    t = _fly(v, [(0.0, sp0), (0.5, sp1)], 8.0)
    yaw = np.unwrap(t.x[:, 8])
    assert yaw.max() < 3.0 + 0.35 + 0.05 and yaw.min() > 3.0 - 0.05  # went up through pi
    assert abs(math.remainder(t.x[-1, 8] + 3.0, 2 * math.pi)) < 0.01
    np.testing.assert_allclose(t.x[-1, 0:3], (0, 0, -10), atol=0.01)


@pytest.mark.parametrize("name", FOREIGN)
def test_kick_is_rejected(name):
    v = get_vehicle(name)
    kick = np.zeros(12)
    kick[3:6], kick[9:12] = (2.0, -1.0, 0.5), (3.0, -2.0, 1.0)
    t = _fly(v, [(0.0, Setpoint((0, 0, -10), 0.0))], 10.0, kicks=((1.0, kick),))
    assert np.abs(t.x[:, 9:12]).max() > 2.0
    np.testing.assert_allclose(t.x[-1, 0:3], (0, 0, -10), atol=0.05)
    assert np.linalg.norm(t.x[-1, 3:6]) < 0.05


def test_feed_forward_reduces_tracking_error_on_a_moving_reference():
    """The same ramp, with and without velocity/acceleration feed-forward: the cascade lags
    less with it."""
    v = get_vehicle("px4-x500")
    c = v.controller
    dt = 1.0 / c.rate_hz
    errs = {}
    for ff in (True, False):
        x = _hover().tolist()
        ref0 = _held_ref()
        st = c.init(x, ref0)
        worst = 0.0
        for k in range(int(8.0 / dt)):
            t = k * dt
            vel = min(t, 2.0)  # ramp to 2 m/s north
            pos = 0.5 * t * t if t < 2.0 else 2.0 + 2.0 * (t - 2.0)
            acc = 1.0 if t < 2.0 else 0.0
            ref = [pos, 0.0, -10.0, *((vel, 0.0, 0.0, acc, 0.0, 0.0) if ff else [math.nan] * 6),
                   0.0, math.nan]  # fmt: skip
            u = c.step(st, x, ref, dt)
            from twin.vehicle.cascade import rk4_step_py

            x = rk4_step_py(x, u, dt, v.vehicle)
            if t > 4.0:
                worst = max(worst, abs(x[0] - pos))
        errs[ff] = worst
    print(errs)
    assert errs[True] < 0.2 * errs[False]
    assert errs[True] < 0.1


def test_controller_state_snapshot_is_a_copy():
    v = get_vehicle("arducopter-heavy")
    st = v.controller.init(_hover().tolist(), _held_ref())
    snap = st.snapshot()
    st.vel_int[0] = 1.0
    assert snap["vel_int"][0] == 0.0


def test_px4_attitude_setpoint_points_thrust_along_the_demand():
    """A pure horizontal velocity error tilts the body z axis against the demanded acceleration."""
    c = Px4Cascade(fleet.X500, Px4Gains(), 400)
    x = _hover()
    x[3] = -1.0  # moving south, setpoint holds: accelerate north
    st = c.init(x.tolist(), _held_ref())
    u = c.step(st, x.tolist(), _held_ref(), 0.0025)
    assert u[2] < 0.0  # nose-down pitch torque (pitch < 0 accelerates north)
    assert u[0] > fleet.X500.mass_kg * 9.81  # tilted: more thrust to hold altitude
    assert q_dcm_z([1.0, 0.0, 0.0, 0.0]) == [0.0, 0.0, 1.0]


# --- shaping and the trajectory generator ---------------------------------------------------


def test_sqrt_controller_is_linear_then_square_root_and_continuous():
    p, lim = 2.0, 4.0
    linear_dist = lim / p**2
    assert sqrt_controller(0.5 * linear_dist, p, lim, 0.0) == pytest.approx(0.5 * linear_dist * p)
    eps = 1e-9
    assert sqrt_controller(linear_dist + eps, p, lim, 0.0) == pytest.approx(
        sqrt_controller(linear_dist - eps, p, lim, 0.0), abs=1e-6
    )
    assert sqrt_controller(10.0, p, lim, 0.0) == pytest.approx(math.sqrt(2 * lim * (10 - 0.5)))
    assert sqrt_controller(-10.0, p, lim, 0.0) == -sqrt_controller(10.0, p, lim, 0.0)
    assert sqrt_controller(0.01, 100.0, 0.0, 0.01) == pytest.approx(1.0)  # no overshoot in dt


LIMITS = MotionLimits(
    vel_xy=4.0, accel_xy=3.0, jerk=4.0, vel_up=2.0, vel_down=1.5, accel_up=3.0, accel_down=2.0
)


@pytest.mark.parametrize("goal", [(12.0, -5.0, -10.0), (1.0, 0.5, -10.0), (3.0, 3.0, -16.0),
                                  (0.0, 0.0, -4.0)])  # fmt: skip
def test_generator_respects_its_limits_and_reaches_the_waypoint(goal):
    dt = 1.0 / 400
    gen = JerkLimitedGenerator(LIMITS, dt, (0.0, 0.0, -10.0))
    rows = [[*gen.pos, *gen.vel, *gen.accel]]
    for _ in range(int(25.0 / dt)):
        p, v, a = gen.step(goal)
        rows.append([*p, *v, *a])
    r = np.array(rows)
    jerk = np.diff(r[:, 6:9], axis=0) / dt
    assert np.hypot(jerk[:, 0], jerk[:, 1]).max() <= LIMITS.jerk * (1 + 1e-9)
    assert np.abs(jerk[:, 2]).max() <= LIMITS.jerk * (1 + 1e-9)
    assert np.hypot(r[:, 6], r[:, 7]).max() <= LIMITS.accel_xy * 1.01
    assert r[:, 8].max() <= LIMITS.accel_down * 1.01 and -r[:, 8].max() <= LIMITS.accel_up * 1.01
    assert np.hypot(r[:, 3], r[:, 4]).max() <= LIMITS.vel_xy * 1.01
    assert r[:, 5].max() <= LIMITS.vel_down * 1.01 and (-r[:, 5]).max() <= LIMITS.vel_up * 1.01
    np.testing.assert_allclose(r[-1, 0:3], goal, atol=1e-3)
    np.testing.assert_allclose(r[-1, 3:9], 0.0, atol=1e-3)
    # no overshoot past the goal along the leg
    start = np.array([0.0, 0.0, -10.0])
    leg = np.asarray(goal) - start
    along = (r[:, 0:3] - start) @ leg / (leg @ leg)
    assert along.max() <= 1.0 + 0.002 / np.linalg.norm(leg)  # at most 2 mm past it


def test_motion_limits_must_be_positive():
    with pytest.raises(ConfigError, match="jerk"):
        dataclasses.replace(LIMITS, jerk=0.0)


# --- the registry ---------------------------------------------------------------------------


def test_registry_lists_the_valid_names():
    assert set(VEHICLES) >= {"reference", *FOREIGN}
    with pytest.raises(ConfigError, match="px4-x500") as err:
        get_vehicle("nope")
    assert "arducopter-heavy" in str(err.value) and "reference" in str(err.value)


def test_presets_differ_from_the_reference_in_mass_inertia_and_controller():
    ref = get_vehicle("reference")
    for name in FOREIGN:
        v = get_vehicle(name)
        assert isinstance(v, ForeignVehicle) and v.name == name
        assert v.vehicle.mass_kg >= 2.0 > ref.vehicle.mass_kg
        assert min(v.vehicle.inertia_kgm2) > max(ref.vehicle.inertia_kgm2)
    assert isinstance(get_vehicle("px4-x500").controller, Px4Cascade)
    assert isinstance(get_vehicle("arducopter-heavy").controller, ArduCopterCascade)
    assert get_vehicle("arducopter-heavy").vehicle.mass_kg == pytest.approx(3.5)


def test_gains_are_checked():
    with pytest.raises(ConfigError):
        Px4Gains(tilt_max_rad=2.0)
    with pytest.raises(ConfigError):
        ArduCopterGains(thrust_to_weight=0.9)


def test_with_rate_changes_the_controller_rate_only():
    v = get_vehicle("px4-x500").with_rate(1000)
    assert v.controller_rate_hz == 1000 and v.vehicle == fleet.X500
    with pytest.raises(ConfigError):
        v.with_rate(0)
    assert REF_DIM == 11
