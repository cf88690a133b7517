"""Foreign vehicles, their missions and the radio telemetry profile in the simulator; the default
path unchanged."""

import math
import time

import numpy as np
import pytest

from twin.errors import ConfigError
from twin.frames import Setpoint
from twin.messages import (
    Attitude,
    GlobalPosition,
    HighresImu,
    LocalPositionNed,
    PositionTarget,
)
from twin.simulator import (
    MISSIONS,
    TELEMETRY_PROFILES,
    Circle,
    Mission,
    SensorModel,
    default_mission,
    fly,
    make_mission,
    simulate_truth_ticks,
    telemetry_profile,
)
from twin.simulator.reference import mission_reference
from twin.simulator.truth import ticks_per_sample
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.dynamics import rigid_body
from twin.vehicle.fleet import get_vehicle

FOREIGN = ("px4-x500", "arducopter-heavy")


def _targets(flight):
    return [e.msg for e in flight.emissions if type(e.msg) is PositionTarget]


def _tilt(x):
    return np.arccos(np.clip(np.cos(x[:, 6]) * np.cos(x[:, 7]), -1, 1))


# --- the default path is unchanged ----------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 5])
def test_default_path_is_bit_identical_through_the_new_api(seed):
    old = fly(default_mission(seed, 30.0), seed=seed)
    for new in (
        fly(make_mission("default", seed, 30.0), vehicle="reference", sensors="rich", seed=seed),
        fly(default_mission(seed, 30.0), ClosedLoop.reference(), SensorModel(), seed=seed),
    ):
        assert np.array_equal(old.truth_x, new.truth_x)
        assert np.array_equal(old.truth_t_ns, new.truth_t_ns)
        assert old.emissions == new.emissions
        assert old.metadata == new.metadata
    assert "vehicle_name" not in old.metadata and "reference" not in old.metadata["mission"]
    targets = _targets(old)
    assert all(math.isnan(m.vel_ned_mps[0]) and math.isnan(m.yaw_rate_rps) for m in targets)


# --- truth of the fixed-rate path -----------------------------------------------------------


@pytest.mark.parametrize("name", FOREIGN)
@pytest.mark.parametrize("mission", ["held", "disturbance", "moving"])
def test_truth_accuracy_against_a_finer_step(name, mission):
    """RK4 once per 400 Hz tick against eight times finer, same controller ticks (ZOH)."""
    m = make_mission(mission, seed=1, duration_s=15.0)
    v = get_vehicle(name)
    coarse = simulate_truth_ticks(m, v, 100, substeps=1)
    fine = simulate_truth_ticks(m, v, 100, substeps=8)
    err = np.abs(coarse.x - fine.x).max(axis=0)
    print(name, mission, "max |coarse - fine| per component:", err.max())
    assert err[0:6].max() < 1e-7 and err.max() < 1e-6


def test_controller_rate_is_a_multiple_of_the_truth_rate():
    assert ticks_per_sample(400, 100) == 4
    assert ticks_per_sample(400, 120) == 4  # 480 Hz
    assert ticks_per_sample(400, 1000) == 1


def test_truth_acceleration_is_the_dynamics_under_the_held_input():
    m = make_mission("held", seed=2, duration_s=10.0)
    v = get_vehicle("px4-x500")
    t = simulate_truth_ticks(m, v, 100)
    # on unwrapped states (yaw wrapping does not change the acceleration)
    want = rigid_body(t.x.T, t.controls.T, v.vehicle)[3:6].T
    np.testing.assert_allclose(t.accel_ned_mps2, want, atol=1e-12)


# --- the missions on every vehicle ----------------------------------------------------------


@pytest.fixture(scope="module")
def flights():
    out = {}
    for name in FOREIGN:
        for mission in ("held", "moving", "circle", "disturbance"):
            out[name, mission] = fly(make_mission(mission, 3, 40.0), vehicle=name, seed=3)
    return out


@pytest.mark.parametrize("name", FOREIGN)
def test_held_mission_settles_at_each_target_with_limited_tilt(flights, name):
    f = flights[name, "held"]
    t_sp = [t for t, _ in f.setpoints] + [int(f.truth_t_ns[-1])]
    assert len(f.setpoints) >= 4
    for k in range(1, len(f.setpoints)):
        end = np.searchsorted(f.truth_t_ns, t_sp[k + 1]) - 1
        if (t_sp[k + 1] - t_sp[k]) < 8e9:
            continue
        sp = f.setpoints[k][1]
        assert np.linalg.norm(f.truth_x[end, 0:3] - sp.pos_ned_m) < 0.1, k
        assert abs(math.remainder(f.truth_x[end, 8] - sp.yaw_rad, 2 * math.pi)) < 0.02
    assert _tilt(f.truth_x).max() < math.radians(35.0)
    for m in _targets(f):  # a GUIDED go-to: position and yaw only
        active = [sp for t, sp in f.setpoints if t <= m.t_ns][-1]
        assert m.pos_ned_m == tuple(active.pos_ned_m)
        assert all(math.isnan(c) for c in (*m.vel_ned_mps, *m.acc_ned_mps2, m.yaw_rate_rps))


