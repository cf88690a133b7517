"""Packed MAVLink messages: what crosses a process boundary rebuilds an equal message."""

from __future__ import annotations

import pickle

import pytest

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.framing import FRAME_OK, FrameDecoder
from twin.adapters.mavlink.packed import SOURCE_JSON_ATTR, PackedMessage, as_message, pack
from twin.adapters.mavlink.schema import message_json


def _decoded(msg, sysid=7, compid=3, seq=42):
    """``msg`` packed to a frame and decoded back, as a reader would have it."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    frame = bytearray(msg.pack(mav))
    status, out, _ = FrameDecoder().at(frame, 0, len(frame))
    assert status == FRAME_OK
    return out


MESSAGES = [
    mavlink.MAVLink_attitude_message(1234, 0.1, -0.2, 3.0, 0.01, 0.02, -0.03),
    mavlink.MAVLink_highres_imu_message(
        5_000_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.0, 0.4, 1013.0, 1.0, 2.0, 25.0, 7, 1
    ),
    mavlink.MAVLink_attitude_quaternion_message(
        99, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [1, 0, 0, 0]
    ),
    mavlink.MAVLink_statustext_message(6, b"caf\xc3\xa9 \xff text", 3, 1),  # text: kept as it is
    mavlink.MAVLink_heartbeat_message(2, 12, 129, 4, 4, 3),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.get_type())
def test_a_packed_message_rebuilds_equal_after_pickling(msg):
    original = _decoded(msg)
    packed = pickle.loads(pickle.dumps(pack(original)))
    rebuilt = packed.message()
    assert rebuilt.get_type() == original.get_type()
    assert rebuilt.to_dict() == original.to_dict()
    h0, h1 = original.get_header(), rebuilt.get_header()
    assert (h1.msgId, h1.seq, h1.srcSystem, h1.srcComponent, h1.mlen) == (
        h0.msgId, h0.seq, h0.srcSystem, h0.srcComponent, h0.mlen,
    )  # fmt: skip
    assert message_json(rebuilt) == message_json(original)  # what passthrough writes


def test_the_source_json_travels_along():
    msg = _decoded(MESSAGES[0])
    setattr(msg, SOURCE_JSON_ATTR, b'{"as":"read"}')
    rebuilt = pickle.loads(pickle.dumps(pack(msg))).message()
    assert getattr(rebuilt, SOURCE_JSON_ATTR) == b'{"as":"read"}'


def test_a_frame_outside_the_dialect_travels_whole():
    frame = bytearray(_decoded(MESSAGES[0]).get_msgbuf())
    frame[7] = 0xEE  # a message id the dialect does not have (v2: bytes 7-9)
    status, unknown, _ = FrameDecoder().at(frame, 0, len(frame))
    assert status == FRAME_OK and isinstance(unknown, mavlink.MAVLink_unknown)
    rebuilt = pickle.loads(pickle.dumps(pack(unknown))).message()
    assert isinstance(rebuilt, mavlink.MAVLink_unknown)
    assert bytes(rebuilt.get_msgbuf()) == bytes(frame)
    assert rebuilt.get_srcSystem() == 7 and rebuilt.get_seq() == 42


def test_as_message_passes_messages_through_and_unpacks_packed_ones():
    msg = _decoded(MESSAGES[0])
    assert as_message(msg) is msg
    assert as_message(PackedMessage(pack(msg).parts)).to_dict() == msg.to_dict()
