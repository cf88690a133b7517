"""The twin's state estimator: an extended Kalman filter over the 12-D state.

State ``x = [x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r]`` (docs/architecture.md §3): position
(m) and velocity (m/s) in the local NED frame, ZYX Euler angles (rad, yaw wrapped to (-pi, pi]),
body rates FRD (rad/s); ``P`` (12, 12) its covariance.

Process model (kinematic, no vehicle parameters)::

    p' = v                 v' = w_a        (white acceleration noise)
    e' = W(roll, pitch) w  w' = w_alpha    (white angular-acceleration noise)

with ``W`` the ZYX Euler kinematics matrix. The mean is propagated with these equations (exact
for position, midpoint rule for the angles), the covariance with ``F = I + A(x) dt``,
``A = df/dx`` at the current estimate, and the continuous-white-noise ``Q = G Qb G'``
(``G = blockdiag(W, I)`` for the rotation, ``I`` for the translation). Nothing in the model or in
the measurements couples translation (rows 0-5) with rotation (rows 6-11), so the filter runs as
two independent 6-D halves and ``P`` is block-diagonal.

Noise levels: a controlled quadrotor either holds station (accelerations near zero) or
manoeuvres (a setpoint step: metres per second squared, tens of rad/s^2), a thousand-fold
difference in the process noise a white-noise model needs. One level cannot be consistent in
both (``python bench/check_estimator.py --single-model`` shows it), so each half is an
interacting multiple model (IMM; Blom and Bar-Shalom 1988) over two copies of the same kinematic
filter, one with the quiet and one with the manoeuvre noise, mixed by a two-state Markov chain
(``EstimatorConfig.manoeuvre_*``; None gives one plain filter).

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

Implementation. The state is mutable: ``KalmanEstimator.step(state, record)`` changes the
``EstimatorState`` it is given in place and returns it (``state.snapshot()`` is an independent
copy, for a caller that needs to keep one). Each half is a ``ModelBank`` of M models, x (M, 6),
P (M, 6, 6), mu (M,). The Kalman equations run on the whole bank at once through one of three
sets of kernels (``KERNELS``):

- ``"native"``, the default where it is built (``DEFAULT_KERNELS``): the equations in C
  (``twin/stream/_kalman.c``, compiled at install; ``setup.py``), one call per bank for the
  IMM prediction, the innovation, the update and the mixture, in place on the bank's arrays;
- ``"numpy"``: the same equations written out on the stacked arrays, in this module (the
  default where no C compiler was there at install);
- ``"filterpy"``: filterpy's own functional ``predict`` / ``update``, model by model, inside
  the numpy code; the test oracle.

``python bench/bench_estimator.py`` times all three on the same records and checks that they
agree to 1e-9: per fused record about 24 us compiled, x9 that in numpy, x15 with filterpy.
Records the filter reads past (ignored, unused gyro, a superseded fallback source) only bump
counters.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any, Protocol, final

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
from twin.state import STATE_DIM
from twin.stream.chi2 import chi2_ppf
from twin.stream.estimator_config import EstimatorConfig
from twin.stream.outputs import Estimate
from twin.stream.targets import localise_target

try:  # the compiled equations (twin/stream/_kalman.c), built at install when a compiler is there
    from twin.stream import _kalman
except ImportError:  # pragma: no cover - a build without a C compiler
    _kalman = None

__all__ = [
    "BLOCKS",
    "DEFAULT_KERNELS",
    "IGNORED_TYPES",
    "KERNELS",
    "MEASUREMENT_TYPES",
    "EstimatorConfig",
    "EstimatorCounts",
    "EstimatorState",
    "KalmanEstimator",
    "MeasurementCounts",
    "ModelBank",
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
#: Attitude known but no position this long after an epoch's first measurement: estimates go
#: out attitude-only (position and velocity components never measured are NaN).
ATTITUDE_ONLY_AFTER_NS = 2_000_000_000
#: Record types the estimator reads past (no estimate; counted as ``ignored``).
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
_LPN, _ATT, _QUAT, _ODO, _IMU, _GPS = range(len(MEASUREMENT_TYPES))
_TR, _ROT = 0, 1
_NB = 6  # rows per block
_YAW = 2  # yaw's row inside the rotation block
_POS, _VEL, _EUL, _RAT = (np.arange(3) + k for k in (0, 3, 6, 9))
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
#: Rows 3-5 of the 6x6 identity, flat: the rate rows of F and G (w' = 0).
_RATE_ROWS = tuple(_I6[3:6].ravel().tolist())
_LOG_2PI = math.log(2.0 * math.pi)
#: Most measurement layouts (rows, sigmas) kept per estimator.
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
    A[0, 0] = qc_rs * tth  # roll' = p + (q s_phi + r c_phi) tan(theta)
    A[0, 1] = qs_rc / (cth * cth)
    A[1, 0] = -qs_rc  # pitch' = q c_phi - r s_phi
    A[2, 0] = qc_rs / cth  # yaw' = (q s_phi + r c_phi) / cos(theta)
    A[2, 1] = qs_rc * tth / cth
    return A


def _block_noise(b: int, xb: np.ndarray, dt: float, psd: np.ndarray) -> np.ndarray:
    """Discrete Q (6, 6) over dt for white (angular) acceleration of spectral density psd (3,):
    Q = G Qb G' with Qb = [[Qc dt^3/3, Qc dt^2/2], [Qc dt^2/2, Qc dt]], Qc = diag(psd), and
    G = blockdiag(W(e), I) (I for translation)."""
    G = _I6.copy()
    if b == _ROT:
        G[0:3, 0:3] = euler_kinematics_matrix(xb[0:3])
    return G @ _white_noise(psd, dt) @ G.T


def _white_noise(psd: np.ndarray, dt: float) -> np.ndarray:
    """Qb (6, 6) of a double integrator per axis: [[Qc dt^3/3, Qc dt^2/2], [Qc dt^2/2, Qc dt]]."""
    Qc = np.diag(psd)
    return np.block([[Qc * dt**3 / 3.0, Qc * dt**2 / 2.0], [Qc * dt**2 / 2.0, Qc * dt]])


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


def _rotation_step(xs: list[list[float]], h: float) -> tuple[list[list[float]], np.ndarray]:
    """One step of h s of the rotation models (each [roll, pitch, yaw, p, q, r]): the new means
    (e = e + W(e_mid) w h with e_mid = e + W(e) w h / 2, yaw wrapped; w constant) and, at the
    old means, F = I + A(e, w) h and G = blockdiag(W(e), I), as one array (2, M, 6, 6)."""
    sin, cos = math.sin, math.cos
    out: list[list[float]] = []
    F: list[float] = []  # the entries of every model's F, row by row, then those of G
    G: list[float] = []
    for e0, e1, e2, p, q, r in xs:
        sphi, cphi = sin(e0), cos(e0)
        cth = _safe_cos(e1)
        tth = sin(e1) / cth
        qs_rc, qc_rs = q * sphi + r * cphi, q * cphi - r * sphi
        # W(e) = [[1, s t, c t], [0, c, -s], [0, s / cth, c / cth]]
        w01, w02, w21, w22 = sphi * tth, cphi * tth, sphi / cth, cphi / cth
        # F = I + A h; the angle rows of A are [d(W w)/de | W] (as in _block_jacobian)
        F += (1.0 + qc_rs * tth * h, qs_rc / (cth * cth) * h, 0.0, h, w01 * h, w02 * h)
        F += (-qs_rc * h, 1.0, 0.0, 0.0, cphi * h, -sphi * h)
        F += (qc_rs / cth * h, qs_rc * tth / cth * h, 1.0, 0.0, w21 * h, w22 * h)
        F += _RATE_ROWS
        G += (1.0, w01, w02, 0.0, 0.0, 0.0, 0.0, cphi, -sphi, 0.0, 0.0, 0.0)
        G += (0.0, w21, w22, 0.0, 0.0, 0.0)
        G += _RATE_ROWS
        # e_mid = e + W(e) w h / 2
        m0 = e0 + 0.5 * h * (p + w01 * q + w02 * r)
        m1 = e1 + 0.5 * h * (cphi * q - sphi * r)
        sm, cm = sin(m0), cos(m0)
        cthm = _safe_cos(m1)
        tthm = sin(m1) / cthm
        # e = e + W(e_mid) w h
        yaw = _wrap(e2 + h * (sm / cthm * q + cm / cthm * r))
        out.append([e0 + h * (p + sm * tthm * q + cm * tthm * r), e1 + h * (cm * q - sm * r), yaw])
        out[-1] += (p, q, r)
    return out, np.array(F + G).reshape(2, len(xs), _NB, _NB)


# --------------------------------------------------------------------------------------------
# the Kalman equations on a bank of models: two sets of kernels


class Kernels(Protocol):
    """The Kalman equations over a bank of M models of one half (6 rows)."""

    name: str

    def predict(self, P: np.ndarray, F: np.ndarray, Q: np.ndarray) -> np.ndarray:
        """P = F P F' + Q for P (M, 6, 6), F (6, 6) or (M, 6, 6), Q (M, 6, 6)."""
        ...

    def update(
        self,
        x: np.ndarray,
        P: np.ndarray,
        y: np.ndarray,
        H: np.ndarray | None,
        R: np.ndarray,
        S_inv: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """x = x + K y, P = (I - K H) P (I - K H)' + K R K' (Joseph form), K = P H' S^-1, for
        x (M, 6), P (M, 6, 6), the residual y (M, k), H (k, 6) or (M, k, 6) (None: I), R
        (k, k) or (M, k, k), S^-1 (M, k, k); new arrays, P symmetrised."""
        ...


@final
class NumpyKernels:
    """The equations written out on the stacked arrays (all models in each product)."""

    name = "numpy"

    def predict(self, P: np.ndarray, F: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return F @ P @ F.swapaxes(-1, -2) + Q  # P = F P F' + Q

    def update(
        self,
        x: np.ndarray,
        P: np.ndarray,
        y: np.ndarray,
        H: np.ndarray | None,
        R: np.ndarray,
        S_inv: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        K = (P if H is None else P @ H.swapaxes(-1, -2)) @ S_inv  # K = P H' S^-1
        x = x + (K @ y[:, :, None])[:, :, 0]  # x = x + K y
        I_KH = _I6 - (K if H is None else K @ H)
        P = I_KH @ P @ I_KH.swapaxes(1, 2) + K @ R @ K.swapaxes(1, 2)  # P = (I-KH)P(I-KH)' + KRK'
        return x, 0.5 * (P + P.swapaxes(1, 2))


@final
class FilterpyKernels:
    """filterpy's functional ``predict`` and ``update``, model by model."""

    name = "filterpy"

    def __init__(self) -> None:
        from filterpy.kalman import predict, update  # imported when these kernels are chosen

        self._predict, self._update = predict, update

    def predict(self, P: np.ndarray, F: np.ndarray, Q: np.ndarray) -> np.ndarray:
        out = np.empty_like(P)
        zero = np.zeros(_NB)  # the mean goes through the nonlinear f, not F x
        for j in range(P.shape[0]):
            Fj = F if F.ndim == 2 else F[j]
            out[j] = self._predict(zero, P[j], Fj, Q[j])[1]  # P = FPF' + Q
        return out

    def update(
        self,
        x: np.ndarray,
        P: np.ndarray,
        y: np.ndarray,
        H: np.ndarray | None,
        R: np.ndarray,
        S_inv: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        xs, Ps = np.empty_like(x), np.empty_like(P)
        for j in range(x.shape[0]):
            Hj = _I6 if H is None else H if H.ndim == 2 else H[j]
            Rj = R if R.ndim == 2 else R[j]
            # filterpy's residual is z - Hx: hand it z = Hx + y, so that it uses the wrapped y
            xj, Pj = self._update(x[j], P[j], Hj @ x[j] + y[j], Rj, Hj)  # Joseph form
            xs[j], Ps[j] = xj, 0.5 * (Pj + Pj.T)
        return xs, Ps


@final
class NativeKernels:
    """The compiled equations (``twin.stream._kalman``, from ``twin/stream/_kalman.c``): the
    whole IMM prediction, innovation, update and mixture of a bank in one call each, in place.
    The same equations as the numpy code around ``NumpyKernels``, which they replace there."""

    name = "native"

    def __init__(self) -> None:
        if _kalman is None:
            raise ConfigError(
                "the compiled estimator (twin.stream._kalman) is not built: reinstall twin with "
                "a C compiler present (pip install -e .), or choose kernels='numpy'"
            )
        self.module = _kalman


#: The kernels by name (``KalmanEstimator(kernels=...)``).
KERNELS: dict[str, Callable[[], Kernels | NativeKernels]] = {
    "native": NativeKernels,
    "numpy": NumpyKernels,
    "filterpy": FilterpyKernels,
}
#: The kernels that run by default: the compiled ones where they are built.
DEFAULT_KERNELS = "numpy" if _kalman is None else "native"


# --------------------------------------------------------------------------------------------
# state and counts


@dataclass(eq=True, slots=True)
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


#: The fields of ``MeasurementCounts``, in order.
_COUNT_NAMES = tuple(f.name for f in fields(MeasurementCounts))


def _zero_counts() -> list[MeasurementCounts]:
    return [MeasurementCounts() for _ in MEASUREMENT_TYPES]


@dataclass(eq=True, slots=True)
class EstimatorCounts:
    """Run counts: ``by_type`` aligned with ``MEASUREMENT_TYPES``; ``clock_resets``;
    ``ignored`` records (nothing for the filter in them); ``origins`` (GpsGlobalOrigin records
    applied)."""

    by_type: list[MeasurementCounts] = field(default_factory=_zero_counts)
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
            for f in _COUNT_NAMES:
                out[f"{name}.{f}"] = getattr(c, f)
        out.update(
            late=self.late,
            stale=self.stale,
            clock_resets=self.clock_resets,
            ignored=self.ignored,
            origins=self.origins,
        )
        return out


@final
class ModelBank:
    """One independent half of the filter (``BLOCKS``) as a bank of M models (M = 2: quiet and
    manoeuvring; 1 without a manoeuvre model): ``x`` (M, 6) the models' means, ``P`` (M, 6, 6)
    their covariances, ``mu`` (M,) their probabilities (summing to 1). ``b``: which half.

    The numpy code replaces the arrays through ``set`` and never writes into them; the compiled
    kernels write into them in place and call ``changed``. The bank keeps what its mixtures
    need until either happens."""

    __slots__ = ("P", "_combined", "_terms", "b", "mu", "x")
    _terms: tuple[list[float], list[float], np.ndarray] | None

    def __init__(self, b: int, x: np.ndarray, P: np.ndarray, mu: np.ndarray) -> None:
        self.b = b
        self.set(x, P, mu)

    def set(self, x: np.ndarray, P: np.ndarray, mu: np.ndarray | None = None) -> None:
        """Replace the means, covariances and (when given) probabilities."""
        self.x, self.P = x, P
        if mu is not None:
            self.mu = mu
        self._terms = None
        self._combined: tuple[np.ndarray, np.ndarray] | None = None

    def changed(self) -> None:
        """The arrays were written into (by the compiled kernels): forget what was kept."""
        self._terms = None
        self._combined = None

    def mixtures(self, weights: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
        """Moment-matched mixtures of the two models, one per weight pair (w_0j, w_1j) (summing
        to 1): x_j = sum_i w_ij x_i, P_j = sum_i w_ij (P_i + d_ij d_ij'), d_ij = x_i - x_j
        (angles averaged on the circle around model 0). With d = x1 - x0 that is
        x_j = x0 + w_1j d and P_j = w_0j P0 + w_1j P1 + w_0j w_1j d d'; (J, 6), (J, 6, 6)."""
        if self._terms is None:
            x0, x1 = self.x.tolist()
            d = [u - v for u, v in zip(x1, x0, strict=True)]
            if self.b == _ROT:
                d[_YAW] = _wrap(d[_YAW])
            terms = np.empty((3, 36))  # [P0; P1; d d'], flat
            terms[0:2] = self.P.reshape(2, 36)
            terms[2] = [u * v for u in d for v in d]
            self._terms = (x0, d, terms)
        x0, d, terms = self._terms
        xs: list[float] = []
        coef: list[float] = []
        for w0, w1 in weights:
            xj = [u + w1 * v for u, v in zip(x0, d, strict=True)]  # x_j = x0 + w_1j d
            if self.b == _ROT:
                xj[_YAW] = _wrap(xj[_YAW])
            xs += xj
            coef += (w0, w1, w0 * w1)
        # P_j = w_0j P0 + w_1j P1 + w_0j w_1j d d', as (J, 3) @ [P0; P1; d d'] (3, 36)
        J = len(weights)
        P = np.array(coef).reshape(J, 3) @ terms
        return np.array(xs).reshape(J, _NB), P.reshape(J, _NB, _NB)

    def combined(self) -> tuple[np.ndarray, np.ndarray]:
        """The models' mixture with weights mu: mean (6,) and covariance (6, 6)."""
        if self._combined is None:
            if self.mu.size == 1:
                self._combined = (self.x[0], self.P[0])
            else:
                x, P = self.mixtures([tuple(self.mu.tolist())])
                self._combined = (x[0], P[0])
        return self._combined


@dataclass(eq=False, slots=True)
class EstimatorState:
    """Everything the filter carries from one record to the next; ``KalmanEstimator.step``
    changes it in place (``snapshot()`` gives an independent copy).

    ``t_ns``: filter time on the autopilot boot clock (None before the first measurement and
    after a clock reset); ``x`` (12,) the estimate, yaw in (-pi, pi]; ``P`` (12, 12) its
    covariance (block-diagonal), both replaced (not written into) at each step; ``blocks``: the
    translation and rotation model banks behind them; ``known`` (12,): components measured so
    far (position and Euler angles start unknown, velocity and rates at 0 with the configured
    sigma); ``origin``: geodetic origin (lat deg, lon deg, alt m MSL) of the local frame for
    GPS, and ``origin_source`` how it was set; ``epoch_start_ns``: first measurement time of
    this clock epoch; ``last_seen_ns`` and ``consecutive_rejections``: per
    ``MEASUREMENT_TYPES``; ``counts``: run counts.
    """

    t_ns: int | None
    x: np.ndarray
    P: np.ndarray
    blocks: list[ModelBank]
    known: list[bool]
    origin: tuple[float, float, float] | None = None
    origin_source: str = ""
    epoch_start_ns: int | None = None
    last_seen_ns: list[int | None] = field(default_factory=lambda: [None] * len(_TYPE_INDEX))
    consecutive_rejections: list[int] = field(default_factory=lambda: [0] * len(_TYPE_INDEX))
    counts: EstimatorCounts = field(default_factory=EstimatorCounts)

    def snapshot(self) -> EstimatorState:
        """An independent copy: stepping either one leaves the other as it was."""
        return copy.deepcopy(self)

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


def _floor_mu(mu: list[float]) -> np.ndarray:
    """Model probabilities (a list) floored at _MIN_MODE_PROBABILITY, summing to 1."""
    mu = [max(m, _MIN_MODE_PROBABILITY) for m in mu]
    total = sum(mu)
    return np.array([m / total for m in mu])


# --------------------------------------------------------------------------------------------
# measurements


@final
class _Layout:
    """Where one block's part of a measurement goes: ``block``; ``rows`` (k,) the block's rows
    it measures (0-5), ``idx`` the same as an index array, ``pick`` as an index or a slice;
    ``r`` (k,) variances and ``R`` (k, k) = diag(r); ``H`` (k, 6) the selection matrix (None:
    all six rows, H = I); ``yaw``: the position of yaw in ``rows`` (-1: yaw not measured);
    ``sel``: the positions of its rows in the measurement (None: all of them)."""

    __slots__ = ("H", "R", "block", "idx", "pick", "r", "rows", "sel", "yaw")

    def __init__(
        self,
        block: int,
        rows: tuple[int, ...],
        sigma: tuple[float, ...],
        sel: tuple[int, ...] | None,
    ) -> None:
        self.block, self.rows, self.sel = block, rows, sel
        self.idx = np.array(rows, dtype=np.intp)
        self.r = np.array(sigma, dtype=float) ** 2
        self.R = np.diag(self.r)
        self.H = None if rows == tuple(range(_NB)) else _I6[self.idx]
        contiguous = rows == tuple(range(rows[0], rows[0] + len(rows)))
        self.pick = slice(rows[0], rows[0] + len(rows)) if contiguous else self.idx
        self.yaw = rows.index(_YAW) if block == _ROT and _YAW in rows else -1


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


@final
class _Innovation:
    """One block's part of a measurement against each of its M models: the residual ``y``
    (M, k), ``H`` and ``R`` it was formed with, ``S_inv`` (M, k, k), ``nis`` (M,) = y' S^-1 y
    and the Gaussian log-likelihoods ``loglik`` (M,)."""

    __slots__ = ("H", "R", "S_inv", "block", "loglik", "nis", "y")

    def __init__(
        self, block: int, y: np.ndarray, H: Any, R: Any, S_inv: Any, nis: Any, ll: Any
    ) -> None:
        self.block, self.y, self.H, self.R, self.S_inv = block, y, H, R, S_inv
        self.nis, self.loglik = nis, ll


# --------------------------------------------------------------------------------------------
# the filter


@final
class KalmanEstimator:
    """Kalman filter over the 12-D state (docs/architecture.md §2).

    ``init()`` gives the empty state; ``step(state, record)`` updates it in place with that
    record and returns it with the ``Estimate`` after that record (None when the record carried
    nothing the filter used, or before position and attitude are both known; when the attitude
    is known and no position has come ``ATTITUDE_ONLY_AFTER_NS`` after the epoch began,
    estimates go out attitude-only, the unmeasured position and velocity components NaN).
    Deterministic: the same records give bit-identical estimates. Times are the records'
    ``t_ns`` (autopilot boot clock).

    ``kernels``: which implementation of the Kalman equations runs (``KERNELS``): ``"native"``
    (compiled; the default where built), ``"numpy"`` or ``"filterpy"`` (filterpy's ``predict``
    / ``update``); the same results to round-off.
    """

    def __init__(
        self, config: EstimatorConfig | None = None, *, kernels: str = DEFAULT_KERNELS
    ) -> None:
        cfg = EstimatorConfig() if config is None else config
        if not isinstance(cfg, EstimatorConfig):
            raise ConfigError(f"KalmanEstimator needs an EstimatorConfig, got {type(cfg).__name__}")
        if kernels not in KERNELS:
            raise ConfigError(f"no kernels {kernels!r}; valid ones: {', '.join(KERNELS)}")
        self.config = cfg
        chosen = KERNELS[kernels]()
        #: the compiled module when kernels="native", else None (the numpy code runs)
        self._native = chosen.module if isinstance(chosen, NativeKernels) else None
        self.kernels: Kernels = NumpyKernels() if isinstance(chosen, NativeKernels) else chosen
        self.kernels_name = kernels
        #: per block: the compiled innovation, kept for its update
        self._ws = tuple(np.zeros(_kalman.WORKSPACE if _kalman else 1) for _ in BLOCKS)
        # NIS gate per measurement dimension m = 1..12: chi2.ppf(gate_probability, m)
        self._gate = [math.inf, *(chi2_ppf(cfg.gate_probability, m) for m in range(1, 13))]
        quiet = (np.array(cfg.accel_psd_m2_s3), np.array(cfg.ang_accel_psd_rad2_s3))
        loud = (cfg.manoeuvre_accel_psd_m2_s3, cfg.manoeuvre_ang_accel_psd_rad2_s3)
        #: per block: the spectral densities (M, 3) of its models
        self._psd = tuple(
            np.array([q] if m is None else [q, np.asarray(m)])
            for q, m in zip(quiet, loud, strict=True)
        )
        #: (h, [(F_translation, Qb_translation), Qb_rotation]) for the last step size h
        self._step_cache: tuple[float, Any] = (math.nan, None)
        #: layout key -> per-block layouts
        self._layouts: dict[Any, list[_Layout]] = {}
        #: (type index, block) -> (fallback window s, type indices of the preferred sources)
        self._preferred: dict[tuple[int, int], tuple[float, tuple[int, ...]]] = {}
        for b, order in enumerate(_PRIORITY):
            for pos, name in enumerate(order):
                window = cfg.gps_fallback_s if name == "GlobalPosition" else cfg.fallback_window_s
                better = tuple(_TYPE_INDEX[n] for n in order[:pos])
                if better:
                    self._preferred[(_TYPE_INDEX[name], b)] = (window, better)
        self._sig_local = (cfg.local_pos_sigma_m,) * 3 + (cfg.local_vel_sigma_mps,) * 3
        self._sig_att = (cfg.attitude_euler_sigma_rad,) * 3 + (cfg.attitude_rate_sigma_rps,) * 3
        self._sig_gyro = (cfg.gyro_sigma_rps,) * 3
        self._dispatch: dict[type, Callable[[EstimatorState, Any], Estimate | None]] = {
            LocalPositionNed: self._on_local_position,
            Attitude: self._on_attitude,
            AttitudeQuaternion: self._on_attitude_quaternion,
            Odometry: self._on_odometry,
            HighresImu: self._on_highres_imu,
            GlobalPosition: self._on_global_position,
            ClockReset: self._clock_reset,
            GpsGlobalOrigin: self._set_origin,
            **dict.fromkeys(IGNORED_TYPES, self._ignore),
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
            Ps = np.repeat(np.diag(var[rows])[None], m, axis=0)
            blocks.append(ModelBank(b, np.zeros((m, _NB)), Ps, _floor_mu(mu.tolist())))
        known = [False] * STATE_DIM
        for i in (*_VEL, *_RAT):
            known[i] = True
        x, P = self._combined(blocks)
        return EstimatorState(t_ns=None, x=x, P=P, blocks=blocks, known=known)

    def run(self, records: Iterable[object]) -> tuple[EstimatorState, list[Estimate]]:
        """Step through ``records`` from ``init()``; the final state and every estimate."""
        state = self.init()
        out: list[Estimate] = []
        step = self.step
        for record in records:
            _, est = step(state, record)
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
        """Process one record (any ``twin.messages.StreamRecord``) at its ``t_ns``: ``state``
        changed in place, returned with the estimate after the record (or None)."""
        handler = self._dispatch.get(type(record))
        if handler is None:
            for kind, h in self._dispatch.items():  # a subclass of a known record
                if isinstance(record, kind):
                    return state, h(state, record)
            state.counts.ignored += 1  # IGNORED_TYPES, and anything else without state in it
            return state, None
        return state, handler(state, record)

    # -- records by type -------------------------------------------------------------------------

    def _on_local_position(self, state: EstimatorState, r: LocalPositionNed) -> Estimate | None:
        pos, vel = r.pos_ned_m, r.vel_ned_mps
        if len(pos) != 3 or len(vel) != 3:
            raise ValueError("LocalPositionNed needs 3 position and 3 velocity components")
        rows = _ROWS_POS + _ROWS_VEL
        return self._measure(state, _LPN, int(r.t_ns), rows, (*pos, *vel), self._sig_local)

    def _on_attitude(self, state: EstimatorState, r: Attitude) -> Estimate | None:
        rpy, rates = r.rpy_rad, r.rates_frd_rps
        if len(rpy) != 3 or len(rates) != 3:
            raise ValueError("Attitude needs 3 Euler angles and 3 body rates")
        rows = _ROWS_EUL + _ROWS_RAT
        return self._measure(state, _ATT, int(r.t_ns), rows, (*rpy, *rates), self._sig_att)

    def _on_attitude_quaternion(
        self, state: EstimatorState, r: AttitudeQuaternion
    ) -> Estimate | None:
        t_ns = int(r.t_ns)
        rates = _vec(r.rates_frd_rps, 3)
        n_euler = _euler_rows(tuple(r.q_wxyz))
        if n_euler >= 0:  # superseded by Attitude (nearly always): before building its values
            n_finite = n_euler + _isfinite(rates[0]) + _isfinite(rates[1]) + _isfinite(rates[2])
            if self._skip_superseded(state, _QUAT, t_ns, _ROT, 6, n_finite):
                return None
        z = (*_euler_or_nan(r.q_wxyz), *rates)
        return self._measure(state, _QUAT, t_ns, _ROWS_EUL + _ROWS_RAT, z, self._sig_att)

    def _on_odometry(self, state: EstimatorState, r: Odometry) -> Estimate | None:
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
        return self._measure(state, _ODO, int(r.t_ns), rows, z, sigma)

    def _on_highres_imu(self, state: EstimatorState, r: HighresImu) -> Estimate | None:
        if not self.config.fuse_gyro:
            c = state.counts.by_type[_IMU]
            c.seen += 1
            c.unused += 1
            return None
        z = _vec(r.gyro_frd_rps, 3)
        return self._measure(state, _IMU, int(r.t_ns), _ROWS_RAT, z, self._sig_gyro)

    def _on_global_position(self, state: EstimatorState, r: GlobalPosition) -> Estimate | None:
        t_ns = int(r.t_ns)
        if state.origin is not None:  # superseded (nearly always): before mapping the fix
            lat, lon, alt = float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m)
            vel = _vec(r.vel_ned_mps, 3)
            n_finite = _isfinite(vel[0]) + _isfinite(vel[1]) + _isfinite(vel[2])
            if _isfinite(lat) and _isfinite(lon) and _isfinite(alt) and abs(lat) < 89.0:
                n_finite += 3
            if self._skip_superseded(state, _GPS, t_ns, _TR, 6, n_finite):
                return None
        rows, z, sigma = self._gps_measurement(state, r)
        return self._measure(state, _GPS, t_ns, rows, z, sigma)

    # -- records that are not measurements -----------------------------------------------------

    def _ignore(self, state: EstimatorState, _record: object) -> None:
        state.counts.ignored += 1

    def _clock_reset(self, state: EstimatorState, _record: ClockReset) -> None:
        """A new time base: the state kept, its covariance inflated, P = P + P_reset."""
        cfg = self.config
        inflate = np.empty(STATE_DIM)
        inflate[_POS] = cfg.reset_pos_sigma_m**2
        inflate[_VEL] = cfg.reset_vel_sigma_mps**2
        inflate[_EUL] = cfg.reset_euler_sigma_rad**2
        inflate[_RAT] = cfg.reset_rate_sigma_rps**2
        for bank, rows in zip(state.blocks, BLOCKS.values(), strict=True):
            bank.set(bank.x, bank.P + np.diag(inflate[rows]))  # P = P + P_reset
        state.x, state.P = self._combined(state.blocks)
        state.t_ns = state.epoch_start_ns = None
        state.last_seen_ns = [None] * len(MEASUREMENT_TYPES)
        state.consecutive_rejections = [0] * len(MEASUREMENT_TYPES)
        state.counts.clock_resets += 1

    def _set_origin(self, state: EstimatorState, r: GpsGlobalOrigin) -> None:
        origin = (float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m))
        if not all(math.isfinite(v) for v in origin) or abs(origin[0]) >= 89.0:
            state.counts.ignored += 1
            return
        state.origin, state.origin_source = origin, "GpsGlobalOrigin"
        state.counts.origins += 1

    def _gps_measurement(
        self, state: EstimatorState, r: GlobalPosition
    ) -> tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
        """The fix in the local frame (rows, values, sigmas). Without an origin, a fix while the
        position is known anchors one (so that the fix maps onto the estimate); otherwise, once
        GPS is in use, the fix itself becomes the origin."""
        cfg = self.config
        fix = (float(r.lat_deg), float(r.lon_deg), float(r.alt_msl_m))
        finite_fix = all(math.isfinite(v) for v in fix) and abs(fix[0]) < 89.0
        if state.origin is None and finite_fix:
            if state.position_known:
                lat, lon, alt = ned_to_geodetic(-state.x[_POS], fix)
                state.origin = (float(lat), float(lon), float(alt))
                state.origin_source = "first fix, anchored"
            elif not self._superseded(state, _GPS, _TR, int(r.t_ns)):
                state.origin, state.origin_source = fix, "first fix"
        vel = _vec(r.vel_ned_mps, 3)
        sig_vel = (cfg.gps_vel_sigma_mps,) * 3
        if state.origin is None:  # no local frame for the fix yet: velocity only
            return _ROWS_VEL, vel, sig_vel
        if finite_fix:
            pos = tuple(geodetic_to_ned(*fix, state.origin).tolist())
        else:
            pos = (math.nan, math.nan, math.nan)
        h, v = cfg.gps_horizontal_sigma_m, cfg.gps_vertical_sigma_m
        return _ROWS_POS + _ROWS_VEL, (*pos, *vel), (h, h, v, *sig_vel)

    # -- measurements ----------------------------------------------------------------------------

    def _superseded(self, state: EstimatorState, ti: int, b: int, t_ns: int) -> bool:
        """A preferred source of block b's quantities arrived within the fallback window
        before t_ns (before it is first seen, the window counts from the epoch's first
        measurement, so a fallback source waits for the preferred one at start-up)."""
        entry = self._preferred.get((ti, b))
        if entry is None:
            return False
        window_s, better = entry
        epoch = state.epoch_start_ns
        for i in better:
            ref = state.last_seen_ns[i]
            if ref is None:
                ref = t_ns if epoch is None else epoch
            if (t_ns - ref) * 1e-9 <= window_s:
                return True
        return False

    def _saw(self, state: EstimatorState, ti: int, t_ns: int) -> None:
        """Note a record of type ti at t_ns (its epoch starts with it if none has)."""
        prev = state.last_seen_ns[ti]
        state.last_seen_ns[ti] = t_ns if prev is None else max(prev, t_ns)
        if state.epoch_start_ns is None:
            state.epoch_start_ns = t_ns

    def _skip_superseded(
        self, state: EstimatorState, ti: int, t_ns: int, b: int, n_rows: int, n_finite: int
    ) -> bool:
        """Count a fallback record whose rows all lie in block b (``n_finite`` of its ``n_rows``
        finite) as superseded and return True when ``_measure`` would; False (nothing changed)
        otherwise. The same checks in the same order as ``_measure``, before the record's
        values are built."""
        if n_finite == 0:
            return False  # empty
        if state.t_ns is not None and (state.t_ns - t_ns) * 1e-9 > self.config.late_tolerance_s:
            return False  # stale
        epoch = state.epoch_start_ns
        if epoch is None:  # as _measure sees it: this record starts the epoch
            state.epoch_start_ns = t_ns
        if not self._superseded(state, ti, b, t_ns):  # (last_seen_ns[ti] does not enter)
            state.epoch_start_ns = epoch
            return False
        self._saw(state, ti, t_ns)
        c = state.counts.by_type[ti]
        c.seen += 1
        c.superseded += 1
        c.nan_rows += n_rows - n_finite
        return True

    def _parts(
        self, rows: tuple[int, ...], z: tuple[float, ...], sigma: tuple[float, ...]
    ) -> list[tuple[_Layout, np.ndarray]]:
        """The measurement split by block: (layout, values (k,)) per block it measures."""
        key = (rows, sigma)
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
    ) -> Estimate | None:
        """One measurement of the rows ``rows`` (increasing) with values z and 1-sigma sigma
        (finite: from the config or ``_sigma_or``) by a record of type ``ti``, at t_ns."""
        c = state.counts.by_type[ti]
        c.seen += 1

        # never let NaN into the filter: drop those rows
        if not all(map(_isfinite, z)):
            keep = [i for i, v in enumerate(z) if _isfinite(v)]
            if not keep:
                c.empty += 1
                return None
            c.nan_rows += len(rows) - len(keep)
            rows, z, sigma = (tuple(v[i] for i in keep) for v in (rows, z, sigma))

        # time: predict forward; apply a slightly late one at the filter time; drop stale ones
        lag_s = 0.0
        if state.t_ns is not None:
            lag_s = (state.t_ns - t_ns) * 1e-9
            if lag_s > self.config.late_tolerance_s:
                c.stale += 1
                return None
        self._saw(state, ti, t_ns)

        # a preferred source of the same quantities is live: keep only the other rows
        drop_tr = rows[0] < _NB and self._superseded(state, ti, _TR, t_ns)
        drop_rot = rows[-1] >= _NB and self._superseded(state, ti, _ROT, t_ns)
        if drop_tr or drop_rot:
            keep = [i for i, row in enumerate(rows) if not (drop_rot if row >= _NB else drop_tr)]
            if not keep:
                c.superseded += 1
                return None
            rows, z, sigma = (tuple(v[i] for i in keep) for v in (rows, z, sigma))
        parts = self._parts(rows, z, sigma)

        if state.t_ns is None:
            state.t_ns = t_ns
        elif lag_s <= 0.0:
            for b, bank in enumerate(state.blocks):
                self._predict(b, bank, -lag_s)
            state.t_ns, lag_s = t_ns, 0.0
        else:
            c.late += 1

        known = state.known
        nis, accepted, reinit = math.nan, True, False
        if not all(map(known.__getitem__, rows)):
            # first measurement of these components: set them from it, with its R
            self._set_components(state, parts)
            for i in rows:
                known[i] = True
            c.initialised += 1
            state.consecutive_rejections[ti] = 0
        else:
            inns = [self._innovation(lay, state.blocks[lay.block], zb, lag_s) for lay, zb in parts]
            # rejected when implausible under every model (of each independent half)
            worst = min(inns[0].nis) if len(inns) == 1 else sum(min(inn.nis) for inn in inns)
            if worst <= self._gate[len(rows)]:
                # the halves are independent: their NIS add up
                nis = 0.0
                for inn in inns:
                    nis += self._update(state.blocks[inn.block], inn)
                c.fused += 1
                state.consecutive_rejections[ti] = 0
            elif state.consecutive_rejections[ti] + 1 >= self.config.reinit_after_rejections:
                # the filter has lost this source: restart its components from it
                self._set_components(state, parts)
                c.reinitialised += 1
                reinit = True
                state.consecutive_rejections[ti] = 0
            else:
                accepted = False
                c.rejected += 1
                state.consecutive_rejections[ti] += 1

        state.x, state.P = x, P = self._combined(state.blocks)
        t_filter, epoch = state.t_ns, state.epoch_start_ns
        if not (known[0] and known[1] and known[2] and known[6] and known[7] and known[8]):
            if not (known[6] and known[7] and known[8]):
                return None  # attitude not known yet: no estimate
            if epoch is None or t_filter - epoch < ATTITUDE_ONLY_AFTER_NS:
                return None  # the position may still come
            # a log without a usable position (invalid flags throughout): attitude-only
            # estimates, the unknown position and velocity components NaN
            x = x.copy()
            for i in range(6):
                if not known[i]:
                    x[i] = math.nan
        dim = len(rows) if nis == nis else 0
        return Estimate(t_filter, x, P, nis, dim, MEASUREMENT_TYPES[ti], accepted, reinit)

    # -- the Kalman filter on one bank -----------------------------------------------------------

    def _step_matrices(self, h: float) -> Any:
        """For a step of h s: the translation's F (6, 6) and Qb (M, 6, 6), and the rotation's
        Qb (M, 6, 6) (kept for the last h: nearly always the same)."""
        if self._step_cache[0] != h:
            F = _I6.copy()
            F[0:3, 3:6] = _I6[:3, :3] * h  # F = I + A dt, p' = v
            Qb = [np.array([_white_noise(q, h) for q in self._psd[b]]) for b in (_TR, _ROT)]
            self._step_cache = (h, (F, Qb[_TR], Qb[_ROT]))
        return self._step_cache[1]

    def _predict(self, b: int, bank: ModelBank, dt: float) -> None:
        """IMM prediction of one bank over dt s: mix the models through the Markov chain, then
        predict each with its own process noise."""
        if dt <= 0.0:
            return
        cfg = self.config
        if self._native is not None:
            self._native.predict(
                b,
                bank.x,
                bank.P,
                bank.mu,
                self._psd[b],
                dt,
                cfg.max_predict_step_s,
                cfg.manoeuvre_onset_per_s,
                cfg.manoeuvre_end_per_s,
            )
            bank.changed()
            return
        x, P, mu = bank.x, bank.P, bank.mu.tolist()
        if len(mu) == 2:
            a = -math.expm1(-cfg.manoeuvre_onset_per_s * dt)  # quiet -> manoeuvre
            e = -math.expm1(-cfg.manoeuvre_end_per_s * dt)  # manoeuvre -> quiet
            (t00, t01), (t10, t11) = T = ((1.0 - a, a), (e, 1.0 - e))  # T_ij = p(j | i)
            mu0, mu1 = mu
            mu = [mu0 * t00 + mu1 * t10, mu0 * t01 + mu1 * t11]  # c_j = sum_i T_ij mu_i
            # w_ij = T_ij mu_i / c_j: model j starts from the mixture with weights w_.j
            w = [(T[0][j] * mu0 / c, T[1][j] * mu1 / c) for j, c in enumerate(mu)]
            x, P = bank.mixtures(w)
        n = min(_MAX_SUBSTEPS, max(1, math.ceil(dt / cfg.max_predict_step_s - 1e-9)))
        h = dt / n
        F_tr, Qb_tr, Qb_rot = self._step_matrices(h)
        for _ in range(n):
            if b == _TR:
                P = self.kernels.predict(P, F_tr, Qb_tr)  # P = F P F' + Q
                x = x @ F_tr.T  # x = F x: p = p + v dt
            else:
                # x = x + f(x) dt (midpoint rule); F = I + A(x) dt, G = [[W(e), 0], [0, I]]
                xs, (F, G) = _rotation_step(x.tolist(), h)
                Q = G @ Qb_rot @ G.swapaxes(1, 2)  # Q = G Qb G'
                P = self.kernels.predict(P, F, Q)  # P = F P F' + Q
                x = np.array(xs)
        bank.set(x, P, _floor_mu(mu))

    def _innovation(
        self, lay: _Layout, bank: ModelBank, z: np.ndarray, lag_s: float
    ) -> _Innovation:
        """Block lay.block's rows of a measurement against each model: y = z - h(x),
        S = H P H' + R, NIS = y' S^-1 y.

        A late measurement (taken lag_s before the filter time) is compared with each model
        taken back to its time, x_m = x - f(x) lag, so H = E (I - A lag), and the process noise
        over the lag is added to R (its correlation with the estimate is neglected)."""
        b = lay.block
        if self._native is not None:
            lagged = self._lagged(b, bank, lay, lag_s) if lag_s > 0.0 else (None, None, None)
            best = self._native.innovate(
                b, bank.x, bank.P, lay.rows, z, lay.r, self._ws[b], *lagged
            )
            return _Innovation(b, None, None, None, None, (best,), None)  # the rest is in _ws[b]
        if lag_s > 0.0:
            H, predicted, R = self._lagged(b, bank, lay, lag_s)
        else:
            H, predicted, R = lay.H, bank.x[:, lay.pick], lay.R
        y = z - predicted  # y = z - h(x)
        if lay.yaw >= 0:
            for j in range(y.shape[0]):
                y[j, lay.yaw] = _wrap(y.item(j, lay.yaw))
        # S = H P H' + R (H = I: S = P + R)
        S = bank.P + R if H is None else H @ bank.P @ H.swapaxes(-1, -2) + R
        S_inv = np.linalg.inv(S)
        nis = (y[:, None, :] @ S_inv @ y[:, :, None]).ravel().tolist()  # NIS = y' S^-1 y
        c = len(lay.rows) * _LOG_2PI
        loglik = [
            -0.5 * (v + ld + c) for v, ld in zip(nis, np.linalg.slogdet(S)[1].tolist(), strict=True)
        ]
        return _Innovation(b, y, H, R, S_inv, nis, loglik)

    def _lagged(
        self, b: int, bank: ModelBank, lay: _Layout, lag_s: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H (M, k, 6), predicted measurement (M, k) and R (M, k, k) of a measurement taken
        lag_s before the filter time, per model: x_m = x - f(x) lag, H = E (I - A lag),
        R = R0 + E Q(lag) E'."""
        E, psd = _I6[lay.idx], self._psd[b]
        H = np.array([E @ (_I6 - _block_jacobian(b, xj) * lag_s) for xj in bank.x])
        pred = np.array([(xj - _block_drift(b, xj) * lag_s)[lay.idx] for xj in bank.x])
        R = np.array(
            [
                lay.R + E @ _block_noise(b, xj, lag_s, q) @ E.T
                for xj, q in zip(bank.x, psd, strict=True)
            ]
        )
        return H, pred, R

    def _update(self, bank: ModelBank, inn: _Innovation) -> float:
        """Update every model with its residual, and the model probabilities with their
        likelihoods, mu_j = mu_j L_j / sum_i mu_i L_i; the NIS of the update,
        sum_j mu_j NIS_j under the updated probabilities.

        (The NIS against the models' moment-matched mixture is not chi-square: the manoeuvre
        model's wide prediction dominates its covariance even when the quiet model explains the
        measurement; weighting by the posterior scores each model in the regime it claims.)"""
        if self._native is not None:
            nis = self._native.update(inn.block, bank.x, bank.P, bank.mu, self._ws[inn.block])
            bank.changed()
            return nis
        x, P = self.kernels.update(bank.x, bank.P, inn.y, inn.H, inn.R, inn.S_inv)
        if inn.block == _ROT:
            for j in range(x.shape[0]):
                x[j, _YAW] = _wrap(x.item(j, _YAW))
        # mu_j = mu_j L_j / sum_i mu_i L_i, in logarithms
        logw = [math.log(m) + ll for m, ll in zip(bank.mu.tolist(), inn.loglik, strict=True)]
        top = max(logw)
        w = [math.exp(v - top) for v in logw]
        total = sum(w)
        mu = [v / total for v in w]
        bank.set(x, P, _floor_mu(mu))
        return sum(m * v for m, v in zip(mu, inn.nis, strict=True))  # NIS = sum_j mu_j NIS_j

    def _set_components(self, state: EstimatorState, parts: list[tuple[_Layout, np.ndarray]]):
        """In every model: x[rows] = z, P[rows, :] = P[:, rows] = 0, P[rows, rows] = R."""
        for lay, z in parts:
            bank, idx = state.blocks[lay.block], lay.idx
            x, P = bank.x.copy(), bank.P.copy()
            x[:, idx] = z
            if lay.block == _ROT:
                for j in range(x.shape[0]):
                    x[j, _YAW] = _wrap(x.item(j, _YAW))
            P[:, idx, :] = 0.0
            P[:, :, idx] = 0.0
            P[:, idx, idx] = lay.r
            bank.set(x, P)

    def _combined(self, blocks: list[ModelBank]) -> tuple[np.ndarray, np.ndarray]:
        """The 12-D estimate (12,) and its block-diagonal covariance (12, 12), each half the
        moment-matched mixture of its models (``ModelBank.combined``); new arrays."""
        x = np.empty(STATE_DIM)
        P = np.zeros((STATE_DIM, STATE_DIM))
        native = self._native
        if native is not None:
            tr, rot = blocks
            native.combine(tr.x, tr.P, tr.mu, rot.x, rot.P, rot.mu, x, P)
            return x, P
        for b, rows in enumerate(BLOCKS.values()):
            x[rows], P[rows, rows] = blocks[b].combined()
        return x, P
