"""Which components of a link are vehicles: ``VehicleSelector``.

A MAVLink link or log carries more than vehicles' flight controllers: the ground station's own
messages (system id 255 by convention), other components of a vehicle (gimbal, camera,
companion computer) and sometimes several vehicles. Their ATTITUDE or position messages fused
into a vehicle's filter would corrupt every figure, so only vehicles feed twins, each its own:
a vehicle is a (system id, component id) whose HEARTBEAT has a MAV_TYPE that flies
(``AERIAL_TYPES``) and a real autopilot (not MAV_AUTOPILOT_INVALID), one per system id (the
first such component of the system). Every vehicle is followed (or only the one with the system
id asked for); everything else is passed through, not used, and counted. Before a system's
vehicle HEARTBEAT has been seen, its flight controller (component 1, not a ground station) is
followed provisionally, so a log that starts between HEARTBEATs loses nothing; a vehicle whose
flight controller is not component 1 is followed from its first HEARTBEAT on.

Pure logic, no I/O; the sources apply it (``twin.adapters.source_base``); the pipeline runs one
twin per followed system id (``twin.stream.pipeline``).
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
    """Decides, per message, whether its component is a followed vehicle.

    ``sysid``: follow that system only (None: every vehicle). ``heartbeat`` tells it what a
    component is; ``admits`` whether a component's messages feed a twin (the twin of its
    system id).

    A system's flight controller (component id 1, not a ground station) is followed
    provisionally from its first message; its own HEARTBEAT confirms it, or shows it is not a
    vehicle (then the system's first component whose HEARTBEAT says it flies is followed).
    ``vehicles``: the (sysid, compid) of every vehicle seen, in order; ``followed``: sysid ->
    compid of each system's confirmed vehicle; ``provisional``: sysid -> compid followed before
    its HEARTBEAT; ``others``: components known not to be vehicles.
    """

    def __init__(self, sysid: int | None = None) -> None:
        self.sysid = sysid
        self.followed: dict[int, int] = {}
        self.provisional: dict[int, int] = {}
        self.vehicles: list[tuple[int, int]] = []
        self.others: set[tuple[int, int]] = set()

    @property
    def primary(self) -> int | None:
        """The system id of the first vehicle followed (confirmed, else provisional), or None."""
        for followed in (self.followed, self.provisional):
            if followed:
                return next(iter(followed))
        return None

    def wanted(self, sysid: int) -> bool:
        """Whether system ``sysid`` may be followed at all (a system id, 1..254, not a ground
        station's; the one asked for, if one was)."""
        return 0 < sysid != GCS_SYSID and (self.sysid is None or sysid == self.sysid)

    def heartbeat(self, sysid: int, compid: int, mav_type: int, autopilot: int) -> None:
        """A HEARTBEAT from (sysid, compid) with its MAV_TYPE and MAV_AUTOPILOT."""
        ids = (sysid, compid)
        if mav_type in AERIAL_TYPES and autopilot != MAV_AUTOPILOT_INVALID:
            if ids not in self.vehicles:
                self.vehicles.append(ids)
            if (
                sysid not in self.followed
                and self.wanted(sysid)
                and self.provisional.get(sysid, compid) == compid
            ):
                self.followed[sysid] = compid
                self.provisional.pop(sysid, None)
        elif ids not in self.vehicles:
            self.others.add(ids)
            if self.provisional.get(sysid) == compid:  # it was not a vehicle after all
                del self.provisional[sysid]

    def settled(self, sysid: int) -> bool:
        """Whether ``admits`` gives a final answer for every component of system ``sysid``
        (its vehicle is confirmed, or the system is never followed)."""
        return sysid in self.followed or not self.wanted(sysid)

    def admits(self, sysid: int, compid: int) -> bool:
        """Whether messages of (sysid, compid) feed a twin."""
        followed = self.followed.get(sysid)
        if followed is not None:
            return followed == compid
        provisional = self.provisional.get(sysid)
        if provisional is not None:
            return provisional == compid
        if compid != AUTOPILOT_COMPID or not self.wanted(sysid) or (sysid, compid) in self.others:
            return False
        self.provisional[sysid] = compid
        return True


__all__ = [
    "AERIAL_TYPES",
    "AUTOPILOT_COMPID",
    "GCS_SYSID",
    "MAV_AUTOPILOT_INVALID",
    "VehicleSelector",
]
