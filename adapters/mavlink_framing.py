"""MAVLink framing: bytes → pymavlink messages (common dialect), re-syncing on damage.

``FrameDecoder`` decodes the one MAVLink 1 or 2 frame at a given offset and says whether it is
whole, cut off, failing its CRC or no frame at all; ``StreamFramer`` splits a byte stream (TCP)
or datagrams (UDP) into messages with it, skipping garbage and counting what it skipped in a
``SourceStats`` (``bad_bytes``, ``bad_crc``). A frame of a message outside the dialect cannot be
CRC-checked: it comes back as pymavlink's ``MAVLink_unknown`` with its header filled in.
"""

from __future__ import annotations

import mmap
import re
import struct
from typing import Any, Final

from twin.adapters._pymavlink import MAVLinkMessage, mavlink
from twin.source import SourceStats

STX_V1: Final = mavlink.PROTOCOL_MARKER_V1
STX_V2: Final = mavlink.PROTOCOL_MARKER_V2
STX_PATTERN: Final = re.compile(rb"[\xfd\xfe]")
_V2_HEADER: Final = struct.Struct("<BBBBBBBHB")
_V1_HEADER: Final = struct.Struct("<BBBBBB")

#: ``FrameDecoder.at``'s status: a whole frame; cut off (more bytes due); failing its CRC; no frame.
FRAME_OK, FRAME_INCOMPLETE, FRAME_BAD_CRC, FRAME_BAD = range(4)


class FrameDecoder:
    """Decodes one MAVLink 1 or 2 frame at a time with pymavlink (common dialect).

    ``at(buf, start, end)`` → ``(status, message, length)``: a known message passes its CRC; a
    message outside the dialect (its CRC cannot be checked) comes back as pymavlink's
    ``MAVLink_unknown`` with its header filled in, so ``get_srcSystem()`` / ``get_seq()`` work.
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)

    def at(self, buf: bytes | mmap.mmap, start: int, end: int) -> tuple[int, Any, int]:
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
    "STX_PATTERN",
    "STX_V1",
    "STX_V2",
    "FrameDecoder",
    "StreamFramer",
]
