"""A MAVLink message as it crosses a process boundary: its header and field values.

Pickling a pymavlink message object costs several times what decoding its frame did; its
header and its field values (a tuple of numbers, strings and lists) pickle in about a
microsecond, and ``PackedMessage.message()`` rebuilds an equal message without decoding or
checking a CRC again (that was done where it was read). The JSON a message was read with
(MAVLink in MCAP) travels along, so passthrough still copies those bytes. A frame outside the
dialect travels as the frame itself, and one with text fields (whose pymavlink constructor
cannot take back the text it keeps) as the pickled message.
"""

from __future__ import annotations

from typing import Any, Final

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.adapters.onboard import OnboardMessage

#: A message read from MAVLink-in-MCAP carries its original JSON bytes under this attribute, so
#: passing it through to another MCAP copies them instead of encoding the fields again.
SOURCE_JSON_ATTR: Final = "_twin_source_json"

_VALUES, _FRAME, _OBJECT = 0, 1, 2


class PackedMessage:
    """``pack(msg)``'s result: ``parts`` is a tuple of plain values (cheap to pickle);
    ``message()`` rebuilds the pymavlink message (a fresh object each call)."""

    __slots__ = ("parts",)

    def __init__(self, parts: tuple[Any, ...]) -> None:
        self.parts = parts

    def __reduce__(self) -> tuple[Any, ...]:
        return (PackedMessage, (self.parts,))

    def message(self) -> MAVLinkMessage:
        return unpack_parts(self.parts)


#: Message ids with text (char array) fields: these travel as the pickled message itself.
_WITH_TEXT: Final = frozenset(
    msgid for msgid, cls in mavlink.mavlink_map.items() if "char" in cls.fieldtypes
)


def pack(msg: MAVLinkMessage) -> PackedMessage:
    """The message as plain values (see the module's doc)."""
    return PackedMessage(pack_parts(msg))


def pack_parts(msg: MAVLinkMessage) -> tuple[Any, ...]:
    """``pack(msg).parts``."""
    if type(msg) is OnboardMessage:  # an onboard log's message: it pickles as it is
        return (_OBJECT, msg)
    if isinstance(msg, mavlink.MAVLink_unknown):
        return (_FRAME, bytes(msg.get_msgbuf()))
    h = msg._header
    if h.msgId in _WITH_TEXT:  # its constructor takes text as bytes and keeps a str: as it is
        return (_OBJECT, msg)
    d = msg.__dict__
    return (
        _VALUES,
        h.msgId,
        h.incompat_flags,
        h.compat_flags,
        h.mlen,
        h.seq,
        h.srcSystem,
        h.srcComponent,
        tuple([d[name] for name in msg._fieldnames]),
        d.get(SOURCE_JSON_ATTR),
    )


def unpack_parts(parts: tuple[Any, ...]) -> MAVLinkMessage:
    """The pymavlink message ``pack_parts`` was given (an equal, new object)."""
    if parts[0] != _VALUES:
        return _unknown(parts[1]) if parts[0] == _FRAME else parts[1]
    _, msgid, incompat, compat, mlen, seq, sysid, compid, values, source_json = parts
    msg = mavlink.mavlink_map[msgid](*values)
    msg._header = mavlink.MAVLink_header(msgid, incompat, compat, mlen, seq, sysid, compid)
    if source_json is not None:
        setattr(msg, SOURCE_JSON_ATTR, source_json)
    return msg


def as_message(raw: Any) -> Any:
    """A pymavlink message from ``raw`` (a ``PackedMessage`` or already a message)."""
    return raw.message() if type(raw) is PackedMessage else raw


def _unknown(frame: bytes) -> MAVLinkMessage:
    from twin.adapters.mavlink.framing import FRAME_OK, FrameDecoder

    status, msg, _ = FrameDecoder().at(frame, 0, len(frame))
    if status != FRAME_OK:
        raise ValueError("a packed MAVLink frame does not decode")
    return msg


__all__ = ["SOURCE_JSON_ATTR", "PackedMessage", "as_message", "pack", "pack_parts", "unpack_parts"]
