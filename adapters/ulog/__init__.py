"""PX4 ULog (``.ulg``) onboard logs as a source (docs/architecture.md §5, §6).

Owns everything that knows the ULog format: reading a log with ``pyulog`` (PX4's own parser,
imported only here), merging its topics into one time-ordered stream (``source``), and decoding
the topics the twin uses into records (``decode``): ``vehicle_local_position`` (validity flags
honoured per component) and its reference point, ``vehicle_attitude`` with the body rates of
``vehicle_angular_velocity``, ``trajectory_setpoint`` (or ``vehicle_local_position_setpoint``),
``vehicle_status``. Every message also goes out whole as an ``OnboardMessage`` on
``/ulog/<topic>`` for passthrough.
"""

from __future__ import annotations

from twin.adapters.ulog.source import UlogSource

__all__ = ["UlogSource"]
