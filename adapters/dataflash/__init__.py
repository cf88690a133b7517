"""ArduPilot DataFlash onboard logs (binary ``.bin`` and text ``.log``) as a Source.

This package owns reading DataFlash logs through pymavlink's own reader (``pymavlink.DFReader``,
``reader.py``), decoding their messages into the twin's records (``decode.py``: XKF1 / NKF1,
ORGN, ATT + RATE, PSCN/PSCE/PSCD, GPS / POS, and the 3.x NTUN / CTUN), and the ``DataflashSource``
that yields every message as a ``Received`` with an ``OnboardMessage`` for passthrough on
``/dataflash/<TYPE>`` (``source.py``). docs/architecture.md §5, §6.
"""

from twin.adapters.dataflash.source import DataflashSource

__all__ = ["DataflashSource"]
