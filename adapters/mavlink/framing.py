"""MAVLink framing: bytes → pymavlink messages (common dialect), re-syncing on damage.

``FrameDecoder`` decodes the one MAVLink 1 or 2 frame at a given offset and says whether it is
whole, cut off, failing its CRC or no frame at all; ``StreamFramer`` splits a byte stream (TCP)
or datagrams (UDP) into messages with it, skipping garbage and counting what it skipped in a
``SourceStats`` (``bad_bytes``, ``bad_crc``). A frame of a message outside the dialect cannot be
CRC-checked: it comes back as pymavlink's ``MAVLink_unknown`` with its header filled in.

A frame of a dialect message is decoded by a ``MessagePlan`` worked out once per message id
(its CRC extra, payload ``Struct``, field order, arrays and strings): the same message object
pymavlink's ``MAVLink.decode`` makes (class, field values, ``_header``, ``_msgbuf``,
``_payload``, ``_crc``), at less than half its cost. Signed frames and frames outside the dialect
go through pymavlink's ``decode`` itself.
"""

from __future__ import annotations

import mmap
import operator
import re
import struct
from collections.abc import Callable
from typing import Any, Final

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.stream.source import SourceStats

STX_V1: Final = mavlink.PROTOCOL_MARKER_V1
STX_V2: Final = mavlink.PROTOCOL_MARKER_V2
STX_PATTERN: Final = re.compile(rb"[\xfd\xfe]")
_V2_HEADER: Final = struct.Struct("<BBBBBBBHB")
_V1_HEADER: Final = struct.Struct("<BBBBBB")

#: ``FrameDecoder.at``'s status: a whole frame; cut off (more bytes due); failing its CRC; no frame.
FRAME_OK, FRAME_INCOMPLETE, FRAME_BAD_CRC, FRAME_BAD = range(4)


#: pymavlink's CRC-16/MCRF4XX (from fastcrc), or None where it runs its pure-Python CRC.
_MCRF4XX: Final[Callable[[bytes | bytearray, int], int] | None] = getattr(mavlink, "mcrf4xx", None)
#: Whether ``MessagePlan`` decodes frames (else pymavlink's ``decode`` does, as it always may).
PLANS_ENABLED: Final = _MCRF4XX is not None and not mavlink.MAVLINK_IGNORE_CRC


class MessagePlan:
    """How pymavlink's ``MAVLink.decode`` turns one message type's payload into its message,
    worked out once: ``message(frame, ...)`` is that message, or None when the CRC fails.

    pymavlink unpacks the payload (zero-padded to the ``Struct``'s size when a MAVLink 2
    sender cut its trailing zeros; cut to that size when longer) in wire order, puts the values
    in the constructor's order, makes lists of arrays and strips char arrays of NULs."""

    __slots__ = ("chars", "cls", "crc_extra", "direct", "lists", "pick", "size", "unpacker")

    def __init__(self, cls: type[MAVLinkMessage]) -> None:
        self.cls = cls
        self.crc_extra = bytes([cls.crc_extra])
        self.unpacker: struct.Struct = cls.unpacker
        self.size: int = cls.unpacker.size
        kinds = self.unpacker.unpack(bytes(self.size))  # which wire values are bytes
        lengths = cls.lengths
        getters: list[int | slice] = []
        lists: list[int] = []
        chars: list[int] = []
        for i, order in enumerate(cls.orders):
            tip, n = sum(lengths[:order]), lengths[order]
            if isinstance(kinds[tip], bytes):
                getters.append(tip)
                chars.append(i)
            elif n == 1:
                getters.append(tip)
            else:
                getters.append(slice(tip, tip + n))
                lists.append(i)
        self.lists = tuple(lists)
        self.chars = tuple(chars)
        #: the unpacked tuple is already the constructor's arguments
        self.direct = not chars and getters == list(range(len(kinds)))
        if len(getters) > 1:
            self.pick: Callable[[tuple[Any, ...]], Any] = operator.itemgetter(*getters)
        else:
            only = getters[0]
            self.pick = lambda values: (values[only],)

    def message(
        self, frame: bytearray, header: mavlink.MAVLink_header, header_len: int
    ) -> MAVLinkMessage | None:
        """The message of an unsigned ``frame`` (its whole bytes; ``header`` already read from
        it), or None when its CRC fails."""
        assert _MCRF4XX is not None
        length = len(frame)
        crc = _MCRF4XX(self.crc_extra, _MCRF4XX(frame[1 : length - 2], 0xFFFF))
        frame_crc = frame[length - 2] | frame[length - 1] << 8
        if crc != frame_crc:
            return None
        mlen = header.mlen
        if mlen >= self.size:
            values = self.unpacker.unpack_from(frame, header_len)
        else:
            payload = frame[header_len : header_len + mlen] + bytes(self.size - mlen)
            values = self.unpacker.unpack(payload)
        if self.direct:
            args = values
        else:
            args = self.pick(values)
            if self.lists or self.chars:
                args = list(args)
                for i in self.lists:
                    args[i] = list(args[i])
                for i in self.chars:
                    args[i] = args[i].rstrip(b"\x00")
        msg = self.cls(*args)  # its _signed is False already, as pymavlink leaves it here
        msg._msgbuf = frame
        msg._payload = frame[6 : length - 2]  # pymavlink's slice, for MAVLink 1 and 2 alike
        msg._crc = frame_crc
        msg._header = header
        return msg


_PLANS: dict[int, MessagePlan] = {}


def message_plan(msg_id: int) -> MessagePlan | None:
    """The plan of a common-dialect message id (made on first use), or None outside it."""
    plan = _PLANS.get(msg_id)
    if plan is None:
        cls = mavlink.mavlink_map.get(msg_id)
        if cls is None:
            return None
        plan = _PLANS[msg_id] = MessagePlan(cls)
    return plan


