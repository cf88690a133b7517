"""The twin's state estimator: a Kalman filter (filterpy 2.0.0) over the 12-D state.

State ``x = [x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r]`` (DESIGN section 4): position (m)
and velocity (m/s) in the local NED frame, ZYX Euler angles (rad, yaw wrapped to (-pi, pi]),
body rates FRD (rad/s); ``P`` (12, 12) its covariance.

Process model (kinematic, no vehicle parameters)::

    p' = v                 v' = w_a        (white acceleration noise)
    e' = W(roll, pitch) w  w' = w_alpha    (white angular-acceleration noise)

with ``W`` the ZYX Euler kinematics matrix. The mean is propagated with these equations (exact
for position, midpoint rule for the angles), the covariance with ``F = I + A(x) dt``,
``A = df/dx`` at the current estimate, and the continuous-white-noise ``Q`` (an extended Kalman
filter). Nothing in the model or in the measurements couples translation (rows 0-5) with
rotation (rows 6-11), so the filter runs as two independent 6-D halves and ``P`` is
block-diagonal.

Noise levels: a controlled quadrotor either holds station (accelerations near zero) or
manoeuvres (a setpoint step: metres per second squared, tens of rad/s^2), a thousand-fold
difference in the process noise a white-noise model needs. One level cannot be consistent in
both, so each half is an interacting multiple model (IMM; Blom and Bar-Shalom 1988) over two
copies of the same kinematic filter, one with the quiet and one with the manoeuvre noise, mixed
by a two-state Markov chain (``EstimatorConfig.manoeuvre_*``; None gives one plain filter).

Measurements, by record type (each fills the rows it carries; NaN components are dropped):

==================== ============================================= ===========================
record               rows                                          used
==================== ============================================= ===========================
LocalPositionNed     position, velocity                            always (preferred)
Attitude             Euler angles, body rates                      always (preferred)
AttitudeQuaternion   Euler angles (from the quaternion), rates     when Attitude is absent
Odometry             position, velocity, Euler angles, rates       rows whose dedicated message
                     (the record's sigmas where finite)            is absent
GlobalPosition       position (via the origin), velocity           when no LocalPositionNed or
                                                                   Odometry for gps_fallback_s
HighresImu           gyro as body rates (accelerometer unused)     only with ``fuse_gyro``
==================== ============================================= ===========================

The autopilot's own estimator produces LocalPositionNed, Attitude, AttitudeQuaternion, Odometry
and GlobalPosition from the same data; fusing two of them for one quantity would count one
measurement twice and make the filter overconfident, hence the preferences above.

``GpsGlobalOrigin`` sets the geodetic origin (else the first fix does); ``ClockReset`` restarts
the time base (state kept, covariance inflated); ``TruthState``, ``Heartbeat``, ``SystemTime``
and ``PositionTarget`` are ignored. Every residual wraps yaw. A measurement is rejected when
its normalised innovation squared exceeds ``chi2.ppf(gate_probability, dim)`` under every
noise level; repeated rejections re-initialise what it measures.

The accelerometer is not used: acceleration is not in the state, and using it as an input would
tie the velocity prediction to the attitude and gravity, which the kinematic model leaves out.
The gyro is off by default: the autopilot already reports bias-corrected body rates at 50 Hz
(Attitude), while the raw gyro carries a constant bias the 12-D state cannot absorb
(``python bench/check_estimator.py --fuse-gyro`` shows the cost).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import final

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from twin.errors import ConfigError
from twin.estimator_config import EstimatorConfig
from twin.geodesy import geodetic_to_ned, ned_to_geodetic
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    ClockReset,
    GlobalPosition,
    GpsGlobalOrigin,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Odometry,
    PositionTarget,
    SystemTime,
    TruthState,
)
from twin.outputs import Estimate
from twin.rotations import quat_to_euler
from twin.state import IYAW, STATE_DIM, wrap_angle

__all__ = [
    "BLOCKS",
    "IGNORED_TYPES",
    "MEASUREMENT_TYPES",
    "BlockState",
    "EstimatorConfig",
    "EstimatorCounts",
    "EstimatorState",
    "KalmanEstimator",
    "MeasurementCounts",
    "euler_kinematics_matrix",
    "kinematics",
    "kinematics_jacobian",
]

#: Record types that update the filter, in the order their counts are kept.
MEASUREMENT_TYPES: tuple[str, ...] = (
    "LocalPositionNed",
    "Attitude",
    "AttitudeQuaternion",
    "Odometry",
    "HighresImu",
    "GlobalPosition",
)
#: Record types the estimator reads past (no estimate; counted as ``ignored``).
IGNORED_TYPES: tuple[type, ...] = (TruthState, Heartbeat, SystemTime, PositionTarget)
#: The two independent halves of the state: name -> rows.
BLOCKS: dict[str, slice] = {"translation": slice(0, 6), "rotation": slice(6, 12)}

_TYPE_INDEX = {name: i for i, name in enumerate(MEASUREMENT_TYPES)}
_TR, _ROT = 0, 1
_NB = 6  # rows per block
_YAW = IYAW - _NB  # yaw's row inside the rotation block
_POS, _VEL, _EUL, _RAT = (np.arange(3) + k for k in (0, 3, 6, 9))
#: Sources of the same quantities, most preferred first, per block.
_PRIORITY: tuple[tuple[str, ...], tuple[str, ...]] = (
    ("LocalPositionNed", "Odometry", "GlobalPosition"),
    ("Attitude", "AttitudeQuaternion", "Odometry"),
)
#: Smallest |cos(pitch)| used in the Euler kinematics (pitch within 0.06 deg of +-90 deg).
_MIN_COS_PITCH = 1e-3
#: Variance of position and Euler angles before their first measurement (never emitted).
_UNKNOWN_VAR = 1e6
#: Most integration steps per prediction; a longer gap takes longer steps.
_MAX_SUBSTEPS = 100
#: Floor on a model's probability, so that a model can always come back.
_MIN_MODE_PROBABILITY = 1e-9
_I6 = np.eye(_NB)
_LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# process model


def euler_kinematics_matrix(euler_rad: np.ndarray) -> np.ndarray:
    """``W`` (3, 3) with ``d(roll, pitch, yaw)/dt = W(roll, pitch) @ (p, q, r)``, for ZYX Euler
    angles (3,) rad and FRD body rates. ``|cos(pitch)|`` is floored at 1e-3 (gimbal lock)."""
    sphi, cphi = math.sin(euler_rad[0]), math.cos(euler_rad[0])
    cth = _safe_cos(euler_rad[1])
    tth = math.sin(euler_rad[1]) / cth
    return np.array(
        [
            [1.0, sphi * tth, cphi * tth],
            [0.0, cphi, -sphi],
            [0.0, sphi / cth, cphi / cth],
        ]
    )


def _safe_cos(theta: float) -> float:
    c = math.cos(theta)
    return c if abs(c) >= _MIN_COS_PITCH else math.copysign(_MIN_COS_PITCH, c)


def _block_drift(b: int, xb: np.ndarray) -> np.ndarray:
    """f (6,) of one block: translation [v, 0], rotation [W(e) w, 0]."""
    out = np.zeros(_NB)
    out[0:3] = xb[3:6] if b == _TR else euler_kinematics_matrix(xb[0:3]) @ xb[3:6]
    return out


def _block_jacobian(b: int, xb: np.ndarray) -> np.ndarray:
    """A = df/dx (6, 6) of one block."""
    A = np.zeros((_NB, _NB))
    if b == _TR:
        A[0:3, 3:6] = _I6[:3, :3]  # p' = v
        return A
    A[0:3, 3:6] = euler_kinematics_matrix(xb[0:3])  # e' = W(e) w
    sphi, cphi = math.sin(xb[0]), math.cos(xb[0])
    cth = _safe_cos(xb[1])
    tth = math.sin(xb[1]) / cth
    q, r = xb[4], xb[5]
    qs_rc = q * sphi + r * cphi
    qc_rs = q * cphi - r * sphi
    # roll' = p + (q s_phi + r c_phi) tan(theta)
    A[0, 0] = qc_rs * tth
    A[0, 1] = qs_rc / (cth * cth)
    # pitch' = q c_phi - r s_phi
    A[1, 0] = -qs_rc
    # yaw' = (q s_phi + r c_phi) / cos(theta)
    A[2, 0] = qc_rs / cth
    A[2, 1] = qs_rc * tth / cth
    return A


def _block_propagate(b: int, xb: np.ndarray, dt: float) -> np.ndarray:
    """x(t + dt) of one block without noise: position exact, Euler angles by the midpoint rule."""
    out = xb.copy()
    if b == _TR:
        out[0:3] += xb[3:6] * dt  # p = p + v dt
        return out
    w = xb[3:6]
    mid = xb[0:3] + 0.5 * dt * (euler_kinematics_matrix(xb[0:3]) @ w)
    out[0:3] += dt * (euler_kinematics_matrix(mid) @ w)  # e = e + W(e_mid) w dt
    out[_YAW] = _wrap(out[_YAW])
    return out


def _block_noise(b: int, xb: np.ndarray, dt: float, psd: np.ndarray) -> np.ndarray:
    """Discrete Q (6, 6) over dt for white (angular) acceleration of spectral density psd (3,).

    Translation, per axis: Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]. Rotation: the same with the
    angle rows mapped through W: [[W Qc W' dt^3/3, W Qc dt^2/2], [Qc W' dt^2/2, Qc dt]]."""
    dt2, dt3 = dt * dt / 2.0, dt**3 / 3.0
    Q = np.zeros((_NB, _NB))
    W = _I6[:3, :3] if b == _TR else euler_kinematics_matrix(xb[0:3])
    WQc = W * psd  # W Qc, Qc = diag(psd)
    Q[0:3, 0:3] = WQc @ W.T * dt3
    Q[0:3, 3:6] = WQc * dt2
    Q[3:6, 0:3] = Q[0:3, 3:6].T
    Q[3:6, 3:6] = np.diag(psd * dt)
    return Q


def kinematics(x: np.ndarray) -> np.ndarray:
    """The process model's drift ``f(x)`` (12,) = ``[v, 0, W(e) w, 0]`` for a state x (12,)."""
    return np.concatenate([_block_drift(_TR, x[0:6]), _block_drift(_ROT, x[6:12])])


