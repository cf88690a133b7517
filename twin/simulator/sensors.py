"""Sensor and autopilot-output model: telemetry records from the true trajectory.

Each stream samples the truth every ``truth_rate / rate`` samples (rates must divide the truth
rate). Noise is white and Gaussian, drawn from generators seeded per stream, so one stream's
numbers do not change when another stream is switched off. ATTITUDE and ATTITUDE_QUATERNION
report one shared noisy attitude estimate; LOCAL_POSITION_NED a noisy position/velocity
estimate; HIGHRES_IMU the raw sensors (specific force, biased gyro, magnetometer, barometer).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from twin.errors import ConfigError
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
from twin.rotations import euler_to_matrix, euler_to_quat
from twin.simulator.geodesy import ned_to_geodetic
from twin.simulator.truth import Truth
from twin.state import wrap_angle

Rng = np.random.Generator

#: The streams, in a fixed order, by MAVLink message name, with the record type each produces.
STREAMS: dict[str, type] = {
    "HEARTBEAT": Heartbeat,
    "SYSTEM_TIME": SystemTime,
    "ATTITUDE": Attitude,
    "ATTITUDE_QUATERNION": AttitudeQuaternion,
    "LOCAL_POSITION_NED": LocalPositionNed,
    "HIGHRES_IMU": HighresImu,
    "GLOBAL_POSITION_INT": GlobalPosition,
    "POSITION_TARGET_LOCAL_NED": PositionTarget,
}
_RATE_FIELDS: dict[str, str] = {
    "HEARTBEAT": "heartbeat_hz",
    "SYSTEM_TIME": "system_time_hz",
    "ATTITUDE": "attitude_hz",
    "ATTITUDE_QUATERNION": "attitude_quaternion_hz",
    "LOCAL_POSITION_NED": "local_position_ned_hz",
    "HIGHRES_IMU": "highres_imu_hz",
    "GLOBAL_POSITION_INT": "global_position_int_hz",
    "POSITION_TARGET_LOCAL_NED": "position_target_hz",
}

#: HEARTBEAT contents: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC, MAV_STATE_ACTIVE.
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_GENERIC = 0
MAV_STATE_ACTIVE = 4
#: MAV_MODE_FLAG: safety armed (128) | stabilize (16) | guided (8) | custom mode enabled (1).
BASE_MODE_ARMED_GUIDED = 128 | 16 | 8 | 1

#: Settings that may be negative; every other noise, link and clock setting must be >= 0.
_SIGNED_FIELDS = {
    "gyro_bias_rps", "mag_field_ned_gauss", "origin_lat_deg", "origin_lon_deg", "origin_alt_m",
}  # fmt: skip

#: Lowest truth rate (Hz) when it is derived from the streams.
MIN_TRUTH_RATE_HZ = 100

# International Standard Atmosphere, troposphere
_P0_HPA = 1013.25
_T0_C = 15.0
_LAPSE_K_PER_M = 0.0065
_ISA_K = 2.25577e-5
_ISA_EXP = 5.25588


def pressure_hpa_from_altitude(alt_msl_m: np.ndarray) -> np.ndarray:
    """Standard-atmosphere static pressure (hPa) at altitude (m above mean sea level)."""
    return _P0_HPA * (1.0 - _ISA_K * np.asarray(alt_msl_m, dtype=float)) ** _ISA_EXP


def altitude_from_pressure_hpa(p_hpa: np.ndarray) -> np.ndarray:
    """Standard-atmosphere altitude (m above mean sea level) at static pressure (hPa)."""
    return (1.0 - (np.asarray(p_hpa, dtype=float) / _P0_HPA) ** (1.0 / _ISA_EXP)) / _ISA_K


@dataclass(frozen=True)
class SensorModel:
    """Rates, noise, link and clock settings of the simulated autopilot (SI units).

    Rates (Hz, integers; 0 switches a stream off): the eight ``*_hz`` fields. ``rate_scale``
    multiplies every rate above 1 Hz (load tests); scaled rates must be integers.
    ``truth_rate_hz``: the truth sample rate; None derives it as the smallest multiple of the
    streams' common multiple that is >= 100 Hz. Every scaled rate must divide it.

    Noise (1-sigma, white Gaussian): ``pos_sigma_m`` / ``vel_sigma_mps`` (LOCAL_POSITION_NED),
    ``euler_sigma_rad`` / ``rate_sigma_rps`` (ATTITUDE, ATTITUDE_QUATERNION, GPS heading),
    ``gyro_sigma_rps`` + constant ``gyro_bias_rps`` and ``accel_sigma_mps2`` (HIGHRES_IMU, body
    FRD), ``mag_sigma_gauss`` around the Earth field ``mag_field_ned_gauss``, ``baro_sigma_m``
    (pressure altitude), ``temperature_sigma_c``, GPS ``gps_horizontal_sigma_m`` (per axis),
    ``gps_vertical_sigma_m`` and ``gps_vel_sigma_mps``.

    Link: each message is lost with ``drop_probability`` and arrives ``latency_s`` plus an
    exponential jitter of mean ``latency_jitter_mean_s`` after its autopilot time.
    Clocks: mission t = 0 is ``boot_offset_s`` after autopilot boot. Geodetic origin of the
    local frame (home): ``origin_lat_deg``, ``origin_lon_deg``, ``origin_alt_m`` (MSL).
    """

    heartbeat_hz: int = 1
    system_time_hz: int = 1
    attitude_hz: int = 50
    attitude_quaternion_hz: int = 50
    local_position_ned_hz: int = 25
    highres_imu_hz: int = 100
    global_position_int_hz: int = 10
    position_target_hz: int = 5
    rate_scale: float = 1.0
    truth_rate_hz: int | None = None

    pos_sigma_m: float = 0.02
    vel_sigma_mps: float = 0.03
    euler_sigma_rad: float = 0.003
    rate_sigma_rps: float = 0.01
    gyro_sigma_rps: float = 0.01
    gyro_bias_rps: tuple[float, float, float] = (0.002, -0.0015, 0.001)
    accel_sigma_mps2: float = 0.05
    mag_sigma_gauss: float = 0.003
    mag_field_ned_gauss: tuple[float, float, float] = (0.21, 0.01, 0.43)
    baro_sigma_m: float = 0.1
    temperature_sigma_c: float = 0.05
    gps_horizontal_sigma_m: float = 0.3
    gps_vertical_sigma_m: float = 0.5
    gps_vel_sigma_mps: float = 0.1

    drop_probability: float = 0.005
    latency_s: float = 0.003
    latency_jitter_mean_s: float = 0.002
    boot_offset_s: float = 12.3
    origin_lat_deg: float = 47.397742
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0

    def __post_init__(self) -> None:
        for name in _RATE_FIELDS.values():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{name} must be a non-negative integer (Hz; 0 = off), got {v!r}")
        if not (math.isfinite(self.rate_scale) and self.rate_scale > 0):
            raise ConfigError(f"rate_scale must be a positive number, got {self.rate_scale}")
        skip = {*_RATE_FIELDS.values(), "rate_scale", "truth_rate_hz"}
        for f in fields(self):
            if f.name in skip:
                continue
            v = np.asarray(getattr(self, f.name), dtype=float)
            if not np.all(np.isfinite(v)):
                raise ConfigError(f"{f.name} must be finite, got {getattr(self, f.name)!r}")
            if f.name not in _SIGNED_FIELDS and np.any(v < 0):
                raise ConfigError(f"{f.name} must be >= 0, got {getattr(self, f.name)!r}")
        for name in ("gyro_bias_rps", "mag_field_ned_gauss"):
            if len(getattr(self, name)) != 3:
                raise ConfigError(f"{name} needs three components (x, y, z)")
        if not self.drop_probability < 1.0:
            raise ConfigError(f"drop_probability must be in [0, 1), got {self.drop_probability}")
        if abs(self.origin_lat_deg) >= 89.0 or abs(self.origin_lon_deg) > 180.0:
            raise ConfigError("the origin needs |lat| < 89 deg and |lon| <= 180 deg")
        rates = self.rates_hz()
        if not any(rates.values()):
            raise ConfigError("every stream is switched off; give at least one a rate > 0")
        if self.truth_rate_hz is not None:
            t = self.truth_rate_hz
            if isinstance(t, bool) or not isinstance(t, int) or t <= 0:
                raise ConfigError(f"truth_rate_hz must be a positive integer or None, got {t!r}")
        truth = self.sample_rate_hz()
        bad = {k: r for k, r in rates.items() if r and truth % r}
        if bad:
            raise ConfigError(
                f"stream rates {bad} do not divide the truth rate {truth} Hz; choose rates "
                "that divide it, or leave truth_rate_hz=None to derive it"
            )

    def rates_hz(self) -> dict[str, int]:
        """Effective rate (Hz) per stream, by MAVLink name, after ``rate_scale``."""
        out: dict[str, int] = {}
        for msg, name in _RATE_FIELDS.items():
            base = getattr(self, name)
            if base <= 1:
                out[msg] = base
                continue
            scaled = base * self.rate_scale
            if abs(scaled - round(scaled)) > 1e-9:
                raise ConfigError(
                    f"rate_scale {self.rate_scale} makes {msg} {scaled} Hz; choose a scale "
                    "that keeps every rate an integer"
                )
            out[msg] = round(scaled)
        return out

    def sample_rate_hz(self) -> int:
        """The truth sample rate (Hz): ``truth_rate_hz`` or derived from the stream rates."""
        if self.truth_rate_hz is not None:
            return self.truth_rate_hz
        common = math.lcm(*(r for r in self.rates_hz().values() if r))
        return common * math.ceil(MIN_TRUTH_RATE_HZ / common)

    @property
    def origin(self) -> tuple[float, float, float]:
        """Geodetic origin of the local frame: (lat deg, lon deg, alt m MSL)."""
        return (self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m)

    def to_dict(self) -> dict:
        """The settings as a JSON-serialisable dict (plus the effective rates)."""
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
        d["effective_rates_hz"] = self.rates_hz()
        d["effective_truth_rate_hz"] = self.sample_rate_hz()
        return d


#: Keys of the per-purpose random generators (a stable number per stream and purpose).
_RNG_KEYS: dict[str, int] = {**{name: i for i, name in enumerate(STREAMS)}, "attitude-estimate": 64}
NOISE, LINK = 0, 1


def stream_rng(seed: int, stream: str, purpose: int = NOISE) -> np.random.Generator:
    """The generator for one stream's noise (``NOISE``) or link effects (``LINK``)."""
    return np.random.default_rng([int(seed), _RNG_KEYS[stream], purpose])


