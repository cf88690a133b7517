"""ULog topics -> the twin's records, one topic at a time on whole numpy columns.

A topic instance comes as ``Columns``: field name -> numpy column, as pyulog names the fields
(array elements as ``q[0]`` .. ``q[3]``), rows in time order. Field names changed across PX4
versions, so every decoder reads the names the log's own format has (checked on PX4 1.9, 1.15
and 1.16 logs) and treats a missing field as absent (NaN):

======================================= ================== ====================================
topic (instance 0)                      record             fields
======================================= ================== ====================================
vehicle_local_position                  LocalPositionNed   x y z vx vy vz; ``xy_valid``,
                                                           ``z_valid``, ``v_xy_valid``,
                                                           ``v_z_valid`` (a component whose
                                                           flag is 0 is NaN; None when none is
                                                           left)
vehicle_local_position (reference)      GpsGlobalOrigin    ref_lat ref_lon (deg) ref_alt (m
                                                           MSL) while ``xy_global`` and
                                                           ``z_global``; once, and again when
                                                           it changes
vehicle_attitude                        AttitudeQuaternion q[0..3] (w-first); body rates: the
                                                           latest vehicle_angular_velocity
                                                           ``xyz[0..2]`` at or before it (at
                                                           most ``RATES_MAX_AGE_NS`` old), else
                                                           its own rollspeed/pitchspeed/yawspeed
                                                           (PX4 <= 1.10), else NaN
trajectory_setpoint, or else            PositionTarget     x y z | position[3]; vx vy vz |
vehicle_local_position_setpoint                            velocity[3]; acc_x acc_y acc_z |
                                                           acceleration[3]; yaw; yawspeed (NaN:
                                                           not controlled; None when all NaN)
vehicle_status                          Heartbeat          arming_state, nav_state, system_type
                                                           (or vehicle_type / is_rotary_wing)
======================================= ================== ====================================

Why these choices (what the estimator and forecaster do with them):

- The estimator fuses each finite component of a record and drops NaN ones (its ``_measure``:
  "never let NaN into the filter"), so an invalid component is written NaN and the valid ones
  are still fused: a log with ``xy_valid = 0`` gives altitude, vertical velocity and attitude,
  never a horizontal position. A record with nothing valid left is None.
- The estimator takes NaN body rates as absent, so attitude without a recent rate keeps its
  angles.
- Setpoints: ``trajectory_setpoint`` is what the flight task commands and the position
  controller takes as its input: position, velocity and acceleration feed-forward, yaw, yaw
  rate, exactly ``PositionTarget``. ``vehicle_local_position_setpoint`` is the controller's own
  working copy, whose velocity and acceleration are its outputs (position error gain plus
  feed-forward), not feed-forward. So a log that has ``trajectory_setpoint`` is read from it
  alone; ``vehicle_local_position_setpoint`` only where a log has no ``trajectory_setpoint``
  (``setpoint_topic``). Using one topic for the whole log keeps the setpoints consistent.
- ``Heartbeat.custom_mode`` is PX4's ``nav_state`` as logged (not MAVLink's packed
  main/sub-mode), ``base_mode`` is 128 (armed) | 1 (custom mode) while ``arming_state`` is 2,
  ``vehicle_type`` is ``system_type`` (PX4 keeps the MAV_TYPE there), or 2 (quadrotor) for a
  rotary wing / 1 for a fixed wing where only ``vehicle_type`` or ``is_rotary_wing`` is logged;
  ``autopilot`` is 12 (PX4).

Messages whose ``timestamp`` is 0 (never set) get no record.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Final, Protocol

import numpy as np

from twin.messages import (
    AttitudeQuaternion,
    GpsGlobalOrigin,
    Heartbeat,
    LocalPositionNed,
    PositionTarget,
    StreamRecord,
)

Columns = Mapping[str, np.ndarray]
"""One topic instance: field name -> column (all the same length, rows in time order)."""

#: Body rates older than this (vehicle_angular_velocity before an attitude) are not used.
RATES_MAX_AGE_NS: Final = 200_000_000
MAV_AUTOPILOT_PX4: Final = 12
MAV_TYPE_FIXED_WING, MAV_TYPE_QUADROTOR = 1, 2
_ARMING_STATE_ARMED: Final = 2
_MAV_STATE_STANDBY, _MAV_STATE_ACTIVE = 3, 4
_MODE_FLAG_ARMED, _MODE_FLAG_CUSTOM = 128, 1

SETPOINT_TOPICS: Final = ("trajectory_setpoint", "vehicle_local_position_setpoint")


class Topics(Protocol):
    """The log's topics, for decoders that read a second topic."""

    def columns(self, topic: str, instance: int = 0) -> Columns | None: ...


