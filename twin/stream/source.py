"""What every input yields: ``Received`` items and ``SourceStats`` (docs/architecture.md §2).

A source (a tlog, an MCAP file, a live link, the simulator) is an iterable of ``Received``; the
core never knows which. ``record`` is the decoded twin record (on the autopilot clock) or None
when the message carries no state the twin uses; ``raw`` is the source's own message object,
opaque to the core, handed to sinks for input passthrough.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from twin.messages import StreamRecord


@dataclass(frozen=True, slots=True)
class StreamKey:
    """Where a message came from: MAVLink system and component ids and the message name."""

    sysid: int
    compid: int
    name: str


#: The key of what concerns every vehicle of a source, not one: the ``ClockReset`` before a
#: new recording session of a log joined from several (system id 0 is no vehicle's).
SESSION_KEY = StreamKey(0, 0, "SESSION")


@dataclass(frozen=True, slots=True)
class Received:
    """One item from a source.

    ``arrival_ns``: when it reached us (Unix ns on this machine, or the log's receive time);
    ``record``: the decoded record (``t_ns`` on the autopilot boot clock) or None;
    ``raw``: the source's message object for passthrough (None for synthetic items);
    ``seq``: the MAVLink sequence number, or -1.
    """

    arrival_ns: int
    key: StreamKey
    record: StreamRecord | None
    raw: Any = None
    seq: int = -1


@dataclass
class SourceStats:
    """Running counts of what a source saw (docs/architecture.md §2).

    ``by_type``: messages read per MAVLink name (including unknown ones); ``decoded``: turned
    into records; ``unknown``: types the twin has no decoder for; ``bad_crc``: frames rejected
    by their checksum (the reader re-synced after each); ``bad_bytes``: bytes skipped while
    re-syncing; ``duplicated`` / ``out_of_order``: dropped by the sequencer; ``clock_resets``:
    backward jumps of the autopilot clock; ``stale``: pre-reset messages dropped after a reset;
    ``seq_gaps``: messages missing by MAVLink sequence number (lost on the link); ``invalid``:
    messages whose fields were unusable (NaN where a value is required, absurd values);
    ``untimed``: messages whose time could not be mapped to the boot clock; ``sessions``:
    recording sessions after the first in a log joined from several (arrival times jumping
    backwards by more than ``SESSION_JUMP_NS``), each behind a clock reset;
    ``other_components``: decoded messages not used because their component is not the followed
    vehicle (a ground station, a gimbal, another vehicle: ``twin.stream.vehicles``);
    ``vehicles``: vehicles seen (by HEARTBEAT); ``followed_sysid``: the one followed (-1: none);
    ``by_component``: messages per sending component, ``"sysid:compid"``; ``vehicle_types``: the
    MAV_TYPE of each vehicle component.
    """

    by_type: Counter[str] = field(default_factory=Counter)
    decoded: int = 0
    unknown: int = 0
    bad_crc: int = 0
    bad_bytes: int = 0
    duplicated: int = 0
    out_of_order: int = 0
    clock_resets: int = 0
    stale: int = 0
    seq_gaps: int = 0
    invalid: int = 0
    untimed: int = 0
    sessions: int = 0
    other_components: int = 0
    vehicles: int = 0
    followed_sysid: int = -1
    by_component: Counter[str] = field(default_factory=Counter)
    vehicle_types: dict[str, int] = field(default_factory=dict)

    @property
    def messages(self) -> int:
        """Messages read (all types)."""
        return sum(self.by_type.values())

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready counts."""
        out: dict[str, Any] = {
            name: getattr(self, name)
            for name in (
                "decoded",
                "unknown",
                "bad_crc",
                "bad_bytes",
                "duplicated",
                "out_of_order",
                "clock_resets",
                "stale",
                "seq_gaps",
                "invalid",
                "untimed",
                "sessions",
                "other_components",
                "vehicles",
                "followed_sysid",
            )
        }
        out["messages"] = self.messages
        out["by_type"] = dict(sorted(self.by_type.items()))
        out["by_component"] = dict(sorted(self.by_component.items()))
        out["vehicle_types"] = dict(sorted(self.vehicle_types.items()))
        return out


class Source(Protocol):
    """An input: iterate for ``Received`` items (in arrival order), read ``stats`` any time,
    ``close()`` when done. ``describe`` names it for messages and metadata."""

    stats: SourceStats
    describe: str

    def __iter__(self) -> Iterator[Received]: ...

    def close(self) -> None: ...
