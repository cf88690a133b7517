"""What reading a damaged or truncated MCAP raises, and nothing else.

Measured by cutting real files (zstd, lz4 and uncompressed chunks) at ~1,500 offsets each and
overwriting random bytes in them (``tests/adapters/test_mcap_recover.py`` repeats a sample):
the mcap reader raises its own ``EndOfFile`` (a cut), ``RecordLengthLimitExceeded`` (a
damaged length) and ``CRCValidationError`` (a damaged chunk); ``struct.error`` (a field cut
short), ``UnicodeDecodeError`` (a damaged string), ``OverflowError`` (a damaged length past
what a read takes), zstandard's ``ZstdError`` and lz4's ``RuntimeError`` whose message starts
with ``LZ4`` (damaged compressed data). ``MemoryError`` is added for a damaged length that asks
for more than there is. Anything else raised while reading is a bug, not damage: it propagates.
"""

from __future__ import annotations

import struct
from typing import Final

from mcap.exceptions import McapError
from mcap.stream_reader import CRCValidationError

_ERRORS: list[type[BaseException]] = [
    McapError,  # EndOfFile, InvalidMagic, RecordLengthLimitExceeded, ...
    CRCValidationError,
    UnicodeDecodeError,
    struct.error,
    OverflowError,
    MemoryError,
]
try:
    import zstandard

    _ERRORS.append(zstandard.ZstdError)
except ImportError:  # (then the reader says zstd is unsupported: an McapError)
    pass

#: The exception types a damaged or truncated MCAP raises while it is read (with lz4's
#: ``RuntimeError``, told apart by ``is_damage``).
DAMAGE_ERRORS: Final[tuple[type[BaseException], ...]] = tuple(_ERRORS)


def is_damage(exc: BaseException) -> bool:
    """Whether ``exc``, raised while reading an MCAP, says the file is damaged (not a bug)."""
    if type(exc) is RuntimeError:  # lz4.frame's error (a subclass such as RecursionError: a bug)
        return str(exc).startswith("LZ4")
    return isinstance(exc, DAMAGE_ERRORS)


def damage_reason(exc: BaseException) -> str:
    """What the reader said about the damage, in a few words."""
    text = str(exc)
    if type(exc).__name__ == "EndOfFile" and not text:
        return "the file ends early"
    return text or type(exc).__name__
