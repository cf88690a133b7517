"""The reference closed loop: equilibrium, linearisation, stability, convergence, symmetry."""

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from twin.errors import ConfigError
from twin.frames import Setpoint, from_setpoint_frame, nearest_heading, to_setpoint_frame
from twin.state import PAPER_BOX
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.dynamics import DYNAMICS
from twin.vehicle.integrate import rk4
from twin.vehicle.lqr import hover_linearisation
from twin.vehicle.presets import REFERENCE_CONTROLLER, VehicleParams

PRESETS = sorted(DYNAMICS)


@pytest.fixture(scope="module", params=PRESETS)
def loop(request):
    return ClosedLoop.reference(request.param)


def _jacobian(f, x, eps=1e-6):
    cols = [(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)]
    return np.stack(cols, axis=1)


def test_hover_is_an_equilibrium(loop):
    np.testing.assert_allclose(loop.rhs(np.zeros(12)), 0.0, atol=1e-12)
    u = loop.control(np.zeros(12))
    np.testing.assert_allclose(u, [0.6 * 9.81, 0, 0, 0])


def test_hover_at_any_setpoint_is_an_equilibrium(loop):
    sp = Setpoint((3.0, -2.0, -5.0), 2.0)
    x = np.zeros(12)
    x[0:3], x[8] = sp.pos_ned_m, sp.yaw_rad
    np.testing.assert_allclose(loop.rhs(x, sp), 0.0, atol=1e-12)


def test_both_presets_share_the_hover_linearisation(loop):
    a, b = hover_linearisation(0.6, (9.169e-3, 9.169e-3, 1.0081e-2))
    jac = _jacobian(loop.rhs, np.zeros(12))
    np.testing.assert_allclose(jac, a - b @ loop.gain, atol=1e-6)
    np.testing.assert_allclose(loop.linearised(), a - b @ loop.gain)


def test_gain_solves_the_riccati_equation():
    a, b = hover_linearisation(REFERENCE_CONTROLLER.mass_kg, REFERENCE_CONTROLLER.inertia_kgm2)
    p = solve_continuous_are(a, b, np.eye(12), 100.0 * np.eye(4))
    k = ClosedLoop.reference().gain
    np.testing.assert_allclose(k, (b.T @ p) / 100.0, rtol=1e-6, atol=1e-9)


def test_closed_loop_is_stable_with_the_known_dominant_poles(loop):
    eig = np.linalg.eigvals(loop.linearised())
    assert np.all(eig.real < 0)
    dominant = eig[np.argmax(eig.real)]
    assert dominant.real == pytest.approx(-0.34, abs=0.01)
    assert abs(dominant.imag) == pytest.approx(0.22, abs=0.01)


def test_trajectories_from_the_box_converge(loop):
    x0 = np.random.default_rng(3).uniform(-1, 1, (20, 12)) * PAPER_BOX
    t = np.linspace(0.0, 40.0, 401)
    y = rk4(loop.rhs_cf, x0, t, substeps=10)
    assert np.all(np.isfinite(y))
    assert np.abs(y[:, -1]).max() < 1e-3
    # far from settled at the paper's horizon (poles at -0.34)
    assert np.abs(y[:, 25, :3]).max() > 0.1


def test_setpoint_closed_loop_is_the_reference_loop_in_relative_coordinates():
    loop = ClosedLoop.reference("rigid-body")
    sp = Setpoint((4.0, -3.0, -10.0), 2.5)
    e0 = np.random.default_rng(5).uniform(-0.5, 0.5, (6, 12)) * PAPER_BOX
    x0 = from_setpoint_frame(e0, sp)
    t = np.linspace(0.0, 2.5, 251)
    x = rk4(lambda s: loop.rhs_cf(s, sp), x0, t)
    e = rk4(loop.rhs_cf, e0, t)
    np.testing.assert_allclose(to_setpoint_frame(x, sp), e, atol=1e-9)


def test_yaw_error_is_continuous_so_the_loop_is_smooth():
    loop = ClosedLoop.reference()
    sp = Setpoint((0.0, 0.0, 0.0), np.pi - 0.1)
    x = np.zeros(12)
    x[8] = -np.pi + 0.1  # 2 pi - 0.2 behind the setpoint, as the state says
    x_far = np.zeros(12)
    x_far[8] = -(2 * np.pi - 0.2)
    np.testing.assert_allclose(loop.control(x, sp), loop.control(x_far), atol=1e-12)
    # the short way: the nearest representative of the setpoint's heading
    near = nearest_heading(sp, x[8])
    assert near.yaw_rad == pytest.approx(-np.pi - 0.1)
    x_small = np.zeros(12)
    x_small[8] = 0.2
    np.testing.assert_allclose(loop.control(x, near), loop.control(x_small), atol=1e-12)


@pytest.mark.parametrize("preset", PRESETS)
def test_half_turn_initial_conditions_do_not_chatter(preset):
    """ICs rotated by pi (the paper's augmentation) turn without chattering at +-pi.

    The plain model stays mildly tilted; the rigid body, whose Euler kinematics couple a fast yaw
    turn into roll and pitch, may tilt far (toward gimbal lock) for some of them, but wherever it
    stays below 1.2 rad the fixed-step RK4 agrees with the adaptive reference.
    """
    from twin.frames import rotate_about_z
    from twin.vehicle.integrate import solve_reference

    loop = ClosedLoop.reference(preset)
    x0 = rotate_about_z(np.random.default_rng(4).uniform(-1, 1, (40, 12)) * PAPER_BOX, np.pi)
    t = np.linspace(0.0, 2.5, 251)
    y = rk4(loop.rhs_cf, x0, t)
    tilt = np.abs(y[..., 6:8]).max(axis=(1, 2))
    if preset == "paper-plain":
        assert tilt.max() < 1.2
    calm = np.flatnonzero(tilt < 1.2)
    assert calm.size >= 20
    for i in calm[::4]:
        assert np.abs(y[i] - solve_reference(loop.rhs_cf, x0[i], t)).max() < 1e-6


def test_rotating_an_ic_is_not_a_symmetry():
    """Why rotated ICs must be simulated: the LQR drives yaw to 0 (docs/architecture.md §4)."""
    from twin.frames import rotate_about_z

    loop = ClosedLoop.reference()
    x0 = np.random.default_rng(9).uniform(-1, 1, (4, 12)) * PAPER_BOX
    t = np.linspace(0.0, 2.5, 251)
    base = rk4(loop.rhs_cf, x0, t)
    rotated = rk4(loop.rhs_cf, rotate_about_z(x0, np.pi / 2), t)
    assert np.abs(rotate_about_z(base, np.pi / 2)[..., :6] - rotated[..., :6]).max() > 0.1


def test_unknown_preset_lists_the_choices():
    with pytest.raises(ConfigError, match="rigid-body"):
        ClosedLoop.reference("bogus")


def test_invalid_vehicle_parameters():
    with pytest.raises(ConfigError, match="mass"):
        VehicleParams(mass_kg=-1.0)
    with pytest.raises(ConfigError, match="inertia"):
        VehicleParams(inertia_kgm2=(1.0, 0.0, 1.0))
