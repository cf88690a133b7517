"""What onboard logs (ArduPilot DataFlash, PX4 ULog) pass through to an output: ``OnboardMessage``.

A MAVLink source hands sinks its pymavlink messages; an onboard-log source hands them one
``OnboardMessage`` per log message: the channel it belongs on (``/dataflash/<TYPE>``,
``/ulog/<topic>``, docs/architecture.md §5), its schema name, its boot time and its fields by
the log's own names, JSON-ready. The MCAP writers turn it into one JSON channel per topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class OnboardMessage:
    """One message of an onboard log, for passthrough.

    ``topic``: ``/dataflash/<TYPE>`` or ``/ulog/<topic>`` (a ULog multi-instance topic other
    than instance 0 as ``/ulog/<topic>/<instance>``); ``schema_name``: ``dataflash.<TYPE>`` or
    ``ulog.<topic>``; ``t_ns``: boot time (ns) of the message, or -1 when it has none;
    ``fields``: name -> value (int, float, str, bool or a list of them; non-finite floats are
    written as null).
    """

    topic: str
    schema_name: str
    t_ns: int
    fields: dict[str, Any]


__all__ = ["OnboardMessage"]