class FrameDecoder:
    """Decodes one MAVLink 1 or 2 frame at a time, as pymavlink does (common dialect).

    ``at(buf, start, end)`` → ``(status, message, length)``: a known message passes its CRC; a
    message outside the dialect (its CRC cannot be checked) comes back as pymavlink's
    ``MAVLink_unknown`` with its header filled in, so ``get_srcSystem()`` / ``get_seq()`` work.
    ``use_plans=False``: every frame through pymavlink's ``decode`` (for comparisons).
    """

    def __init__(self, use_plans: bool = True) -> None:
        self._mav = mavlink.MAVLink(None)
        self._use_plans = use_plans and PLANS_ENABLED

    def at(self, buf: bytes | bytearray | mmap.mmap, start: int, end: int) -> tuple[int, Any, int]:
        """The frame at ``buf[start:]`` (``end``: where the data ends): see the class doc."""
        if end - start < 3:
            return FRAME_INCOMPLETE, None, 0
        stx, payload_len, flags = buf[start], buf[start + 1], buf[start + 2]
        if stx == STX_V2:
            if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return FRAME_BAD, None, 0
            length = 12 + payload_len + (13 if flags & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif stx == STX_V1:
            length = 8 + payload_len
        else:
            return FRAME_BAD, None, 0
        if end - start < length:
            return FRAME_INCOMPLETE, None, length
        frame = bytearray(buf[start : start + length])
        # unsigned frames by their plans (the third byte of a MAVLink 1 frame is its seq)
        if self._use_plans and (stx == STX_V1 or not flags):
            if stx == STX_V2:
                _, mlen, incompat, compat, seq, sysid, compid, lo, hi = _V2_HEADER.unpack_from(
                    frame
                )
                msg_id, header_len = lo | hi << 16, 10
            else:
                _, mlen, seq, sysid, compid, msg_id = _V1_HEADER.unpack_from(frame)
                incompat = compat = 0
                header_len = 6
            plan = message_plan(msg_id)
            if plan is not None:
                header = mavlink.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)
                msg = plan.message(frame, header, header_len)
                if msg is None:
                    return FRAME_BAD_CRC, None, length
                return FRAME_OK, msg, length
        try:
            msg = self._mav.decode(frame)
        except mavlink.MAVError as exc:
            return (FRAME_BAD_CRC if "CRC" in exc.message else FRAME_BAD), None, length
        if isinstance(msg, mavlink.MAVLink_unknown):
            _fill_unknown_header(msg, frame)
        return FRAME_OK, msg, length


def _fill_unknown_header(msg: MAVLinkMessage, frame: bytearray) -> None:
    if frame[0] == STX_V2:
        _, mlen, incompat, compat, seq, sysid, compid, lo, hi = _V2_HEADER.unpack_from(frame)
        msg_id = lo | hi << 16
    else:
        _, mlen, seq, sysid, compid, msg_id = _V1_HEADER.unpack_from(frame)
        incompat = compat = 0
    msg._header = mavlink.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)


class StreamFramer:
    """Splits a byte stream (TCP) or datagrams (UDP) into MAVLink messages, re-syncing on
    garbage: bytes that are not part of a frame are counted ``bad_bytes``; a frame that fails
    its CRC where a frame was due (right after a good one, or at a datagram's start) is counted
    ``bad_crc``. A frame of an unknown type (no CRC check possible) is accepted only when what
    follows it is another frame's start or the end of the data."""

    def __init__(self, stats: SourceStats) -> None:
        self.stats = stats
        self._frames = FrameDecoder()
        self._buf = bytearray()
        self._in_sync = True

    def feed(self, data: bytes, *, datagram: bool = False) -> list[MAVLinkMessage]:
        """The messages completed by ``data``. ``datagram``: ``data`` is a whole UDP datagram
        (frames never span datagrams: what is left at its end is counted bad)."""
        if datagram:
            self._buf = bytearray(data)
            self._in_sync = True
        else:
            self._buf += data
        out: list[MAVLinkMessage] = []
        buf, pos, end = self._buf, 0, len(self._buf)
        while pos < end:
            if buf[pos] not in (STX_V1, STX_V2):
                match = STX_PATTERN.search(buf, pos)
                nxt = end if match is None else match.start()
                self.stats.bad_bytes += nxt - pos
                pos, self._in_sync = nxt, False
                continue
            status, msg, length = self._frames.at(buf, pos, end)
            if status == FRAME_INCOMPLETE and not datagram:
                break
            if status == FRAME_OK and isinstance(msg, mavlink.MAVLink_unknown):
                after = pos + length
                if after < end and buf[after] not in (STX_V1, STX_V2):
                    status = FRAME_BAD
            if status == FRAME_OK:
                out.append(msg)
                pos += length
                self._in_sync = True
                continue
            if status == FRAME_BAD_CRC and self._in_sync:
                self.stats.bad_crc += 1
            self.stats.bad_bytes += 1
            pos += 1
            self._in_sync = False
        if datagram:
            self.stats.bad_bytes += end - pos
            pos = end
        del self._buf[:pos]
        return out

    def finish(self) -> None:
        """End of stream: what is left over was not a frame."""
        self.stats.bad_bytes += len(self._buf)
        self._buf.clear()


__all__ = [
    "FRAME_BAD",
    "FRAME_BAD_CRC",
    "FRAME_INCOMPLETE",
    "FRAME_OK",
    "PLANS_ENABLED",
    "STX_PATTERN",
    "STX_V1",
    "STX_V2",
    "FrameDecoder",
    "MessagePlan",
    "StreamFramer",
    "message_plan",
]
