"""MAVLink framing without sockets: ``FrameDecoder`` on one frame, ``StreamFramer`` on streams
cut anywhere and on datagrams, with garbage, bad CRCs and frames outside the dialect; the
decoder's own decoding (``MessagePlan``) against pymavlink's ``decode`` on every message type."""

from __future__ import annotations

import random

import pytest
from _random_mavlink import ALL_CLASSES, frame, payload_of, random_message, same_message

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.framing import (
    FRAME_BAD,
    FRAME_BAD_CRC,
    FRAME_INCOMPLETE,
    FRAME_OK,
    PLANS_ENABLED,
    FrameDecoder,
    StreamFramer,
    message_plan,
)
from twin.messages import Attitude
from twin.stream.source import SourceStats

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


# -- the decoder's own decoding against pymavlink's ---------------------------------------------


def _pymavlink(data: bytes) -> tuple[int, mavlink.MAVLink_message | None]:
    """What pymavlink's own ``decode`` makes of one whole frame: (status, message)."""
    try:
        return FRAME_OK, mavlink.MAVLink(None).decode(bytearray(data))
    except mavlink.MAVError as exc:
        return (FRAME_BAD_CRC if "CRC" in exc.message else FRAME_BAD), None


def _planned(data: bytes, monkeypatch: pytest.MonkeyPatch) -> tuple[int, object, int]:
    """``FrameDecoder.at`` on ``data`` inside other bytes, pymavlink's ``decode`` barred (so
    the plans must decode it)."""
    dec = FrameDecoder()
    monkeypatch.setattr(dec._mav, "decode", lambda _: pytest.fail("pymavlink decoded it"))
    buf = b"\x00\xfd" + data + b"\xfe\x00"
    return dec.at(buf, 2, len(buf) - 2)


def _frames_of(cls: type, rng: random.Random) -> list[bytes]:
    """Frames of one message type: pymavlink's own (MAVLink 2, trailing zeros cut; MAVLink 1
    for ids below 256), and by hand with the payload cut anywhere (zero padding), longer than
    the dialect's (extensions it does not know), and as MAVLink 1 without the extensions."""
    mav = mavlink.MAVLink(None, srcSystem=rng.randint(0, 255), srcComponent=rng.randint(0, 255))
    mav.seq = rng.randint(0, 255)
    msg = random_message(cls, rng)
    out = [msg.pack(mav)]
    full = payload_of(out[0]) + bytes(cls.unpacker.size)
    full = full[: cls.unpacker.size]
    if cls.id < 256:
        out.append(msg.pack(mav, force_mavlink1=True))
        out.append(frame(cls.id, full[: rng.randint(0, len(full))], v1=True, seq=7))
    for _ in range(3):
        out.append(frame(cls.id, full[: rng.randint(0, len(full))], seq=rng.randint(0, 255)))
    if len(full) < 255:
        out.append(frame(cls.id, full + rng.randbytes(rng.randint(1, 255 - len(full)))))
    return out


@pytest.mark.skipif(
    not PLANS_ENABLED, reason="no fastcrc, or MAVLINK_IGNORE_CRC: pymavlink decodes"
)
@pytest.mark.parametrize("cls", ALL_CLASSES, ids=lambda c: c.msgname)
def test_plans_decode_every_message_as_pymavlink_does(cls, monkeypatch):
    rng = random.Random(cls.id)
    assert message_plan(cls.id) is not None
    for _ in range(4):
        for data in _frames_of(cls, rng):
            want_status, want = _pymavlink(data)
            assert want_status == FRAME_OK
            status, got, length = _planned(data, monkeypatch)
            assert (status, length) == (FRAME_OK, len(data))
            same_message(got, want)
            assert got._msgbuf == bytearray(data) and type(got._msgbuf) is bytearray


@pytest.mark.skipif(
    not PLANS_ENABLED, reason="no fastcrc, or MAVLINK_IGNORE_CRC: pymavlink decodes"
)
def test_plans_reject_a_bad_crc_anywhere_in_the_frame(monkeypatch):
    rng = random.Random(1)
    checked = 0
    for cls in ALL_CLASSES * 3:
        data = bytearray(random_message(cls, rng).pack(mavlink.MAVLink(None)))
        data[rng.randrange(1, len(data))] ^= 1 << rng.randrange(8)
        if (
            data[1] + 12 != len(data)
            or data[2]
            or message_plan(int.from_bytes(data[7:10], "little")) is None
        ):
            continue  # the length, the flags or the id changed to no message of the dialect
        assert _pymavlink(bytes(data)) == (FRAME_BAD_CRC, None)
        assert _planned(bytes(data), monkeypatch) == (FRAME_BAD_CRC, None, len(data))
        checked += 1
    assert checked > len(ALL_CLASSES)


def test_signed_unknown_and_plain_decoding_agree_with_pymavlink():
    rng = random.Random(2)
    signer = mavlink.MAVLink(None, srcSystem=3, srcComponent=4)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    for cls in ALL_CLASSES[::7]:
        signed = random_message(cls, rng).pack(signer)
        assert signed[2] == mavlink.MAVLINK_IFLAG_SIGNED
        for dec in (FrameDecoder(), FrameDecoder(use_plans=False)):
            status, got, length = dec.at(signed, 0, len(signed))
            assert (status, length) == (FRAME_OK, len(signed))
            same_message(got, _pymavlink(signed)[1])
    for data in (UNKNOWN, _frames(1)[0]):
        got = [FrameDecoder(use_plans=use).at(data, 0, len(data)) for use in (True, False)]
        assert got[0][0] == got[1][0] == FRAME_OK and got[0][2] == got[1][2]
        same_message(got[0][1], got[1][1])
