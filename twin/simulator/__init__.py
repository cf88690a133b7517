"""The built-in simulator as a telemetry source (core: numpy only, no file or socket I/O).

``fly(default_mission(seed=0))`` flies the reference closed loop through station-keeping,
waypoints and disturbances and returns a ``SimulatedFlight``; ``fly(make_mission("moving"),
vehicle="px4-x500", sensors="radio")`` flies a foreign vehicle (``twin.vehicle.fleet``) on one of
``MISSIONS`` with one of ``TELEMETRY_PROFILES``. Either way: ``twin.messages`` records with
realistic rates, noise, latency and losses, plus the truth behind them. Adapters write it to
MCAP / tlog or send it over UDP.
"""

from twin.simulator.flight import DEFAULT_START_UNIX_NS, Emission, SimulatedFlight, fly
from twin.simulator.geodesy import geodetic_to_ned, ned_to_geodetic
from twin.simulator.mission import MISSIONS, Circle, Mission, default_mission, make_mission
from twin.simulator.sensors import (
    STREAMS,
    TELEMETRY_PROFILES,
    SensorModel,
    altitude_from_pressure_hpa,
    pressure_hpa_from_altitude,
    telemetry_profile,
)
from twin.simulator.truth import Truth, simulate_truth, simulate_truth_ticks

__all__ = [
    "DEFAULT_START_UNIX_NS",
    "MISSIONS",
    "STREAMS",
    "TELEMETRY_PROFILES",
    "Circle",
    "Emission",
    "Mission",
    "SensorModel",
    "SimulatedFlight",
    "Truth",
    "altitude_from_pressure_hpa",
    "default_mission",
    "fly",
    "geodetic_to_ned",
    "make_mission",
    "ned_to_geodetic",
    "pressure_hpa_from_altitude",
    "simulate_truth",
    "simulate_truth_ticks",
    "telemetry_profile",
]