#: Timestamps (µs) at or beyond this are damage, not time (2^53 µs is 285 years): such a row
#: is untimed (0).
MAX_TIMESTAMP_US = 2**53


def t_ns_of(cols: Columns) -> np.ndarray:
    """Boot time in ns (int64) of each row: ``timestamp`` (boot µs) * 1000; 0 (untimed) for a
    timestamp no clock gives (a damaged log)."""
    ts = cols["timestamp"].astype(np.uint64)
    return np.where(ts < MAX_TIMESTAMP_US, ts, 0).astype(np.int64) * 1000


def _column(cols: Columns, *names: str) -> np.ndarray:
    """The first of ``names`` the topic has, as float64; all NaN when it has none of them."""
    for name in names:
        col = cols.get(name)
        if col is not None:
            return col.astype(np.float64)
    return np.full(len(cols["timestamp"]), np.nan)


def _vec3(cols: Columns, *spellings: tuple[str, str, str]) -> list[np.ndarray]:
    """Three float64 columns, each from the first spelling the log has (else NaN)."""
    return [_column(cols, *(s[i] for s in spellings)) for i in range(3)]


def _flag(cols: Columns, name: str) -> np.ndarray:
    """A validity flag as bool; a log without the flag is taken as valid."""
    col = cols.get(name)
    if col is None:
        return np.ones(len(cols["timestamp"]), dtype=bool)
    return col != 0


def _timed(cols: Columns, records: list[StreamRecord | None]) -> list[StreamRecord | None]:
    """``records`` with None where the message has no time (``timestamp`` 0)."""
    untimed = np.flatnonzero(cols["timestamp"] == 0).tolist()
    for i in untimed:
        records[i] = None
    return records


def _rows(*columns: np.ndarray) -> list[tuple[float, ...]]:
    return list(zip(*(c.tolist() for c in columns), strict=True))


# -- vehicle_local_position ------------------------------------------------------------------


def local_position(cols: Columns, _topics: Topics) -> list[StreamRecord | None]:
    """``vehicle_local_position`` -> LocalPositionNed, invalid components NaN (None if all)."""
    nan = np.nan
    xy, z_ok = _flag(cols, "xy_valid"), _flag(cols, "z_valid")
    vxy, vz_ok = _flag(cols, "v_xy_valid"), _flag(cols, "v_z_valid")
    x, y, z = (_column(cols, n) for n in ("x", "y", "z"))
    vx, vy, vz = (_column(cols, n) for n in ("vx", "vy", "vz"))
    x, y, z = np.where(xy, x, nan), np.where(xy, y, nan), np.where(z_ok, z, nan)
    vx, vy, vz = np.where(vxy, vx, nan), np.where(vxy, vy, nan), np.where(vz_ok, vz, nan)
    usable = np.isfinite(np.stack([x, y, z, vx, vy, vz])).any(axis=0).tolist()
    records: list[StreamRecord | None] = [
        LocalPositionNed(t, (a, b, c), (d, e, f)) if ok else None
        for t, ok, (a, b, c, d, e, f) in zip(
            t_ns_of(cols).tolist(), usable, _rows(x, y, z, vx, vy, vz), strict=True
        )
    ]
    return _timed(cols, records)


