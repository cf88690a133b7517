"""Random messages of every common-dialect type, and frames of them built by hand, for the tests
that compare a decoder against pymavlink's (``test_mavlink_framing``, ``test_mcap_source``)."""

from __future__ import annotations

import random
import struct
from typing import Any

from twin.adapters.mavlink._pymavlink import MAVLinkMessage, mavlink
from twin.adapters.mavlink.schema import INTEGER_RANGES

#: every message class of the common dialect, by id
ALL_CLASSES: list[type[MAVLinkMessage]] = [
    mavlink.mavlink_map[i] for i in sorted(mavlink.mavlink_map)
]


def _scalar(ctype: str, rng: random.Random) -> Any:
    """Any value of a MAVLink scalar type: floats from random bits (NaN, infinities and
    subnormals included), integers over their whole range, now and then zero."""
    if rng.random() < 0.2:
        return 0.0 if ctype in ("float", "double") else 0
    if ctype == "float":
        return struct.unpack("<f", rng.randbytes(4))[0]
    if ctype == "double":
        return struct.unpack("<d", rng.randbytes(8))[0]
    lo, hi = INTEGER_RANGES[ctype]
    return rng.randint(lo, hi)


def _text(length: int, rng: random.Random) -> bytes:
    """Bytes for a char array: any bytes, NULs inside and at the end included."""
    return bytes(rng.choice((0, 0, 65, 97, 200, 255)) for _ in range(rng.randint(0, length)))


def random_message(cls: type[MAVLinkMessage], rng: random.Random) -> MAVLinkMessage:
    """A message of ``cls`` with random field values; half of the time its last fields (in
    the constructor's order) are zero, so that MAVLink 2 cuts the payload's trailing zeros."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    zero_from = rng.randint(0, len(cls.fieldnames)) if rng.random() < 0.5 else len(cls.fieldnames)
    args: list[Any] = []
    for i, (name, ctype) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
        n = lengths[name]
        if ctype == "char":
            args.append(_text(max(n, 1), rng) if i < zero_from else b"")
        elif n:
            args.append([_scalar(ctype, rng) if i < zero_from else 0 for _ in range(n)])
        else:
            args.append(_scalar(ctype, rng) if i < zero_from else 0)
    return cls(*args)


def frame(
    msg_id: int,
    payload: bytes,
    *,
    v1: bool = False,
    seq: int = 0,
    sysid: int = 1,
    compid: int = 1,
) -> bytes:
    """A MAVLink 1 or 2 frame of ``payload`` (any length, cut or padded as the test likes) with
    a good CRC (the dialect's CRC extra for ``msg_id``)."""
    if v1:
        header = struct.pack(
            "<BBBBBB", mavlink.PROTOCOL_MARKER_V1, len(payload), seq, sysid, compid, msg_id
        )
    else:
        header = struct.pack(
            "<BBBBBBBHB",
            mavlink.PROTOCOL_MARKER_V2,
            len(payload),
            0,
            0,
            seq,
            sysid,
            compid,
            msg_id & 0xFFFF,
            msg_id >> 16,
        )
    crc = mavlink.x25crc(header[1:] + payload)
    crc.accumulate(bytes([mavlink.mavlink_map[msg_id].crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def payload_of(packed: bytes) -> bytes:
    """The payload of a whole unsigned MAVLink 1 or 2 frame."""
    start = 10 if packed[0] == mavlink.PROTOCOL_MARKER_V2 else 6
    return packed[start : start + packed[1]]


def same_message(got: MAVLinkMessage, want: MAVLinkMessage) -> None:
    """``got`` is what pymavlink made: the same class, the same attributes in the same order,
    with the same values (repr: exact floats, NaN as nan, bytes apart from bytearray)."""
    assert type(got) is type(want)
    assert list(vars(got)) == list(vars(want))
    for name, value in vars(want).items():
        if name == "_header":
            assert vars(got._header) == vars(value)
        else:
            assert repr(getattr(got, name)) == repr(value), (want.get_type(), name)
