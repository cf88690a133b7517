"""Training windows from logged flights: what the operator saw, and what the vehicle then did.

For fine-tuning on a vehicle's own logs (``twin finetune``). The twin runs over a log
(``twin.evaluation.log_evaluation.record_run``); at every forecast the operator made whose
setpoint stayed in effect over the horizon, the window's input is the operator's own input (the
estimate relative to the setpoint: ``twin.frames.to_setpoint_frame``; for a moving reference,
or a far waypoint flown as one, in the frame moving with it, as the forecaster works) and its
label is the estimates that followed over the horizon, in the same frame (the reference's
motion taken out: ``reference_motion``), sampled on the model's grid and fitted to its
B-spline's control points (least squares, the first pinned to the input). Moving references
only when asked for (``moving``). The inputs are causal (what the forecaster had); the labels
are, by ``labels``, the filter's later estimates (``"filtered"``) or those estimates smoothed
(``"smoothed"``: a Rauch-Tung-Striebel backward pass over them, ``twin.datasets.smoothing``,
never across an epoch, a reinitialisation or a gap of more than ``max_gap_s``), which also use
the measurements after each one. ``DEFAULT_LABELS`` was chosen with ``bench/check_labels.py``
(label error against the simulator's truth, x500 preset).

Forecasts across a setpoint change or a gap in the estimates (more than ``max_gap_s``; 0.2 s by
default, 1.1 s lets through ground-station logs whose telemetry comes at 1 Hz, whose labels
are then coarse: measured on the x500 preset, such windows cost the moving scenarios),
constant-velocity fallbacks and disarmed holds give no window; the counts say why. Windows
keep their flight (``flight``) so that training and validation split by flight.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from twin.datasets.smoothing import SmootherModel, rts_smooth, segment_cuts
from twin.evaluation.log_evaluation import Recording, setpoint_split
from twin.frames import to_setpoint_frame, to_setpoint_frame_cf
from twin.operator.bspline import BSplineBasis, SplineFitter
from twin.state import STATE_DIM
from twin.stream.forecaster import reference_motion

#: The forecast method whose forecasts give windows.
OPERATOR_METHOD = "operator"
#: What a window's label is made of: the filter's estimates, or the same smoothed.
LABELS: tuple[str, ...] = ("filtered", "smoothed")
DEFAULT_LABELS = "smoothed"


@dataclass
class LogWindows:
    """Windows of one or more flights: ``x0`` (N, 12) setpoint-relative inputs, ``ctrl``
    (N, l, 12) label control points in the same frame, ``flight`` (N,) the index of the flight
    each came from; ``counts``: windows made and forecasts skipped, by reason; ``t0_ns`` (N,)
    each window's forecast time (boot clock ns, in its flight's clock epoch), None where not
    kept."""

    x0: np.ndarray
    ctrl: np.ndarray
    flight: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    t0_ns: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    @classmethod
    def concat(cls, parts: list[LogWindows]) -> LogWindows:
        """One set of every part's windows (flight indices as they are)."""
        counts: dict[str, int] = {}
        for p in parts:
            for k, v in p.counts.items():
                counts[k] = counts.get(k, 0) + v
        if not parts:
            raise ValueError("no windows to join")
        times = [p.t0_ns for p in parts if p.t0_ns is not None]
        return cls(
            np.concatenate([p.x0 for p in parts]),
            np.concatenate([p.ctrl for p in parts]),
            np.concatenate([p.flight for p in parts]),
            counts,
            np.concatenate(times) if len(times) == len(parts) else None,
        )

    def subset(self, rows: np.ndarray) -> LogWindows:
        """The windows at ``rows``."""
        t0 = None if self.t0_ns is None else self.t0_ns[rows]
        return LogWindows(self.x0[rows], self.ctrl[rows], self.flight[rows], dict(self.counts), t0)


