"""``twin.stream.setpoints``: targets as references over time."""

from __future__ import annotations

import math

import pytest

from twin.frames import Setpoint
from twin.geodesy import ned_to_geodetic
from twin.messages import ALT_MSL, ALT_RELATIVE, ALT_TERRAIN, GlobalPositionTarget, PositionTarget
from twin.stream.setpoints import (
    MOVING_TOL_M,
    accel_shapes,
    matches,
    resolve,
    same_target,
    target_value,
    toward_waypoint,
)
from twin.stream.targets import localise_target

NAN = math.nan
S = 1_000_000_000


def test_a_target_needs_a_position_or_velocity_component() -> None:
    assert target_value(PositionTarget(0, (NAN, NAN, NAN), 0.5)) is None
    assert target_value(PositionTarget(0, (math.inf, 0.0, 0.0), 0.5)) is None
    v = target_value(PositionTarget(0, (NAN, NAN, NAN), NAN, (1.0, NAN, 0.0)))
    assert v is not None and v.vel_ned_mps == (1.0, 0.0, 0.0) and v.moving


def test_held_targets_repeat_exactly_and_moving_ones_continue_their_line() -> None:
    held = target_value(PositionTarget(0, (1.0, 2.0, -3.0), 0.5))
    assert same_target(held, target_value(PositionTarget(S, (1.0, 2.0, -3.0), 0.5 + 2 * math.pi)))
    assert not same_target(held, target_value(PositionTarget(S, (1.0, 2.0 + 1e-3, -3.0), 0.5)))
    mov = target_value(PositionTarget(0, (0.0, 0.0, -10.0), 0.0, (2.0, 0.0, 0.0)))
    on_line = target_value(PositionTarget(S, (2.0 + 0.1, 0.0, -10.0), 0.0, (2.1, 0.0, 0.0)))
    jumped = target_value(PositionTarget(S, (2.0 + 3 * MOVING_TOL_M, 0.0, -10.0), 0.0, (2.0, 0, 0)))
    assert same_target(mov, on_line) and not same_target(mov, jumped)


def test_resolve_fills_absent_parts_from_the_vehicle_and_stops_when_stale() -> None:
    x0 = (5.0, 6.0, -7.0, 0, 0, 0, 0, 0, 1.25, 0, 0, 0)
    tv = target_value(PositionTarget(0, (NAN, 1.0, NAN), NAN, (0.0, 1.0, 0.0)))
    sp = resolve(tv, S, x0, stale_s=2.0)
    assert sp == Setpoint((5.0, 2.0, -7.0), 1.25, (0.0, 1.0, 0.0))
    late = resolve(tv, 5 * S, x0, stale_s=2.0)
    assert late == Setpoint((5.0, 3.0, -7.0), 1.25, (0.0, 0.0, 0.0))
    assert matches(tv, sp, S) and not matches(tv, Setpoint((5.0, 9.0, -7.0), 1.25), S)


def test_global_targets_map_through_the_origin() -> None:
    origin = (-15.84, -47.93, 1052.36)
    lat, lon, _ = ned_to_geodetic([30.0, -40.0, 0.0], origin)
    msl = GlobalPositionTarget(7, float(lat), float(lon), 1077.36, ALT_MSL, NAN, (1.0, 2.0, 3.0))
    local = localise_target(msl, origin)
    assert local.pos_ned_m == pytest.approx((30.0, -40.0, -25.0), abs=1e-6)
    assert local.vel_ned_mps == (1.0, 2.0, 3.0) and local.t_ns == 7
    rel = GlobalPositionTarget(7, float(lat), float(lon), 25.0, ALT_RELATIVE, 0.5)
    assert localise_target(rel, origin).pos_ned_m[2] == pytest.approx(-25.0)
    terrain = GlobalPositionTarget(7, float(lat), float(lon), 25.0, ALT_TERRAIN, 0.5)
    assert math.isnan(localise_target(terrain, origin).pos_ned_m[2])
    assert localise_target(msl, None) is None


def test_toward_waypoint_moves_from_the_vehicle_and_never_passes_the_waypoint() -> None:
    wp = Setpoint((30.0, 40.0, -10.0), 0.7)
    x0 = (0.0, 0.0, -10.0, 6.0, 8.0, 0.0, 0, 0, 0, 0, 0, 0)  # 10 m/s straight at it, 50 m away
    sp = toward_waypoint(wp, x0, horizon_s=2.5)
    assert sp.pos_ned_m == (0.0, 0.0, -10.0) and sp.yaw_rad == 0.7
    assert sp.vel_ned_mps == pytest.approx((6.0, 8.0, 0.0))
    close = (27.0, 36.0, -10.0, 6.0, 8.0, 0.0, 0, 0, 0, 0, 0, 0)  # 5 m left: 2 m/s at most
    assert math.hypot(*toward_waypoint(wp, close, 2.5).vel_ned_mps) == pytest.approx(2.0)
    away = (0.0, 0.0, -10.0, -6.0, -8.0, 0.0, 0, 0, 0, 0, 0, 0)  # flying away: no speed to it
    assert toward_waypoint(wp, away, 2.5).vel_ned_mps == (0.0, 0.0, 0.0)


def test_accel_shapes_integrate_a_fading_acceleration() -> None:
    """velocity' = acceleration and position' = velocity, numerically; inf is constant."""
    assert accel_shapes(2.0, math.inf) == (2.0, 2.0, 1.0)
    assert accel_shapes(0.0, 1.0) == (0.0, 0.0, 1.0)
    h = 1e-6
    for tau in (0.3, 1.0, 2.4):
        p0, v0, a0 = accel_shapes(tau, 1.0)
        p1, v1, _ = accel_shapes(tau + h, 1.0)
        assert (p1 - p0) / h == pytest.approx(v0, rel=1e-5)
        assert (v1 - v0) / h == pytest.approx(a0, rel=1e-5)