@pytest.mark.parametrize("name", FOREIGN)
def test_moving_mission_emits_a_moving_setpoint_and_the_vehicle_follows_it(flights, name):
    f = flights[name, "moving"]
    v = get_vehicle(name)
    targets = _targets(f)
    pos = np.array([m.pos_ned_m for m in targets])
    vel = np.array([m.vel_ned_mps for m in targets])
    acc = np.array([m.acc_ned_mps2 for m in targets])
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(acc))
    assert all(m.yaw_rate_rps == 0.0 for m in targets)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    assert speed.max() > 0.8 * v.trajectory.vel_xy  # it moves
    assert speed.max() <= v.trajectory.vel_xy * 1.01
    assert np.hypot(acc[:, 0], acc[:, 1]).max() <= v.trajectory.accel_xy * 1.01
    # consecutive targets: the position moves as the velocity says (5 Hz)
    t = np.array([m.t_ns for m in targets]) * 1e-9
    mid_v = 0.5 * (vel[1:] + vel[:-1])
    np.testing.assert_allclose(np.diff(pos, axis=0), mid_v * np.diff(t)[:, None], atol=0.02)
    # the vehicle tracks the reference
    truth = f.truth_at(np.array([m.t_ns for m in targets]))
    err = np.linalg.norm(truth[:, 0:3] - pos, axis=1)
    print(name, "tracking error p50/max:", np.median(err), err.max())
    assert np.median(err) < 0.15 and err.max() < 0.6


@pytest.mark.parametrize("name", FOREIGN)
def test_circle_mission_flies_round_the_circle(flights, name):
    f = flights[name, "circle"]
    c = make_mission("circle", 3, 40.0).circle
    late = f.truth_t_ns >= f.truth_t_ns[0] + 15e9
    x = f.truth_x[late]
    radius = np.hypot(x[:, 0] - c.center_ned_m[0], x[:, 1] - c.center_ned_m[1])
    assert np.abs(radius - c.radius_m).max() < 0.25
    np.testing.assert_allclose(np.hypot(x[:, 3], x[:, 4]), abs(c.speed_mps), atol=0.2)
    assert np.abs(x[:, 2] - c.center_ned_m[2]).max() < 0.1
    targets = _targets(f)
    assert all(np.isfinite(m.acc_ned_mps2).all() for m in targets)


@pytest.mark.parametrize("name", FOREIGN)
def test_disturbance_mission_kicks_and_recovers(flights, name):
    f = flights[name, "disturbance"]
    assert len(f.disturbances) >= 5
    sp = np.array(f.setpoints[0][1].pos_ned_m)
    for t_ns, dx in f.disturbances:
        k = int(np.searchsorted(f.truth_t_ns, t_ns))
        np.testing.assert_allclose(f.truth_x[k, 3:6] - f.truth_x[k - 1, 3:6], dx[3:6], atol=0.1)
        # recovered 4.5 s later (kicks are >= 5 s apart)
        j = min(k + 450, len(f.truth_t_ns) - 1)
        if j - k == 450:
            assert np.linalg.norm(f.truth_x[j, 0:3] - sp) < 0.25


def test_reference_vehicle_flies_moving_references_with_the_lqr():
    f = fly(make_mission("moving", 0, 30.0), vehicle="reference")
    assert f.metadata["controller"] == "lqr" and f.metadata["vehicle_name"] == "reference"
    targets = _targets(f)
    pos = np.array([m.pos_ned_m for m in targets])
    err = np.linalg.norm(f.truth_at(np.array([m.t_ns for m in targets]))[:, 0:3] - pos, axis=1)
    assert np.median(err) < 0.3
    with pytest.raises(ConfigError, match="rigid-body"):
        fly(make_mission("circle", 0, 5.0), ClosedLoop.reference("paper-plain"))


def test_metadata_names_the_vehicle_and_the_integrator(flights):
    md = flights["px4-x500", "moving"].metadata
    assert md["vehicle_name"] == "px4-x500" and md["controller"] == "px4"
    assert md["controller_rate_hz"] == 400
    assert md["vehicle"]["mass_kg"] == 2.0
    assert "RK4" in md["truth_integrator"] and "zero-order hold" in md["truth_integrator"]
    assert md["mission"]["reference"] == "waypoints"


def test_same_seed_is_bit_identical_on_a_foreign_vehicle():
    m = make_mission("disturbance", 4, 8.0)
    a = fly(m, vehicle="arducopter-heavy", sensors="radio", seed=2)
    b = fly(m, vehicle="arducopter-heavy", sensors="radio", seed=2)
    assert np.array_equal(a.truth_x, b.truth_x) and a.emissions == b.emissions


def test_sixty_second_flight_is_fast():
    """CPU time, not wall time (waits for a core do not count): ~2.5 s at load 3; 2x margin for
    the slowdown of a shared core."""
    t0, c0 = time.perf_counter(), time.process_time()
    fly(make_mission("moving", 0, 60.0), vehicle="px4-x500")
    cpu_s = time.process_time() - c0
    print(f"60 s px4-x500 moving mission: {time.perf_counter() - t0:.2f} s wall, {cpu_s:.2f} s CPU")
    assert cpu_s < 5.0