def windows_from_recording(
    recording: Recording,
    basis: BSplineBasis,
    n_samples: int,
    flight: int = 0,
    *,
    setpoint_tol_m: float = 0.1,
    max_gap_s: float = 0.2,
    moving: bool = False,
    labels: str = DEFAULT_LABELS,
    smoother: SmootherModel | None = None,
) -> LogWindows:
    """The windows of one recorded run (see the module doc), on ``basis`` sampled at
    ``n_samples`` points over its domain; every window tagged with ``flight``. ``moving``: also
    from forecasts toward a moving reference (or a far waypoint flown as one); without it they
    are counted as ``moving_skipped``. ``labels``: one of ``LABELS``; ``smoother``: the
    smoothed labels' process noise (default ``SmootherModel.from_estimator()``)."""
    if labels not in LABELS:
        raise ValueError(f"labels must be one of {', '.join(LABELS)}, got {labels!r}")
    lo, hi = basis.domain
    times_s = np.linspace(lo, hi, n_samples)
    fitter = SplineFitter(basis, times_s)
    by_epoch = label_series(recording, labels, max_gap_s, smoother)
    # "moving": of the windows, those toward a moving reference (or a far waypoint)
    counts = {"windows": 0, "not_operator": 0, "changed": 0, "gap": 0, "moving": 0}
    counts["moving_skipped"] = 0
    inputs: list[np.ndarray] = []
    rows: list[np.ndarray] = []
    starts: list[int] = []
    for epoch, fc in recording.forecasts:
        if fc.method != OPERATOR_METHOD:
            counts["not_operator"] += 1
            continue
        sp = fc.setpoint
        if sp.moving and not moving:
            counts["moving_skipped"] += 1
            continue
        t0 = int(fc.t0_ns)
        t_end = t0 + round(hi * 1e9)
        targets = recording.targets[epoch] if epoch < len(recording.targets) else []
        if setpoint_split(targets, t0, t_end, setpoint_tol_m) == "changed":
            counts["changed"] += 1
            continue
        t, x = by_epoch.get(epoch, (np.zeros(0, dtype=np.int64), np.zeros((0, STATE_DIM))))
        states = _interpolate(t, x, t0 + np.round(times_s * 1e9).astype(np.int64), max_gap_s)
        if states is None:
            counts["gap"] += 1
            continue
        x0 = np.asarray(fc.x0, dtype=float)
        if sp.moving:  # in the frame moving with the reference, as the forecaster works
            x0, states = x0.copy(), states - reference_motion(sp, times_s)
            x0 -= reference_motion(sp, np.zeros(1))[0]
            counts["moving"] += 1
        e0 = to_setpoint_frame(x0, sp)
        rel = to_setpoint_frame_cf(states.T, sp, wrap_yaw=False).T  # (M, 12)
        shift = e0[8] - rel[0, 8]  # the label's yaw continues the input's
        if labels == "smoothed":  # by whole turns: the smoothed yaw at t0 is not the input's
            shift = 2.0 * np.pi * np.round(shift / (2.0 * np.pi))
        rel[:, 8] += shift
        inputs.append(e0)
        rows.append(rel)
        starts.append(t0)
        counts["windows"] += 1
    if not inputs:
        n_ctrl = basis.n_ctrl
        empty = np.zeros((0, STATE_DIM))
        no = np.zeros(0, int)
        return LogWindows(empty, np.zeros((0, n_ctrl, STATE_DIM)), no, counts, no.astype(np.int64))
    x0 = np.array(inputs)
    ctrl = fitter.fit(np.array(rows), initial=x0)
    t0s = np.array(starts, dtype=np.int64)
    return LogWindows(x0, ctrl, np.full(len(x0), flight, dtype=int), counts, t0s)


def label_series(
    recording: Recording,
    labels: str = DEFAULT_LABELS,
    max_gap_s: float = 0.2,
    smoother: SmootherModel | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per clock epoch, the states labels are cut from: times (N,) int64 ns sorted and states
    (N, 12) local NED, yaw continuous; the estimates as they are (``"filtered"``) or smoothed
    (``"smoothed"``, ``twin.datasets.smoothing.rts_smooth``)."""
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for epoch in {e for e, _ in recording.estimates}:
        ests = [est for e, est in recording.estimates if e == epoch]
        t = np.array([est.t_ns for est in ests], dtype=np.int64)
        order = np.argsort(t, kind="stable")
        t = t[order]
        x = np.array([ests[i].x for i in order], dtype=float)
        if labels == "smoothed":
            P = np.array([ests[i].P for i in order], dtype=float)
            reinit = np.array([ests[i].reinitialised for i in order], dtype=bool)
            x = rts_smooth(t, x, P, segment_cuts(t, reinit, max_gap_s), smoother)
        else:
            x[:, 8] = np.unwrap(x[:, 8])  # continuous yaw to interpolate
        out[epoch] = (t, x)
    return out


def _interpolate(
    t: np.ndarray, x: np.ndarray, at: np.ndarray, max_gap_s: float
) -> np.ndarray | None:
    """States (len(at), 12) linearly interpolated at times ``at`` (ns) from samples (t, x);
    None where ``at`` is not covered or a gap between samples exceeds ``max_gap_s``."""
    if len(t) < 2 or at[0] < t[0] or at[-1] > t[-1]:
        return None
    i0 = int(np.searchsorted(t, at[0], side="right")) - 1
    i1 = int(np.searchsorted(t, at[-1], side="left"))
    if np.any(np.diff(t[i0 : i1 + 1]) > max_gap_s * 1e9):
        return None
    tt = (t[i0 : i1 + 1] - at[0]).astype(float)
    q = (at - at[0]).astype(float)
    return np.stack([np.interp(q, tt, x[i0 : i1 + 1, k]) for k in range(STATE_DIM)], axis=1)


def window_counts(windows: LogWindows) -> dict[str, Any]:
    """The counts of a set of windows, with how many flights they come from."""
    return {**windows.counts, "flights": len(np.unique(windows.flight))}


__all__ = [
    "DEFAULT_LABELS",
    "LABELS",
    "LogWindows",
    "label_series",
    "window_counts",
    "windows_from_recording",
]
