"""Settings of the Kalman estimator (``twin.stream.estimator``): one frozen record, units in the
names.

Defaults match the built-in simulator's ``SensorModel`` (measurement sigmas) and were tuned on its
default flights (process noise; see ``bench/check_estimator.py``). ``EstimatorConfig.from_mapping``
reads a plain dict (from TOML / JSON); ``to_dict`` writes one back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, final

from twin.errors import ConfigError

Vec3 = tuple[float, float, float]


@final
@dataclass(frozen=True)
class EstimatorConfig:
    """What the estimator assumes about its inputs and the vehicle's motion (SI units).

    Measurement noise, 1-sigma per component, by record type:

    - ``local_pos_sigma_m`` / ``local_vel_sigma_mps``: ``LocalPositionNed``.
    - ``attitude_euler_sigma_rad`` / ``attitude_rate_sigma_rps``: ``Attitude`` and
      ``AttitudeQuaternion`` (Euler angles from the quaternion).
    - ``gyro_sigma_rps``: ``HighresImu`` gyro, fused only with ``fuse_gyro``.
    - ``gps_horizontal_sigma_m`` (north and east each), ``gps_vertical_sigma_m``,
      ``gps_vel_sigma_mps``: ``GlobalPosition``.
    - ``odometry_*``: ``Odometry`` components whose record sigma is NaN or not positive (a finite
      record sigma is used as it is); rates always use ``odometry_rate_sigma_rps``.

    Process model: constant velocity and constant body rates driven by white noise with these
    power spectral densities (variance growth per second of the velocity / rate), at two
    levels, mixed by an interacting-multiple-model filter (one for the translation half of the
    state, one for the rotation half):

    - ``accel_psd_m2_s3``: (north, east, down) acceleration, m^2/s^3, while station-keeping.
    - ``ang_accel_psd_rad2_s3``: (p, q, r) angular acceleration, rad^2/s^3, likewise.
    - ``manoeuvre_accel_psd_m2_s3`` / ``manoeuvre_ang_accel_psd_rad2_s3``: the same during a
      manoeuvre (a setpoint step, a gust); None gives a single-model Kalman filter.
    - ``manoeuvre_onset_per_s`` / ``manoeuvre_end_per_s``: switching rates (1/s) of the
      two-state Markov chain between the levels: over dt a quiet model becomes a manoeuvring
      one with probability ``1 - exp(-onset dt)``, and back with ``1 - exp(-end dt)``.

    Initial state: velocities and body rates start at 0 with ``initial_vel_sigma_mps`` /
    ``initial_rate_sigma_rps``; position and attitude are set by their first measurement.
    A ``ClockReset`` keeps the state and adds ``reset_*_sigma_*`` (1-sigma) to its covariance.

    The defaults were tuned on ``fly(default_mission(seed, 60))`` for seeds 0-2 so that the mean
    NIS of LocalPositionNed and Attitude is within 2% of its dimension (and held on seeds 3-6):
    station-keeping needs about 1/1000 of the manoeuvre noise.

    Gating: a measurement whose normalised innovation squared exceeds
    ``chi2.ppf(gate_probability, dim)`` under every noise level is rejected;
    ``reinit_after_rejections`` consecutive rejections of one record type re-initialise the
    components it measures from it.

    Timing: a measurement up to ``late_tolerance_s`` older than the filter time is applied at the
    filter time (its prediction taken back to its own time); older ones are dropped as stale.
    The prediction integrates in steps of at most ``max_predict_step_s``.

    Redundant sources (the autopilot's estimator reports the same state in several messages):
    ``GlobalPosition`` is used only when no ``LocalPositionNed`` / ``Odometry`` has arrived for
    ``gps_fallback_s``; ``AttitudeQuaternion`` only when no ``Attitude`` has arrived for
    ``fallback_window_s``; ``Odometry`` components only when the dedicated message for them
    (``LocalPositionNed`` for position/velocity, ``Attitude`` / ``AttitudeQuaternion`` for
    attitude/rates) has not arrived for ``fallback_window_s``.
    """

    local_pos_sigma_m: float = 0.02
    local_vel_sigma_mps: float = 0.03
    attitude_euler_sigma_rad: float = 0.003
    attitude_rate_sigma_rps: float = 0.01
    gyro_sigma_rps: float = 0.01
    gps_horizontal_sigma_m: float = 0.3
    gps_vertical_sigma_m: float = 0.5
    gps_vel_sigma_mps: float = 0.1
    odometry_pos_sigma_m: float = 0.02
    odometry_vel_sigma_mps: float = 0.03
    odometry_euler_sigma_rad: float = 0.003
    odometry_rate_sigma_rps: float = 0.01

    accel_psd_m2_s3: Vec3 = (0.01, 0.01, 0.0005)
    ang_accel_psd_rad2_s3: Vec3 = (0.004, 0.004, 0.004)
    manoeuvre_accel_psd_m2_s3: Vec3 | None = (5.0, 5.0, 1.0)
    manoeuvre_ang_accel_psd_rad2_s3: Vec3 | None = (100.0, 100.0, 100.0)
    manoeuvre_onset_per_s: float = 0.1
    manoeuvre_end_per_s: float = 1.0

    initial_vel_sigma_mps: float = 5.0
    initial_rate_sigma_rps: float = 5.0
    reset_pos_sigma_m: float = 1.0
    reset_vel_sigma_mps: float = 1.0
    reset_euler_sigma_rad: float = 0.1
    reset_rate_sigma_rps: float = 1.0

    gate_probability: float = 0.9999
    reinit_after_rejections: int = 10

    late_tolerance_s: float = 0.1
    max_predict_step_s: float = 0.02
    gps_fallback_s: float = 1.0
    fallback_window_s: float = 0.1

    fuse_gyro: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "fuse_gyro":
                if not isinstance(v, bool):
                    raise ConfigError(f"fuse_gyro must be true or false, got {v!r}")
            elif f.name == "reinit_after_rejections":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ConfigError(f"reinit_after_rejections must be an integer >= 1, got {v!r}")
            elif f.name.endswith("_s3"):
                if v is None and f.name.startswith("manoeuvre_"):
                    continue
                vec = _as_vec3(v, f.name)
                object.__setattr__(self, f.name, vec)
                if not all(math.isfinite(c) and c >= 0.0 for c in vec):
                    raise ConfigError(f"{f.name} must hold three finite numbers >= 0, got {v!r}")
            else:
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ConfigError(f"{f.name} must be a finite number, got {v!r}")
                object.__setattr__(self, f.name, float(v))
                low_ok = v >= 0.0 if f.name.endswith("_s") else v > 0.0
                if not low_ok:
                    bound = ">= 0" if f.name.endswith("_s") else "> 0"
                    raise ConfigError(f"{f.name} must be {bound}, got {v!r}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError(
                f"gate_probability must lie in (0, 1) (e.g. 0.9999), got {self.gate_probability}"
            )
        if self.max_predict_step_s <= 0.0:
            raise ConfigError(f"max_predict_step_s must be > 0, got {self.max_predict_step_s}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> EstimatorConfig:
        """A config from a plain mapping (e.g. a parsed TOML / JSON table); keys are the field
        names, missing ones take their defaults. Unknown keys raise a ConfigError that lists the
        valid ones."""
        if not isinstance(values, Mapping):
            raise ConfigError(f"estimator settings must be a mapping, got {type(values).__name__}")
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ConfigError(
                f"unknown estimator setting(s) {', '.join(map(repr, unknown))}; valid keys: "
                f"{', '.join(valid)}"
            )
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        """The settings as a JSON-serialisable dict (tuples as lists); ``from_mapping`` reads it
        back to an equal config."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def _as_vec3(v: object, name: str) -> Vec3:
    try:
        items = tuple(v)  # type: ignore[arg-type]
    except TypeError:
        raise ConfigError(f"{name} must be three numbers (x, y, z), got {v!r}") from None
    if len(items) != 3 or any(isinstance(c, bool) or not isinstance(c, int | float) for c in items):
        raise ConfigError(f"{name} must be three numbers (x, y, z), got {v!r}")
    return (float(items[0]), float(items[1]), float(items[2]))
