"""A fixed-interval smoother over the twin's recorded estimates, for fine-tuning labels.

``twin finetune`` labels a window with what the vehicle did next; the filter's estimates
(``twin.stream.estimator``) are causal, so each one knows only the measurements before it. A
Rauch-Tung-Striebel backward pass (Rauch, Tung and Striebel 1965) over them also uses the
measurements after it. The recording keeps each step's filtered mean and covariance
(``Estimate.x``, ``Estimate.P``) but neither the measurements nor the filter's predictions, and a
backward pass needs only those two and the process model: for consecutive estimates k, k + 1
(dt apart), per half of the state (translation rows 0-5, rotation rows 6-11, independent in the
filter)::

    x_p = f(x_k, dt)       F = df/dx at x_k       P_p = F P_k F' + Q(dt)
    C_k = P_k F' P_p^-1    xs_k = x_k + C_k (xs_{k+1} - x_p)      (xs = x at a segment's end)

with the estimator's own kinematic model: constant velocity (exact), and constant body rates
with ZYX Euler kinematics ``e' = W(e) w`` integrated as the filter does (midpoint rule, steps of
at most ``max_step_s``, ``F`` the product of ``I + A h``). Whether the step between them was an
update or a prediction does not enter: for a Kalman filter with this model and noise this is
its RTS smoother exactly (the tests check it against filterpy's ``rts_smoother``).

This is a smoother of the filter's outputs, not a second filter over them: treating the
estimates as measurements with covariance ``P`` would count each measurement once per later
estimate that carries it (consecutive estimates share nearly all their information), and so
trust them far more than they deserve.

What the recording lacks is the filter's interacting-multiple-model state (the probability of
its manoeuvre noise level at each step), so ``Q`` is one level per half, between the
estimator's quiet and manoeuvre noise: ``quiet + w (manoeuvre - quiet)``
(``SmootherModel.from_estimator``). A larger level trusts the model less and smooths less. The
defaults were measured with ``bench/check_labels.py`` (seeds 1, 2; reported on others):
translation at the manoeuvre level (w = 1; lower levels spread a manoeuvre's onset over a
second and more and cost position), rotation at w = 0.03.

Segments: the pass never joins two estimates across a gap longer than ``max_gap_s``, a
``reinitialised`` step (the estimates before and after do not join up), a non-finite half of
the state or covariance (left as it is), or a clock epoch (the caller smooths one epoch at a
time). Yaw is unwrapped before smoothing and comes back continuous.

Cost: batched numpy for the models and gains; the backward recursion in chunks of sqrt(N)
steps batched over the chunks (``_backward``). About 0.2 s for a 10-minute flight's 30,000
estimates on one core, a few times less than cutting its windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin.state import IYAW
from twin.stream.estimator_config import EstimatorConfig

#: Rows of the two independent halves of the state: translation, rotation.
_HALVES: tuple[slice, slice] = (slice(0, 6), slice(6, 12))
#: Smallest |cos(pitch)| in the Euler kinematics, as the estimator floors it.
_MIN_COS_PITCH = 1e-3
#: Most integration steps of one prediction, as the estimator takes.
_MAX_SUBSTEPS = 100
#: The default process noise, per half, as weights of the step from the estimator's quiet to its
#: manoeuvre level (``SmootherModel.from_estimator``; measured with ``bench/check_labels.py``).
TRANSLATION_WEIGHT = 1.0
ROTATION_WEIGHT = 0.03


@dataclass(frozen=True)
class SmootherModel:
    """The smoother's process noise: white acceleration ``accel_psd_m2_s3`` (3,) NED and white
    angular acceleration ``ang_accel_psd_rad2_s3`` (3,) FRD, spectral densities; predictions
    integrated in steps of at most ``max_step_s``."""

    accel_psd_m2_s3: tuple[float, float, float]
    ang_accel_psd_rad2_s3: tuple[float, float, float]
    max_step_s: float = 0.02

    @classmethod
    def from_estimator(
        cls,
        config: EstimatorConfig | None = None,
        translation: float = TRANSLATION_WEIGHT,
        rotation: float = ROTATION_WEIGHT,
    ) -> SmootherModel:
        """The estimator's quiet noise plus ``translation`` / ``rotation`` (>= 0) times the step
        from it to its manoeuvre noise, per half: 0 the quiet level, 1 the manoeuvre level (the
        quiet level alone when the estimator has no manoeuvre level)."""
        cfg = EstimatorConfig() if config is None else config
        halves = (
            (translation, cfg.accel_psd_m2_s3, cfg.manoeuvre_accel_psd_m2_s3),
            (rotation, cfg.ang_accel_psd_rad2_s3, cfg.manoeuvre_ang_accel_psd_rad2_s3),
        )
        levels = []
        for weight, quiet, hard in halves:
            if not (math.isfinite(weight) and weight >= 0.0):
                raise ValueError(f"a manoeuvre weight must be a finite number >= 0, got {weight}")
            q = np.asarray(quiet, dtype=float)
            step = np.zeros(3) if hard is None else np.asarray(hard, dtype=float) - q
            a, b, c = (float(v) for v in q + weight * step)
            levels.append((a, b, c))
        return cls(levels[0], levels[1], cfg.max_predict_step_s)


def segment_cuts(t_ns: np.ndarray, reinitialised: np.ndarray, max_gap_s: float) -> np.ndarray:
    """(N - 1,) bool: True where estimates k and k + 1 (times ``t_ns`` (N,) ns, sorted) must not
    be joined: more than ``max_gap_s`` apart, or k + 1 ``reinitialised`` (N,)."""
    t = np.asarray(t_ns, dtype=np.int64)
    gap = np.diff(t) > max_gap_s * 1e9
    return gap | np.asarray(reinitialised, dtype=bool)[1:]


def unwrap_yaw(x: np.ndarray) -> np.ndarray:
    """States (N, 12) with yaw unwrapped over its finite entries (a copy)."""
    out = np.array(x, dtype=float)
    yaw = out[:, IYAW]
    ok = np.isfinite(yaw)
    yaw[ok] = np.unwrap(yaw[ok])
    return out


def rts_smooth(
    t_ns: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    cuts: np.ndarray,
    model: SmootherModel | None = None,
) -> np.ndarray:
    """Smoothed states (N, 12), yaw continuous, of filtered estimates at ``t_ns`` (N,) ns
    (sorted) with means ``x`` (N, 12) (yaw wrapped or not) and covariances ``P`` (N, 12, 12),
    never joining k to k + 1 where ``cuts`` (N - 1,) is True (``segment_cuts``)."""
    model = SmootherModel.from_estimator() if model is None else model
    xs = unwrap_yaw(x)
    n = xs.shape[0]
    if n < 2:
        return xs
    P = np.asarray(P, dtype=float)
    dt = np.diff(np.asarray(t_ns, dtype=np.int64)) / 1e9
    cuts = np.asarray(cuts, dtype=bool) | (dt < 0.0)
    out = np.empty_like(xs)
    for half, rows in enumerate(_HALVES):
        xb, Pb = xs[:, rows], P[:, rows, rows]
        finite = np.isfinite(xb).all(axis=1) & np.isfinite(Pb).all(axis=(1, 2))
        join = np.flatnonzero(~cuts & finite[:-1] & finite[1:])
        C = np.zeros((n - 1, 6, 6))
        d = np.where(finite[:-1, None], xb[:-1], 0.0)  # a segment's end: xs = x (C = 0)
        if join.size:
            if half == 0:
                xp, F, Q = _translation(xb[join], dt[join], np.asarray(model.accel_psd_m2_s3))
            else:
                psd = np.asarray(model.ang_accel_psd_rad2_s3)
                xp, F, Q = _rotation(xb[join], dt[join], psd, model.max_step_s)
            C[join] = _gains(Pb[join], F, Q, dt[join] == 0.0)
            d[join] = xb[join] - np.einsum("nij,nj->ni", C[join], xp)
        smoothed = _backward(C, d, np.nan_to_num(xb[-1]))
        smoothed[~finite] = xb[~finite]  # a half not finite stays as it was
        out[:, rows] = smoothed
    return out


def _gains(P: np.ndarray, F: np.ndarray, Q: np.ndarray, same_time: np.ndarray) -> np.ndarray:
    """RTS gains C (n, 6, 6) = P F' (F P F' + Q)^-1 from P, F, Q (n, 6, 6); the identity for
    estimates at the same time (``same_time`` (n,))."""
    FP = F @ P
    Pp = FP @ F.transpose(0, 2, 1) + Q
    Pp = 0.5 * (Pp + Pp.transpose(0, 2, 1))
    try:
        G = np.linalg.solve(Pp, FP)  # Pp^-1 F P = C' (P, Pp symmetric)
    except np.linalg.LinAlgError:
        G = np.linalg.pinv(Pp, hermitian=True) @ FP
    gain = G.transpose(0, 2, 1)
    gain[same_time] = np.eye(gain.shape[-1])
    return gain


def _backward(C: np.ndarray, d: np.ndarray, last: np.ndarray) -> np.ndarray:
    """xs (N, k) of the affine recursion xs_j = C_j xs_{j+1} + d_j, j = N - 2 ... 0, from
    C (N - 1, k, k), d (N - 1, k) and xs_{N-1} = ``last`` (k,).

    In chunks of about sqrt(N) steps, batched over the chunks: each step's map composed to its
    chunk's end (``A_i = C_i A_{i+1}``, ``b_i = C_i b_{i+1} + d_i``), then the chunks' ends in
    sequence, then every state at once: about 2 sqrt(N) numpy calls, not N."""
    m, dim = d.shape
    size = max(1, math.isqrt(m))
    nb = -(-m // size)
    A = np.empty((nb * size, dim, dim))
    A[:m], A[m:] = C, np.eye(dim)  # identity steps after the last keep xs_{N-1}
    b = np.zeros((nb * size, dim, 1))
    b[:m, :, 0] = d
    A, b = A.reshape(nb, size, dim, dim), b.reshape(nb, size, dim, 1)
    for i in range(size - 2, -1, -1):
        b[:, i] += A[:, i] @ b[:, i + 1]
        A[:, i] = A[:, i] @ A[:, i + 1]
    ends = np.empty((nb, dim, 1))  # ends[j]: xs at the first step after chunk j
    nxt = np.asarray(last, dtype=float)[:, None]
    for j in range(nb - 1, -1, -1):
        ends[j] = nxt
        nxt = A[j, 0] @ nxt + b[j, 0]
    xs = (A @ ends[:, None] + b).reshape(nb * size, dim)
    return np.concatenate([xs[:m], np.asarray(last, dtype=float)[None]])


def _translation(
    xb: np.ndarray, dt: np.ndarray, psd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant-velocity prediction of translation halves xb (n, 6) [p m, v m/s] over dt (n,) s:
    x_p (n, 6), F (n, 6, 6), Q (n, 6, 6) for white acceleration of density psd (3,)."""
    n = xb.shape[0]
    eye3 = np.eye(3)
    xp = xb.copy()
    xp[:, 0:3] += xb[:, 3:6] * dt[:, None]
    F = np.tile(np.eye(6), (n, 1, 1))
    F[:, 0:3, 3:6] = eye3 * dt[:, None, None]
    Qc = eye3 * np.broadcast_to(psd, (n, 3))[:, None, :]  # diag(psd) (n, 3, 3)
    Q = np.zeros((n, 6, 6))
    Q[:, 0:3, 0:3] = Qc * (dt**3 / 3.0)[:, None, None]
    Q[:, 0:3, 3:6] = Qc * (dt**2 / 2.0)[:, None, None]
    Q[:, 3:6, 0:3] = Q[:, 0:3, 3:6]
    Q[:, 3:6, 3:6] = Qc * dt[:, None, None]
    return xp, F, Q


