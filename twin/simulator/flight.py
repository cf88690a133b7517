"""Fly a mission: truth, sensors and link, as one deterministic ``SimulatedFlight``.

Clocks: mission t = 0 is ``sensors.boot_offset_s`` after autopilot boot; every record's ``t_ns``
is on the boot clock; ``arrival_ns`` is Unix time on the ground station,
``boot_unix_ns + t_ns + latency``. The same mission, models and seed give bit-identical flights.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from twin.errors import ConfigError
from twin.frames import Setpoint
from twin.messages import Telemetry
from twin.simulator.mission import HELD, Mission
from twin.simulator.sensors import (
    LINK,
    STREAMS,
    SensorModel,
    measure,
    stream_rng,
    telemetry_profile,
)
from twin.simulator.truth import TRUTH_TOL, simulate_truth, simulate_truth_ticks, ticks_per_sample
from twin.state import IYAW, STATE_DIM, wrap_angle
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.fleet import (
    CONTROLLER_RATE_HZ,
    REFERENCE_TRAJECTORY,
    VEHICLES,
    ForeignVehicle,
    LqrTracker,
    Vehicle,
    get_vehicle,
)

#: Default Unix time (ns) of mission start: 2026-01-01T12:00:00Z.
DEFAULT_START_UNIX_NS = 1_767_268_800 * 1_000_000_000


@dataclass(frozen=True, slots=True)
class Emission:
    """One message as the ground station sees it."""

    arrival_ns: int  # receive time on the ground-station clock, Unix ns
    msg: Telemetry  # a twin.messages record (t_ns = autopilot boot clock)
    dropped: bool = False  # lost on the link: consumes a MAVLink sequence number, never delivered


@dataclass(frozen=True, eq=False)
class SimulatedFlight:
    """A simulated flight: the emitted telemetry and the truth behind it.

    ``truth_t_ns`` (K,) int64 boot clock; ``truth_x`` (K, 12) our state order, yaw wrapped to
    (-pi, pi]; ``setpoints`` / ``disturbances``: (boot-clock t_ns, value) when each took effect.
    """

    emissions: tuple[Emission, ...]
    truth_t_ns: np.ndarray
    truth_x: np.ndarray
    setpoints: tuple[tuple[int, Setpoint], ...]
    disturbances: tuple[tuple[int, np.ndarray], ...]
    boot_unix_ns: int
    sysid: int = 1
    compid: int = 1
    metadata: dict = field(default_factory=dict)
    _yaw_continuous: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("truth_t_ns", "truth_x"):
            getattr(self, name).flags.writeable = False
        object.__setattr__(self, "_yaw_continuous", np.unwrap(self.truth_x[:, IYAW]))

    def delivered(self) -> Iterator[Emission]:
        """The emissions that were not dropped, in arrival order."""
        return (e for e in self.emissions if not e.dropped)

    def counts(self) -> dict[str, int]:
        """Message counts: ``"<Record>.emitted"``, ``".delivered"``, ``".dropped"`` per record
        type name (e.g. ``"Attitude.dropped"``), and totals ``"emitted"``, ``"delivered"``,
        ``"dropped"``."""
        out: dict[str, int] = {"emitted": 0, "delivered": 0, "dropped": 0}
        for e in self.emissions:
            name = type(e.msg).__name__
            kind = "dropped" if e.dropped else "delivered"
            for key in (f"{name}.emitted", f"{name}.{kind}", "emitted", kind):
                out[key] = out.get(key, 0) + 1
        for name in sorted({k.split(".")[0] for k in out if "." in k}):
            for kind in ("emitted", "delivered", "dropped"):
                out.setdefault(f"{name}.{kind}", 0)
        return out

    def truth_at(self, t_ns: int | np.ndarray) -> np.ndarray:
        """True state at boot-clock time(s) ``t_ns``: (12,) or (..., 12), linearly interpolated
        (yaw on the circle, then wrapped). Times must lie within the flight."""
        t = np.asarray(t_ns, dtype=np.int64)
        t0, t1 = int(self.truth_t_ns[0]), int(self.truth_t_ns[-1])
        if np.any(t < t0) or np.any(t > t1):
            raise ConfigError(f"truth is known for t_ns in [{t0}, {t1}] only")
        # interpolate on offsets from the first sample: exact in float64 for days of flight
        grid = (self.truth_t_ns - t0).astype(float)
        q = (t - t0).astype(float)
        out = np.empty((*t.shape, STATE_DIM))
        for i in range(STATE_DIM):
            column = self._yaw_continuous if i == IYAW else self.truth_x[:, i]
            out[..., i] = np.interp(q, grid, column)
        out[..., IYAW] = wrap_angle(out[..., IYAW])
        return out


def _transmit(
    streams: dict[str, list[Telemetry]], sensors: SensorModel, seed: int, boot_unix_ns: int
) -> tuple[Emission, ...]:
    """Latency and losses per stream, then everything in arrival order (ties: stream order)."""
    msgs: list[Telemetry] = []
    arrivals: list[np.ndarray] = []
    drops: list[np.ndarray] = []
    for name, records in streams.items():
        n = len(records)
        rng = stream_rng(seed, name, LINK)
        latency_s = sensors.latency_s + rng.exponential(sensors.latency_jitter_mean_s, size=n)
        t = np.fromiter((r.t_ns for r in records), dtype=np.int64, count=n)
        arrivals.append(boot_unix_ns + t + np.round(latency_s * 1e9).astype(np.int64))
        drops.append(rng.random(size=n) < sensors.drop_probability)
        msgs.extend(records)
    if not msgs:
        return ()
    arrival = np.concatenate(arrivals)
    dropped = np.concatenate(drops)
    order = np.argsort(arrival, kind="stable")
    arrival_list, dropped_list = arrival[order].tolist(), dropped[order].tolist()
    return tuple(
        Emission(a, msgs[i], d)
        for a, i, d in zip(arrival_list, order.tolist(), dropped_list, strict=True)
    )


def _resolve_vehicle(
    closed_loop: ClosedLoop | None, vehicle: str | Vehicle | None
) -> ClosedLoop | ForeignVehicle:
    if closed_loop is not None and vehicle is not None:
        raise ConfigError("give fly either closed_loop or vehicle, not both")
    if vehicle is None:
        return ClosedLoop.reference() if closed_loop is None else closed_loop
    if isinstance(vehicle, str):
        return get_vehicle(vehicle)
    if isinstance(vehicle, ClosedLoop | ForeignVehicle):
        return vehicle
    raise ConfigError(
        f"vehicle must be a name ({', '.join(VEHICLES)}), a ClosedLoop or a ForeignVehicle, "
        f"got {type(vehicle).__name__}"
    )


def fly(
    mission: Mission,
    closed_loop: ClosedLoop | None = None,
    sensors: SensorModel | str | None = None,
    seed: int = 0,
    start_unix_ns: int | None = None,
    vehicle: str | Vehicle | None = None,
) -> SimulatedFlight:
    """Simulate ``mission`` with ``closed_loop`` (default: the reference vehicle, rigid-body
    preset) or ``vehicle`` (a name of ``twin.vehicle.fleet.VEHICLES``, a ``ClosedLoop`` or a
    ``ForeignVehicle``) and emit telemetry through ``sensors`` (a ``SensorModel`` or a profile
    name of ``TELEMETRY_PROFILES``, default ``SensorModel()``, i.e. ``"rich"``).

    The reference vehicle (a ``ClosedLoop``) on held setpoints flies as it always has (DOP853
    per segment, ``simulate_truth``); foreign vehicles, and the reference on moving references
    (``LqrTracker``), fly at their controller's fixed rate (``simulate_truth_ticks``).

    ``seed`` drives sensor noise, latency and drops (the mission carries its own randomness).
    ``start_unix_ns`` is the Unix time (ns) of mission t = 0, default 2026-01-01T12:00:00Z.
    """
    if not isinstance(mission, Mission):
        raise ConfigError(f"fly needs a twin.simulator.Mission, got {type(mission).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"the sensor seed must be a non-negative integer, got {seed!r}")
    chosen = _resolve_vehicle(closed_loop, vehicle)
    if isinstance(sensors, str):
        sensors = telemetry_profile(sensors)
    sensors = SensorModel() if sensors is None else sensors
    if not isinstance(sensors, SensorModel):
        raise ConfigError(f"sensors must be a SensorModel or a profile name, got {sensors!r}")
    start = DEFAULT_START_UNIX_NS if start_unix_ns is None else int(start_unix_ns)
    boot_offset_ns = round(sensors.boot_offset_s * 1e9)
    boot_unix_ns = start - boot_offset_ns
    if boot_unix_ns < 0:
        raise ConfigError("start_unix_ns must be later than the boot offset after 1970")

    rate = sensors.sample_rate_hz()
    extra: dict = {}
    if isinstance(chosen, ClosedLoop) and mission.reference == HELD:
        truth = simulate_truth(mission, chosen, rate, boot_offset_ns)
        integrator = f"DOP853 rtol=atol={TRUTH_TOL:g}"
    else:
        if isinstance(chosen, ClosedLoop):
            if chosen.preset != "rigid-body":
                raise ConfigError(
                    f"moving references fly the rigid-body preset only, not {chosen.preset!r}"
                )
            chosen = ForeignVehicle(
                "reference", LqrTracker(chosen, CONTROLLER_RATE_HZ), REFERENCE_TRAJECTORY
            )
        truth = simulate_truth_ticks(mission, chosen, rate, boot_offset_ns)
        integrator = truth.integrator
        extra = {
            "vehicle_name": chosen.name,
            "controller": chosen.controller.kind,
            "controller_rate_hz": ticks_per_sample(chosen.controller_rate_hz, rate) * rate,
            "trajectory_limits": dataclasses.asdict(chosen.trajectory),
        }
    streams = measure(truth, sensors, seed, boot_unix_ns)
    emissions = _transmit(streams, sensors, seed, boot_unix_ns)
    metadata = {
        "generator": "twin.simulator",
        "preset": chosen.preset,
        "vehicle": {
            "mass_kg": chosen.vehicle.mass_kg,
            "gravity_mps2": chosen.vehicle.gravity_mps2,
            "inertia_kgm2": list(chosen.vehicle.inertia_kgm2),
        },
        **extra,
        "seed": int(seed),
        "duration_s": mission.duration_s,
        "start_unix_ns": start,
        "boot_unix_ns": boot_unix_ns,
        "truth_rate_hz": truth.rate_hz,
        "truth_integrator": integrator,
        "streams": list(STREAMS),
        "sensors": sensors.to_dict(),
        "mission": mission.summary(),
    }
    return SimulatedFlight(
        emissions=emissions,
        truth_t_ns=truth.t_ns,
        truth_x=truth.x,
        setpoints=tuple(zip(truth.setpoint_t_ns, truth.setpoints, strict=True)),
        disturbances=tuple(zip(truth.disturbance_t_ns, truth.disturbances, strict=True)),
        boot_unix_ns=boot_unix_ns,
        metadata=metadata,
    )
