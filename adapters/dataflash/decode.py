"""DataFlash messages -> the twin's records (``DataflashDecoder``).

Each message is given as its type, its fields (the log's own names, pymavlink's units after the
format's multipliers) and its boot time ``t_ns``; the decoder answers a record or None. It keeps
a little state: an Attitude needs an ATT and the RATE of the same loop, a setpoint the three
position-controller axes, a 3.x position NTUN and CTUN.

What is read (checked on ``../shared/data``; docs/architecture.md §6):

==========================  ==============================================================
message                     record
==========================  ==============================================================
XKF1 (core ``C`` == 0)      LocalPositionNed: PN/PE/PD (m), VN/VE/VD (m/s), NED from the EKF
                            origin. NKF1 (EKF2) the same, only when the log has no XKF1.
ORGN (``Type`` 0)           GpsGlobalOrigin (the EKF origin; Type 1, home, is not an origin)
ATT + RATE                  Attitude: Roll/Pitch/Yaw (deg, yaw 0..360 wrapped to (-pi, pi]),
                            RATE R/P/Y (deg/s, the achieved body rates; 3.2: Rll/Pit/Yaw)
PSCN + PSCE + PSCD          PositionTarget: TPN/TPE/TPD (m), velocity DVN/DVE/DVD (m/s) and
                            acceleration DAN/DAE/DAD (m/s^2) feed-forward, yaw = ATT DesYaw
GPS (``I`` 0, fix >= 3D)    GlobalPosition, only when the log has no local position at all
  or POS                    (GPS preferred: it has a velocity, Spd/GCrs/VZ; POS has none)
NTUN + CTUN (3.2+)          LocalPositionNed from NTUN PosX/PosY (cm from home, x north) and
                            CTUN Alt (m, up); PositionTarget from NTUN DPosX/DPosY/DVelX/DVelY
                            (cm, cm/s) and CTUN DAlt (m, up)
everything else             None (still passed through)
==========================  ==============================================================

Pairing. In the real 4.1 log each loop writes ATT, then RATE 18 us later, then PSCN, PSCE and
PSCD 13 us apart. So an Attitude comes out on the RATE that follows its ATT within 20 ms (the
record has the ATT's time; a RATE written first, within 20 ms before, pairs the same way), and
a setpoint on the PSCD, with the PSCN/PSCE of the same loop (within 20 ms, not used before; an
axis that is missing is NaN, "not controlled", as when only the z controller runs). In a log
without RATE an ATT gives an Attitude with NaN rates. An ATT that finds no RATE while the log
has RATE gives nothing.

Frames, checked on ``arducopter-4.1-takeoff-hover.bin``: PSCx's actual position (PN/PE/PD)
equals XKF1 core 0 to 0.5 mm in D (median 0.13 mm) and to 2-5 cm in N/E (median 0, the two are
written ~1 ms apart), and TPD has the sign of XKF1 PD (down positive: ArduPilot logs -z of its
NEU controller). So the targets are local NED from the EKF origin, the frame of XKF1: no
conversion. Target minus actual: median 7 mm N/E, p95 0.33 m in D. Caveat: that log was never
armed (PreArm messages, ThO = 0; it sits on the ground, PD wandering +-0.5 m on the baro), so
the controller re-initialises its targets to the state and the agreement is partly by
construction; no in-flight check was possible on the logs at hand.

Velocity feed-forward: ArduPilot's PSC logs DV (the shaped reference's velocity, which moves TP)
and TV (= DV + P * position error, the controller's output, feedback included), likewise DA and
TA. A setpoint's feed-forward is DV/DA, so those are used; TV/TA stay in the passthrough.

3.x logs: 3.1 text logs carry no boot time in most messages (ATT, CTUN, NTUN, MODE); their GPS
``TimeMS`` is GPS time of week, not boot time, and is not used. Their GPS ``T`` is boot ms and
is used. 3.1's NTUN has no position (PErX/PErY errors, VelX/VelY), so nothing local: positions
come from GPS (GlobalPosition) and angles from ATT (Attitude without rates, the time
interpolated by the source).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from typing import Any, Final

from twin.messages import (
    Attitude,
    GlobalPosition,
    GpsGlobalOrigin,
    Heartbeat,
    LocalPositionNed,
    PositionTarget,
    StreamRecord,
)
from twin.stream.source import SourceStats

NAN: Final = math.nan
_DEG: Final = math.pi / 180.0
#: ATT and RATE of one loop, PSCN/E/D of one loop: at most this far apart (ns).
PAIR_NS: Final = 20_000_000
#: A 3.x NTUN and the CTUN it borrows altitude from (and the reverse); ATT DesYaw for a PSC.
BORROW_NS: Final = 500_000_000
#: GPS fix status from which a position is usable (3 = 3D fix).
GPS_FIX_3D: Final = 3

#: Types that may give a record (the others are passed through only).
DECODED_TYPES: Final = frozenset(
    {"XKF1", "NKF1", "ORGN", "ATT", "RATE", "PSCN", "PSCE", "PSCD", "GPS", "POS", "NTUN", "CTUN"}
)


#: EV ids of ArduPilot's LogEvent: armed, disarmed.
EV_ARMED, EV_DISARMED = 10, 11
#: The firmware banner's first word -> MAV_TYPE of the Heartbeats (copter 2, plane 1, heli 4,
#: rover 10, sub 12: the last two never fly, and the forecaster ignores their arming).
FIRMWARE_TYPES: dict[str, int] = {
    "ArduCopter": 2,
    "ArduPlane": 1,
    "ArduHeli": 4,
    "ArduRover": 10,
    "ArduSub": 12,
}
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4


def _num(fields: Mapping[str, Any], name: str, scale: float = 1.0) -> float:
    """The field as a float times ``scale``, NaN when absent or not a number."""
    value = fields.get(name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return NAN
    return float(value) * scale


def _first(fields: Mapping[str, Any], names: tuple[str, ...], scale: float = 1.0) -> float:
    for name in names:
        if name in fields:
            return _num(fields, name, scale)
    return NAN


def _any_finite(*values: float) -> bool:
    return any(math.isfinite(v) for v in values)


def _yaw(deg: float) -> float:
    """Degrees (0..360 or any) to rad in (-pi, pi]."""
    if not math.isfinite(deg):
        return NAN
    return math.pi - (math.pi - deg * _DEG) % (2.0 * math.pi)


class DataflashDecoder:
    """Turns DataFlash messages into records. ``present``: the types the log holds (with at
    least one message) and their columns, which decide the sources of position (XKF1, else NKF1,
    else a 3.x NTUN with PosX; GPS / POS only without any of them) and whether ATT waits for
    RATE. Unusable values (a NaN-only record) are counted ``invalid`` in ``stats``."""

    def __init__(self, stats: SourceStats, present: Mapping[str, Collection[str]]) -> None:
        self.stats = stats
        ntun_pos = "PosX" in present.get("NTUN", ())
        self.local_source: str | None = next(
            (name for name in ("XKF1", "NKF1") if name in present), "NTUN" if ntun_pos else None
        )
        self.global_source: str | None = None
        if self.local_source is None:
            self.global_source = next((n for n in ("GPS", "POS") if n in present), None)
        self.has_rate = "RATE" in present
        self._handlers: dict[str, Callable[[Mapping[str, Any], int], StreamRecord | None]] = {
            "ORGN": self._orgn,
            "ATT": self._att,
            "RATE": self._rate,
            "PSCN": self._psc,
            "PSCE": self._psc,
            "PSCD": self._psc,
            "MODE": self._status,
            "EV": self._status,
            "ARM": self._status,
            "MSG": self._msg,
        }
        if self.local_source in ("XKF1", "NKF1"):
            self._handlers[self.local_source] = self._ekf
        if self.local_source == "NTUN":
            self._handlers["NTUN"] = self._ntun
            self._handlers["CTUN"] = self._ctun
        if self.global_source == "GPS":
            self._handlers["GPS"] = self._gps
        elif self.global_source == "POS":
            self._handlers["POS"] = self._pos
        # arming state (ArduPilot boots disarmed), mode and vehicle type for the Heartbeats
        self._armed = False
        self._mode = 0
        self._vehicle_type = FIRMWARE_TYPES["ArduCopter"]
        # pairing state
        self._att_pending: tuple[int, tuple[float, float, float]] | None = None
        self._rate_last: tuple[int, tuple[float, float, float]] | None = None
        self._des_yaw: tuple[int, float] | None = None
        self._psc: dict[str, tuple[int, float, float, float]] = {}
        self._ntun_last: tuple[int, Mapping[str, Any]] | None = None
        self._ctun_last: tuple[int, Mapping[str, Any]] | None = None

    def decodes(self, name: str) -> bool:
        """Whether messages of type ``name`` may give a record in this log."""
        return name in self._handlers

    def decode(self, name: str, fields: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        """The record of one message (type ``name``, its ``fields``, boot time ``t_ns``)."""
        handler = self._handlers.get(name)
        return None if handler is None else handler(fields, t_ns)

    # -- arming -------------------------------------------------------------------------------

    def _status(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        """MODE, EV and ARM as a Heartbeat: ArduPilot boots disarmed; EV 10 / 11 (ARMED /
        DISARMED) and ARM's ArmState change that; MODE gives the mode number. Only a change
        of the armed state or a MODE message gives a record."""
        armed, is_mode = self._armed, False
        if "ArmState" in f:  # ARM (4.x)
            armed = bool(f["ArmState"])
        elif "Id" in f:  # EV
            armed = {EV_ARMED: True, EV_DISARMED: False}.get(int(f["Id"]), armed)
        elif "ModeNum" in f or "Mode" in f:
            is_mode = True
            mode = f.get("ModeNum", f.get("Mode"))
            if isinstance(mode, int | float) and not isinstance(mode, bool):
                self._mode = int(mode)
        else:
            return None
        if armed == self._armed and not is_mode:
            return None
        self._armed = armed
        return Heartbeat(
            t_ns,
            self._vehicle_type,
            MAV_AUTOPILOT_ARDUPILOTMEGA,
            MAV_MODE_FLAG_SAFETY_ARMED if armed else 0,
            self._mode,
            MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY,
        )

    def _msg(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        """The firmware banner (``ArduCopter V4.1.1``, ``ArduPlane ...``) names the vehicle
        type the arming records report; no record of its own."""
        text = str(f.get("Message", ""))
        for name, mav_type in FIRMWARE_TYPES.items():
            if text.startswith(name):
                self._vehicle_type = mav_type
        return None

    def _invalid(self) -> None:
        self.stats.invalid += 1

    # -- 4.x ----------------------------------------------------------------------------------

    def _ekf(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        if f.get("C", 0) != 0:  # another EKF core
            return None
        pos = (_num(f, "PN"), _num(f, "PE"), _num(f, "PD"))
        vel = (_num(f, "VN"), _num(f, "VE"), _num(f, "VD"))
        if not _any_finite(*pos, *vel):
            self._invalid()
            return None
        return LocalPositionNed(t_ns, pos, vel)

    def _orgn(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        if f.get("Type", 0) != 0:  # 1 = home, not the EKF origin
            return None
        lat, lon, alt = _num(f, "Lat"), _num(f, "Lng"), _num(f, "Alt")
        if not all(map(math.isfinite, (lat, lon, alt))) or abs(lat) >= 90.0 or lat == lon == 0:
            self._invalid()
            return None
        return GpsGlobalOrigin(t_ns, lat, lon, alt)

    def _att(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        rpy = (_num(f, "Roll", _DEG), _num(f, "Pitch", _DEG), _yaw(_num(f, "Yaw")))
        des = _first(f, ("DesYaw", "NavYaw"))
        if math.isfinite(des):
            self._des_yaw = (t_ns, _yaw(des))
        self._att_pending = None
        if not _any_finite(*rpy):
            self._invalid()
            return None
        if not self.has_rate:
            return Attitude(t_ns, rpy, (NAN, NAN, NAN))
        rate = self._rate_last
        if rate is not None and 0 <= t_ns - rate[0] <= PAIR_NS:
            self._rate_last = None
            return Attitude(t_ns, rpy, rate[1])
        self._att_pending = (t_ns, rpy)
        return None

    def _rate(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        rates = (
            _first(f, ("R", "Rll"), _DEG),
            _first(f, ("P", "Pit"), _DEG),
            _first(f, ("Y", "Yaw"), _DEG),
        )
        if not all(map(math.isfinite, rates)):
            rates = (NAN, NAN, NAN)  # paired all the same: the angles are still good
        att = self._att_pending
        if att is not None and 0 <= t_ns - att[0] <= PAIR_NS:
            self._att_pending = None
            return Attitude(att[0], att[1], rates)
        self._rate_last = (t_ns, rates)
        return None

    def _psc(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        axis = next((k for k in ("N", "E", "D") if f"TP{k}" in f), None)
        if axis is None:
            return None
        self._psc[axis] = (
            t_ns,
            _num(f, f"TP{axis}"),
            _num(f, f"DV{axis}"),
            _num(f, f"DA{axis}"),
        )
        if axis != "D":
            return None
        parts = self._psc
        self._psc = {}
        got = {k: v for k, v in parts.items() if 0 <= t_ns - v[0] <= PAIR_NS}
        nan4 = (0, NAN, NAN, NAN)
        n, e, d = (got.get(k, nan4) for k in ("N", "E", "D"))
        yaw = NAN
        if self._des_yaw is not None and 0 <= t_ns - self._des_yaw[0] <= BORROW_NS:
            yaw = self._des_yaw[1]
        target = PositionTarget(
            t_ns,
            (n[1], e[1], d[1]),
            yaw,
            vel_ned_mps=(n[2], e[2], d[2]),
            acc_ned_mps2=(n[3], e[3], d[3]),
        )
        if not _any_finite(*target.pos_ned_m, *target.vel_ned_mps, *target.acc_ned_mps2):
            self._invalid()
            return None
        return target

    def _gps(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        if f.get("I", f.get("Instance", 0)) != 0 or _num(f, "Status") < GPS_FIX_3D:
            return None
        lat, lon, alt = _num(f, "Lat"), _num(f, "Lng"), _num(f, "Alt")
        if not all(map(math.isfinite, (lat, lon, alt))) or abs(lat) >= 90.0 or lat == lon == 0:
            self._invalid()
            return None
        spd, crs = _num(f, "Spd"), _num(f, "GCrs", _DEG)
        vel = (spd * math.cos(crs), spd * math.sin(crs), _num(f, "VZ"))
        return GlobalPosition(t_ns, lat, lon, alt, _num(f, "RelAlt"), vel, NAN)

    def _pos(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        lat, lon, alt = _num(f, "Lat"), _num(f, "Lng"), _num(f, "Alt")
        if not all(map(math.isfinite, (lat, lon, alt))) or abs(lat) >= 90.0 or lat == lon == 0:
            self._invalid()
            return None
        return GlobalPosition(t_ns, lat, lon, alt, _num(f, "RelHomeAlt"), (NAN, NAN, NAN), NAN)

    # -- 3.x ----------------------------------------------------------------------------------

    def _recent(self, last: tuple[int, Mapping[str, Any]] | None, t_ns: int) -> Mapping[str, Any]:
        if last is not None and abs(t_ns - last[0]) <= BORROW_NS:
            return last[1]
        return {}

    def _ntun(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        self._ntun_last = (t_ns, f)
        ctun = self._recent(self._ctun_last, t_ns)
        pos = (_num(f, "PosX", 0.01), _num(f, "PosY", 0.01), -_num(ctun, "Alt"))
        vel = (_num(f, "VelX", 0.01), _num(f, "VelY", 0.01), -_num(ctun, "CRt", 0.01))
        if not _any_finite(*pos, *vel):
            self._invalid()
            return None
        return LocalPositionNed(t_ns, pos, vel)

    def _ctun(self, f: Mapping[str, Any], t_ns: int) -> StreamRecord | None:
        self._ctun_last = (t_ns, f)
        ntun = self._recent(self._ntun_last, t_ns)
        pos = (_num(ntun, "DPosX", 0.01), _num(ntun, "DPosY", 0.01), -_num(f, "DAlt"))
        vel = (_num(ntun, "DVelX", 0.01), _num(ntun, "DVelY", 0.01), NAN)
        if not _any_finite(*pos, *vel):
            self._invalid()
            return None
        yaw = NAN
        if self._des_yaw is not None and 0 <= t_ns - self._des_yaw[0] <= BORROW_NS:
            yaw = self._des_yaw[1]
        return PositionTarget(t_ns, pos, yaw, vel_ned_mps=vel)


__all__ = ["DECODED_TYPES", "PAIR_NS", "DataflashDecoder"]