# --- missions and references ----------------------------------------------------------------


def test_mission_registry_and_errors():
    assert list(MISSIONS) == ["default", "held", "moving", "circle", "disturbance"]
    with pytest.raises(ConfigError, match="choose one of: default, held, moving"):
        make_mission("zigzag")
    x0 = np.zeros(12)
    with pytest.raises(ConfigError, match="unknown mission reference"):
        Mission(1.0, x0, ((0.0, Setpoint()),), reference="spiral")
    with pytest.raises(ConfigError, match="circle"):
        Mission(1.0, x0, ((0.0, Setpoint()),), reference="circle")
    with pytest.raises(ConfigError):
        Circle((0, 0, -10), -1.0, 2.0)


def test_missions_are_seeded():
    for name in ("held", "moving", "circle", "disturbance"):
        a, b = make_mission(name, 7, 30.0), make_mission(name, 7, 30.0)
        assert a.summary() == b.summary()
        assert a.summary() != make_mission(name, 8, 30.0).summary()


def test_held_reference_has_no_feed_forward_and_waypoints_do():
    m = make_mission("held", 0, 10.0)
    ref = mission_reference(m, get_vehicle("px4-x500").trajectory, 400, 4000)
    assert np.all(np.isnan(ref[:, 3:9])) and np.all(np.isnan(ref[:, 10]))
    assert np.all(np.isfinite(ref[:, [0, 1, 2, 9]]))
    m = make_mission("moving", 0, 10.0)
    ref = mission_reference(m, get_vehicle("px4-x500").trajectory, 400, 4000)
    assert np.all(np.isfinite(ref))
    np.testing.assert_allclose(ref[0, 0:3], m.setpoints[0][1].pos_ned_m)


def test_circle_reference_is_consistent():
    m = make_mission("circle", 1, 30.0)
    c = m.circle
    lim = get_vehicle("arducopter-heavy").trajectory
    hz = 400
    ref = mission_reference(m, lim, hz, 30 * hz)
    np.testing.assert_allclose(ref[0, 0:3], c.start_point(), atol=1e-12)
    r = np.hypot(ref[:, 0] - c.center_ned_m[0], ref[:, 1] - c.center_ned_m[1])
    np.testing.assert_allclose(r, c.radius_m, atol=1e-9)
    # velocity is the derivative of position, acceleration that of velocity
    np.testing.assert_allclose(np.gradient(ref[:, 0], 1 / hz)[1:-1], ref[1:-1, 3], atol=2e-3)
    np.testing.assert_allclose(np.gradient(ref[:, 3], 1 / hz)[1:-1], ref[1:-1, 6], atol=2e-2)
    assert np.hypot(ref[-1, 3], ref[-1, 4]) == pytest.approx(abs(c.speed_mps), abs=1e-6)


# --- the radio profile ----------------------------------------------------------------------


def test_radio_profile_rates_loss_and_latency():
    assert set(TELEMETRY_PROFILES) == {"rich", "radio"}
    assert telemetry_profile("rich") == SensorModel()
    with pytest.raises(ConfigError, match="rich, radio"):
        telemetry_profile("wifi")
    radio = telemetry_profile("radio")
    d = 120.0
    f = fly(make_mission("held", 0, d), vehicle="px4-x500", sensors="radio", seed=1)
    c = f.counts()
    hz = {name: c[f"{name}.emitted"] / d for name in ("LocalPositionNed", "GlobalPosition",
                                                      "Attitude", "PositionTarget")}  # fmt: skip
    print("radio rates:", hz)
    assert 1.0 <= hz["LocalPositionNed"] <= 4.1 and 1.0 <= hz["GlobalPosition"] <= 4.1
    assert 4.0 <= hz["Attitude"] <= 10.1
    assert 1.0 <= hz["PositionTarget"] <= 2.1
    assert c.get("HighresImu.emitted", 0) == 0 and c.get("AttitudeQuaternion.emitted", 0) == 0
    assert not any(type(e.msg) is HighresImu for e in f.emissions)
    share = c["dropped"] / c["emitted"]
    assert 0.015 < share < 0.05 and radio.drop_probability > SensorModel().drop_probability
    lat = np.array([e.arrival_ns - f.boot_unix_ns - e.msg.t_ns for e in f.emissions]) * 1e-9
    assert lat.min() >= radio.latency_s and lat.mean() > 2 * SensorModel().latency_s
    # no reordering within a stream on a serial radio link
    for cls in (Attitude, LocalPositionNed, GlobalPosition, PositionTarget):
        t = [e.msg.t_ns for e in f.emissions if type(e.msg) is cls]
        assert t == sorted(t)


def test_radio_profile_works_with_rate_scale_and_every_vehicle():
    import dataclasses

    scaled = dataclasses.replace(telemetry_profile("radio"), rate_scale=2)
    assert scaled.rates_hz()["ATTITUDE"] == 10
    for name in ("reference", *FOREIGN):
        f = fly(make_mission("circle", 0, 6.0), vehicle=name, sensors="radio")
        assert f.counts()["PositionTarget.emitted"] == 13
