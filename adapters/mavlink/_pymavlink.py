"""The one door to pymavlink: MAVLink 2 and the v2.0 ``common`` dialect.

``MAVLINK20`` must be set before pymavlink is first imported, or its parser speaks MAVLink 1 and
the v2-only messages are missing. Every adapter imports pymavlink through this module.
``mavutil`` (links and their parsers; slow to import) is imported when first asked for.
"""

from __future__ import annotations

import os
from types import ModuleType

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink

MAVLinkMessage = mavlink.MAVLink_message


def __getattr__(name: str) -> ModuleType:
    """``mavutil``, imported on first use."""
    if name == "mavutil":
        from pymavlink import mavutil

        return mavutil
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["MAVLinkMessage", "mavlink"]