def _vec(a: np.ndarray) -> list[tuple[float, ...]]:
    return [tuple(row) for row in a.tolist()]


def sample_indices(truth: Truth, rate_hz: int) -> np.ndarray:
    """Truth sample indices of a stream at ``rate_hz`` (every truth_rate / rate samples)."""
    if rate_hz <= 0:
        return np.empty(0, dtype=np.int64)
    return np.arange(0, truth.t_ns.size, truth.rate_hz // rate_hz, dtype=np.int64)


def measure(
    truth: Truth, model: SensorModel, seed: int, boot_unix_ns: int
) -> dict[str, list[Telemetry]]:
    """Telemetry records per stream (by MAVLink name), each list in autopilot-time order."""
    if truth.rate_hz != model.sample_rate_hz():
        raise ConfigError(
            f"the truth is sampled at {truth.rate_hz} Hz but the sensor model needs "
            f"{model.sample_rate_hz()} Hz"
        )
    rates = model.rates_hz()
    k_all = truth.x.shape[0]
    x = truth.x
    # the autopilot's attitude and position estimates, shared by the streams that report them
    att_noise = stream_rng(seed, "attitude-estimate").normal(size=(k_all, 6))
    att = x[:, 6:9] + model.euler_sigma_rad * att_noise[:, :3]
    att[:, 2] = wrap_angle(att[:, 2])
    att_rates = x[:, 9:12] + model.rate_sigma_rps * att_noise[:, 3:]

    ctx = _Context(truth, model, att, att_rates, boot_unix_ns)
    out: dict[str, list[Telemetry]] = {}
    for name, rate in rates.items():
        idx = sample_indices(truth, rate)
        out[name] = _BUILDERS[name](ctx, idx, truth.t_ns[idx].tolist(), stream_rng(seed, name))
    return out


@dataclass(frozen=True, eq=False)
class _Context:
    """What every stream builder reads: truth, settings, the shared attitude estimate."""

    truth: Truth
    model: SensorModel
    att: np.ndarray  # (K, 3) noisy Euler angles, yaw wrapped
    att_rates: np.ndarray  # (K, 3) noisy body rates
    boot_unix_ns: int


def _heartbeat(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    mode, status = BASE_MODE_ARMED_GUIDED, MAV_STATE_ACTIVE
    return [Heartbeat(ti, MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC, mode, 0, status) for ti in t]


def _system_time(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    return [SystemTime(ti, ctx.boot_unix_ns + ti) for ti in t]


def _attitude(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    rpy, rates = _vec(ctx.att[idx]), _vec(ctx.att_rates[idx])
    return [Attitude(ti, a, w) for ti, a, w in zip(t, rpy, rates, strict=True)]


def _attitude_quaternion(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    q, rates = _vec(euler_to_quat(ctx.att[idx])), _vec(ctx.att_rates[idx])
    return [AttitudeQuaternion(ti, qi, w) for ti, qi, w in zip(t, q, rates, strict=True)]


def _local_position(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    n, x, m = idx.size, ctx.truth.x[idx], ctx.model
    pos = x[:, 0:3] + m.pos_sigma_m * rng.normal(size=(n, 3))
    vel = x[:, 3:6] + m.vel_sigma_mps * rng.normal(size=(n, 3))
    return [LocalPositionNed(ti, p, v) for ti, p, v in zip(t, _vec(pos), _vec(vel), strict=True)]


def _highres_imu(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    n, x, m = idx.size, ctx.truth.x[idx], ctx.model
    r_bn = euler_to_matrix(x[:, 6:9])  # body FRD -> NED
    # specific force in body axes: f = R^T (a - g e3); at rest it reads (0, 0, -g)
    f_ned = ctx.truth.accel_ned_mps2[idx].copy()
    f_ned[:, 2] -= ctx.truth.gravity_mps2
    accel = np.einsum("kji,kj->ki", r_bn, f_ned) + m.accel_sigma_mps2 * rng.normal(size=(n, 3))
    gyro = x[:, 9:12] + np.asarray(m.gyro_bias_rps) + m.gyro_sigma_rps * rng.normal(size=(n, 3))
    mag = np.einsum("kji,j->ki", r_bn, np.asarray(m.mag_field_ned_gauss))
    mag += m.mag_sigma_gauss * rng.normal(size=(n, 3))
    alt = m.origin_alt_m - x[:, 2] + m.baro_sigma_m * rng.normal(size=n)
    pressure = pressure_hpa_from_altitude(alt)
    temp = _T0_C - _LAPSE_K_PER_M * alt + m.temperature_sigma_c * rng.normal(size=n)
    columns = (
        t, _vec(accel), _vec(gyro), _vec(mag), pressure.tolist(),
        altitude_from_pressure_hpa(pressure).tolist(), temp.tolist(),
    )  # fmt: skip
    return [HighresImu(*row) for row in zip(*columns, strict=True)]


def _global_position(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    n, x, m = idx.size, ctx.truth.x[idx], ctx.model
    sigma = np.array([m.gps_horizontal_sigma_m] * 2 + [m.gps_vertical_sigma_m])
    lat, lon, alt = ned_to_geodetic(x[:, 0:3] + sigma * rng.normal(size=(n, 3)), m.origin)
    vel = x[:, 3:6] + m.gps_vel_sigma_mps * rng.normal(size=(n, 3))
    heading = np.mod(ctx.att[idx, 2], 2.0 * np.pi)  # [0, 2 pi)
    rel_alt = alt - m.origin_alt_m
    columns = (
        t,
        lat.tolist(),
        lon.tolist(),
        alt.tolist(),
        rel_alt.tolist(),
        _vec(vel),
        heading.tolist(),
    )
    return [GlobalPosition(*row) for row in zip(*columns, strict=True)]


def _position_target(ctx: _Context, idx: np.ndarray, t: list[int], rng: Rng) -> list[Telemetry]:
    if ctx.truth.targets is not None:  # a moving reference: position, feed-forward, yaw rate
        ref = ctx.truth.targets[idx].copy()
        ref[:, 9] = wrap_angle(ref[:, 9])
        return [
            PositionTarget(ti, tuple(r[0:3]), r[9], tuple(r[3:6]), tuple(r[6:9]), r[10])
            for ti, r in zip(t, ref.tolist(), strict=True)
        ]
    targets = [
        (tuple(float(v) for v in sp.pos_ned_m), float(sp.yaw_rad)) for sp in ctx.truth.setpoints
    ]
    ks = ctx.truth.setpoint_index[idx].tolist()
    return [PositionTarget(ti, *targets[k]) for ti, k in zip(t, ks, strict=True)]


_BUILDERS = {
    "HEARTBEAT": _heartbeat,
    "SYSTEM_TIME": _system_time,
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "LOCAL_POSITION_NED": _local_position,
    "HIGHRES_IMU": _highres_imu,
    "GLOBAL_POSITION_INT": _global_position,
    "POSITION_TARGET_LOCAL_NED": _position_target,
}


#: Telemetry profiles by name (``telemetry_profile``); ``rich`` is the default ``SensorModel()``.
#: ``radio``: what a ground station gets over a telemetry radio (docs/architecture.md §6; PX4's
#: radio profile, ArduPilot's SRx_ defaults): LOCAL_POSITION_NED 2 Hz, GLOBAL_POSITION_INT 4 Hz,
#: ATTITUDE 5 Hz, POSITION_TARGET_LOCAL_NED 2 Hz, HEARTBEAT and SYSTEM_TIME 1 Hz, no
#: ATTITUDE_QUATERNION and no HIGHRES_IMU; 3 % loss, 50 ms latency + 20 ms mean jitter.
TELEMETRY_PROFILES: dict[str, SensorModel] = {
    "rich": SensorModel(),
    "radio": SensorModel(
        attitude_hz=5,
        attitude_quaternion_hz=0,
        local_position_ned_hz=2,
        highres_imu_hz=0,
        global_position_int_hz=4,
        position_target_hz=2,
        drop_probability=0.03,
        latency_s=0.05,
        latency_jitter_mean_s=0.02,
    ),
}
DEFAULT_TELEMETRY = "rich"

#: One line per profile, for ``--help``.
TELEMETRY_HELP: dict[str, str] = {
    "rich": "onboard-rate: IMU 100 Hz, attitude 50 Hz, position 25/10 Hz, target 5 Hz",
    "radio": "ground station over a radio: position 2/4 Hz, attitude 5 Hz, target 2 Hz, no IMU",
}


def telemetry_profile(name: str) -> SensorModel:
    """The sensor model registered under ``name``."""
    try:
        return TELEMETRY_PROFILES[name]
    except (KeyError, TypeError):
        choices = ", ".join(TELEMETRY_PROFILES)
        raise ConfigError(f"unknown telemetry profile {name!r}; choose one of: {choices}") from None
