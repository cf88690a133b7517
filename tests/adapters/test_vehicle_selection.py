"""Only the vehicle feeds the twin: ground stations, gimbals and other vehicles on the same link
are passed through, never fused (``twin.stream.vehicles``, applied by every MAVLink source)."""

from __future__ import annotations

import math

import pytest

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.tlog import TlogWriter
from twin.adapters.sources import open_source
from twin.errors import ConfigError
from twin.messages import Attitude
from twin.simulator import default_mission, fly
from twin.stream.estimator import KalmanEstimator
from twin.stream.vehicles import VehicleSelector


def _write(path, streams) -> None:
    """``streams``: (encoder, [(arrival_ns, record or pymavlink message), ...]); written to
    one tlog in arrival order, each through its own (sysid, compid) encoder."""
    rows = [(t, i, enc, msg) for i, (enc, items) in enumerate(streams) for t, msg in items]
    rows.sort(key=lambda r: (r[0], r[1]))
    with TlogWriter(path) as log:
        for t, _, enc, msg in rows:
            log.write(enc.pack(msg).get_msgbuf(), t)


def _flight_items(flight):
    return [(e.arrival_ns, e.msg) for e in flight.emissions if not e.dropped]


def _estimates(path, vehicle=1, **options):
    """The estimates of one filter over the records of system ``vehicle``, and the stats; every
    record the source admits must come from a vehicle (system 1 or 2, component 1)."""
    est = KalmanEstimator()
    state, out = est.init(), []
    with open_source(path, truth=False, **options) as src:
        for item in src:
            if item.record is None:
                continue
            assert (item.key.sysid, item.key.compid) in ((1, 1), (2, 1))
            if item.key.sysid == vehicle:
                state, e = est.step(state, item.record)
                if e is not None:
                    out.append((e.t_ns, tuple(e.x.tolist())))
    return out, src.stats


@pytest.fixture(scope="module")
def flights():
    return fly(default_mission(0, 12.0), seed=0), fly(default_mission(1, 12.0), seed=1)


def test_a_second_vehicle_a_ground_station_and_a_gimbal_do_not_change_the_estimates(
    tmp_path, flights
):
    a, b = flights
    t0 = a.emissions[0].arrival_ns
    gcs = MavlinkEncoder(255, 190)
    gcs_beats = [
        (t0 + k * 10**9, mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)) for k in range(12)
    ]
    gimbal = MavlinkEncoder(1, 154)
    gimbal_items = [
        (t0 + k * 10**8, Attitude(k * 10**8, (1.0, -1.0, 2.0), (3.0, 3.0, 3.0))) for k in range(120)
    ]
    gimbal_beats = [
        (t0 + k * 10**9 + 5, mavlink.MAVLink_heartbeat_message(26, 8, 0, 0, 4, 3))
        for k in range(12)
    ]
    alone, merged = tmp_path / "alone.tlog", tmp_path / "merged.tlog"
    _write(alone, [(MavlinkEncoder(1, 1), _flight_items(a))])
    _write(
        merged,
        [
            (MavlinkEncoder(1, 1), _flight_items(a)),
            (MavlinkEncoder(2, 1), _flight_items(b)),
            (gcs, gcs_beats),
            (gimbal, gimbal_items + gimbal_beats),
        ],
    )
    want, stats_alone = _estimates(alone)
    got, stats = _estimates(merged)
    assert len(want) > 500 and got == want  # the same estimates, bit for bit
    assert stats.vehicles == 2 and stats.followed_sysid == 1
    assert stats.vehicle_types == {"1:1": 2, "2:1": 2}  # two quadrotors; the GCS, gimbal: none
    assert stats.by_component["255:190"] == 12 and stats.by_component["1:154"] == 132
    assert sum(stats.by_component.values()) == stats.messages
    assert stats.other_components >= len(gimbal_items)  # vehicle 2's messages are used now
    assert stats_alone.vehicles == 1 and stats_alone.other_components == 0
    # the other vehicle, asked for by its system id, gives its own estimates
    b_path = tmp_path / "b.tlog"
    _write(b_path, [(MavlinkEncoder(2, 1), _flight_items(b))])
    want_b, _ = _estimates(b_path, vehicle=2)
    got_b, _ = _estimates(merged, vehicle=2)  # every vehicle is admitted, each its own
    assert got_b == want_b
    only_b, stats_b = _estimates(merged, vehicle=2, sysid=2)  # or only the one asked for
    assert only_b == want_b and stats_b.followed_sysid == 2
    assert stats_b.other_components > stats.other_components


def test_the_selector_rules() -> None:
    s = VehicleSelector()
    assert not s.admits(255, 1) and not s.admits(1, 154)  # a GCS; not a flight controller
    assert not s.admits(0, 1)  # 0 is no system id (broadcast)
    assert s.admits(3, 1) and s.admits(4, 1)  # flight controllers: followed provisionally
    assert s.primary == 3 and s.provisional == {3: 1, 4: 1}
    s.heartbeat(4, 1, 13, 12)  # a hexarotor: confirmed
    s.heartbeat(3, 1, 2, 3)  # a quadrotor: confirmed
    s.heartbeat(3, 191, 2, 3)  # a second "vehicle" component of system 3: not followed
    assert s.followed == {4: 1, 3: 1} and s.vehicles == [(4, 1), (3, 1), (3, 191)]
    assert s.admits(3, 1) and s.admits(4, 1) and not s.admits(3, 191)
    assert s.settled(3) and s.settled(255) and not s.settled(7)
    rover = VehicleSelector()
    assert rover.admits(5, 1)
    rover.heartbeat(5, 1, 10, 3)  # a rover does not fly: not a vehicle for the twin
    assert (5, 1) in rover.others and rover.provisional == {} and not rover.admits(5, 1)
    rover.heartbeat(5, 2, 2, 3)  # the system's vehicle is another component
    assert rover.followed == {5: 2} and rover.admits(5, 2) and rover.primary == 5
    chosen = VehicleSelector(sysid=4)
    assert not chosen.admits(3, 1) and chosen.admits(4, 1)
    chosen.heartbeat(3, 1, 2, 3)
    assert chosen.followed == {} and not chosen.admits(3, 1)
    chosen.heartbeat(4, 1, 2, 3)
    assert chosen.followed == {4: 1}


def test_sysid_option_is_checked(tmp_path) -> None:
    for bad in (0, 256, True, 1.5):
        with pytest.raises(ConfigError, match="sysid"):
            open_source(tmp_path / "x.tlog", sysid=bad)
    assert not math.isnan(1.0)
