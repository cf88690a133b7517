"""Which component of a link is the vehicle: ``VehicleSelector``.

A MAVLink link or log carries more than the vehicle's flight controller: the ground station's own
messages (system id 255 by convention), other components of the vehicle (gimbal, camera,
companion computer) and sometimes other vehicles. Their ATTITUDE or position messages fused
into the vehicle's filter would corrupt every figure, so only one component feeds the twin: the
vehicle, a (system id, component id) whose HEARTBEAT has a MAV_TYPE that flies
(``AERIAL_TYPES``) and a real autopilot (not MAV_AUTOPILOT_INVALID). The first such one is
followed (or the one with the system id asked for); everything else is passed through, not used,
and counted. Before any vehicle HEARTBEAT has been seen, the first flight controller whose
messages arrive (component 1, not a ground station) is followed provisionally, so a log that
starts between HEARTBEATs loses nothing; a vehicle whose flight controller is not component 1
is followed from its first HEARTBEAT on.

Pure logic, no I/O; the sources apply it (``twin.adapters.source_base``).
"""

from __future__ import annotations

from typing import Final

#: MAV_TYPEs of vehicles that fly (common.xml): fixed wing 1, quadrotor 2, coaxial 3,
#: helicopter 4, airship 7, free balloon 8, hexa- 13, octo- 14, tricopter 15, flapping wing 16,
#: kite 17, the VTOL types 19-25, parafoil 28, dodeca- 29, decarotor 35, generic multirotor 43,
#: VTOL gyrodyne 47. Not rovers (10), boats, gimbals (26), cameras (30), ground stations (6)...
AERIAL_TYPES: Final[frozenset[int]] = frozenset(
    {1, 2, 3, 4, 7, 8, 13, 14, 15, 16, 17, 19, 20, 21, 22, 23, 24, 25, 28, 29, 35, 43, 47}
)
MAV_AUTOPILOT_INVALID: Final = 8
#: The system id ground stations use by convention.
GCS_SYSID: Final = 255


#: The component id of a vehicle's flight controller (MAV_COMP_ID_AUTOPILOT1).
AUTOPILOT_COMPID: Final = 1


class VehicleSelector:
    """Decides, per message, whether its component is the followed vehicle.

    ``sysid``: follow that system only (None: the first vehicle seen). ``heartbeat`` tells it
    what a component is; ``admits`` whether a component's messages feed the twin.

    Before any vehicle HEARTBEAT, the first flight-controller component (component id 1, not a
    ground station, of the asked system) whose messages arrive is followed provisionally and
    nothing else is admitted; its own HEARTBEAT confirms it, or shows it is not a vehicle (then
    the first vehicle whose HEARTBEAT arrives is followed). ``vehicles``: the (sysid, compid) of
    every vehicle seen; ``followed``: the one followed (None before one is known); ``others``:
    components known not to be vehicles.
    """

    def __init__(self, sysid: int | None = None) -> None:
        self.sysid = sysid
        self.followed: tuple[int, int] | None = None
        self.provisional: tuple[int, int] | None = None
        self.vehicles: list[tuple[int, int]] = []
        self.others: set[tuple[int, int]] = set()

    def heartbeat(self, sysid: int, compid: int, mav_type: int, autopilot: int) -> None:
        """A HEARTBEAT from (sysid, compid) with its MAV_TYPE and MAV_AUTOPILOT."""
        ids = (sysid, compid)
        if mav_type in AERIAL_TYPES and autopilot != MAV_AUTOPILOT_INVALID:
            if ids not in self.vehicles:
                self.vehicles.append(ids)
            wanted = self.sysid is None or sysid == self.sysid
            if self.followed is None and wanted and self.provisional in (None, ids):
                self.followed = ids
        elif ids not in self.vehicles:
            self.others.add(ids)
            if ids == self.provisional:  # it was not a vehicle after all
                self.provisional = None

    def admits(self, sysid: int, compid: int) -> bool:
        """Whether messages of (sysid, compid) feed the twin."""
        followed = self.followed
        if followed is not None:
            return followed[0] == sysid and followed[1] == compid
        provisional = self.provisional
        if provisional is not None:
            return provisional[0] == sysid and provisional[1] == compid
        if (
            compid != AUTOPILOT_COMPID
            or sysid == GCS_SYSID
            or (self.sysid is not None and sysid != self.sysid)
            or (sysid, compid) in self.others
        ):
            return False
        self.provisional = (sysid, compid)
        return True


__all__ = [
    "AERIAL_TYPES",
    "AUTOPILOT_COMPID",
    "GCS_SYSID",
    "MAV_AUTOPILOT_INVALID",
    "VehicleSelector",
]