def _rotation(
    xb: np.ndarray, dt: np.ndarray, psd: np.ndarray, max_step_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant-rate prediction of rotation halves xb (n, 6) [roll, pitch, yaw rad (continuous),
    p, q, r rad/s FRD] over dt (n,) s in equal steps of at most ``max_step_s``, as the estimator
    integrates: x_p (n, 6), F (n, 6, 6) the product of the steps' ``I + A h``, and Q (n, 6, 6)
    accumulated as ``Q <- F_i Q F_i' + Q_i(h)``."""
    n = xb.shape[0]
    psd = np.broadcast_to(psd, (n, 3))
    steps = np.clip(np.ceil(dt / max_step_s - 1e-9), 1, _MAX_SUBSTEPS).astype(int)
    h = dt / steps
    x = xb.copy()
    F = np.tile(np.eye(6), (n, 1, 1))
    Q = np.zeros((n, 6, 6))
    for i in range(int(steps.max())):
        on = np.flatnonzero(steps > i)
        xi, hi = x[on], h[on]
        Fi = np.eye(6) + _rotation_jacobian(xi) * hi[:, None, None]
        Qi = _rotation_noise(xi, hi, psd[on])
        F[on] = Fi @ F[on]
        Q[on] = Fi @ Q[on] @ Fi.transpose(0, 2, 1) + Qi
        x[on] = _rotation_step(xi, hi)
    return x, F, Q


def _euler_w(e: np.ndarray) -> np.ndarray:
    """W (n, 3, 3) with d(roll, pitch, yaw)/dt = W @ (p, q, r), for ZYX Euler angles e (n, 3)
    rad; |cos(pitch)| floored at 1e-3."""
    sphi, cphi = np.sin(e[:, 0]), np.cos(e[:, 0])
    cth = _safe_cos(e[:, 1])
    tth = np.sin(e[:, 1]) / cth
    W = np.zeros((e.shape[0], 3, 3))
    W[:, 0, 0] = 1.0
    W[:, 0, 1], W[:, 0, 2] = sphi * tth, cphi * tth
    W[:, 1, 1], W[:, 1, 2] = cphi, -sphi
    W[:, 2, 1], W[:, 2, 2] = sphi / cth, cphi / cth
    return W


def _safe_cos(theta: np.ndarray) -> np.ndarray:
    """cos(theta) (n,), its magnitude floored at 1e-3 (sign kept)."""
    c = np.cos(theta)
    return np.where(np.abs(c) >= _MIN_COS_PITCH, c, np.copysign(_MIN_COS_PITCH, c))


def _rotation_jacobian(xb: np.ndarray) -> np.ndarray:
    """A = df/dx (n, 6, 6) of the rotation drift [W(e) w, 0] at halves xb (n, 6)."""
    A = np.zeros((xb.shape[0], 6, 6))
    A[:, 0:3, 3:6] = _euler_w(xb[:, 0:3])
    sphi, cphi = np.sin(xb[:, 0]), np.cos(xb[:, 0])
    cth = _safe_cos(xb[:, 1])
    tth = np.sin(xb[:, 1]) / cth
    q, r = xb[:, 4], xb[:, 5]
    qs_rc = q * sphi + r * cphi
    qc_rs = q * cphi - r * sphi
    A[:, 0, 0] = qc_rs * tth  # roll' = p + (q s + r c) tan(pitch)
    A[:, 0, 1] = qs_rc / (cth * cth)
    A[:, 1, 0] = -qs_rc  # pitch' = q c - r s
    A[:, 2, 0] = qc_rs / cth  # yaw' = (q s + r c) / cos(pitch)
    A[:, 2, 1] = qs_rc * tth / cth
    return A


def _rotation_noise(xb: np.ndarray, h: np.ndarray, psd: np.ndarray) -> np.ndarray:
    """Q (n, 6, 6) over h (n,) s of white angular acceleration of density psd (3,), the angle
    rows mapped through W(e) at halves xb (n, 6)."""
    W = _euler_w(xb[:, 0:3])
    psd = np.broadcast_to(psd, (xb.shape[0], 3))
    WQc = W * psd[:, None, :]  # W diag(psd)
    Q = np.zeros((xb.shape[0], 6, 6))
    Q[:, 0:3, 0:3] = WQc @ W.transpose(0, 2, 1) * (h**3 / 3.0)[:, None, None]
    Q[:, 0:3, 3:6] = WQc * (h**2 / 2.0)[:, None, None]
    Q[:, 3:6, 0:3] = Q[:, 0:3, 3:6].transpose(0, 2, 1)
    Q[:, 3:6, 3:6] = np.eye(3) * psd[:, None, :] * h[:, None, None]
    return Q


def _rotation_step(xb: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Rotation halves (n, 6) after h (n,) s at constant rates: midpoint rule in the angles,
    yaw not wrapped."""
    e, w = xb[:, 0:3], xb[:, 3:6]
    mid = e + 0.5 * h[:, None] * np.einsum("nij,nj->ni", _euler_w(e), w)
    out = xb.copy()
    out[:, 0:3] = e + h[:, None] * np.einsum("nij,nj->ni", _euler_w(mid), w)
    return out


__all__ = [
    "ROTATION_WEIGHT",
    "TRANSLATION_WEIGHT",
    "SmootherModel",
    "rts_smooth",
    "segment_cuts",
    "unwrap_yaw",
]