def origins(cols: Columns) -> dict[int, GpsGlobalOrigin]:
    """Row -> GpsGlobalOrigin of ``vehicle_local_position``'s reference point, at the first row
    where it is valid (``xy_global`` and ``z_global``, finite) and at each row where it changed."""
    lat, lon, alt = (_column(cols, n) for n in ("ref_lat", "ref_lon", "ref_alt"))
    ok = _flag(cols, "xy_global") & _flag(cols, "z_global") & (cols["timestamp"] != 0)
    ok &= np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt) & (np.abs(lat) <= 90.0)
    ok &= ~((lat == 0.0) & (lon == 0.0))  # never set
    out: dict[int, GpsGlobalOrigin] = {}
    last: tuple[float, float, float] | None = None
    t_ns = t_ns_of(cols)
    for i in np.flatnonzero(ok).tolist():
        ref = (float(lat[i]), float(lon[i]), float(alt[i]))
        if ref != last:
            out[i] = GpsGlobalOrigin(int(t_ns[i]), *ref)
            last = ref
    return out


# -- vehicle_attitude ------------------------------------------------------------------------


def attitude(cols: Columns, topics: Topics) -> list[StreamRecord | None]:
    """``vehicle_attitude`` -> AttitudeQuaternion (w-first) with the latest body rates."""
    t_ns = t_ns_of(cols)
    q = [_column(cols, f"q[{i}]") for i in range(4)]
    rates = _rates_at(t_ns, topics)
    if rates is None:
        rates = [_column(cols, n) for n in ("rollspeed", "pitchspeed", "yawspeed")]
    qs = np.stack(q)
    norm = np.sqrt((qs * qs).sum(axis=0))
    q_ok = np.isfinite(qs).all(axis=0) & (norm > 0.5) & (norm < 1.5)
    rates_ok = np.isfinite(np.stack(rates)).any(axis=0)
    q = [np.where(q_ok, c, np.nan) for c in q]
    usable = (q_ok | rates_ok).tolist()
    records: list[StreamRecord | None] = [
        AttitudeQuaternion(t, (w, a, b, c), (p, r, s)) if ok else None
        for t, ok, (w, a, b, c, p, r, s) in zip(
            t_ns.tolist(), usable, _rows(*q, *rates), strict=True
        )
    ]
    return _timed(cols, records)


def _rates_at(t_ns: np.ndarray, topics: Topics) -> list[np.ndarray] | None:
    """The body rates of ``vehicle_angular_velocity`` (instance 0) latest at or before each
    time, NaN where there is none within ``RATES_MAX_AGE_NS``; None when the log has no such
    topic (or it has no ``xyz``)."""
    av = topics.columns("vehicle_angular_velocity")
    if av is None or "xyz[0]" not in av:
        return None
    av_t = t_ns_of(av)
    xyz = [_column(av, f"xyz[{i}]") for i in range(3)]
    k = np.searchsorted(av_t, t_ns, side="right") - 1
    fresh = (k >= 0) & (t_ns - av_t[np.maximum(k, 0)] <= RATES_MAX_AGE_NS)
    k = np.maximum(k, 0)
    return [np.where(fresh, c[k], np.nan) for c in xyz]


# -- setpoints -------------------------------------------------------------------------------


def setpoint_topic(topics: Sequence[str]) -> str | None:
    """Which topic the log's setpoints are read from: ``trajectory_setpoint`` where the log has
    it, else ``vehicle_local_position_setpoint``, else None (see the module docstring)."""
    for name in SETPOINT_TOPICS:
        if name in topics:
            return name
    return None


