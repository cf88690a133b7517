"""Missions for the simulator: an initial state, a setpoint schedule and impulsive disturbances.

Times are seconds from the start of the flight (mission time ``t = 0``); the simulator maps them
onto the autopilot's boot clock. A disturbance is an instantaneous jump of velocity (m/s, NED)
and body rates (rad/s, FRD), e.g. a gust or a bump; position and attitude do not jump.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from twin.errors import ConfigError
from twin.frames import Setpoint, from_setpoint_frame
from twin.state import PAPER_BOX, STATE_DIM, wrap_angle

#: Grid (Hz) the default mission's event times are snapped to; any truth rate that is a
#: multiple of it (100, 200, 1000 Hz, ...) holds them exactly.
MISSION_GRID_HZ = 100

#: State components a disturbance may change: velocity (3:6) and body rates (9:12).
_KICKABLE = np.zeros(STATE_DIM, dtype=bool)
_KICKABLE[3:6] = True
_KICKABLE[9:12] = True


#: What a mission's setpoints are (``Mission.reference``).
HELD, WAYPOINTS, CIRCLE = "held", "waypoints", "circle"
REFERENCES = (HELD, WAYPOINTS, CIRCLE)


@dataclass(frozen=True)
class Circle:
    """A circular reference: centre (m, NED), radius (m), cruise speed (m/s, > 0 clockwise seen
    from above, < 0 the other way), start time (s) and start angle (rad from north, toward
    east); the heading stays ``yaw_rad``."""

    center_ned_m: tuple[float, float, float]
    radius_m: float
    speed_mps: float
    start_s: float = 0.0
    start_angle_rad: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        vals = (*self.center_ned_m, self.radius_m, self.speed_mps, self.start_s,
                self.start_angle_rad, self.yaw_rad)  # fmt: skip
        if len(self.center_ned_m) != 3 or not all(math.isfinite(v) for v in vals):
            raise ConfigError("a circle needs a 3-D centre and finite numbers")
        if not self.radius_m > 0 or self.speed_mps == 0 or self.start_s < 0:
            raise ConfigError("a circle needs radius > 0, speed != 0 and start_s >= 0")

    def start_point(self) -> tuple[float, float, float]:
        """Where the circle begins (m, NED)."""
        c, r, a = self.center_ned_m, self.radius_m, self.start_angle_rad
        return (c[0] + r * math.cos(a), c[1] + r * math.sin(a), c[2])

    def to_dict(self) -> dict:
        return {
            "center_ned_m": [float(v) for v in self.center_ned_m],
            "radius_m": self.radius_m,
            "speed_mps": self.speed_mps,
            "start_s": self.start_s,
            "start_angle_rad": self.start_angle_rad,
            "yaw_rad": self.yaw_rad,
        }


def _as_state(x: object, what: str) -> np.ndarray:
    arr = np.array(x, dtype=float)
    if arr.shape != (STATE_DIM,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what} must be {STATE_DIM} finite numbers, got shape {arr.shape}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Mission:
    """What the simulated vehicle does.

    ``reference`` says what the setpoints are:

    - ``"held"`` (default): each setpoint is a target that jumps and is held (GUIDED go-to); the
      autopilot reports it as a position and yaw, without feed-forward.
    - ``"waypoints"``: each setpoint is a waypoint that the vehicle's onboard jerk-limited
      trajectory generator flies to, from where its reference is when the waypoint becomes
      active; the reported setpoint moves (position, velocity, acceleration feed-forward).
    - ``"circle"``: the first setpoint is held until ``circle.start_s``, then the reference runs
      round ``circle`` (speed ramped up with the generator's acceleration and jerk limits).

    - ``duration_s``: flight length (s), > 0.
    - ``initial_state``: (12,) state at t = 0, our state order, local NED.
    - ``setpoints``: ``((t_s, Setpoint), ...)``; the first at t = 0, times strictly increasing
      and < duration; each is active until the next.
    - ``disturbances``: ``((t_s, delta_state (12,)), ...)``, times non-decreasing in
      [0, duration); ``delta_state`` is added to the state at that instant and may only be
      non-zero in velocity and body rates.
    """

    duration_s: float
    initial_state: np.ndarray
    setpoints: tuple[tuple[float, Setpoint], ...]
    disturbances: tuple[tuple[float, np.ndarray], ...] = ()
    name: str = "custom"
    reference: str = HELD
    circle: Circle | None = None

    def __post_init__(self) -> None:
        d = float(self.duration_s)
        if not (math.isfinite(d) and d > 0):
            raise ConfigError(f"mission duration must be a positive number of seconds, got {d}")
        if self.reference not in REFERENCES:
            raise ConfigError(
                f"unknown mission reference {self.reference!r}; choose one of: "
                + ", ".join(REFERENCES)
            )
        if (self.reference == CIRCLE) != (self.circle is not None):
            raise ConfigError("a circle mission needs a Circle, and only a circle mission has one")
        object.__setattr__(self, "duration_s", d)
        object.__setattr__(self, "initial_state", _as_state(self.initial_state, "initial_state"))
        object.__setattr__(self, "setpoints", self._check_setpoints(self.setpoints, d))
        object.__setattr__(self, "disturbances", self._check_disturbances(self.disturbances, d))

    @staticmethod
    def _check_setpoints(items: object, duration: float) -> tuple[tuple[float, Setpoint], ...]:
        out = tuple((float(t), sp) for t, sp in items)  # type: ignore[union-attr]
        if not out:
            raise ConfigError("a mission needs at least one setpoint, active from t = 0")
        if out[0][0] != 0.0:
            raise ConfigError(f"the first setpoint must start at t = 0 s, got {out[0][0]} s")
        for t, sp in out:
            if not isinstance(sp, Setpoint):
                raise ConfigError(
                    f"setpoints must be twin.frames.Setpoint, got {type(sp).__name__}"
                )
            if not (math.isfinite(t) and 0.0 <= t < duration):
                raise ConfigError(f"setpoint time {t} s must lie in [0, {duration}) s")
        times = [t for t, _ in out]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ConfigError("setpoint times must be strictly increasing")
        return out

    @staticmethod
    def _check_disturbances(items: object, duration: float) -> tuple[tuple[float, np.ndarray], ...]:
        out = tuple((float(t), _as_state(dx, "a disturbance")) for t, dx in items)  # type: ignore[union-attr]
        for t, dx in out:
            if not (math.isfinite(t) and 0.0 <= t < duration):
                raise ConfigError(f"disturbance time {t} s must lie in [0, {duration}) s")
            if np.any(dx[~_KICKABLE] != 0.0):
                raise ConfigError(
                    "a disturbance may only change velocity (indices 3-5) and body rates "
                    "(9-11); set the position and attitude entries of delta_state to 0"
                )
        times = [t for t, _ in out]
        if any(b < a for a, b in itertools.pairwise(times)):
            raise ConfigError("disturbance times must be non-decreasing")
        return out

    def setpoint_at(self, t_s: float) -> Setpoint:
        """The setpoint active at mission time ``t_s`` (s)."""
        active = self.setpoints[0][1]
        for t, sp in self.setpoints:
            if t > t_s:
                break
            active = sp
        return active

    def summary(self) -> dict:
        """A JSON-serialisable description (times s, positions m, angles rad)."""
        return {
            "name": self.name,
            "duration_s": self.duration_s,
            "initial_state": self.initial_state.tolist(),
            "setpoints": [
                {"t_s": t, "pos_ned_m": [float(v) for v in sp.pos_ned_m], "yaw_rad": sp.yaw_rad}
                for t, sp in self.setpoints
            ],
            "disturbances": [{"t_s": t, "delta_state": dx.tolist()} for t, dx in self.disturbances],
            **self.describe_reference(),
        }

    def describe_reference(self) -> dict:
        """The reference kind (and circle) for summaries; empty for held setpoints."""
        if self.reference == HELD:
            return {}
        out: dict = {"reference": self.reference}
        if self.circle is not None:
            out["circle"] = self.circle.to_dict()
        return out


def _snap(t_s: float) -> float:
    return round(t_s * MISSION_GRID_HZ) / MISSION_GRID_HZ


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


#: Default mission parameters: hover altitude (m up), waypoint hold (s), step sizes.
HOME_ALTITUDE_M = 10.0
HOLD_S = (5.0, 8.0)
SMALL_HORIZONTAL_STEP_M = (0.5, 1.5)
SMALL_VERTICAL_STEP_M = 0.8
SMALL_YAW_STEP_RAD = math.pi / 6
LARGE_HORIZONTAL_STEP_M = 3.0
LARGE_YAW_STEP_RAD = math.pi / 2
KICK_VELOCITY_MPS = 1.5
KICK_RATE_RPS = 3.0
_ALTITUDE_RANGE_M = (5.0, 20.0)
_MAX_RADIUS_M = 25.0


def default_mission(seed: int = 0, duration_s: float = 60.0) -> Mission:
    """Station-keeping from a perturbed start, then waypoints and disturbances, for any duration.

    - t = 0: setpoint 10 m above the origin at a random heading; the initial state is drawn
      uniformly from half the paper's box around it (in the setpoint frame).
    - Every 5-8 s a new setpoint: mostly small steps (horizontal 0.5-1.5 m, vertical up to
      0.8 m, yaw up to pi/6), so the setpoint-relative state stays in the paper's box; in each
      full minute one 3 m horizontal step and one pi/2 heading change leave it for a while.
    - One impulsive disturbance per minute (1.5 m/s velocity plus 3 rad/s body-rate kick),
      1-2 s after a small step.

    Times are snapped to a 100 Hz grid. Altitude stays within 5-20 m, the waypoints within 25 m
    of the origin.
    """
    d = float(duration_s)
    if not (math.isfinite(d) and d > 0):
        raise ConfigError(f"mission duration must be a positive number of seconds, got {d}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"the mission seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), 0x4D15])

    sp0 = Setpoint((0.0, 0.0, -HOME_ALTITUDE_M), float(rng.uniform(-math.pi, math.pi)))
    e0 = rng.uniform(-0.5, 0.5, STATE_DIM) * PAPER_BOX
    x0 = from_setpoint_frame(e0, sp0)
    x0[8] = wrap_angle(x0[8])

    change_times: list[float] = []
    t = _snap(rng.uniform(*HOLD_S))
    while t < d:
        change_times.append(t)
        t = _snap(t + rng.uniform(*HOLD_S))

    n_blocks = math.ceil(d / 60.0)
    large_pos: set[int] = set()
    large_yaw: set[int] = set()
    kick_after: list[int] = []
    for b in range(n_blocks):
        idx = [i for i, tc in enumerate(change_times) if 60.0 * b <= tc < 60.0 * (b + 1)]
        if len(idx) >= 3:
            i_pos, i_yaw = rng.choice(idx, size=2, replace=False)
            large_pos.add(int(i_pos))
            large_yaw.add(int(i_yaw))
        small = [i for i in idx if i not in large_pos and i not in large_yaw]
        if small:
            kick_after.append(int(rng.choice(small)))

    setpoints: list[tuple[float, Setpoint]] = [(0.0, sp0)]
    pos = np.array(sp0.pos_ned_m)
    yaw = sp0.yaw_rad
    for i, tc in enumerate(change_times):
        step = np.zeros(3)
        dyaw = 0.0
        if i in large_pos:
            step[:2] = LARGE_HORIZONTAL_STEP_M * _unit(rng, 2)
        elif i in large_yaw:
            dyaw = LARGE_YAW_STEP_RAD * rng.choice([-1.0, 1.0])
        else:
            step[:2] = rng.uniform(*SMALL_HORIZONTAL_STEP_M) * _unit(rng, 2)
            step[2] = rng.uniform(-SMALL_VERTICAL_STEP_M, SMALL_VERTICAL_STEP_M)
            dyaw = rng.uniform(-SMALL_YAW_STEP_RAD, SMALL_YAW_STEP_RAD)
        if np.hypot(*(pos[:2] + step[:2])) > _MAX_RADIUS_M:
            step[:2] = -step[:2]  # head back towards the origin
        if not (_ALTITUDE_RANGE_M[0] <= -(pos[2] + step[2]) <= _ALTITUDE_RANGE_M[1]):
            step[2] = -step[2]
        pos = pos + step
        yaw = float(wrap_angle(yaw + dyaw))
        setpoints.append((tc, Setpoint(tuple(float(v) for v in pos), yaw)))

    disturbances: list[tuple[float, np.ndarray]] = []
    for i in kick_after:
        td = _snap(change_times[i] + rng.uniform(1.0, 2.0))
        if td >= d:
            continue
        dx = np.zeros(STATE_DIM)
        dx[3:5] = KICK_VELOCITY_MPS * _unit(rng, 2)
        dx[5] = rng.uniform(-0.3, 0.3)
        dx[9:12] = KICK_RATE_RPS * _unit(rng, 3)
        disturbances.append((td, dx))
    if not disturbances and d > 2.0:
        # too short for a waypoint: kick the station-keeping hover half-way through
        dx = np.zeros(STATE_DIM)
        dx[3:5] = KICK_VELOCITY_MPS * _unit(rng, 2)
        dx[9:12] = KICK_RATE_RPS * _unit(rng, 3)
        disturbances.append((_snap(0.5 * d), dx))

    return Mission(d, x0, tuple(setpoints), tuple(disturbances), name=f"default(seed={seed})")


# --- missions for foreign vehicles -----------------------------------------------------------


def _check_args(seed: object, duration_s: object) -> float:
    d = float(duration_s)  # type: ignore[arg-type]
    if not (math.isfinite(d) and d > 0):
        raise ConfigError(f"mission duration must be a positive number of seconds, got {d}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"the mission seed must be a non-negative integer, got {seed!r}")
    return d


def _hover(sp: Setpoint) -> np.ndarray:
    x0 = np.zeros(STATE_DIM)
    x0[0:3] = sp.pos_ned_m
    x0[8] = sp.yaw_rad
    return x0


def _keep_inside(pos: np.ndarray, step: np.ndarray) -> np.ndarray:
    if np.hypot(*(pos[:2] + step[:2])) > _MAX_RADIUS_M:
        step[:2] = -step[:2]
    if not (_ALTITUDE_RANGE_M[0] <= -(pos[2] + step[2]) <= _ALTITUDE_RANGE_M[1]):
        step[2] = -step[2]
    return step


#: Held-setpoint (GUIDED go-to) mission: hold time (s), horizontal and vertical jumps (m).
GOTO_HOLD_S = (9.0, 12.0)
GOTO_HORIZONTAL_M = (2.0, 5.0)
GOTO_VERTICAL_M = 1.0
GOTO_YAW_RAD = math.pi / 4


def held_mission(seed: int = 0, duration_s: float = 60.0) -> Mission:
    """GUIDED go-to: from a hover 10 m up, every 9-12 s the target jumps 2-5 m horizontally
    (and up to 1 m vertically, a heading change of up to pi/4 every other time) and is held."""
    d = _check_args(seed, duration_s)
    rng = np.random.default_rng([int(seed), 0x601D])
    sp0 = Setpoint((0.0, 0.0, -HOME_ALTITUDE_M), float(rng.uniform(-math.pi, math.pi)))
    setpoints: list[tuple[float, Setpoint]] = [(0.0, sp0)]
    pos, yaw = np.array(sp0.pos_ned_m), sp0.yaw_rad
    t = _snap(rng.uniform(2.0, 4.0))
    i = 0
    while t < d:
        step = np.zeros(3)
        step[:2] = rng.uniform(*GOTO_HORIZONTAL_M) * _unit(rng, 2)
        step[2] = rng.uniform(-GOTO_VERTICAL_M, GOTO_VERTICAL_M)
        pos = pos + _keep_inside(pos, step)
        if i % 2:
            yaw = float(wrap_angle(yaw + rng.uniform(-GOTO_YAW_RAD, GOTO_YAW_RAD)))
        setpoints.append((t, Setpoint(tuple(float(v) for v in pos), yaw)))
        t = _snap(t + rng.uniform(*GOTO_HOLD_S))
        i += 1
    return Mission(d, _hover(sp0), tuple(setpoints), (), name=f"held(seed={seed})")


#: Waypoint mission: time between waypoints (s), leg lengths (m).
LEG_S = (11.0, 15.0)
LEG_HORIZONTAL_M = (6.0, 14.0)
LEG_VERTICAL_M = 2.0


def moving_mission(seed: int = 0, duration_s: float = 60.0) -> Mission:
    """Waypoints 6-14 m apart (up to 2 m of climb) every 11-15 s, flown by the vehicle's
    jerk-limited trajectory generator at a fixed heading: the setpoint moves, with velocity and
    acceleration feed-forward."""
    d = _check_args(seed, duration_s)
    rng = np.random.default_rng([int(seed), 0x3A7E])
    sp0 = Setpoint((0.0, 0.0, -HOME_ALTITUDE_M), float(rng.uniform(-math.pi, math.pi)))
    setpoints: list[tuple[float, Setpoint]] = [(0.0, sp0)]
    pos = np.array(sp0.pos_ned_m)
    t = _snap(rng.uniform(1.0, 3.0))
    while t < d:
        step = np.zeros(3)
        step[:2] = rng.uniform(*LEG_HORIZONTAL_M) * _unit(rng, 2)
        step[2] = rng.uniform(-LEG_VERTICAL_M, LEG_VERTICAL_M)
        pos = pos + _keep_inside(pos, step)
        setpoints.append((t, Setpoint(tuple(float(v) for v in pos), sp0.yaw_rad)))
        t = _snap(t + rng.uniform(*LEG_S))
    return Mission(
        d, _hover(sp0), tuple(setpoints), (), name=f"moving(seed={seed})", reference=WAYPOINTS
    )


CIRCLE_RADIUS_M = (5.0, 8.0)
CIRCLE_SPEED_MPS = (2.0, 3.0)


def circle_mission(seed: int = 0, duration_s: float = 60.0) -> Mission:
    """Hover at a point of a circle (radius 5-8 m, 10 m up), then from t = 2 s fly round it at
    2-3 m/s (either way round), the heading fixed."""
    d = _check_args(seed, duration_s)
    rng = np.random.default_rng([int(seed), 0xC12C])
    yaw = float(rng.uniform(-math.pi, math.pi))
    speed = float(rng.uniform(*CIRCLE_SPEED_MPS)) * float(rng.choice([-1.0, 1.0]))
    circle = Circle(
        (0.0, 0.0, -HOME_ALTITUDE_M),
        float(rng.uniform(*CIRCLE_RADIUS_M)),
        speed,
        start_s=min(2.0, _snap(0.5 * d)),
        start_angle_rad=float(rng.uniform(-math.pi, math.pi)),
        yaw_rad=yaw,
    )
    sp0 = Setpoint(circle.start_point(), yaw)
    return Mission(
        d, _hover(sp0), ((0.0, sp0),), (), name=f"circle(seed={seed})", reference=CIRCLE,
        circle=circle,
    )  # fmt: skip


KICK_EVERY_S = (5.0, 7.0)
KICK_VELOCITY_RANGE_MPS = (1.0, 2.5)
KICK_RATE_RANGE_RPS = (1.5, 4.0)


def disturbance_mission(seed: int = 0, duration_s: float = 60.0) -> Mission:
    """A held setpoint 10 m up, kicked every 5-7 s: a velocity jump of 1-2.5 m/s (horizontal,
    up to 0.5 m/s vertical) and a body-rate jump of 1.5-4 rad/s."""
    d = _check_args(seed, duration_s)
    rng = np.random.default_rng([int(seed), 0xD157])
    sp0 = Setpoint((0.0, 0.0, -HOME_ALTITUDE_M), float(rng.uniform(-math.pi, math.pi)))
    kicks: list[tuple[float, np.ndarray]] = []
    t = _snap(rng.uniform(1.0, 3.0))
    while t < d:
        dx = np.zeros(STATE_DIM)
        dx[3:5] = rng.uniform(*KICK_VELOCITY_RANGE_MPS) * _unit(rng, 2)
        dx[5] = rng.uniform(-0.5, 0.5)
        dx[9:12] = rng.uniform(*KICK_RATE_RANGE_RPS) * _unit(rng, 3)
        kicks.append((t, dx))
        t = _snap(t + rng.uniform(*KICK_EVERY_S))
    return Mission(d, _hover(sp0), ((0.0, sp0),), tuple(kicks), name=f"disturbance(seed={seed})")


#: Missions by name (``make_mission``); ``default`` is the reference vehicle's default mission.
MISSIONS = {
    "default": default_mission,
    "held": held_mission,
    "moving": moving_mission,
    "circle": circle_mission,
    "disturbance": disturbance_mission,
}
DEFAULT_MISSION = "default"

#: One line per mission, for ``--help``.
MISSION_HELP = {
    "default": "perturbed hover, small waypoint steps, a 3 m step, a 90 deg turn, a kick a minute",
    "held": "GUIDED go-to: the target jumps 2-5 m every 9-12 s and is held",
    "moving": "waypoints 6-14 m apart flown by the onboard jerk-limited trajectory generator",
    "circle": "a 5-8 m circle at 2-3 m/s after a 2 s hover",
    "disturbance": "a held hover kicked in velocity and body rates every 5-7 s",
}


def make_mission(name: str = DEFAULT_MISSION, seed: int = 0, duration_s: float = 60.0) -> Mission:
    """The mission registered under ``name``, for ``seed`` and ``duration_s``."""
    try:
        build = MISSIONS[name]
    except (KeyError, TypeError):
        raise ConfigError(
            f"unknown mission {name!r}; choose one of: {', '.join(MISSIONS)}"
        ) from None
    return build(seed=seed, duration_s=duration_s)
