"""The one door to pymavlink: MAVLink 2 and the v2.0 ``common`` dialect.

``MAVLINK20`` must be set before pymavlink is first imported, or its parser speaks MAVLink 1 and
the v2-only messages are missing. Every adapter imports pymavlink through this module.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

MAVLinkMessage = mavlink.MAVLink_message

__all__ = ["MAVLinkMessage", "mavlink", "mavutil"]
