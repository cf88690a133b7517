"""The built-in simulator as a telemetry source (core: numpy only, no file or socket I/O).

``fly(default_mission(seed=0))`` flies the reference closed loop through station-keeping,
waypoints and disturbances and returns a ``SimulatedFlight``: ``twin.messages`` records with
realistic rates, noise, latency and losses, plus the truth behind them. Adapters write it to
MCAP / tlog or send it over UDP.
"""

from twin.simulator.flight import DEFAULT_START_UNIX_NS, Emission, SimulatedFlight, fly
from twin.simulator.geodesy import geodetic_to_ned, ned_to_geodetic
from twin.simulator.mission import Mission, default_mission
from twin.simulator.sensors import (
    STREAMS,
    SensorModel,
    altitude_from_pressure_hpa,
    pressure_hpa_from_altitude,
)
from twin.simulator.truth import Truth, simulate_truth

__all__ = [
    "DEFAULT_START_UNIX_NS",
    "STREAMS",
    "Emission",
    "Mission",
    "SensorModel",
    "SimulatedFlight",
    "Truth",
    "altitude_from_pressure_hpa",
    "default_mission",
    "fly",
    "geodetic_to_ned",
    "ned_to_geodetic",
    "pressure_hpa_from_altitude",
    "simulate_truth",
]
