"""The simulated vehicle's true trajectory: the closed loop flown through a mission.

The truth is sampled on a uniform grid of ``rate_hz`` on the autopilot's boot clock and
integrated piecewise between events by scipy's DOP853 (``twin.vehicle.integrate.solve_reference``,
rtol = atol = ``TRUTH_TOL``): a setpoint change switches the controller's target, a disturbance
adds its jump to the state. Event times are rounded to the nearest truth sample. Between events
the vehicle flies ``closed_loop.rhs_cf(s, setpoint)`` toward the active setpoint, whose yaw is
taken within pi of the vehicle's heading when it becomes active (the short way round). For a single
trajectory an adaptive solver takes far fewer right-hand-side calls than fixed-step RK4, and
each call costs the same numpy overhead, so this is both the faster and the more accurate path.

Foreign vehicles (``twin.vehicle.fleet``), whose controllers carry state (integrators, filters,
trajectory generators), fly by ``simulate_truth_ticks`` instead: the controller runs at a fixed
rate (400 Hz, rounded up to a multiple of the truth rate) with its input held between ticks, and
the rigid body is integrated across each tick by classical RK4 (error against 8x finer steps
< 1e-7 m on the missions, tested).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from twin.errors import ConfigError
from twin.frames import Setpoint, nearest_heading
from twin.simulator.mission import Mission
from twin.state import STATE_DIM, wrap_angle
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import solve_reference

if TYPE_CHECKING:
    from twin.vehicle.fleet import ForeignVehicle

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

    From the fixed-rate path (``simulate_truth_ticks``) also: ``targets`` (K, 11) the trajectory
    setpoint at each sample (``twin.vehicle.cascade.REF_FIELDS``, NaN where absent), None for
    held setpoints; ``controls`` (K, 4) the input held from each sample on (thrust N, torques
    N m). ``integrator`` says how the truth was integrated.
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
    targets: np.ndarray | None = None
    controls: np.ndarray | None = None
    integrator: str = f"DOP853 rtol=atol={TRUTH_TOL:g}"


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


def _event_samples(mission: Mission, rate_hz: int) -> tuple[int, list[int], list[int]]:
    """The index of the last truth sample at ``rate_hz`` and the samples the setpoints and the
    disturbances of ``mission`` fall on; one ConfigError for a bad rate or crowded events."""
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
    return last, sp_k, dist_k


def simulate_truth(
    mission: Mission, closed_loop: ClosedLoop, rate_hz: int, boot_offset_ns: int = 0
) -> Truth:
    """Integrate ``mission`` with ``closed_loop``, sampled at ``rate_hz`` from boot time
    ``boot_offset_ns`` (the boot-clock time of mission t = 0)."""
    last, sp_k, dist_k = _event_samples(mission, rate_hz)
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


#: RK4 steps per controller tick in ``simulate_truth_ticks``.
TICK_SUBSTEPS = 1


def ticks_per_sample(controller_rate_hz: int, rate_hz: int) -> int:
    """Controller ticks per truth sample: the controller's nominal rate rounded up to a multiple
    of the truth rate (so every truth sample falls on a tick)."""
    return max(1, -(-int(controller_rate_hz) // int(rate_hz)))


def simulate_truth_ticks(
    mission: Mission,
    vehicle: ForeignVehicle,
    rate_hz: int,
    boot_offset_ns: int = 0,
    substeps: int = TICK_SUBSTEPS,
) -> Truth:
    """Fly ``mission`` with a discrete-time controller: the controller runs every tick
    (``ticks_per_sample`` per truth sample, at least its nominal rate), its input is held
    between ticks (zero-order hold), and the rigid body is integrated across each tick by
    ``substeps`` classical RK4 steps. The controller's state (integrators, filters, shaped
    target) lives in the controller's ``ControllerState``; a disturbance jumps the vehicle's
    state at its sample (a tick), the controller keeps its own.

    The reference comes from ``twin.simulator.reference.mission_reference`` with the vehicle's
    onboard trajectory limits.
    """
    from twin.simulator.reference import mission_reference
    from twin.vehicle.cascade import rk4_step_py

    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ConfigError(f"substeps must be a positive integer, got {substeps!r}")
    last, sp_k, dist_k = _event_samples(mission, rate_hz)
    kicks: dict[int, list[float]] = {}
    for k, (_, dx) in zip(dist_k, mission.disturbances, strict=True):
        kicks[k] = (np.asarray(kicks.get(k, np.zeros(STATE_DIM))) + dx).tolist()

    n_tick = ticks_per_sample(vehicle.controller_rate_hz, rate_hz)
    tick_hz = n_tick * rate_hz
    dt = 1.0 / tick_hz
    h = dt / substeps
    ref = mission_reference(mission, vehicle.trajectory, tick_hz, last * n_tick)
    ref_rows = ref.tolist()
    controller = vehicle.controller
    params = vehicle.vehicle
    g = params.gravity_mps2

    x = np.empty((last + 1, STATE_DIM))
    accel = np.empty((last + 1, 3))
    controls = np.empty((last + 1, 4))
    state = mission.initial_state.tolist()
    cstate = controller.init(state, ref_rows[0])
    m = params.mass_kg
    for k in range(last + 1):
        if k in kicks:
            state = [a + b for a, b in zip(state, kicks[k], strict=True)]
        x[k] = state
        for j in range(n_tick if k < last else 1):
            u = controller.step(cstate, state, ref_rows[k * n_tick + j], dt)
            if j == 0:
                controls[k] = u
                # NED acceleration under the input held from this sample on
                cphi, sphi = math.cos(state[6]), math.sin(state[6])
                cth, sth = math.cos(state[7]), math.sin(state[7])
                cpsi, spsi = math.cos(state[8]), math.sin(state[8])
                t_m = u[0] / m
                accel[k] = (
                    -t_m * (cpsi * sth * cphi + spsi * sphi),
                    -t_m * (spsi * sth * cphi - cpsi * sphi),
                    g - t_m * (cth * cphi),
                )
            if k == last:
                break
            for _ in range(substeps):
                state = rk4_step_py(state, u, h, params)
        if not math.isfinite(state[0] + state[1] + state[2]):
            raise ConfigError("the simulated flight diverged; use smaller steps or disturbances")
    if not np.all(np.isfinite(x)):
        raise ConfigError("the simulated flight diverged; use smaller steps or disturbances")
    x[:, 8] = wrap_angle(x[:, 8])
    sp_index = np.searchsorted(np.array(sp_k), np.arange(last + 1), side="right") - 1
    t_ns = boot_offset_ns + (np.arange(last + 1, dtype=np.int64) * 1_000_000_000) // rate_hz
    targets = None
    if mission.reference != "held":
        targets = ref[::n_tick][: last + 1].copy()
    return Truth(
        t_ns=t_ns,
        x=x,
        accel_ned_mps2=accel,
        setpoint_index=sp_index.astype(np.int64),
        setpoints=tuple(sp for _, sp in mission.setpoints),
        setpoint_t_ns=tuple(int(t_ns[k]) for k in sp_k),
        disturbances=tuple(dx for _, dx in mission.disturbances),
        disturbance_t_ns=tuple(int(t_ns[k]) for k in dist_k),
        rate_hz=rate_hz,
        gravity_mps2=g,
        targets=targets,
        controls=controls,
        integrator=f"controller {tick_hz} Hz (zero-order hold), RK4 x{substeps} per tick",
    )