def position_target(cols: Columns, _topics: Topics) -> list[StreamRecord | None]:
    """``trajectory_setpoint`` / ``vehicle_local_position_setpoint`` -> PositionTarget, NaN
    where a part is not controlled (None when nothing is)."""
    pos = _vec3(cols, ("x", "y", "z"), ("position[0]", "position[1]", "position[2]"))
    vel = _vec3(cols, ("vx", "vy", "vz"), ("velocity[0]", "velocity[1]", "velocity[2]"))
    acc = _vec3(
        cols,
        ("acc_x", "acc_y", "acc_z"),
        ("acceleration[0]", "acceleration[1]", "acceleration[2]"),
    )
    yaw, yaw_rate = _column(cols, "yaw"), _column(cols, "yawspeed")
    usable = np.isfinite(np.stack([*pos, *vel, *acc, yaw, yaw_rate])).any(axis=0).tolist()
    records: list[StreamRecord | None] = [
        PositionTarget(t, (x, y, z), h, (u, v, w), (a, b, c), r) if ok else None
        for t, ok, (x, y, z, h, u, v, w, a, b, c, r) in zip(
            t_ns_of(cols).tolist(), usable, _rows(*pos, yaw, *vel, *acc, yaw_rate), strict=True
        )
    ]
    return _timed(cols, records)


# -- vehicle_status --------------------------------------------------------------------------


def _int_column(cols: Columns, name: str, default: int) -> list[int]:
    col = cols.get(name)
    if col is None:
        return [default] * len(cols["timestamp"])
    return col.astype(np.int64).tolist()


def heartbeat(cols: Columns, _topics: Topics) -> list[StreamRecord | None]:
    """``vehicle_status`` -> Heartbeat (armed, ``nav_state`` as custom_mode, MAV_TYPE)."""
    n = len(cols["timestamp"])
    if "system_type" in cols:
        mav_type = cols["system_type"].astype(np.int64).tolist()
    elif "is_rotary_wing" in cols:
        rotary = cols["is_rotary_wing"].tolist()
        mav_type = [MAV_TYPE_QUADROTOR if r else MAV_TYPE_FIXED_WING for r in rotary]
    elif "vehicle_type" in cols:  # VEHICLE_TYPE_ROTARY_WING = 1, FIXED_WING = 2
        kinds = cols["vehicle_type"].tolist()
        mav_type = [{1: MAV_TYPE_QUADROTOR, 2: MAV_TYPE_FIXED_WING}.get(k, 0) for k in kinds]
    else:
        mav_type = [0] * n
    armed = [a == _ARMING_STATE_ARMED for a in _int_column(cols, "arming_state", 0)]
    nav_state = _int_column(cols, "nav_state", 0)
    records: list[StreamRecord | None] = [
        Heartbeat(
            t,
            kind,
            MAV_AUTOPILOT_PX4,
            _MODE_FLAG_CUSTOM | (_MODE_FLAG_ARMED if arm else 0),
            mode,
            _MAV_STATE_ACTIVE if arm else _MAV_STATE_STANDBY,
        )
        for t, kind, arm, mode in zip(
            t_ns_of(cols).tolist(), mav_type, armed, nav_state, strict=True
        )
    ]
    return _timed(cols, records)


TopicDecoder = Callable[[Columns, Topics], list[StreamRecord | None]]

#: topic -> decoder (instance 0 only); the setpoint topic is added by ``decoders_for``.
DECODERS: Final[dict[str, TopicDecoder]] = {
    "vehicle_local_position": local_position,
    "vehicle_attitude": attitude,
    "vehicle_status": heartbeat,
}


def decoders_for(topics: Sequence[str]) -> dict[str, TopicDecoder]:
    """The decoders for a log with these topics: ``DECODERS`` plus its one setpoint topic."""
    out = {name: fn for name, fn in DECODERS.items() if name in topics}
    sp = setpoint_topic(topics)
    if sp is not None:
        out[sp] = position_target
    return out


__all__ = [
    "DECODERS",
    "RATES_MAX_AGE_NS",
    "SETPOINT_TOPICS",
    "Columns",
    "TopicDecoder",
    "Topics",
    "attitude",
    "decoders_for",
    "heartbeat",
    "local_position",
    "origins",
    "position_target",
    "setpoint_topic",
    "t_ns_of",
]
