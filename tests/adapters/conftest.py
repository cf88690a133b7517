"""A small hand-built flight for the adapter tests: every record type, known values, drops.

It is a real ``twin.simulator.SimulatedFlight`` built from hand-made records rather than flown,
so the adapters are tested on exact values; the CLI tests use the real simulator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.frames import Setpoint
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    GlobalPosition,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    PositionTarget,
    SystemTime,
    Telemetry,
)
from twin.simulator import Emission, SimulatedFlight

BOOT_UNIX_NS = 1_700_000_000_000_000_000
LATENCY_NS = 7_000_000


def _records(k: int, t_ns: int) -> list[Telemetry]:
    """All eight record types at boot time t_ns, values varying with k."""
    s = 0.01 * k
    yaw = math.remainder(0.3 * k, 2 * math.pi)
    half = 0.5 * yaw
    return [
        LocalPositionNed(t_ns, (1.0 + s, -2.0 + 0.5 * s, -3.0 - s), (0.1 * s, 0.2, -0.3)),
        Attitude(t_ns, (0.01 * k, -0.02, yaw), (0.5, -0.25, 0.125 * s)),
        AttitudeQuaternion(t_ns, (math.cos(half), 0.0, 0.0, math.sin(half)), (0.5, -0.25, 0.0)),
        HighresImu(
            t_ns,
            (0.1, -0.2, -9.81 + s),
            (0.01, 0.02, 0.03),
            (0.21, 0.0, 0.43),
            1013.25 - s,
            10.0 + s,
            math.nan if k % 2 else 25.0,  # temperature sometimes unknown
        ),
        GlobalPosition(
            t_ns,
            47.3977419 + 1e-6 * k,
            8.5455938 - 1e-6 * k,
            488.0 + s,
            3.0 + s,
            (1.23, -4.56, 0.07),
            math.nan if k % 3 == 0 else yaw,
        ),
        PositionTarget(t_ns, (5.0, -5.0, -2.5), 0.75),
        Heartbeat(t_ns, 2, 12, 129, 4, 4),
        SystemTime(t_ns, BOOT_UNIX_NS + t_ns),
    ]


def build_flight(cycles: int = 40, drop_every: int = 9, sysid: int = 1, compid: int = 1):
    """``cycles`` x 8 emissions at 20 ms spacing, every ``drop_every``-th one dropped, and a
    100 Hz truth."""
    emissions = []
    i = 0
    for k in range(cycles):
        t_ns = 1_000_000_000 + k * 20_000_000 + 123_456
        for j, rec in enumerate(_records(k, t_ns)):
            i += 1
            arrival = BOOT_UNIX_NS + t_ns + LATENCY_NS + j * 10_000
            emissions.append(Emission(arrival, rec, dropped=i % drop_every == 0))
    truth_t = 1_000_000_000 + np.arange(0, cycles * 2, dtype=np.int64) * 10_000_000
    truth_x = np.linspace(0, 1, len(truth_t))[:, None] * np.arange(1, 13)[None, :]
    return SimulatedFlight(
        emissions=tuple(emissions),
        truth_t_ns=truth_t,
        truth_x=truth_x,
        setpoints=((0, Setpoint()), (int(truth_t[10]), Setpoint((5.0, -5.0, -2.5), 0.75))),
        disturbances=((int(truth_t[5]), np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.01])),),
        boot_unix_ns=BOOT_UNIX_NS,
        sysid=sysid,
        compid=compid,
        metadata={"mission": "hand-built", "seed": 0, "rates_hz": {"ATTITUDE": 50}},
    )


@pytest.fixture
def flight() -> SimulatedFlight:
    """The default hand-built flight: 40 cycles x 8 records, every 9th emission dropped."""
    return build_flight()


@pytest.fixture
def make_flight():
    """``build_flight`` itself, for tests that need other sizes, drop patterns or ids."""
    return build_flight