def kinematics_jacobian(x: np.ndarray) -> np.ndarray:
    """``A = df/dx`` (12, 12) of ``kinematics`` at the state x (12,) (block-diagonal)."""
    A = np.zeros((STATE_DIM, STATE_DIM))
    A[0:6, 0:6] = _block_jacobian(_TR, x[0:6])
    A[6:12, 6:12] = _block_jacobian(_ROT, x[6:12])
    return A


def _wrap(a: float) -> float:
    """A scalar angle (rad) wrapped to (-pi, pi] (as ``twin.state.wrap_angle``)."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def _diff(b: int, a: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """a - ref for block states (..., 6), yaw difference wrapped."""
    d = a - ref
    if b == _ROT:
        d[..., _YAW] = wrap_angle(d[..., _YAW])
    return d


# --------------------------------------------------------------------------------------------
# state and counts


@final
@dataclass(frozen=True, slots=True)
class MeasurementCounts:
    """What happened to the records of one measurement type.

    ``seen``: records that reached the filter; ``fused``: accepted Kalman updates;
    ``rejected``: gated out; ``initialised``: used to set components for the first time;
    ``reinitialised``: used to reset its components after ``reinit_after_rejections``
    consecutive rejections; ``late``: applied at the filter time; ``stale``: too old, dropped;
    ``superseded``: not used because a preferred source of the same quantities is live;
    ``unused``: not fused by configuration; ``empty``: every component NaN; ``nan_rows``: NaN
    components dropped from otherwise usable records.
    """

    seen: int = 0
    fused: int = 0
    rejected: int = 0
    initialised: int = 0
    reinitialised: int = 0
    late: int = 0
    stale: int = 0
    superseded: int = 0
    unused: int = 0
    empty: int = 0
    nan_rows: int = 0

    def bump(self, **increments: int) -> MeasurementCounts:
        """A copy with the named counts increased."""
        return replace(self, **{k: getattr(self, k) + v for k, v in increments.items()})


def _zero_counts() -> tuple[MeasurementCounts, ...]:
    return tuple(MeasurementCounts() for _ in MEASUREMENT_TYPES)


@final
@dataclass(frozen=True, slots=True)
class EstimatorCounts:
    """Run counts: ``by_type`` aligned with ``MEASUREMENT_TYPES``; ``clock_resets``;
    ``ignored`` records (nothing for the filter in them); ``origins`` (GpsGlobalOrigin records
    applied)."""

    by_type: tuple[MeasurementCounts, ...] = field(default_factory=_zero_counts)
    clock_resets: int = 0
    ignored: int = 0
    origins: int = 0

    def of(self, name: str) -> MeasurementCounts:
        """Counts of one measurement type, by record name (e.g. ``"Attitude"``)."""
        if name not in _TYPE_INDEX:
            raise ConfigError(
                f"no measurement type {name!r}; valid ones: {', '.join(MEASUREMENT_TYPES)}"
            )
        return self.by_type[_TYPE_INDEX[name]]

    @property
    def late(self) -> int:
        """Measurements applied at the filter time, all types."""
        return sum(c.late for c in self.by_type)

    @property
    def stale(self) -> int:
        """Measurements dropped as too old, all types."""
        return sum(c.stale for c in self.by_type)

    def rejections(self) -> dict[str, int]:
        """Gate rejections per measurement type."""
        return {n: c.rejected for n, c in zip(MEASUREMENT_TYPES, self.by_type, strict=True)}

    def as_dict(self) -> dict[str, int]:
        """Flat counts for stats: ``"<Type>.<count>"`` per measurement type, plus ``late``,
        ``stale``, ``clock_resets``, ``ignored``, ``origins``."""
        out: dict[str, int] = {}
        for name, c in zip(MEASUREMENT_TYPES, self.by_type, strict=True):
            for f in MeasurementCounts.__dataclass_fields__:
                out[f"{name}.{f}"] = getattr(c, f)
        out.update(
            late=self.late,
            stale=self.stale,
            clock_resets=self.clock_resets,
            ignored=self.ignored,
            origins=self.origins,
        )
        return out

    def _bump(self, name: str, **increments: int) -> EstimatorCounts:
        i = _TYPE_INDEX[name]
        by_type = list(self.by_type)
        by_type[i] = by_type[i].bump(**increments)
        return replace(self, by_type=tuple(by_type))


@final
@dataclass(frozen=True, eq=False, slots=True)
class BlockState:
    """One independent half of the filter (``BLOCKS``) as a bank of M models (M = 2: quiet and
    manoeuvring; 1 without a manoeuvre model): ``x`` (M, 6) the models' means, ``P`` (M, 6, 6)
    their covariances, ``mu`` (M,) their probabilities (summing to 1)."""

    x: np.ndarray
    P: np.ndarray
    mu: np.ndarray

    def combined(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """The mixture's mean (6,) and covariance (6, 6): x = sum mu_j x_j,
        P = sum mu_j (P_j + d_j d_j'), d_j = x_j - x (yaw wrapped)."""
        return _mix(b, self.x, self.P, self.mu)


@final
@dataclass(frozen=True, eq=False, slots=True)
class EstimatorState:
    """Everything the filter carries from one record to the next (read-only arrays).

    ``t_ns``: filter time on the autopilot boot clock (None before the first measurement and
    after a clock reset); ``x`` (12,) the estimate, yaw in (-pi, pi]; ``P`` (12, 12) its
    covariance (block-diagonal); ``blocks``: the translation and rotation model banks behind
    them; ``known`` (12,): components measured so far (position and Euler angles start
    unknown, velocity and rates at 0 with the configured sigma); ``origin``: geodetic origin
    (lat deg, lon deg, alt m MSL) of the local frame for GPS, and ``origin_source`` how it was
    set; ``epoch_start_ns``: first measurement time of this clock epoch; ``last_seen_ns`` and
    ``consecutive_rejections``: per ``MEASUREMENT_TYPES``; ``counts``: run counts.
    """

    t_ns: int | None
    x: np.ndarray
    P: np.ndarray
    blocks: tuple[BlockState, BlockState]
    known: tuple[bool, ...]
    origin: tuple[float, float, float] | None = None
    origin_source: str = ""
    epoch_start_ns: int | None = None
    last_seen_ns: tuple[int | None, ...] = (None,) * len(MEASUREMENT_TYPES)
    consecutive_rejections: tuple[int, ...] = (0,) * len(MEASUREMENT_TYPES)
    counts: EstimatorCounts = field(default_factory=EstimatorCounts)

    @property
    def position_known(self) -> bool:
        """All three position components have been measured."""
        return all(self.known[0:3])

    @property
    def attitude_known(self) -> bool:
        """All three Euler angles have been measured."""
        return all(self.known[6:9])

    @property
    def initialised(self) -> bool:
        """Position and attitude known: the filter emits estimates."""
        return self.position_known and self.attitude_known

    @property
    def manoeuvre_probability(self) -> tuple[float, float]:
        """Probability of the manoeuvre model in the (translation, rotation) halves; 0 without
        one."""
        tr, rot = (float(blk.mu[1]) if blk.mu.size > 1 else 0.0 for blk in self.blocks)
        return tr, rot


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _mix(b: int, xs: np.ndarray, Ps: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mixture: x = sum w_i x_i, P = sum w_i (P_i + d_i d_i'), d_i = x_i - x."""
    if w.size == 1:
        return xs[0].copy(), Ps[0].copy()
    x = xs[0] + w @ _diff(b, xs, xs[0])  # angles averaged on the circle around model 0
    if b == _ROT:
        x[_YAW] = _wrap(x[_YAW])
    d = _diff(b, xs, x)
    P = np.einsum("i,ijk->jk", w, Ps) + (d.T * w) @ d
    return x, P


# --------------------------------------------------------------------------------------------
# measurements


@dataclass(frozen=True, slots=True)
class _Measurement:
    """Rows of the state a record measures: ``rows`` (m,) state indices, ``z`` (m,) values,
    ``sigma`` (m,) 1-sigma noise."""

    rows: np.ndarray
    z: np.ndarray
    sigma: np.ndarray

    def select(self, keep: np.ndarray) -> _Measurement:
        return _Measurement(self.rows[keep], self.z[keep], self.sigma[keep])


def _meas(parts: Iterable[tuple[np.ndarray, object, object]]) -> _Measurement:
    rows, z, sigma = [], [], []
    for r, zi, si in parts:
        rows.append(r)
        z.append(np.asarray(zi, dtype=float).reshape(len(r)))
        sigma.append(np.asarray(si, dtype=float) * np.ones(len(r)))
    return _Measurement(np.concatenate(rows), np.concatenate(z), np.concatenate(sigma))


def _euler_or_nan(q_wxyz: tuple[float, float, float, float]) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.any(q):
        return np.full(3, np.nan)
    return quat_to_euler(q)


def _sigma_or(record_sigma: tuple[float, float, float], default: float) -> np.ndarray:
    s = np.asarray(record_sigma, dtype=float)
    return np.where(np.isfinite(s) & (s > 0.0), s, default)


def _local_position(cfg: EstimatorConfig, r: LocalPositionNed) -> _Measurement:
    return _meas(
        [(_POS, r.pos_ned_m, cfg.local_pos_sigma_m), (_VEL, r.vel_ned_mps, cfg.local_vel_sigma_mps)]
    )


def _attitude(cfg: EstimatorConfig, r: Attitude) -> _Measurement:
    return _meas(
        [
            (_EUL, r.rpy_rad, cfg.attitude_euler_sigma_rad),
            (_RAT, r.rates_frd_rps, cfg.attitude_rate_sigma_rps),
        ]
    )


def _attitude_quaternion(cfg: EstimatorConfig, r: AttitudeQuaternion) -> _Measurement:
    return _meas(
        [
            (_EUL, _euler_or_nan(r.q_wxyz), cfg.attitude_euler_sigma_rad),
            (_RAT, r.rates_frd_rps, cfg.attitude_rate_sigma_rps),
        ]
    )


def _odometry(cfg: EstimatorConfig, r: Odometry) -> _Measurement:
    eul = cfg.odometry_euler_sigma_rad
    return _meas(
        [
            (_POS, r.pos_ned_m, _sigma_or(r.pos_sigma_m, cfg.odometry_pos_sigma_m)),
            (_VEL, r.vel_ned_mps, _sigma_or(r.vel_sigma_mps, cfg.odometry_vel_sigma_mps)),
            (_EUL, _euler_or_nan(r.q_wxyz), _sigma_or(r.rpy_sigma_rad, eul)),
            (_RAT, r.rates_frd_rps, cfg.odometry_rate_sigma_rps),
        ]
    )


def _highres_imu(cfg: EstimatorConfig, r: HighresImu) -> _Measurement:
    return _meas([(_RAT, r.gyro_frd_rps, cfg.gyro_sigma_rps)])


#: Measurement builders by record type (GlobalPosition needs the origin: see _gps_measurement).
_BUILDERS: dict[type, Callable[[EstimatorConfig, object], _Measurement]] = {
    LocalPositionNed: _local_position,  # type: ignore[dict-item]
    Attitude: _attitude,  # type: ignore[dict-item]
    AttitudeQuaternion: _attitude_quaternion,  # type: ignore[dict-item]
    Odometry: _odometry,  # type: ignore[dict-item]
    HighresImu: _highres_imu,  # type: ignore[dict-item]
}


@dataclass(frozen=True, slots=True)
class _BlockInnovation:
    """Block ``block``'s part of a measurement (state ``rows`` (m,)) under each model j: residuals
    ``y`` (M, m) (yaw wrapped), ``H`` (M, m, 6), ``R`` (M, m, m), NIS ``nis_models`` (M,) and
    log-likelihoods ``loglik`` (M,)."""

    block: int
    rows: np.ndarray
    y: np.ndarray
    H: np.ndarray
    R: np.ndarray
    nis_models: np.ndarray
    loglik: np.ndarray


# --------------------------------------------------------------------------------------------
# the filter


@final
class KalmanEstimator:
    """Kalman filter over the 12-D state with explicit state (DESIGN section 3).

    ``init()`` gives the empty state; ``step(state, record)`` returns the next state and the
    ``Estimate`` after that record (None when the record carried nothing the filter used, or
    before position and attitude are both known). Deterministic: the same records give
    bit-identical estimates. Times are the records' ``t_ns`` (autopilot boot clock).
    """

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        cfg = EstimatorConfig() if config is None else config
        if not isinstance(cfg, EstimatorConfig):
            raise ConfigError(f"KalmanEstimator needs an EstimatorConfig, got {type(cfg).__name__}")
        self.config = cfg
        # NIS gate per measurement dimension m = 1..12: chi2.ppf(gate_probability, m)
        self._gate = np.array(
            [np.inf, *(float(chi2.ppf(cfg.gate_probability, m)) for m in range(1, 13))]
        )
        quiet = (np.array(cfg.accel_psd_m2_s3), np.array(cfg.ang_accel_psd_rad2_s3))
        loud = (cfg.manoeuvre_accel_psd_m2_s3, cfg.manoeuvre_ang_accel_psd_rad2_s3)
        #: per block: the spectral densities (M, 3) of its models
        self._psd = tuple(
            np.array([q] if m is None else [q, np.asarray(m)])
            for q, m in zip(quiet, loud, strict=True)
        )

    def gate(self, dim: int) -> float:
        """The NIS threshold for a ``dim``-dimensional measurement."""
        return float(self._gate[dim])

    # -- public steps --------------------------------------------------------------------------

    def init(self) -> EstimatorState:
        """The state before any record: x = 0, position and attitude unknown, velocity and rates
        0 +- the configured initial sigma; each half's models at their stationary
        probabilities."""
        cfg = self.config
        var = np.full(STATE_DIM, _UNKNOWN_VAR)
        var[_VEL] = cfg.initial_vel_sigma_mps**2
        var[_RAT] = cfg.initial_rate_sigma_rps**2
        blocks = []
        for b, rows in enumerate(BLOCKS.values()):
            m = self._psd[b].shape[0]
            rates = cfg.manoeuvre_onset_per_s + cfg.manoeuvre_end_per_s
            p_loud = cfg.manoeuvre_onset_per_s / rates if rates > 0 else 0.5
            mu = np.array([1.0]) if m == 1 else np.array([1.0 - p_loud, p_loud])
            xs = np.zeros((m, _NB))
            Ps = np.repeat(np.diag(var[rows])[None], m, axis=0)
            blocks.append(BlockState(_frozen(xs), _frozen(Ps), _frozen(_floor_mu(mu))))
        known = [False] * STATE_DIM
        for i in (*_VEL, *_RAT):
            known[i] = True
        x, P = _combine(blocks)
        return EstimatorState(
            t_ns=None, x=x, P=P, blocks=(blocks[0], blocks[1]), known=tuple(known)
        )

    def run(self, records: Iterable[object]) -> tuple[EstimatorState, list[Estimate]]:
        """Step through ``records`` from ``init()``; the final state and every estimate."""
        state = self.init()
        out: list[Estimate] = []
        for record in records:
            state, est = self.step(state, record)
            if est is not None:
                out.append(est)
        return state, out

    def counts(self, state: EstimatorState) -> dict[str, int]:
        """The state's run counts as flat JSON-ready numbers for stats:
        ``"<Type>.<count>"`` per measurement type plus ``late``, ``stale``, ``clock_resets``,
        ``ignored``, ``origins`` (see ``EstimatorCounts.as_dict``)."""
        return state.counts.as_dict()

    def step(self, state: EstimatorState, record: object) -> tuple[EstimatorState, Estimate | None]:
        """Process one record (any ``twin.messages.StreamRecord``) at its ``t_ns``."""
        if isinstance(record, ClockReset):
            return self._clock_reset(state), None
        if isinstance(record, GpsGlobalOrigin):
            return self._set_origin(state, record), None
        if isinstance(record, GlobalPosition):
            state, meas = self._gps_measurement(state, record)
            name = "GlobalPosition"
        elif type(record) in _BUILDERS:
            name = type(record).__name__
            meas = _BUILDERS[type(record)](self.config, record)
        else:  # IGNORED_TYPES, and anything else without state in it
            counts = replace(state.counts, ignored=state.counts.ignored + 1)
            return replace(state, counts=counts), None
        return self._measure(state, name, int(record.t_ns), meas)  # type: ignore[attr-defined]

    # -- records that are not measurements -----------------------------------------------------

    def _clock_reset(self, state: EstimatorState) -> EstimatorState:
        cfg = self.config
        inflate = np.empty(STATE_DIM)
        inflate[_POS] = cfg.reset_pos_sigma_m**2
        inflate[_VEL] = cfg.reset_vel_sigma_mps**2
        inflate[_EUL] = cfg.reset_euler_sigma_rad**2
        inflate[_RAT] = cfg.reset_rate_sigma_rps**2
        blocks = [
            BlockState(blk.x, _frozen(blk.P + np.diag(inflate[rows])), blk.mu)  # P = P + P_reset
            for blk, rows in zip(state.blocks, BLOCKS.values(), strict=True)
        ]
        x, P = _combine(blocks)
        counts = replace(state.counts, clock_resets=state.counts.clock_resets + 1)
        return replace(
            state,
            t_ns=None,
            x=x,
            P=P,
            blocks=(blocks[0], blocks[1]),
            epoch_start_ns=None,
            last_seen_ns=(None,) * len(MEASUREMENT_TYPES),
            consecutive_rejections=(0,) * len(MEASUREMENT_TYPES),
            counts=counts,
        )

    def _set_origin(self, state: EstimatorState, r: GpsGlobalOrigin) -> EstimatorState:
        origin = (float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m))
        if not all(math.isfinite(v) for v in origin) or abs(origin[0]) >= 89.0:
            counts = replace(state.counts, ignored=state.counts.ignored + 1)
            return replace(state, counts=counts)
        counts = replace(state.counts, origins=state.counts.origins + 1)
        return replace(state, origin=origin, origin_source="GpsGlobalOrigin", counts=counts)

    def _gps_measurement(
        self, state: EstimatorState, r: GlobalPosition
    ) -> tuple[EstimatorState, _Measurement]:
        """The fix in the local frame. Without an origin, a fix while the position is known
        anchors one (so that the fix maps onto the estimate); otherwise, once GPS is in use,
        the fix itself becomes the origin."""
        cfg = self.config
        fix = (float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m))
        finite_fix = all(math.isfinite(v) for v in fix) and abs(fix[0]) < 89.0
        if state.origin is None and finite_fix:
            if state.position_known:
                lat, lon, alt = ned_to_geodetic(-state.x[_POS], fix)
                origin = (float(lat), float(lon), float(alt))
                state = replace(state, origin=origin, origin_source="first fix, anchored")
            elif not self._superseded(state, "GlobalPosition", _TR, int(r.t_ns)):
                state = replace(state, origin=fix, origin_source="first fix")
        sig_pos = (cfg.gps_horizontal_sigma_m, cfg.gps_horizontal_sigma_m, cfg.gps_vertical_sigma_m)
        vel = (_VEL, r.vel_ned_mps, cfg.gps_vel_sigma_mps)
        if state.origin is None:  # no local frame for the fix yet: velocity only
            return state, _meas([vel])
        pos = geodetic_to_ned(*fix, state.origin) if finite_fix else np.full(3, np.nan)
        return state, _meas([(_POS, pos, sig_pos), vel])

    # -- measurements ----------------------------------------------------------------------------

    def _superseded(self, state: EstimatorState, name: str, b: int, t_ns: int) -> bool:
        """A preferred source of block b's quantities arrived within the fallback window
        before t_ns (before it is first seen, the window counts from the epoch's first
        measurement, so a fallback source waits for the preferred one at start-up)."""
        order = _PRIORITY[b]
        if name not in order:
            return False
        cfg = self.config
        window_s = cfg.gps_fallback_s if name == "GlobalPosition" else cfg.fallback_window_s
        for better in order[: order.index(name)]:
            ref = state.last_seen_ns[_TYPE_INDEX[better]]
            if ref is None:
                ref = t_ns if state.epoch_start_ns is None else state.epoch_start_ns
            if (t_ns - ref) * 1e-9 <= window_s:
                return True
        return False

    def _measure(
        self, state: EstimatorState, name: str, t_ns: int, meas: _Measurement
    ) -> tuple[EstimatorState, Estimate | None]:
        cfg = self.config
        ti = _TYPE_INDEX[name]
        inc = {"seen": 1}  # this record's count increments, applied once at the end

        def skip(reason: str, **changes: object) -> tuple[EstimatorState, None]:
            inc[reason] = 1
            return replace(state, counts=state.counts._bump(name, **inc), **changes), None

        if name == "HighresImu" and not cfg.fuse_gyro:
            return skip("unused")

        # never let NaN into the filter: drop those rows
        finite = np.isfinite(meas.z) & np.isfinite(meas.sigma)
        if not finite.any():
            return skip("empty")
        if not finite.all():
            inc["nan_rows"] = int((~finite).sum())
            meas = meas.select(finite)

        # time: predict forward; apply a slightly late one at the filter time; drop stale ones
        lag_s = 0.0
        if state.t_ns is not None:
            lag_s = (state.t_ns - t_ns) * 1e-9
            if lag_s > cfg.late_tolerance_s:
                return skip("stale")
        seen = list(state.last_seen_ns)
        seen[ti] = t_ns if seen[ti] is None else max(seen[ti], t_ns)
        epoch_start = t_ns if state.epoch_start_ns is None else state.epoch_start_ns
        state = replace(state, epoch_start_ns=epoch_start, last_seen_ns=tuple(seen))

        # a preferred source of the same quantities is live: keep only the other rows
        keep = np.ones(meas.rows.size, dtype=bool)
        for b, in_block in enumerate((meas.rows < _NB, meas.rows >= _NB)):
            if in_block.any() and self._superseded(state, name, b, t_ns):
                keep &= ~in_block
        if not keep.any():
            return skip("superseded")
        if not keep.all():
            meas = meas.select(keep)

        blocks = list(state.blocks)
        if state.t_ns is None:
            t_filter = t_ns
        elif lag_s <= 0.0:
            blocks = [self._advance(b, blk, -lag_s) for b, blk in enumerate(blocks)]
            t_filter, lag_s = t_ns, 0.0
        else:
            t_filter = state.t_ns
            inc["late"] = 1

        consecutive = list(state.consecutive_rejections)
        known = state.known
        nis, accepted = float("nan"), True
        if not all(known[i] for i in meas.rows):
            # first measurement of these components: set them from it, with its R
            blocks = _set_components(blocks, meas)
            known = _mark_known(known, meas.rows)
            inc["initialised"] = 1
            consecutive[ti] = 0
        else:
            parts = [
                self._innovation(b, blocks[b], meas, lag_s)
                for b, in_block in enumerate((meas.rows < _NB, meas.rows >= _NB))
                if in_block.any()
            ]
            # rejected when implausible under every model (of each independent half)
            nis_best = sum(float(p.nis_models.min()) for p in parts)
            if nis_best <= self._gate[meas.rows.size]:
                nis = 0.0
                for p in parts:  # the halves are independent: their NIS add up
                    blocks[p.block], nis_block = _update_block(p.block, blocks[p.block], p)
                    nis += nis_block
                inc["fused"] = 1
                consecutive[ti] = 0
            else:
                consecutive[ti] += 1
                if consecutive[ti] >= cfg.reinit_after_rejections:
                    # the filter has lost this source: restart its components from it
                    blocks = _set_components(blocks, meas)
                    inc["reinitialised"] = 1
                    consecutive[ti] = 0
                else:
                    accepted = False
                    inc["rejected"] = 1

        x, P = _combine(blocks)
        state = replace(
            state,
            t_ns=t_filter,
            x=x,
            P=P,
            blocks=(blocks[0], blocks[1]),
            known=known,
            consecutive_rejections=tuple(consecutive),
            counts=state.counts._bump(name, **inc),
        )
        if not state.initialised:
            return state, None
        est = Estimate(
            t_ns=t_filter,
            x=x,
            P=P,
            nis=nis,
            nis_dim=int(meas.rows.size) if math.isfinite(nis) else 0,
            measurement=name,
            accepted=accepted,
        )
        return state, est

    def _advance(self, b: int, blk: BlockState, dt: float) -> BlockState:
        """IMM prediction of one block over dt s: mix the models through the Markov chain, then
        predict each with its own process noise."""
        if dt <= 0.0:
            return blk
        xs, Ps, mu = blk.x, blk.P, blk.mu
        m = mu.size
        if m > 1:
            a = -math.expm1(-self.config.manoeuvre_onset_per_s * dt)  # quiet -> manoeuvre
            e = -math.expm1(-self.config.manoeuvre_end_per_s * dt)  # manoeuvre -> quiet
            T = np.array([[1.0 - a, a], [e, 1.0 - e]])  # T[i, j] = p(model j | model i)
            c = mu @ T  # c_j = sum_i T_ij mu_i
            w = (T * mu[:, None]) / c[None, :]  # w_ij = T_ij mu_i / c_j
            mixed = [_mix(b, xs, Ps, w[:, j]) for j in range(m)]
            xs = np.array([mx for mx, _ in mixed])
            Ps = np.array([mp for _, mp in mixed])
            mu = c
        n = min(_MAX_SUBSTEPS, max(1, math.ceil(dt / self.config.max_predict_step_s - 1e-9)))
        h = dt / n
        out_x = np.empty_like(xs)
        out_P = np.empty_like(Ps)
        for j in range(m):
            xj, Pj = xs[j], Ps[j]
            for _ in range(n):
                F = _I6 + _block_jacobian(b, xj) * h  # F = I + A(x) dt
                Q = _block_noise(b, xj, h, self._psd[b][j])
                _, Pj = kf_predict(xj, Pj, F, Q)  # P = FPF' + Q
                xj = _block_propagate(b, xj, h)  # x = x + f(x) dt (not F x: f is nonlinear)
            out_x[j], out_P[j] = xj, Pj
        return BlockState(_frozen(out_x), _frozen(out_P), _frozen(_floor_mu(mu)))

    def _innovation(
        self, b: int, blk: BlockState, meas: _Measurement, lag_s: float
    ) -> _BlockInnovation:
        """Block b's rows of a measurement against each of its models.

        A late measurement (taken lag_s before the filter time) is compared with each model
        taken back to its time, x_m = x - f(x) lag, so H = E (I - A lag), and the process noise
        over the lag is added to R (its correlation with the estimate is neglected)."""
        sel = (meas.rows >= _NB) if b == _ROT else (meas.rows < _NB)
        rows = meas.rows[sel]
        local = rows - _NB * b
        z, R0 = meas.z[sel], np.diag(meas.sigma[sel] ** 2)
        k = local.size
        E = np.zeros((k, _NB))
        E[np.arange(k), local] = 1.0
        yaw = local == _YAW if b == _ROT else np.zeros(k, dtype=bool)
        m = blk.mu.size
        ys, Hs, Rs = (np.empty(s) for s in ((m, k), (m, k, _NB), (m, k, k)))
        nis_models, loglik = np.empty(m), np.empty(m)
        for j in range(m):
            xj, Pj = blk.x[j], blk.P[j]
            if lag_s > 0.0:
                H = E @ (_I6 - _block_jacobian(b, xj) * lag_s)
                predicted = (xj - _block_drift(b, xj) * lag_s)[local]
                R = R0 + E @ _block_noise(b, xj, lag_s, self._psd[b][j]) @ E.T
            else:
                H, predicted, R = E, xj[local], R0
            y = z - predicted  # y = z - h(x)
            y[yaw] = wrap_angle(y[yaw])
            S = H @ Pj @ H.T + R  # S = HPH' + R
            Sinv_y = np.linalg.solve(S, y)
            nis_models[j] = float(y @ Sinv_y)  # NIS = y' S^-1 y
            loglik[j] = -0.5 * (nis_models[j] + np.linalg.slogdet(S)[1] + k * _LOG_2PI)
            ys[j], Hs[j], Rs[j] = y, H, R
        return _BlockInnovation(b, rows, ys, Hs, Rs, nis_models, loglik)


def _update_block(b: int, blk: BlockState, inn: _BlockInnovation) -> tuple[BlockState, float]:
    """Update every model with its residual, and the model probabilities with their
    likelihoods, mu_j = mu_j L_j / sum_i mu_i L_i; with the NIS of the update,
    sum_j mu_j NIS_j under the updated probabilities.

    (The NIS against the models' moment-matched mixture is not chi-square: the manoeuvre model's
    wide prediction dominates its covariance even when the quiet model explains the
    measurement; weighting by the posterior scores each model in the regime it claims.)"""
    m = blk.mu.size
    xs = np.empty_like(blk.x)
    Ps = np.empty_like(blk.P)
    for j in range(m):
        H = inn.H[j]
        # filterpy's residual is z - Hx: hand it z = Hx + y, so that it uses the wrapped y
        xj, Pj = kf_update(blk.x[j], blk.P[j], H @ blk.x[j] + inn.y[j], inn.R[j], H)  # Joseph
        if b == _ROT:
            xj[_YAW] = _wrap(xj[_YAW])
        xs[j], Ps[j] = xj, 0.5 * (Pj + Pj.T)
    logw = np.log(blk.mu) + inn.loglik
    mu = np.exp(logw - logw.max())
    mu /= mu.sum()
    nis = float(mu @ inn.nis_models)
    return BlockState(_frozen(xs), _frozen(Ps), _frozen(_floor_mu(mu))), nis


def _floor_mu(mu: np.ndarray) -> np.ndarray:
    mu = np.maximum(mu, _MIN_MODE_PROBABILITY)
    return mu / mu.sum()


def _set_components(blocks: list[BlockState], meas: _Measurement) -> list[BlockState]:
    """In every model: x[rows] = z, P[rows, :] = P[:, rows] = 0, P[rows, rows] = R."""
    out = list(blocks)
    for b in (_TR, _ROT):
        sel = (meas.rows >= _NB) if b == _ROT else (meas.rows < _NB)
        if not sel.any():
            continue
        local = meas.rows[sel] - _NB * b
        xs = np.array(out[b].x)
        Ps = np.array(out[b].P)
        xs[:, local] = meas.z[sel]
        if b == _ROT:
            xs[:, _YAW] = wrap_angle(xs[:, _YAW])
        Ps[:, local, :] = 0.0
        Ps[:, :, local] = 0.0
        Ps[:, local, local] = meas.sigma[sel] ** 2
        out[b] = BlockState(_frozen(xs), _frozen(Ps), out[b].mu)
    return out


def _combine(blocks: list[BlockState] | tuple[BlockState, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The 12-D estimate (12,) and its block-diagonal covariance (12, 12) from the halves."""
    x = np.empty(STATE_DIM)
    P = np.zeros((STATE_DIM, STATE_DIM))
    for b, rows in enumerate(BLOCKS.values()):
        x[rows], P[rows, rows] = blocks[b].combined(b)
    return _frozen(x), _frozen(P)


def _mark_known(known: tuple[bool, ...], rows: np.ndarray) -> tuple[bool, ...]:
    out = list(known)
    for i in rows.tolist():
        out[i] = True
    return tuple(out)
