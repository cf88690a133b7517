"""The simulated vehicle's true trajectory: the closed loop flown through a mission.

The truth is sampled on a uniform grid of ``rate_hz`` on the autopilot's boot clock and
integrated piecewise between events by scipy's DOP853 (``twin.vehicle.integrate.solve_reference``,
rtol = atol = ``TRUTH_TOL``): a setpoint change switches the controller's target, a disturbance
adds its jump to the state. Event times are rounded to the nearest truth sample. Between events
the vehicle flies ``closed_loop.rhs_cf(s, setpoint)`` toward the active setpoint, whose yaw is
taken within pi of the vehicle's heading when it becomes active (the short way round). For a single
trajectory an adaptive solver takes far fewer right-hand-side calls than fixed-step RK4, and
each call costs the same numpy overhead, so this is both the faster and the more accurate path.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from twin.errors import ConfigError
from twin.frames import Setpoint, nearest_heading
from twin.simulator.mission import Mission
from twin.state import STATE_DIM, wrap_angle
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import solve_reference

#: Relative and absolute tolerance of the truth integration.
TRUTH_TOL = 1e-10


@dataclass(frozen=True, eq=False)
class Truth:
    """Sampled true trajectory.

    ``t_ns`` (K,) int64 on the boot clock; ``x`` (K, 12) our state order with yaw wrapped to
    (-pi, pi]; ``accel_ned_mps2`` (K, 3) the NED acceleration (m/s^2) from the dynamics at each
    sample; ``setpoint_index`` (K,) index into ``setpoints`` of the setpoint active there;
    ``setpoint_t_ns`` / ``disturbance_t_ns`` when each event took effect. At a disturbance's
    sample the state is the one right after the jump.
    """

    t_ns: np.ndarray
    x: np.ndarray
    accel_ned_mps2: np.ndarray
    setpoint_index: np.ndarray
    setpoints: tuple[Setpoint, ...]
    setpoint_t_ns: tuple[int, ...]
    disturbances: tuple[np.ndarray, ...]
    disturbance_t_ns: tuple[int, ...]
    rate_hz: int
    gravity_mps2: float


def integrate_segment(
    closed_loop: ClosedLoop,
    setpoint: Setpoint,
    x0: np.ndarray,
    n: int,
    rate_hz: int,
) -> np.ndarray:
    """Fly ``n`` sample intervals (1 / rate_hz s each) toward ``setpoint`` from x0 (12,).

    Returns (n + 1, 12), the first row x0; yaw is continuous (not wrapped).
    """
    t_eval = np.arange(n + 1) / rate_hz
    return solve_reference(
        lambda s: closed_loop.rhs_cf(s, setpoint), x0, t_eval, "DOP853", TRUTH_TOL, TRUTH_TOL
    )


def _event_index(t_s: float, rate_hz: int, last: int, what: str) -> int:
    k = round(t_s * rate_hz)
    if not 0 <= k <= last:
        raise ConfigError(f"{what} at {t_s} s falls outside the flight's {last + 1} samples")
    return k


def simulate_truth(
    mission: Mission, closed_loop: ClosedLoop, rate_hz: int, boot_offset_ns: int = 0
) -> Truth:
    """Integrate ``mission`` with ``closed_loop``, sampled at ``rate_hz`` from boot time
    ``boot_offset_ns`` (the boot-clock time of mission t = 0)."""
    if not (isinstance(rate_hz, int) and rate_hz > 0):
        raise ConfigError(f"the truth rate must be a positive integer (Hz), got {rate_hz!r}")
    last = round(mission.duration_s * rate_hz)
    if last < 1:
        raise ConfigError(
            f"a {mission.duration_s} s mission is shorter than one truth sample at {rate_hz} Hz"
        )
    sp_k = [_event_index(t, rate_hz, last, "a setpoint") for t, _ in mission.setpoints]
    if any(b <= a for a, b in itertools.pairwise(sp_k)):
        raise ConfigError(
            f"two setpoints fall on the same {rate_hz} Hz truth sample; space them further apart"
        )
    dist_k = [_event_index(t, rate_hz, last, "a disturbance") for t, _ in mission.disturbances]
    kicks: dict[int, np.ndarray] = {}
    for k, (_, dx) in zip(dist_k, mission.disturbances, strict=True):
        kicks[k] = kicks.get(k, np.zeros(STATE_DIM)) + dx

    bounds = sorted({0, last, *sp_k, *dist_k})
    x = np.empty((last + 1, STATE_DIM))
    accel = np.empty((last + 1, 3))
    sp_index = np.empty(last + 1, dtype=np.int64)
    state = mission.initial_state.copy()
    active = 0
    for a, b in itertools.pairwise(bounds):
        while active + 1 < len(sp_k) and sp_k[active + 1] <= a:
            active += 1
        if a in kicks:
            state = state + kicks[a]
        sp = nearest_heading(mission.setpoints[active][1], state[8])
        seg = integrate_segment(closed_loop, sp, state, b - a, rate_hz)
        x[a:b] = seg[:-1]
        sp_index[a:b] = active
        accel[a:b] = closed_loop.rhs_cf(seg[:-1].T, sp)[3:6].T
        state = seg[-1]
    # the final sample: the last segment's end (a disturbance there still applies)
    while active + 1 < len(sp_k) and sp_k[active + 1] <= last:
        active += 1
    if last in kicks:
        state = state + kicks[last]
    sp = nearest_heading(mission.setpoints[active][1], state[8])
    x[last] = state
    sp_index[last] = active
    accel[last] = closed_loop.rhs_cf(state[:, None], sp)[3:6, 0]

    if not np.all(np.isfinite(x)):
        raise ConfigError("the simulated flight diverged; use smaller steps or disturbances")
    x[:, 8] = wrap_angle(x[:, 8])
    t_ns = boot_offset_ns + (np.arange(last + 1, dtype=np.int64) * 1_000_000_000) // rate_hz
    return Truth(
        t_ns=t_ns,
        x=x,
        accel_ned_mps2=accel,
        setpoint_index=sp_index,
        setpoints=tuple(sp for _, sp in mission.setpoints),
        setpoint_t_ns=tuple(int(t_ns[k]) for k in sp_k),
        disturbances=tuple(dx for _, dx in mission.disturbances),
        disturbance_t_ns=tuple(int(t_ns[k]) for k in dist_k),
        rate_hz=rate_hz,
        gravity_mps2=closed_loop.vehicle.gravity_mps2,
    )
