"""Onboard-log messages (``OnboardMessage``) through the MCAP writer and across processes."""

from __future__ import annotations

import json
import math
import pickle

import jsonschema
import pytest
from _mcap_read import read_mcap

from twin.adapters.mavlink.packed import PackedMessage, pack_parts
from twin.adapters.mcap.mavlink_channels import McapMavlinkWriter, onboard_schema
from twin.adapters.onboard import OnboardMessage
from twin.adapters.workers.process_sink import passthrough_call


def _att(t_us: int, roll: float) -> OnboardMessage:
    fields = {"TimeUS": t_us, "Roll": roll, "Pitch": -1.5, "Mode": "AUTO", "q": [1.0, 0.0]}
    return OnboardMessage("/dataflash/ATT", "dataflash.ATT", t_us * 1000, fields)


def test_onboard_messages_round_trip_through_mcap_as_strict_json(tmp_path) -> None:
    path = tmp_path / "onboard.mcap"
    with McapMavlinkWriter(path) as out:
        out.write(_att(1_000, 2.5), 1_000_000)
        out.write(_att(2_000, math.nan), 2_000_000)
        out.write(PackedMessage(pack_parts(_att(3_000, 0.5))), 3_000_000)
    rows, _, _ = read_mcap(path)
    assert [c.topic for _, c, _, _ in rows] == ["/dataflash/ATT"] * 3
    assert [m.publish_time for _, _, m, _ in rows] == [1_000_000, 2_000_000, 3_000_000]
    decoded = [d for *_, d in rows]
    assert [d["Roll"] for d in decoded] == [2.5, None, 0.5]
    for _, _, m, _ in rows:  # strict JSON: no NaN token
        json.loads(m.data, parse_constant=lambda tok: pytest.fail(f"non-strict JSON {tok}"))
    schema = json.loads(rows[0][0].data)
    assert rows[0][0].name == "dataflash.ATT" and schema["title"] == "dataflash.ATT"
    for d in decoded:
        jsonschema.validate(d, schema)


def test_the_onboard_schema_requires_every_field() -> None:
    schema = onboard_schema("ulog.vehicle_attitude", {"timestamp": 1, "q": [1.0, 0.0]})
    jsonschema.validate({"timestamp": 5, "q": [0.5]}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"timestamp": 5}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"timestamp": "x", "q": []}, schema)


def test_onboard_messages_cross_the_worker_pipes_whole() -> None:
    msg = _att(7, 1.0)
    call = passthrough_call(None, msg, 7_000)
    assert call is not None
    again = pickle.loads(pickle.dumps(call))
    assert PackedMessage(again[2]).message() == msg


def test_passthrough_json_is_strict_even_when_the_input_was_not(tmp_path) -> None:
    """An input MCAP whose JSON holds NaN / Infinity tokens: the output has null there (strict
    JSON readers refuse the tokens); other messages pass byte for byte."""
    from twin.adapters.mcap.mavlink_channels import strict_json

    loose = b'{"time_boot_ms":5,"roll":NaN,"pitch":-Infinity,"yaw":0.5,"text":"NaN ok"}'
    strict = strict_json(loose)
    assert json.loads(strict) == {
        "time_boot_ms": 5,
        "roll": None,
        "pitch": None,
        "yaw": 0.5,
        "text": "NaN ok",
    }
    json.loads(strict, parse_constant=lambda tok: pytest.fail(f"non-strict JSON {tok}"))
    plain = b'{"time_boot_ms":5,"roll":0.1}'
    assert strict_json(plain) is plain
    path = tmp_path / "out.mcap"
    with McapMavlinkWriter(path) as out:
        out.write_encoded(1, 1, "ATTITUDE", 3, loose, 1_000, 5_000_000)
    rows, _, _ = read_mcap(path)
    (only,) = rows
    assert only[3]["roll"] is None and only[3]["yaw"] == 0.5
