"""The twin's state estimator: a Kalman filter (filterpy 2.0.0) over the 12-D state.

State ``x = [x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r]`` (docs/architecture.md §3): position
(m)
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

Implementation (speed: the twin replays flights at 50x real time, about 250 records per second
of flight, two thirds of them read past; ``python bench/bench_estimator.py`` times it). A
record the filter reads past, an unused gyro record and a superseded fallback record
(AttitudeQuaternion, GlobalPosition) return after a few tuple operations, before any numpy
work; states and counts are copied by generated field-by-field constructors, not
``dataclasses.replace``. For a fused record, the models of both halves are predicted together,
stacked as (N, 6) means and (N, 6, 6) covariances, with batched matrix products; the IMM
mixture of two models uses its closed form ``P = w0 P0 + w1 P1 + w0 w1 d d'`` (d = x1 - x0);
the 6-vectors are Python floats; the chi-square gates are computed once; the inverse and
log-determinant of S come from numpy's LAPACK kernels without their per-call wrapper.

filterpy's ``predict`` / ``update`` cost about 5 / 17 us a call here, and a fused record takes
four predictions and two updates, one model at a time: that path costs about 3.5x the batched
one. So the fast path writes their equations out inline, batched over the models, each quoted
next to its code: the prediction
``P = F P F' + Q`` (computed as ``[F | G] blockdiag(P, Qb) [F | G]'`` with ``Q = G Qb G'``),
and the update ``y = z - Hx``, ``S = H P H' + R``, ``K = P H' S^-1``, ``x = x + K y`` and the
Joseph form ``P = (I - K H) P (I - K H)' + K R K'`` (then symmetrised), the operations
``filterpy.kalman.update`` performs. ``KalmanEstimator(config, reference=True)`` runs the same
filter with the original per-model code through filterpy's ``predict`` / ``update``; the tests
check that both give the same x, P and NIS to round-off (1e-9 relative), and against results
stored from the filter before the rewrite.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any, final

import numpy as np

from twin.errors import ConfigError
from twin.geodesy import geodetic_to_ned, ned_to_geodetic
from twin.messages import (
    Attitude,
    AttitudeQuaternion,
    ClockReset,
    GlobalPosition,
    GlobalPositionTarget,
    GpsGlobalOrigin,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Odometry,
    PositionTarget,
    SystemTime,
    TruthState,
)
from twin.state import IYAW, STATE_DIM, wrap_angle
from twin.stream.chi2 import chi2_ppf
from twin.stream.estimator_config import EstimatorConfig
from twin.stream.outputs import Estimate
from twin.stream.targets import localise_target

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
#: Attitude known but no position this long after an epoch's first measurement: estimates go
#: out attitude-only (position and velocity components never measured are NaN).
ATTITUDE_ONLY_AFTER_NS = 2_000_000_000

IGNORED_TYPES: tuple[type, ...] = (
    TruthState,
    Heartbeat,
    SystemTime,
    PositionTarget,
    GlobalPositionTarget,
)
#: The two independent halves of the state: name -> rows.
BLOCKS: dict[str, slice] = {"translation": slice(0, 6), "rotation": slice(6, 12)}

_TYPE_INDEX = {name: i for i, name in enumerate(MEASUREMENT_TYPES)}
_TR, _ROT = 0, 1
_NB = 6  # rows per block
_YAW = IYAW - _NB  # yaw's row inside the rotation block
_POS, _VEL, _EUL, _RAT = (np.arange(3) + k for k in (0, 3, 6, 9))
#: The same rows as tuples (the measurement code works on plain tuples).
_ROWS_POS, _ROWS_VEL, _ROWS_EUL, _ROWS_RAT = ((k, k + 1, k + 2) for k in (0, 3, 6, 9))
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
#: Most measurement layouts (rows, sigmas) kept precomputed per estimator.
_LAYOUT_CACHE_SIZE = 256
_isfinite = math.isfinite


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
# fast copies of frozen dataclasses

_COPIERS: dict[tuple[Any, ...], Callable[..., Any]] = {}


def _replaced(t: tuple[Any, ...], i: int, value: Any) -> tuple[Any, ...]:
    """The tuple t with t[i] = value."""
    out = list(t)
    out[i] = value
    return tuple(out)


def _generate(key: tuple[Any, ...], header: str, lines: list[str], env: dict[str, Any]) -> Any:
    """Compile ``def <header>: <lines>`` in env, keep it under key, return it."""
    source = f"def {header}:\n" + "\n".join(f"    {line}" for line in lines)
    exec(source, env)  # from the dataclasses' own field names only
    fn = env[header.split("(")[0]]
    _COPIERS[key] = fn
    return fn


def _setters(cls: type, prefix: str, env: dict[str, Any]) -> list[str]:
    """The field names of cls; puts their slot setters in env as ``<prefix>_<field>``."""
    names = [f.name for f in fields(cls)]
    for n in names:
        env[f"{prefix}_{n}"] = cls.__dict__[n].__set__
    return names


def _copier(cls: type, changed: tuple[str, ...], add: bool = False) -> Callable[..., Any]:
    """``f(obj, *values)``: a copy of the frozen slots dataclass instance ``obj`` with the fields
    ``changed`` set to ``values`` (``add``: increased by them), in that order.

    What ``dataclasses.replace`` does for these classes (their ``__init__`` only stores the
    fields), without its generic overhead: the code is generated once per field set, like the
    dataclass's own ``__init__``, and stores through the slots' descriptors."""
    key = (cls, changed, add)
    fn = _COPIERS.get(key)
    if fn is not None:
        return fn
    env: dict[str, Any] = {"_new": object.__new__, "_cls": cls}
    names = _setters(cls, "set", env)
    if set(changed) - set(names):
        raise TypeError(f"{cls.__name__} has no field(s) {sorted(set(changed) - set(names))}")
    lines = ["new = _new(_cls)"]
    for n in names:
        value = f"obj.{n}"
        if n in changed:
            value = f"obj.{n} + v_{n}" if add else f"v_{n}"
        lines.append(f"set_{n}(new, {value})")
    lines.append("return new")
    args = "".join(f", v_{n}" for n in changed)
    return _generate(key, f"copy(obj{args})", lines, env)


def _type_bumper(increments: tuple[str, ...]) -> Callable[..., Any]:
    """``f(counts, i, *values)``: the ``EstimatorCounts`` counts with the ``MeasurementCounts``
    fields ``increments`` of ``by_type[i]`` increased by values (one generated function)."""
    key = ("bump", increments)
    fn = _COPIERS.get(key)
    if fn is not None:
        return fn
    env: dict[str, Any] = {"_new": object.__new__, "_MC": MeasurementCounts, "_replaced": _replaced}
    env["_EC"] = EstimatorCounts
    names = _setters(MeasurementCounts, "mc", env)
    if set(increments) - set(names):
        raise TypeError(f"MeasurementCounts has no field(s) {set(increments) - set(names)}")
    lines = ["by_type = counts.by_type", "c = by_type[i]", "nc = _new(_MC)"]
    for n in names:
        lines.append(f"mc_{n}(nc, c.{n} + v_{n})" if n in increments else f"mc_{n}(nc, c.{n})")
    lines.append("new = _new(_EC)")
    for n in _setters(EstimatorCounts, "ec", env):
        value = "_replaced(by_type, i, nc)" if n == "by_type" else f"counts.{n}"
        lines.append(f"ec_{n}(new, {value})")
    lines.append("return new")
    args = "".join(f", v_{n}" for n in increments)
    return _generate(key, f"bump(counts, i{args})", lines, env)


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
        return _copier(MeasurementCounts, tuple(increments), add=True)(self, *increments.values())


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
        return _bump_type(self, _TYPE_INDEX[name], increments)


def _bump_type(counts: EstimatorCounts, i: int, increments: dict[str, int]) -> EstimatorCounts:
    """counts with ``by_type[i]`` increased by ``increments``."""
    return _type_bumper(tuple(increments))(counts, i, *increments.values())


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


# copies of the states and counts with some fields changed, by the fields they change
_ADD_IGNORED = _copier(EstimatorCounts, ("ignored",), add=True)
_SET_COUNTS = _copier(EstimatorState, ("counts",))
_SET_SEEN = _copier(EstimatorState, ("epoch_start_ns", "last_seen_ns", "counts"))
_SET_ORIGIN = _copier(EstimatorState, ("origin", "origin_source", "counts"))
_SET_STEP = _copier(
    EstimatorState,
    (
        "t_ns",
        "x",
        "P",
        "blocks",
        "known",
        "epoch_start_ns",
        "last_seen_ns",
        "consecutive_rejections",
        "counts",
    ),
)
_make_block = _copier(BlockState, ("x", "P", "mu"))  # called with obj None: a new bank
_BUMP_UNUSED = _type_bumper(("seen", "unused"))
_BUMP_SUPERSEDED = _type_bumper(("seen", "superseded"))
_BUMP_NAN_SUPERSEDED = _type_bumper(("seen", "nan_rows", "superseded"))
_BUMP_FUSED = _type_bumper(("seen", "fused"))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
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


def _floor_mu(mu: np.ndarray) -> np.ndarray:
    mu = np.maximum(mu, _MIN_MODE_PROBABILITY)
    return mu / mu.sum()


def _floor_mu_list(mu: list[float]) -> np.ndarray:
    """``_floor_mu`` of a short list, as a read-only array."""
    mu = [m if m > _MIN_MODE_PROBABILITY else _MIN_MODE_PROBABILITY for m in mu]
    total = sum(mu)
    return _frozen(np.array([m / total for m in mu]))


def _inv_logdet(S: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """S^-1 and log|det S| (a list) of a stack of symmetric positive-definite matrices
    (M, k, k); np.linalg raises LinAlgError for a singular S."""
    return np.linalg.inv(S), np.linalg.slogdet(S)[1].tolist()


# --------------------------------------------------------------------------------------------
# measurements


@final
class _Layout:
    """Where one block's part of a measurement goes: ``block``; ``rows`` (k,) the block's rows
    it measures (0-5), ``idx`` the same as an index array; ``r`` (k,) variances and ``R``
    (k, k) = diag(r); ``H`` (k, 6) the selection matrix, None when all six rows are measured
    (H = I); ``yaw``: the position of yaw in ``rows`` (-1: yaw not measured); ``sel``: the
    positions of its rows in the measurement (None: all of them)."""

    __slots__ = ("H", "R", "block", "idx", "r", "rows", "sel", "yaw")

    def __init__(
        self,
        block: int,
        rows: tuple[int, ...],
        sigma: tuple[float, ...],
        sel: tuple[int, ...] | None,
    ) -> None:
        k = len(rows)
        self.block, self.rows = block, rows
        self.idx = _frozen(np.array(rows, dtype=np.intp))
        self.r = _frozen(np.array(sigma, dtype=float) ** 2)
        self.R = _frozen(np.diag(self.r))
        self.H: np.ndarray | None = None
        if rows != tuple(range(_NB)):
            H = np.zeros((k, _NB))
            H[np.arange(k), self.idx] = 1.0
            self.H = _frozen(H)
        self.yaw = rows.index(_YAW) if block == _ROT and _YAW in rows else -1
        self.sel = sel


#: One block's part of a measurement: its layout and its values z (k,).
_Part = tuple[_Layout, np.ndarray]


def _sigma_or(record_sigma: tuple[float, float, float], default: float) -> tuple[float, ...]:
    out = []
    for s in _vec(record_sigma, 3):
        s = float(s)
        out.append(s if _isfinite(s) and s > 0.0 else default)
    return tuple(out)


def _vec(v: Iterable[float], n: int) -> tuple[float, ...]:
    t = tuple(v)
    if len(t) != n:
        raise ValueError(f"expected {n} components, got {len(t)}")
    return t


def _euler_or_nan(q_wxyz: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """ZYX Euler angles (rad) of a w-first quaternion (normalised here), NaN when it is not
    four finite numbers, not all zero; the arithmetic of ``twin.rotations.quat_to_euler``."""
    q = tuple(q_wxyz)
    if len(q) != 4 or not all(map(_isfinite, q)) or not any(q):
        return (math.nan, math.nan, math.nan)
    w, x, y, z = (float(c) for c in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if norm == 0.0 or not _isfinite(norm):
        raise ConfigError("quaternions must be finite and non-zero")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(min(1.0, max(-1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def _euler_rows(q_wxyz: tuple[float, ...]) -> int:
    """How many finite Euler angles ``_euler_or_nan`` gives for the quaternion (0 or 3); -1
    when only it can tell (it raises for a norm of 0 or one that overflows)."""
    if len(q_wxyz) != 4:
        return 0
    w, x, y, z = q_wxyz
    s = w * w + x * x + y * y + z * z
    if 0.0 < s < math.inf:
        return 3
    return 0 if s != s else -1  # NaN: a component not finite


#: Block b's part of a measurement under each model j: (b, NIS (M,), log-likelihoods (M,),
#: what the update needs (its algebra's own)).
_BlockInnovation = tuple[int, list[float], list[float], tuple[Any, ...]]


# --------------------------------------------------------------------------------------------
# the arithmetic on the model banks

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@final
class _FastAlgebra:
    """The filter's arithmetic on the model banks, batched over models and halves.

    The models of both halves are predicted together, stacked in one (N, 6) mean and
    (N, 6, 6) covariance array, translation first (N = M_translation + M_rotation); the
    ``BlockState`` pair made from them holds views. The default layout, two models per half,
    has its own straight-line code (``_advance22``, ``_combine22``), with the 6-vectors as
    Python floats.

    The prediction of every model, P = F P F' + G Qb G', is one product ``L M L'`` with
    ``L = [F | G]`` (6, 12) and ``M = blockdiag(P, Qb)`` (12, 12); the rows of L of the
    translation models and the Qb half of M depend on the step only."""

    def __init__(self, cfg: EstimatorConfig, psd: tuple[np.ndarray, np.ndarray]) -> None:
        m_tr, m_rot = psd[0].shape[0], psd[1].shape[0]
        n = m_tr + m_rot
        self.m_tr, self.n = m_tr, n
        self.spans = ((0, m_tr), (m_tr, m_rot))
        self.imm = max(m_tr, m_rot) > 1
        self.onset, self.end = cfg.manoeuvre_onset_per_s, cfg.manoeuvre_end_per_s
        self.max_step = cfg.max_predict_step_s
        # Q without the angle mapping, per model: Qb = dt^3/3 B0 + dt^2/2 B1 + dt B2 with
        # B0 = [[Qc, 0], [0, 0]], B1 = [[0, Qc], [Qc, 0]], B2 = [[0, 0], [0, Qc]]
        basis = np.zeros((3, n, _NB, _NB))
        for j, q in enumerate(np.concatenate(psd)):
            for a in range(3):
                basis[0, j, a, a] = q[a]
                basis[1, j, a, a + 3] = basis[1, j, a + 3, a] = q[a]
                basis[2, j, a + 3, a + 3] = q[a]
        self.q_basis = basis.reshape(3, n * _NB * _NB)
        #: (h, L0, M0) of the last step size (see _step_arrays)
        self._step: tuple[float, np.ndarray, np.ndarray] = (math.nan, np.empty(0), np.empty(0))
        #: per half, the last bank whose means were turned into lists, and the lists
        self._lists: list[tuple[Any, Any]] = [(None, None), (None, None)]
        if (m_tr, m_rot) == (2, 2):
            self.advance = self._advance22  # type: ignore[method-assign]
            self.combine = self._combine22  # type: ignore[method-assign]

    def _split(
        self, X: np.ndarray, P: np.ndarray, mu_tr: np.ndarray, mu_rot: np.ndarray
    ) -> tuple[BlockState, BlockState]:
        """The bank pair viewing the stacked X (N, 6), P (N, 6, 6) (made read-only)."""
        m = self.m_tr
        X.setflags(write=False)
        P.setflags(write=False)
        return _make_block(None, X[:m], P[:m], mu_tr), _make_block(None, X[m:], P[m:], mu_rot)

    def _step_arrays(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """L0 (N, 6, 12) and M0 (N, 12, 12) for a step of h s: L = [F | G] with F = I + A h,
        G = I of the translation models (identity rows for the rotation models, filled in
        per step), M = blockdiag(0, Qb) (P filled in per step); kept for the last h (nearly
        always the same)."""
        step = self._step
        if step[0] != h:
            n, m = self.n, self.m_tr
            L = np.zeros((n, _NB, 2 * _NB))
            L[:, :, 0:_NB] = L[:, :, _NB:] = _I6
            L[:m, 0:3, 3:6] = _I6[:3, :3] * h  # F = I + A dt, p' = v
            dt3, dt2 = h**3 / 3.0, h * h / 2.0
            M = np.zeros((n, 2 * _NB, 2 * _NB))
            M[:, _NB:, _NB:] = (np.array((dt3, dt2, h)) @ self.q_basis).reshape(n, _NB, _NB)
            step = self._step = (h, L, M)
        return step[1], step[2]

    # -- prediction ------------------------------------------------------------------------------

    def advance(self, blocks: tuple[BlockState, BlockState], dt: float) -> tuple[BlockState, ...]:
        """IMM prediction of both halves over dt s: mix the models through the Markov chain,
        then predict each with its own process noise."""
        if dt <= 0.0:
            return blocks
        tr, rot = blocks
        X = tr.x.tolist() + rot.x.tolist()
        P = np.concatenate((tr.P, rot.P))
        mus = [tr.mu.tolist(), rot.mu.tolist()]
        if self.imm:
            X, P, mus = self._mix_models(X, P, mus, dt)
        n = min(_MAX_SUBSTEPS, max(1, math.ceil(dt / self.max_step - 1e-9)))
        h = dt / n
        for _ in range(n):
            X, P = self._predict(X, P, h)
        return self._split(np.array(X), P, _floor_mu_list(mus[0]), _floor_mu_list(mus[1]))

    def _mix_models(
        self, X: list[list[float]], P: np.ndarray, mus: list[list[float]], dt: float
    ) -> tuple[list[list[float]], np.ndarray, list[list[float]]]:
        """IMM mixing: model j of a half starts from the mixture of its models with weights
        w_ij = T_ij mu_i / c_j, c_j = sum_i T_ij mu_i (its predicted probability). For two
        models, with d = x1 - x0: x_j = x0 + w_1j d and P_j = w_0j P0 + w_1j P1 + w_0j w_1j d d'
        (the moment-matched mixture in closed form)."""
        a = -math.expm1(-self.onset * dt)  # quiet -> manoeuvre
        e = -math.expm1(-self.end * dt)  # manoeuvre -> quiet
        t00, t01, t10, t11 = 1.0 - a, a, e, 1.0 - e  # T[i, j] = p(model j | model i)
        n = self.n
        coef = [[0.0] * (n + 2) for _ in range(n)]  # P_r = sum_s coef_rs P_s + coef_r,n+b D_b
        D = [[0.0] * _NB, [0.0] * _NB]
        X = list(X)
        out_mu = []
        for b, (o, m) in enumerate(self.spans):
            if m == 1:
                coef[o][o] = 1.0
                out_mu.append(mus[b])
                continue
            mu0, mu1 = mus[b]
            c0 = mu0 * t00 + mu1 * t10  # c_j = sum_i T_ij mu_i
            c1 = mu0 * t01 + mu1 * t11
            x0, x1 = X[o], X[o + 1]
            d = [u - v for u, v in zip(x1, x0, strict=True)]
            if b == _ROT:
                d[_YAW] = _wrap(d[_YAW])
            D[b] = d
            w = ((t00 * mu0 / c0, t10 * mu1 / c0), (t01 * mu0 / c1, t11 * mu1 / c1))
            for j, (w0, w1) in enumerate(w):
                xj = [u + w1 * v for u, v in zip(x0, d, strict=True)]
                if b == _ROT:
                    xj[_YAW] = _wrap(xj[_YAW])  # angles averaged on the circle around model 0
                X[o + j] = xj
                row = coef[o + j]
                row[o], row[o + 1], row[n + b] = w0, w1, w0 * w1
            out_mu.append([c0, c1])
        Dm = np.array(D)
        DD = (Dm[:, :, None] * Dm[:, None, :]).reshape(2, _NB * _NB)
        P = np.array(coef) @ np.concatenate((P.reshape(n, _NB * _NB), DD))
        return X, P.reshape(n, _NB, _NB), out_mu

    def _means(self, b: int, blk: BlockState) -> list[list[float]]:
        """blk.x as lists (kept for the last bank of each half; never changed in place)."""
        last = self._lists[b]
        if last[0] is blk:
            return last[1]
        xs = blk.x.tolist()
        self._lists[b] = (blk, xs)
        return xs

    def _advance22(
        self, blocks: tuple[BlockState, BlockState], dt: float
    ) -> tuple[BlockState, ...]:
        """``advance`` for two models per half, straight through."""
        if dt <= 0.0:
            return blocks
        tr, rot = blocks
        (u0, u1), (v0, v1) = tr.mu.tolist(), rot.mu.tolist()
        a = -math.expm1(-self.onset * dt)  # quiet -> manoeuvre
        e = -math.expm1(-self.end * dt)  # manoeuvre -> quiet
        t00, t01, t10, t11 = 1.0 - a, a, e, 1.0 - e  # T[i, j] = p(model j | model i)
        c0, c1 = u0 * t00 + u1 * t10, u0 * t01 + u1 * t11  # c_j = sum_i T_ij mu_i
        k0, k1 = v0 * t00 + v1 * t10, v0 * t01 + v1 * t11
        # w_ij = T_ij mu_i / c_j, translation (w) and rotation (s)
        w00, w10, w01, w11 = t00 * u0 / c0, t10 * u1 / c0, t01 * u0 / c1, t11 * u1 / c1
        s00, s10, s01, s11 = t00 * v0 / k0, t10 * v1 / k0, t01 * v0 / k1, t11 * v1 / k1
        # x_j = x0 + w_1j d; P_j = w_0j P0 + w_1j P1 + w_0j w_1j d d' (d = x1 - x0)
        x0, x1 = self._means(_TR, tr)
        y0, y1 = self._means(_ROT, rot)
        dx = [p - q for p, q in zip(x1, x0, strict=True)]
        dy = [p - q for p, q in zip(y1, y0, strict=True)]
        dy[_YAW] = _wrap(dy[_YAW])
        ya = [p + s10 * q for p, q in zip(y0, dy, strict=True)]
        yb = [p + s11 * q for p, q in zip(y0, dy, strict=True)]
        ya[_YAW] = _wrap(ya[_YAW])  # angles averaged on the circle around model 0
        yb[_YAW] = _wrap(yb[_YAW])
        X = [
            [p + w10 * q for p, q in zip(x0, dx, strict=True)],
            [p + w11 * q for p, q in zip(x0, dx, strict=True)],
            ya,
            yb,
        ]
        # [d per half; the mixing weights per model over (P0, P1, P0', P1', dd', dd'')]
        A = np.array(
            (
                dx,
                dy,
                (w00, w10, 0.0, 0.0, w00 * w10, 0.0),
                (w01, w11, 0.0, 0.0, w01 * w11, 0.0),
                (0.0, 0.0, s00, s10, 0.0, s00 * s10),
                (0.0, 0.0, s01, s11, 0.0, s01 * s11),
            )
        )
        D = A[0:2]
        DD = (D[:, :, None] * D[:, None, :]).reshape(2, 36)
        P = A[2:6] @ np.concatenate((tr.P.reshape(2, 36), rot.P.reshape(2, 36), DD))
        P = P.reshape(4, _NB, _NB)
        n = min(_MAX_SUBSTEPS, max(1, math.ceil(dt / self.max_step - 1e-9)))
        h = dt / n
        for _ in range(n):
            X, P = self._predict(X, P, h)
        tr, rot = self._split(np.array(X), P, _floor_mu_list([c0, c1]), _floor_mu_list([k0, k1]))
        self._lists = [(tr, X[0:2]), (rot, X[2:4])]
        return tr, rot

    def _predict(
        self, X: list[list[float]], P: np.ndarray, h: float
    ) -> tuple[list[list[float]], np.ndarray]:
        """One step of h s for every model: P = F P F' + Q, F = I + A(x) h (A at the current
        mean), Q = G Qb G' with G = blockdiag(W(e), I) (I for translation); then the mean,
        x = x + f(x) h (position exact, angles by the midpoint rule)."""
        L0, M0 = self._step_arrays(h)
        out: list[list[float]] = []
        top: list[float] = []  # per rotation model, rows 0-2 of L: [F = I + A h | G = W]
        m = self.m_tr
        half = 0.5 * h
        sin, cos = math.sin, math.cos
        for j, x in enumerate(X):
            if j < m:  # p = p + v dt
                out.append([x[0] + x[3] * h, x[1] + x[4] * h, x[2] + x[5] * h, x[3], x[4], x[5]])
                continue
            e0, e1, e2, p, q, r = x
            sphi, cphi = sin(e0), cos(e0)
            cth = cos(e1)  # |cos(pitch)| floored as in _safe_cos
            if -_MIN_COS_PITCH < cth < _MIN_COS_PITCH:
                cth = math.copysign(_MIN_COS_PITCH, cth)
            tth = sin(e1) / cth
            w01, w02, w21, w22 = sphi * tth, cphi * tth, sphi / cth, cphi / cth
            qs_rc = q * sphi + r * cphi
            qc_rs = q * cphi - r * sphi
            # A as in _block_jacobian: roll' = p + (q s + r c) tan, pitch' = q c - r s,
            # yaw' = (q s + r c) / cos; e' = W(e) w. F = I + A dt: [I + J dt | W dt];
            # G = blockdiag(W, I): the last three of each row
            top.extend(
                (
                    *(1.0 + qc_rs * tth * h, qs_rc / (cth * cth) * h, 0.0, h, w01 * h, w02 * h),
                    *(1.0, w01, w02),
                    *(-qs_rc * h, 1.0, 0.0, 0.0, cphi * h, -sphi * h, 0.0, cphi, -sphi),
                    *(qc_rs / cth * h, qs_rc * tth / cth * h, 1.0, 0.0, w21 * h, w22 * h),
                    *(0.0, w21, w22),
                )
            )
            # e_mid = e + W(e) w dt / 2; e = e + W(e_mid) w dt
            mid0 = e0 + half * (p + w01 * q + w02 * r)
            mid1 = e1 + half * (cphi * q - sphi * r)
            sm, cm = sin(mid0), cos(mid0)
            cthm = cos(mid1)
            if -_MIN_COS_PITCH < cthm < _MIN_COS_PITCH:
                cthm = math.copysign(_MIN_COS_PITCH, cthm)
            tthm = sin(mid1) / cthm
            yaw = e2 + h * (sm / cthm * q + cm / cthm * r)
            out.append(
                [
                    e0 + h * (p + sm * tthm * q + cm * tthm * r),
                    e1 + h * (cm * q - sm * r),
                    _PI - (_PI - yaw) % _TWO_PI,  # wrapped
                    p,
                    q,
                    r,
                ]
            )
        L = L0.copy()
        L[m:, 0:3, 0:9] = np.array(top).reshape(self.n - m, 3, 9)
        M = M0.copy()
        M[:, 0:_NB, 0:_NB] = P
        # P = F P F' + Q, Q = G Qb G': [F | G] blockdiag(P, Qb) [F | G]'
        return out, L @ M @ L.transpose(0, 2, 1)

    # -- update ----------------------------------------------------------------------------------

    def innovation(
        self, b: int, blk: BlockState, part: _Part, lag_s: float, psd: np.ndarray
    ) -> _BlockInnovation:
        """Block b's rows of a measurement against each of its models (see
        ``_ReferenceAlgebra.innovation``): y = z - h(x), S = H P H' + R, NIS = y' S^-1 y."""
        lay, z = part
        X, P = blk.x, blk.P
        r: np.ndarray | None = lay.r
        if lag_s > 0.0:  # taken back to the measurement's time: H = E (I - A lag)
            H, predicted, R = _lagged(b, blk, lay, lag_s, psd)
            r = None
            y = z - predicted  # y = z - h(x)
            PHt = P @ H.transpose(0, 2, 1)
            S = H @ PHt + R  # S = H P H' + R
        else:
            H, R = lay.H, lay.R
            if H is None:  # H = I
                y = z - X
                PHt = P
                S = P + R  # S = H P H' + R
            else:  # H = E, a selection of rows
                idx = lay.idx
                y = z - X[:, idx]
                PHt = P[:, :, idx]
                S = PHt[:, idx, :] + R  # S = H P H' + R
        yaw = lay.yaw
        if yaw >= 0:
            for j in range(y.shape[0]):
                v = y.item(j, yaw)
                if not -_PI < v <= _PI:
                    y[j, yaw] = _wrap(v)
        Sinv, logdet = _inv_logdet(S)
        Sy = Sinv @ y[:, :, None]
        nis = (y[:, None, :] @ Sy).ravel().tolist()  # NIS = y' S^-1 y
        c = len(lay.rows) * _LOG_2PI
        loglik = [-0.5 * (v + ld + c) for v, ld in zip(nis, logdet, strict=True)]
        return (b, nis, loglik, (Sinv, PHt, Sy, H, R, r))

    def update(self, b: int, blk: BlockState, inn: _BlockInnovation) -> tuple[BlockState, float]:
        """Every model updated with its residual (filterpy's update, in Joseph form), and the
        model probabilities with their likelihoods (see ``_ReferenceAlgebra.update``)."""
        _, nis_models, loglik, (Sinv, PHt, Sy, H, R, r) = inn
        K = PHt @ Sinv  # K = P H' S^-1
        Kt = K.transpose(0, 2, 1)
        x = blk.x + (PHt @ Sy)[:, :, 0]  # x = x + K y
        I_KH = _I6 - (K if H is None else K @ H)
        KRK = (K * r) @ Kt if r is not None else K @ R @ Kt  # (R diagonal: K R = K * r)
        P = I_KH @ blk.P @ I_KH.transpose(0, 2, 1) + KRK  # P = (I-KH) P (I-KH)' + K R K'
        P = 0.5 * (P + P.transpose(0, 2, 1))
        if b == _ROT:
            for j in range(x.shape[0]):
                v = x.item(j, _YAW)
                if not -_PI < v <= _PI:
                    x[j, _YAW] = _wrap(v)
        x.setflags(write=False)
        P.setflags(write=False)
        # mu_j = mu_j L_j / sum_i mu_i L_i; NIS = sum_j mu_j NIS_j
        logw = [math.log(m) + ll for m, ll in zip(blk.mu.tolist(), loglik, strict=True)]
        top = max(logw)
        w = [math.exp(v - top) for v in logw]
        total = sum(w)
        mu = [v / total for v in w]
        nis = sum(m * v for m, v in zip(mu, nis_models, strict=True))
        return _make_block(None, x, P, _floor_mu_list(mu)), nis

    # -- the estimate ----------------------------------------------------------------------------

    def combine(self, blocks: tuple[BlockState, ...] | list[BlockState]) -> tuple[Any, ...]:
        """(banks, x, P): the banks (as given), the 12-D estimate (12,) and its block-diagonal
        covariance (12, 12), each half the moment-matched mixture of its models: for two,
        x = x0 + mu1 d, P = mu0 P0 + mu1 P1 + mu0 mu1 d d' (d = x1 - x0; that is
        sum mu_j (P_j + d_j d_j'))."""
        Ps = np.concatenate((blocks[0].P, blocks[1].P))
        n = self.n
        coef = [[0.0] * (n + 2), [0.0] * (n + 2)]
        D = [[0.0] * _NB, [0.0] * _NB]
        x: list[float] = []
        for b, (o, m) in enumerate(self.spans):
            blk = blocks[b]
            xs = blk.x.tolist()
            if m == 1:
                coef[b][o] = 1.0
                x += xs[0]
                continue
            w0, w1 = blk.mu.tolist()
            x0, x1 = xs
            d = [u - v for u, v in zip(x1, x0, strict=True)]
            if b == _ROT:
                d[_YAW] = _wrap(d[_YAW])
            xb = [u + w1 * v for u, v in zip(x0, d, strict=True)]
            if b == _ROT:
                xb[_YAW] = _wrap(xb[_YAW])
            x += xb
            D[b] = d
            coef[b][o], coef[b][o + 1], coef[b][n + b] = w0, w1, w0 * w1
        Dm = np.array(D)
        DD = (Dm[:, :, None] * Dm[:, None, :]).reshape(2, _NB * _NB)
        Pc = np.array(coef) @ np.concatenate((Ps.reshape(n, 36), DD))
        return (blocks[0], blocks[1]), _frozen(np.array(x)), _block_diagonal(Pc)

    def _combine22(self, blocks: tuple[BlockState, ...] | list[BlockState]) -> tuple[Any, ...]:
        """``combine`` for two models per half, straight through."""
        tr, rot = blocks
        (u0, u1), (v0, v1) = tr.mu.tolist(), rot.mu.tolist()
        x0, x1 = self._means(_TR, tr)
        y0, y1 = self._means(_ROT, rot)
        # x = x0 + mu1 d; P = mu0 P0 + mu1 P1 + mu0 mu1 d d' (d = x1 - x0)
        dx = [p - q for p, q in zip(x1, x0, strict=True)]
        dy = [p - q for p, q in zip(y1, y0, strict=True)]
        dy[_YAW] = _wrap(dy[_YAW])
        xr = [p + v1 * q for p, q in zip(y0, dy, strict=True)]
        xr[_YAW] = _wrap(xr[_YAW])
        # [x per half; d per half; the weights per half over (P0, P1, P0', P1', dd', dd'')]
        A = np.array(
            (
                [p + u1 * q for p, q in zip(x0, dx, strict=True)],
                xr,
                dx,
                dy,
                (u0, u1, 0.0, 0.0, u0 * u1, 0.0),
                (0.0, 0.0, v0, v1, 0.0, v0 * v1),
            )
        )
        A.setflags(write=False)
        D = A[2:4]
        DD = (D[:, :, None] * D[:, None, :]).reshape(2, 36)
        Pc = A[4:6] @ np.concatenate((tr.P.reshape(2, 36), rot.P.reshape(2, 36), DD))
        return (tr, rot), A[0:2].reshape(STATE_DIM), _block_diagonal(Pc)


#: Where the two (6, 6) blocks go in the flattened (12, 12) covariance.
_BLOCK_DIAGONAL_AT = np.concatenate(
    [
        np.ravel_multi_index(np.ix_(np.arange(k, k + _NB), np.arange(k, k + _NB)), (12, 12)).ravel()
        for k in (0, _NB)
    ]
)


def _block_diagonal(Pc: np.ndarray) -> np.ndarray:
    """The read-only (12, 12) covariance from its two (6, 6) blocks, flattened in Pc (2, 36)."""
    P = np.zeros(STATE_DIM * STATE_DIM)
    P[_BLOCK_DIAGONAL_AT] = Pc.ravel()
    P = P.reshape(STATE_DIM, STATE_DIM)
    P.setflags(write=False)
    return P


def _lagged(
    b: int, blk: BlockState, lay: _Layout, lag_s: float, psd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H (M, k, 6), predicted measurement (M, k) and R (M, k, k) of a measurement taken lag_s
    before the filter time, per model: x_m = x - f(x) lag, H = E (I - A lag),
    R = R0 + E Q(lag) E'."""
    m = blk.x.shape[0]
    k = len(lay.rows)
    idx = lay.idx
    E = np.zeros((k, _NB))
    E[np.arange(k), idx] = 1.0
    Hs, pred, Rs = np.empty((m, k, _NB)), np.empty((m, k)), np.empty((m, k, k))
    for j in range(m):
        xj = blk.x[j]
        Hs[j] = E @ (_I6 - _block_jacobian(b, xj) * lag_s)
        pred[j] = (xj - _block_drift(b, xj) * lag_s)[idx]
        Rs[j] = lay.R + E @ _block_noise(b, xj, lag_s, psd[j]) @ E.T
    return Hs, pred, Rs


@final
class _ReferenceAlgebra:
    """The same arithmetic model by model through filterpy's ``predict`` and ``update`` (the
    filter as first written; slow). The fast path's test oracle."""

    def __init__(self, cfg: EstimatorConfig, psd: tuple[np.ndarray, np.ndarray]) -> None:
        from filterpy.kalman import predict, update  # the oracle only: slow to import

        self.config = cfg
        self._psd = psd
        self._kf_predict, self._kf_update = predict, update

    def advance(self, blocks: tuple[BlockState, BlockState], dt: float) -> tuple[BlockState, ...]:
        """IMM prediction of both halves over dt s (``_advance`` per half)."""
        return tuple(self._advance(b, blk, dt) for b, blk in enumerate(blocks))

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
                _, Pj = self._kf_predict(xj, Pj, F, Q)  # P = FPF' + Q
                xj = _block_propagate(b, xj, h)  # x = x + f(x) dt (not F x: f is nonlinear)
            out_x[j], out_P[j] = xj, Pj
        return BlockState(_frozen(out_x), _frozen(out_P), _frozen(_floor_mu(mu)))

    def innovation(
        self, b: int, blk: BlockState, part: _Part, lag_s: float, psd: np.ndarray
    ) -> _BlockInnovation:
        """Block b's rows of a measurement against each of its models.

        A late measurement (taken lag_s before the filter time) is compared with each model
        taken back to its time, x_m = x - f(x) lag, so H = E (I - A lag), and the process noise
        over the lag is added to R (its correlation with the estimate is neglected)."""
        lay, z = part
        local, R0 = lay.idx, lay.R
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
                R = R0 + E @ _block_noise(b, xj, lag_s, psd[j]) @ E.T
            else:
                H, predicted, R = E, xj[local], R0
            y = z - predicted  # y = z - h(x)
            y[yaw] = wrap_angle(y[yaw])
            S = H @ Pj @ H.T + R  # S = HPH' + R
            Sinv_y = np.linalg.solve(S, y)
            nis_models[j] = float(y @ Sinv_y)  # NIS = y' S^-1 y
            loglik[j] = -0.5 * (nis_models[j] + np.linalg.slogdet(S)[1] + k * _LOG_2PI)
            ys[j], Hs[j], Rs[j] = y, H, R
        return (b, nis_models.tolist(), loglik.tolist(), (ys, Hs, Rs))

    def update(self, b: int, blk: BlockState, inn: _BlockInnovation) -> tuple[BlockState, float]:
        """Update every model with its residual, and the model probabilities with their
        likelihoods, mu_j = mu_j L_j / sum_i mu_i L_i; with the NIS of the update,
        sum_j mu_j NIS_j under the updated probabilities.

        (The NIS against the models' moment-matched mixture is not chi-square: the manoeuvre
        model's wide prediction dominates its covariance even when the quiet model explains the
        measurement; weighting by the posterior scores each model in the regime it claims.)"""
        _, nis_models, loglik, (ys, Hs, Rs) = inn
        m = blk.mu.size
        xs = np.empty_like(blk.x)
        Ps = np.empty_like(blk.P)
        for j in range(m):
            H = Hs[j]
            # filterpy's residual is z - Hx: hand it z = Hx + y, so that it uses the wrapped y
            xj, Pj = self._kf_update(blk.x[j], blk.P[j], H @ blk.x[j] + ys[j], Rs[j], H)  # Joseph
            if b == _ROT:
                xj[_YAW] = _wrap(xj[_YAW])
            xs[j], Ps[j] = xj, 0.5 * (Pj + Pj.T)
        logw = np.log(blk.mu) + np.array(loglik)
        mu = np.exp(logw - logw.max())
        mu /= mu.sum()
        nis = float(mu @ np.array(nis_models))
        return BlockState(_frozen(xs), _frozen(Ps), _frozen(_floor_mu(mu))), nis

    def combine(self, blocks: tuple[BlockState, ...] | list[BlockState]) -> tuple[Any, ...]:
        """(banks, x, P): the banks, the 12-D estimate (12,) and its block-diagonal
        covariance (12, 12) from the halves."""
        x = np.empty(STATE_DIM)
        P = np.zeros((STATE_DIM, STATE_DIM))
        for b, rows in enumerate(BLOCKS.values()):
            x[rows], P[rows, rows] = blocks[b].combined(b)
        return (blocks[0], blocks[1]), _frozen(x), _frozen(P)


# --------------------------------------------------------------------------------------------
# the filter

#: Layout keys of the records' full measurements (all rows finite and used).
_FULL_LOCAL, _FULL_ATTITUDE, _FULL_GYRO = "local", "attitude", "gyro"


@final
class KalmanEstimator:
    """Kalman filter over the 12-D state with explicit state (docs/architecture.md §2).

    ``init()`` gives the empty state; ``step(state, record)`` returns the next state and the
    ``Estimate`` after that record (None when the record carried nothing the filter used, or
    before position and attitude are both known; when the attitude is known and no position
    has come ``ATTITUDE_ONLY_AFTER_NS`` after the epoch began, estimates go out attitude-only,
    the unmeasured position and velocity components NaN). Deterministic: the same records give
    bit-identical estimates. Times are the records' ``t_ns`` (autopilot boot clock).

    ``reference=True`` runs the arithmetic model by model through filterpy's ``predict`` and
    ``update`` (slow; the same results to round-off).
    """

    def __init__(self, config: EstimatorConfig | None = None, *, reference: bool = False) -> None:
        cfg = EstimatorConfig() if config is None else config
        if not isinstance(cfg, EstimatorConfig):
            raise ConfigError(f"KalmanEstimator needs an EstimatorConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.reference = reference
        # NIS gate per measurement dimension m = 1..12: chi2.ppf(gate_probability, m)
        self._gate = [math.inf, *(chi2_ppf(cfg.gate_probability, m) for m in range(1, 13))]
        quiet = (np.array(cfg.accel_psd_m2_s3), np.array(cfg.ang_accel_psd_rad2_s3))
        loud = (cfg.manoeuvre_accel_psd_m2_s3, cfg.manoeuvre_ang_accel_psd_rad2_s3)
        #: per block: the spectral densities (M, 3) of its models
        self._psd = tuple(
            np.array([q] if m is None else [q, np.asarray(m)])
            for q, m in zip(quiet, loud, strict=True)
        )
        algebra = _ReferenceAlgebra if reference else _FastAlgebra
        self._algebra = algebra(cfg, self._psd)  # type: ignore[arg-type]
        self._late_s = cfg.late_tolerance_s
        #: layout key -> per-block (layout, positions of its rows in the measurement or None)
        self._layouts: dict[Any, list[_Layout]] = {}
        #: (type index, block) -> (fallback window s, type indices of the preferred sources)
        self._preferred: dict[tuple[int, int], tuple[float, tuple[int, ...]]] = {}
        for b, order in enumerate(_PRIORITY):
            for pos, name in enumerate(order):
                window = cfg.gps_fallback_s if name == "GlobalPosition" else cfg.fallback_window_s
                better = tuple(_TYPE_INDEX[n] for n in order[:pos])
                if better:
                    self._preferred[(_TYPE_INDEX[name], b)] = (window, better)
        #: types that some preferred source can supersede
        self._fallbacks = frozenset(ti for ti, _ in self._preferred)
        self._sig_local = (cfg.local_pos_sigma_m,) * 3 + (cfg.local_vel_sigma_mps,) * 3
        self._sig_att = (cfg.attitude_euler_sigma_rad,) * 3 + (cfg.attitude_rate_sigma_rps,) * 3
        self._sig_gyro = (cfg.gyro_sigma_rps,) * 3
        for key, rows, sig in (
            (_FULL_LOCAL, _ROWS_POS + _ROWS_VEL, self._sig_local),
            (_FULL_ATTITUDE, _ROWS_EUL + _ROWS_RAT, self._sig_att),
            (_FULL_GYRO, _ROWS_RAT, self._sig_gyro),
        ):
            self._layouts[key] = self._layouts[(rows, sig)] = _layouts_of(rows, sig)
        self._dispatch: dict[type, Callable[[EstimatorState, Any], tuple[Any, Any]]] = {
            LocalPositionNed: self._on_local_position,
            Attitude: self._on_attitude,
            AttitudeQuaternion: self._on_attitude_quaternion,
            Odometry: self._on_odometry,
            HighresImu: self._on_highres_imu,
            GlobalPosition: self._on_global_position,
            **dict.fromkeys(IGNORED_TYPES, self._on_ignored),
        }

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
        banks, x, P = self._algebra.combine(blocks)
        return EstimatorState(t_ns=None, x=x, P=P, blocks=banks, known=tuple(known))

    def run(self, records: Iterable[object]) -> tuple[EstimatorState, list[Estimate]]:
        """Step through ``records`` from ``init()``; the final state and every estimate."""
        state = self.init()
        out: list[Estimate] = []
        step = self.step
        for record in records:
            state, est = step(state, record)
            if est is not None:
                out.append(est)
        return state, out

    def counts(self, state: EstimatorState) -> dict[str, int]:
        """The state's run counts as flat JSON-ready numbers for stats:
        ``"<Type>.<count>"`` per measurement type plus ``late``, ``stale``, ``clock_resets``,
        ``ignored``, ``origins`` (see ``EstimatorCounts.as_dict``)."""
        return state.counts.as_dict()

    def origin(self, state: EstimatorState | None) -> tuple[float, float, float] | None:
        """The geodetic origin (lat deg, lon deg, alt m MSL) of the state's local frame, or
        None before it has one."""
        return None if state is None else state.origin

    def localise_target(
        self, state: EstimatorState, target: GlobalPositionTarget
    ) -> PositionTarget | None:
        """A global setpoint in this filter's local frame (through the origin its GPS positions
        use; ``twin.stream.targets``), or None before the frame has an origin."""
        return localise_target(target, None if state is None else state.origin)

    def step(self, state: EstimatorState, record: object) -> tuple[EstimatorState, Estimate | None]:
        """Process one record (any ``twin.messages.StreamRecord``) at its ``t_ns``."""
        handler = self._dispatch.get(type(record))
        if handler is not None:
            return handler(state, record)
        if isinstance(record, ClockReset):
            return self._clock_reset(state), None
        if isinstance(record, GpsGlobalOrigin):
            return self._set_origin(state, record), None
        if isinstance(record, GlobalPosition):
            return self._on_global_position(state, record)
        # IGNORED_TYPES, and anything else without state in it
        return _SET_COUNTS(state, _ADD_IGNORED(state.counts, 1)), None

    # -- records by type -------------------------------------------------------------------------

    def _on_ignored(self, state: EstimatorState, _record: object) -> tuple[EstimatorState, None]:
        return _SET_COUNTS(state, _ADD_IGNORED(state.counts, 1)), None

    def _on_local_position(
        self, state: EstimatorState, r: LocalPositionNed
    ) -> tuple[EstimatorState, Estimate | None]:
        pos, vel = r.pos_ned_m, r.vel_ned_mps
        if len(pos) != 3 or len(vel) != 3:
            raise ValueError("LocalPositionNed needs 3 position and 3 velocity components")
        z = (*pos, *vel)
        rows = _ROWS_POS + _ROWS_VEL
        return self._measure(state, 0, int(r.t_ns), rows, z, self._sig_local, _FULL_LOCAL)

    def _on_attitude(
        self, state: EstimatorState, r: Attitude
    ) -> tuple[EstimatorState, Estimate | None]:
        rpy, rates = r.rpy_rad, r.rates_frd_rps
        if len(rpy) != 3 or len(rates) != 3:
            raise ValueError("Attitude needs 3 Euler angles and 3 body rates")
        z = (*rpy, *rates)
        rows = _ROWS_EUL + _ROWS_RAT
        return self._measure(state, 1, int(r.t_ns), rows, z, self._sig_att, _FULL_ATTITUDE)

    def _on_attitude_quaternion(
        self, state: EstimatorState, r: AttitudeQuaternion
    ) -> tuple[EstimatorState, Estimate | None]:
        t_ns = int(r.t_ns)
        rates = _vec(r.rates_frd_rps, 3)
        n_euler = _euler_rows(tuple(r.q_wxyz))
        if n_euler >= 0:  # superseded by Attitude (nearly always): before building its values
            n_finite = n_euler + _isfinite(rates[0]) + _isfinite(rates[1]) + _isfinite(rates[2])
            skipped = self._superseded_early(state, 2, t_ns, _ROT, 6, n_finite)
            if skipped is not None:
                return skipped, None
        z = (*_euler_or_nan(r.q_wxyz), *rates)
        rows = _ROWS_EUL + _ROWS_RAT
        return self._measure(state, 2, t_ns, rows, z, self._sig_att, _FULL_ATTITUDE)

    def _on_odometry(
        self, state: EstimatorState, r: Odometry
    ) -> tuple[EstimatorState, Estimate | None]:
        cfg = self.config
        rows = _ROWS_POS + _ROWS_VEL + _ROWS_EUL + _ROWS_RAT
        z = (
            *_vec(r.pos_ned_m, 3),
            *_vec(r.vel_ned_mps, 3),
            *_euler_or_nan(r.q_wxyz),
            *_vec(r.rates_frd_rps, 3),
        )
        sigma = (
            *_sigma_or(r.pos_sigma_m, cfg.odometry_pos_sigma_m),
            *_sigma_or(r.vel_sigma_mps, cfg.odometry_vel_sigma_mps),
            *_sigma_or(r.rpy_sigma_rad, cfg.odometry_euler_sigma_rad),
            *(cfg.odometry_rate_sigma_rps,) * 3,
        )
        return self._measure(state, 3, int(r.t_ns), rows, z, sigma)

    def _on_highres_imu(
        self, state: EstimatorState, r: HighresImu
    ) -> tuple[EstimatorState, Estimate | None]:
        if not self.config.fuse_gyro:
            return _SET_COUNTS(state, _BUMP_UNUSED(state.counts, 4, 1, 1)), None
        z = _vec(r.gyro_frd_rps, 3)
        return self._measure(state, 4, int(r.t_ns), _ROWS_RAT, z, self._sig_gyro, _FULL_GYRO)

    def _on_global_position(
        self, state: EstimatorState, r: GlobalPosition
    ) -> tuple[EstimatorState, Estimate | None]:
        t_ns = int(r.t_ns)
        if state.origin is not None:  # superseded (nearly always): before mapping the fix
            lat, lon, alt = float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m)
            vel = _vec(r.vel_ned_mps, 3)
            n_finite = _isfinite(vel[0]) + _isfinite(vel[1]) + _isfinite(vel[2])
            if _isfinite(lat) and _isfinite(lon) and _isfinite(alt) and abs(lat) < 89.0:
                n_finite += 3
            skipped = self._superseded_early(state, 5, t_ns, _TR, 6, n_finite)
            if skipped is not None:
                return skipped, None
        state, rows, z, sigma = self._gps_measurement(state, r)
        return self._measure(state, 5, t_ns, rows, z, sigma)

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
        banks, x, P = self._algebra.combine(blocks)
        counts = _copier(EstimatorCounts, ("clock_resets",), add=True)(state.counts, 1)
        fields_ = ("t_ns", "x", "P", "blocks", "epoch_start_ns", "last_seen_ns")
        reset = _copier(EstimatorState, (*fields_, "consecutive_rejections", "counts"))
        none, zero = (None,) * len(MEASUREMENT_TYPES), (0,) * len(MEASUREMENT_TYPES)
        return reset(state, None, x, P, banks, None, none, zero, counts)

    def _set_origin(self, state: EstimatorState, r: GpsGlobalOrigin) -> EstimatorState:
        origin = (float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m))
        if not all(math.isfinite(v) for v in origin) or abs(origin[0]) >= 89.0:
            return _SET_COUNTS(state, _ADD_IGNORED(state.counts, 1))
        counts = _copier(EstimatorCounts, ("origins",), add=True)(state.counts, 1)
        return _SET_ORIGIN(state, origin, "GpsGlobalOrigin", counts)

    def _gps_measurement(
        self, state: EstimatorState, r: GlobalPosition
    ) -> tuple[EstimatorState, tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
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
                state = _SET_ORIGIN(state, origin, "first fix, anchored", state.counts)
            elif not self._superseded(
                state.last_seen_ns, state.epoch_start_ns, 5, _TR, int(r.t_ns)
            ):
                state = _SET_ORIGIN(state, fix, "first fix", state.counts)
        vel = _vec(r.vel_ned_mps, 3)
        sig_vel = (cfg.gps_vel_sigma_mps,) * 3
        if state.origin is None:  # no local frame for the fix yet: velocity only
            return state, _ROWS_VEL, vel, sig_vel
        if finite_fix:
            pos = tuple(geodetic_to_ned(*fix, state.origin).tolist())
        else:
            pos = (math.nan, math.nan, math.nan)
        h, v = cfg.gps_horizontal_sigma_m, cfg.gps_vertical_sigma_m
        return state, _ROWS_POS + _ROWS_VEL, (*pos, *vel), (h, h, v, *sig_vel)

    # -- measurements ----------------------------------------------------------------------------

    def _superseded(
        self,
        last_seen_ns: tuple[int | None, ...],
        epoch_start_ns: int | None,
        ti: int,
        b: int,
        t_ns: int,
    ) -> bool:
        """A preferred source of block b's quantities arrived within the fallback window
        before t_ns (before it is first seen, the window counts from the epoch's first
        measurement, so a fallback source waits for the preferred one at start-up)."""
        entry = self._preferred.get((ti, b))
        if entry is None:
            return False
        window_s, better = entry
        for i in better:
            ref = last_seen_ns[i]
            if ref is None:
                ref = t_ns if epoch_start_ns is None else epoch_start_ns
            if (t_ns - ref) * 1e-9 <= window_s:
                return True
        return False

    def _superseded_early(
        self, state: EstimatorState, ti: int, t_ns: int, b: int, n_rows: int, n_finite: int
    ) -> EstimatorState | None:
        """The state after a fallback record whose rows all lie in block b (``n_finite`` of
        its ``n_rows`` finite), when ``_measure`` would count it superseded; None otherwise.
        The same checks in the same order as ``_measure``, before the record's values are
        built."""
        if n_finite == 0:
            return None  # empty
        t_state = state.t_ns
        if t_state is not None and (t_state - t_ns) * 1e-9 > self._late_s:
            return None  # stale
        seen = state.last_seen_ns
        epoch = t_ns if state.epoch_start_ns is None else state.epoch_start_ns
        if not self._superseded(seen, epoch, ti, b, t_ns):  # (seen[ti] does not enter)
            return None
        prev = seen[ti]
        seen = _replaced(seen, ti, t_ns if prev is None else max(prev, t_ns))
        if n_finite < n_rows:
            counts = _BUMP_NAN_SUPERSEDED(state.counts, ti, 1, n_rows - n_finite, 1)
        else:
            counts = _BUMP_SUPERSEDED(state.counts, ti, 1, 1)
        return _SET_SEEN(state, epoch, seen, counts)

    def _parts(
        self, key: Any, rows: tuple[int, ...], z: tuple[float, ...], sigma: tuple[float, ...]
    ) -> list[_Part]:
        """The measurement split by block: (layout, values) per block it measures."""
        layouts = self._layouts.get(key)
        if layouts is None:
            layouts = _layouts_of(rows, sigma)
            if len(self._layouts) < _LAYOUT_CACHE_SIZE:
                self._layouts[key] = layouts
        if len(layouts) == 1 and layouts[0].sel is None:
            return [(layouts[0], np.array(z, dtype=float))]
        return [(lay, np.array([z[i] for i in lay.sel], dtype=float)) for lay in layouts]

    def _measure(
        self,
        state: EstimatorState,
        ti: int,
        t_ns: int,
        rows: tuple[int, ...],
        z: tuple[float, ...],
        sigma: tuple[float, ...],
        full: str | None = None,
    ) -> tuple[EstimatorState, Estimate | None]:
        """One measurement of the rows ``rows`` (increasing) with values z and 1-sigma sigma
        (finite: from the config or ``_sigma_or``) by a record of type ``ti``, at t_ns;
        ``full``: the key of its layout while all its rows are used."""
        cfg = self.config
        inc = {"seen": 1}  # this record's count increments, applied once at the end

        # never let NaN into the filter: drop those rows
        if not all(map(_isfinite, z)):
            keep = [i for i, v in enumerate(z) if _isfinite(v)]
            if not keep:
                inc["empty"] = 1
                return _SET_COUNTS(state, _bump_type(state.counts, ti, inc)), None
            inc["nan_rows"] = len(rows) - len(keep)
            rows, z, sigma = (tuple(v[i] for i in keep) for v in (rows, z, sigma))
            full = None

        # time: predict forward; apply a slightly late one at the filter time; drop stale ones
        lag_s = 0.0
        t_state = state.t_ns
        if t_state is not None:
            lag_s = (t_state - t_ns) * 1e-9
            if lag_s > self._late_s:
                inc["stale"] = 1
                return _SET_COUNTS(state, _bump_type(state.counts, ti, inc)), None
        seen = state.last_seen_ns
        prev = seen[ti]
        seen = _replaced(seen, ti, t_ns if prev is None else max(prev, t_ns))
        epoch = t_ns if state.epoch_start_ns is None else state.epoch_start_ns

        # a preferred source of the same quantities is live: keep only the other rows
        if ti in self._fallbacks:
            drop_tr = rows[0] < _NB and self._superseded(seen, epoch, ti, _TR, t_ns)
            drop_rot = rows[-1] >= _NB and self._superseded(seen, epoch, ti, _ROT, t_ns)
            if drop_tr or drop_rot:
                keep = [
                    i for i, row in enumerate(rows) if not (drop_rot if row >= _NB else drop_tr)
                ]
                if not keep:
                    inc["superseded"] = 1
                    return _SET_SEEN(state, epoch, seen, _bump_type(state.counts, ti, inc)), None
                rows, z, sigma = (tuple(v[i] for i in keep) for v in (rows, z, sigma))
                full = None
        parts = self._parts((rows, sigma) if full is None else full, rows, z, sigma)

        alg = self._algebra
        blocks = state.blocks
        if t_state is None:
            t_filter = t_ns
        elif lag_s <= 0.0:
            blocks = alg.advance(blocks, -lag_s)
            t_filter, lag_s = t_ns, 0.0
        else:
            t_filter = t_state
            inc["late"] = 1

        consecutive = state.consecutive_rejections
        known = state.known
        nis, accepted = math.nan, True
        reset = False
        if not all(map(known.__getitem__, rows)):
            # first measurement of these components: set them from it, with its R
            blocks = _set_components(blocks, parts)
            known = tuple(k or i in rows for i, k in enumerate(known))
            inc["initialised"] = 1
            reset = True
        else:
            psd = self._psd
            inns = [
                alg.innovation(p[0].block, blocks[p[0].block], p, lag_s, psd[p[0].block])
                for p in parts
            ]
            # rejected when implausible under every model (of each independent half)
            nis_best = sum(min(inn[1]) for inn in inns)
            if nis_best <= self._gate[len(rows)]:
                nis = 0.0
                blocks = list(blocks)
                for inn in inns:  # the halves are independent: their NIS add up
                    b = inn[0]
                    blocks[b], nis_block = alg.update(b, blocks[b], inn)
                    nis += nis_block
                inc["fused"] = 1
                reset = True
            elif consecutive[ti] + 1 >= cfg.reinit_after_rejections:
                # the filter has lost this source: restart its components from it
                blocks = _set_components(blocks, parts)
                inc["reinitialised"] = 1
                reset = True
            else:
                accepted = False
                inc["rejected"] = 1
                consecutive = _replaced(consecutive, ti, consecutive[ti] + 1)
        if reset and consecutive[ti] != 0:
            consecutive = _replaced(consecutive, ti, 0)

        banks, x, P = alg.combine(blocks)
        if len(inc) == 2 and "fused" in inc:
            counts = _BUMP_FUSED(state.counts, ti, 1, 1)
        else:
            counts = _bump_type(state.counts, ti, inc)
        state = _SET_STEP(state, t_filter, x, P, banks, known, epoch, seen, consecutive, counts)
        if not (known[0] and known[1] and known[2] and known[6] and known[7] and known[8]):
            if not (known[6] and known[7] and known[8]):
                return state, None  # attitude not known yet: no estimate
            if epoch is None or t_filter - epoch < ATTITUDE_ONLY_AFTER_NS:
                return state, None  # the position may still come
            # a log without a usable position (invalid flags throughout): attitude-only
            # estimates, the unknown position and velocity components NaN
            x = x.copy()
            for i in range(6):
                if not known[i]:
                    x[i] = math.nan
        dim = len(rows) if nis == nis else 0
        reinit = "reinitialised" in inc
        return state, Estimate(t_filter, x, P, nis, dim, MEASUREMENT_TYPES[ti], accepted, reinit)


def _layouts_of(rows: tuple[int, ...], sigma: tuple[float, ...]) -> list[_Layout]:
    """The layouts of a measurement of the state rows ``rows`` (increasing) with 1-sigma
    ``sigma``, per block it measures."""
    out = []
    for b in (_TR, _ROT):
        sel = tuple(i for i, row in enumerate(rows) if (row >= _NB) == (b == _ROT))
        if sel:
            local = tuple(rows[i] - _NB * b for i in sel)
            sig = tuple(sigma[i] for i in sel)
            out.append(_Layout(b, local, sig, None if len(sel) == len(rows) else sel))
    return out


def _set_components(
    blocks: tuple[BlockState, ...] | list[BlockState], parts: list[_Part]
) -> list[BlockState]:
    """In every model: x[rows] = z, P[rows, :] = P[:, rows] = 0, P[rows, rows] = R."""
    out = list(blocks)
    for lay, z in parts:
        b, local = lay.block, lay.idx
        xs = np.array(out[b].x)
        Ps = np.array(out[b].P)
        xs[:, local] = z
        if b == _ROT:
            xs[:, _YAW] = wrap_angle(xs[:, _YAW])
        Ps[:, local, :] = 0.0
        Ps[:, :, local] = 0.0
        Ps[:, local, local] = lay.r
        out[b] = BlockState(_frozen(xs), _frozen(Ps), out[b].mu)
    return out
