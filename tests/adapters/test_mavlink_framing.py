"""MAVLink framing without sockets: ``FrameDecoder`` on one frame, ``StreamFramer`` on streams
cut anywhere and on datagrams, with garbage, bad CRCs and frames outside the dialect."""

from __future__ import annotations

from twin.adapters._pymavlink import mavlink
from twin.adapters.mavlink_encode import MavlinkEncoder
from twin.adapters.mavlink_framing import (
    FRAME_BAD,
    FRAME_BAD_CRC,
    FRAME_INCOMPLETE,
    FRAME_OK,
    FrameDecoder,
    StreamFramer,
)
from twin.messages import Attitude
from twin.source import SourceStats

#: ArduPilot's SIMSTATE (id 164), outside the common dialect: no CRC check, any two bytes do.
UNKNOWN = bytes([0xFD, 4, 0, 0, 3, 1, 1, 164, 0, 0]) + b"\x01\x02\x03\x04" + b"\x12\x34"


def _frames(n: int) -> list[bytes]:
    enc = MavlinkEncoder(1, 1)
    return [
        enc.frame(Attitude(1_000_000 * (k + 1), (0.01 * k, 0.0, 0.0), (0.0, 0.0, 0.0)))
        for k in range(n)
    ]


def test_frame_decoder_tells_whole_cut_damaged_and_foreign_frames():
    (frame,) = _frames(1)
    dec = FrameDecoder()
    status, msg, length = dec.at(frame, 0, len(frame))
    assert (status, msg.get_type(), length) == (FRAME_OK, "ATTITUDE", len(frame))
    assert dec.at(frame, 0, len(frame) - 1) == (FRAME_INCOMPLETE, None, len(frame))
    assert dec.at(frame, 0, 2) == (FRAME_INCOMPLETE, None, 0)
    damaged = frame[:-1] + bytes([frame[-1] ^ 0x5A])
    assert dec.at(damaged, 0, len(damaged)) == (FRAME_BAD_CRC, None, len(frame))
    assert dec.at(b"\x00" + frame, 0, len(frame) + 1)[0] == FRAME_BAD
    bad_flags = frame[:2] + b"\x80" + frame[3:]  # an incompat flag MAVLink does not define
    assert dec.at(bad_flags, 0, len(bad_flags))[0] == FRAME_BAD
    status, msg, length = dec.at(UNKNOWN, 0, len(UNKNOWN))
    assert (status, length) == (FRAME_OK, len(UNKNOWN))
    assert isinstance(msg, mavlink.MAVLink_unknown)
    assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()) == (1, 1, 3)


def test_a_stream_cut_anywhere_gives_the_same_messages():
    frames = _frames(5)
    blob = b"".join([frames[0], b"\x00garbage", *frames[1:3], UNKNOWN, *frames[3:]])
    for step in (1, 2, 7, 50, len(blob)):
        stats = SourceStats()
        framer = StreamFramer(stats)
        got = []
        for pos in range(0, len(blob), step):
            got += framer.feed(blob[pos : pos + step])
        framer.finish()
        assert [m.get_type() for m in got] == ["ATTITUDE"] * 3 + ["UNKNOWN_164"] + ["ATTITUDE"] * 2
        assert (stats.bad_bytes, stats.bad_crc) == (len(b"\x00garbage"), 0), step


def test_bad_crc_after_a_good_frame_is_counted_and_skipped():
    a, b, c = _frames(3)
    damaged = b[:-1] + bytes([b[-1] ^ 0x5A])
    stats = SourceStats()
    framer = StreamFramer(stats)
    got = framer.feed(a + damaged + c + c[:5])
    assert len(got) == 2
    assert (stats.bad_crc, stats.bad_bytes) == (1, len(b))
    framer.finish()  # the cut-off frame at the end was never whole
    assert stats.bad_bytes == len(b) + 5


def test_datagrams_never_carry_frames_over():
    a, b = _frames(2)
    stats = SourceStats()
    framer = StreamFramer(stats)
    assert len(framer.feed(a + b[:-3], datagram=True)) == 1
    assert stats.bad_bytes == len(b) - 3
    assert len(framer.feed(b, datagram=True)) == 1  # the next datagram starts afresh
    # a frame outside the dialect followed by something that is no frame: not accepted
    assert framer.feed(UNKNOWN + b"\x00\x01", datagram=True) == []
    assert stats.bad_bytes == len(b) - 3 + len(UNKNOWN) + 2
