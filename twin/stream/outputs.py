"""The records the streaming twin emits: ``Estimate``, ``Forecast``, ``ForecastError``.

Times are integer ns on the autopilot boot clock; arrays use our state order
(``twin.state.STATE_NAMES``) in the vehicle's local NED frame. These are plain values: the
estimator, forecaster and error tracker make them, sinks write them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.frames import Setpoint
from twin.messages import pickled_by_fields
from twin.state import GROUPS

#: Horizons (s) at which a forecast's realised error is measured (docs/architecture.md §7).
ERROR_HORIZONS_S: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5)
#: Component groups of an error row, in column order.
ERROR_GROUPS: tuple[str, ...] = tuple(GROUPS)


@pickled_by_fields
@dataclass(frozen=True, eq=False, slots=True)
class Estimate:
    """The filter's state after one step.

    ``x`` (12,) with yaw wrapped to (-pi, pi]; ``P`` (12, 12) covariance; ``sigma`` (12,) its
    1-sigma diagonal; ``nis`` the normalised innovation squared of this step's update (NaN when
    the step was a prediction only or the measurement was rejected) and ``nis_dim`` its degrees
    of freedom; ``measurement`` the record type that drove the step (e.g. ``"Attitude"``);
    ``accepted`` False when the chi-square gate rejected it; ``reinitialised`` True when this
    step restarted components from the measurement after repeated rejections (a jump of the
    autopilot's local frame, say): the estimates before and after do not join up.
    """

    t_ns: int
    x: np.ndarray
    P: np.ndarray
    nis: float = float("nan")
    nis_dim: int = 0
    measurement: str = ""
    accepted: bool = True
    reinitialised: bool = False

    @property
    def sigma(self) -> np.ndarray:
        """1-sigma per component (12,)."""
        return np.sqrt(np.clip(np.diag(self.P), 0.0, None))


@pickled_by_fields
@dataclass(frozen=True, eq=False, slots=True)
class Forecast:
    """A forecast issued at ``t0_ns``: a cubic clamped B-spline per state component.

    ``knots`` (l + degree + 1,) in s relative to t0 over [0, horizon_s]; ``control_points``
    (l, 12) in the local NED frame, mapped back from setpoint-relative coordinates (yaw is
    continuous, not wrapped, so the curve has no jumps); ``x0`` (12,) the estimate it started
    from; ``setpoint`` the one it was made relative to; ``model_id`` the operator's name;
    ``method``: ``"operator"``, or ``"constant-velocity"`` where the initial state lay outside
    the operator's domain (``ForecasterConfig.domain_margin``).
    """

    t0_ns: int
    horizon_s: float
    degree: int
    knots: np.ndarray
    control_points: np.ndarray
    x0: np.ndarray
    setpoint: Setpoint
    model_id: str
    method: str = "operator"

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-component (lower, upper) (12,) each: the control points' bounding box, which
        contains the whole curve (convex-hull property)."""
        return self.control_points.min(axis=0), self.control_points.max(axis=0)


@pickled_by_fields
@dataclass(frozen=True, eq=False, slots=True)
class ForecastError:
    """A forecast's realised error, emitted once its whole horizon has passed.

    Each array is (len(horizons_s), len(ERROR_GROUPS)): the Euclidean norm of the error of each
    component group (position m, velocity m/s, attitude rad with yaw wrapped, rates rad/s) at
    each horizon. ``vs_estimate``: forecast minus the estimates at t0 + tau; ``vs_truth``: minus
    the true state (None when the input has no truth); ``cv_vs_estimate`` / ``cv_vs_truth``: the
    same for a constant-velocity extrapolation of the forecast's initial estimate (position
    p0 + v0 tau, everything else held), the baseline. ``setpoint_changed``: the active setpoint
    changed within (t0, t0 + horizon], which the operator cannot know. ``setpoint_stale``: the
    forecast was made relative to another setpoint than the one in effect at t0 as later known
    (a target that arrived after the estimate, or none known yet), so it also aimed wrong.
    """

    t0_ns: int
    horizons_s: tuple[float, ...]
    vs_estimate: np.ndarray
    cv_vs_estimate: np.ndarray
    vs_truth: np.ndarray | None
    cv_vs_truth: np.ndarray | None
    setpoint_changed: bool
    setpoint_stale: bool = False
