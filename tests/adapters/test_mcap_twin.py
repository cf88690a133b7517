"""The MCAP sink: every twin channel read back with CRCs, validated against its schema."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
from _mcap_read import read_mcap

from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.framing import FRAME_OK, FrameDecoder
from twin.adapters.mcap import twin_channels as ch
from twin.adapters.mcap.twin_sink import PATH_TOPIC, POSE_TOPIC, SCENE_TOPIC, McapTwinSink
from twin.adapters.sources import open_source
from twin.frames import Setpoint
from twin.messages import LocalPositionNed, TruthState
from twin.operator.bspline import BSplineBasis
from twin.state import STATE_NAMES
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast, ForecastError
from twin.stream.source import Received, StreamKey

jsonschema = pytest.importorskip("jsonschema", reason="install the test extra: `jsonschema`")


def _estimate(t_ns: int) -> Estimate:
    x = np.linspace(-1.0, 1.0, 12)
    return Estimate(t_ns, x, np.diag(np.full(12, 0.04)), nis=2.5, nis_dim=6, measurement="X")


def _forecast(t0_ns: int) -> Forecast:
    basis = BSplineBasis.clamped(50, 3, 2.5)
    # a straight line in x: control points on the line give exactly that line
    ctrl = np.zeros((50, 12))
    ctrl[:, 0] = np.linspace(0.0, 2.5, 50)
    return Forecast(t0_ns, 2.5, 3, basis.knots, ctrl, ctrl[0], Setpoint((1.0, 2.0, -3.0), 0.5), "m")


def _error(t0_ns: int) -> ForecastError:
    shape = (len(ERROR_HORIZONS_S), 4)
    vs = np.full(shape, 0.25)
    vs[0, 0] = math.nan  # an unknown value must become null
    return ForecastError(t0_ns, ERROR_HORIZONS_S, vs, vs * 2, None, None, False)


def _write(path, raise_inside: bool = False):
    enc = MavlinkEncoder()
    raw = enc.pack(LocalPositionNed(1_000_000, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0)))
    key = StreamKey(1, 1, "LOCAL_POSITION_NED")
    with McapTwinSink(path, {"model_id": "m"}) as sink:
        sink.received(Received(5_000, key, None, raw, 0))
        truth = TruthState(1_000_000, tuple(float(i) for i in range(12)))
        sink.received(Received(5_001, StreamKey(0, 0, "TRUTH"), truth))
        sink.estimate(_estimate(1_000_000), 5_002)
        sink.forecast(_forecast(1_000_000), 5_003)
        sink.forecast_error(_error(1_000_000), 5_004)
        sink.note(1_000_000, 5_005, "warning", "autopilot clock reset")
        sink.stats({"status": "running", "inputs": {"messages": 1}, "x": math.nan}, 5_006)
        if raise_inside:
            raise RuntimeError("a stage crashed")
        sink.finish({"status": "complete", "forecasts": 1})


def test_every_channel_is_written_and_valid(tmp_path):
    path = tmp_path / "out.mcap"
    _write(path)
    rows, _summary, metadata = read_mcap(path)
    topics = Counter(c.topic for _, c, _, _ in rows)
    expected = {
        "/mavlink/1/1/LOCAL_POSITION_NED", "/truth/state", ch.ESTIMATE_TOPIC, ch.FORECAST_TOPIC,
        ch.BOUNDS_TOPIC, ch.ERROR_TOPIC, ch.STATS_TOPIC, POSE_TOPIC, "/viewer/tf", PATH_TOPIC,
        SCENE_TOPIC, "/viewer/log",
    }  # fmt: skip
    assert set(topics) == expected
    for schema, channel, _message, obj in rows:
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        spec = json.loads(schema.data)
        assert spec["title"] == schema.name
        jsonschema.validate(obj, spec)
        assert not jsonschema.Draft202012Validator(spec).is_valid({}), schema.name  # can fail
    assert json.loads(metadata["twin"]["summary"]) == {"status": "complete", "forecasts": 1}
    assert metadata["twin"]["model_id"] == "m"


def test_values_round_trip(tmp_path):
    path = tmp_path / "out.mcap"
    _write(path)
    rows, _, _ = read_mcap(path)
    by_topic = {c.topic: (m, obj) for _, c, m, obj in rows}
    m, est = by_topic[ch.ESTIMATE_TOPIC]
    assert m.publish_time == 1_000_000 and m.log_time == 5_002
    assert [est[n] for n in STATE_NAMES] == pytest.approx(np.linspace(-1, 1, 12).tolist())
    assert est["sigma_x"] == pytest.approx(0.2)
    _, fc = by_topic[ch.FORECAST_TOPIC]
    ctrl = np.array(fc["control_points"])
    assert ctrl.shape == (50, 12) and fc["end"]["x"] == pytest.approx(2.5)
    assert fc["setpoint"] == {"x": 1.0, "y": 2.0, "z": -3.0, "yaw": 0.5}
    _, bounds = by_topic[ch.BOUNDS_TOPIC]
    assert bounds["lower"]["x"] == 0.0 and bounds["upper"]["x"] == pytest.approx(2.5)
    _, err = by_topic[ch.ERROR_TOPIC]
    assert err["vs_estimate"]["position"]["t0_5"] is None  # NaN -> null
    assert err["cv_vs_estimate"]["velocity"]["t2_5"] == pytest.approx(0.5)
    assert err["vs_truth"] is None
    _, stats = by_topic[ch.STATS_TOPIC]
    assert stats["x"] is None
    _, path_msg = by_topic[PATH_TOPIC]
    # the path follows the spline: x goes 0 -> 2.5 m north, i.e. ENU y
    ys = [p["position"]["y"] for p in path_msg["poses"]]
    assert ys[0] == pytest.approx(0.0) and ys[-1] == pytest.approx(2.5)
    assert np.all(np.diff(ys) > 0)


def test_file_is_valid_when_the_run_crashes(tmp_path):
    path = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError):
        _write(path, raise_inside=True)
    rows, _, metadata = read_mcap(path)
    assert len(rows) > 0
    assert json.loads(metadata["twin"]["summary"]) == {"status": "unfinished"}


def test_passthrough_and_viewer_can_be_left_out(tmp_path):
    path = tmp_path / "out.mcap"
    enc = MavlinkEncoder()
    raw = enc.pack(LocalPositionNed(1_000_000, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0)))
    with McapTwinSink(path, passthrough=False, viewer=False) as sink:
        sink.received(Received(5_000, StreamKey(1, 1, "LOCAL_POSITION_NED"), None, raw))
        sink.estimate(_estimate(1_000_000), 5_002)
        sink.forecast(_forecast(1_000_000), 5_003)
    rows, _, _ = read_mcap(path)
    assert {c.topic for _, c, _, _ in rows} == {
        ch.ESTIMATE_TOPIC, ch.FORECAST_TOPIC, ch.BOUNDS_TOPIC
    }  # fmt: skip


def test_passthrough_keeps_frames_outside_the_dialect_whole(tmp_path):
    # ArduPilot's SIMSTATE (id 164), not in the common dialect: no CRC check, any two bytes do
    frame = bytes([0xFD, 42, 0, 0, 17, 1, 1, 164, 0, 0]) + bytes(range(42)) + b"\x12\x34"
    status, raw, _ = FrameDecoder().at(frame, 0, len(frame))
    assert status == FRAME_OK and raw.get_type() == "UNKNOWN_164"
    path = tmp_path / "out.mcap"
    with McapTwinSink(path, viewer=False) as sink:
        sink.received(Received(5_000, StreamKey(1, 1, "UNKNOWN_164"), None, raw, 17))
        sink.estimate(_estimate(1_000_000), 5_002)
        sink.finish({"status": "complete"})
    rows, _, _ = read_mcap(path)
    (row,) = [r for r in rows if r[1].topic == "/mavlink/1/1/UNKNOWN_164"]
    assert row[0].name == "mavlink.UNKNOWN" and row[2].sequence == 17
    with open_source(path) as source:  # a twin output is a valid input: the frame comes back
        (item,) = list(source)
    assert bytes(item.raw.get_msgbuf()) == frame
    assert (item.arrival_ns, item.key, item.seq) == (5_000, StreamKey(1, 1, "UNKNOWN_164"), 17)


def _compact(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _same_json_values(a, b) -> bool:
    """Equal JSON values, floats to the bit (-0.0 is not 0.0)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same_json_values(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same_json_values(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _odd_forecast(rng, t0_ns: int) -> Forecast:
    fc = _forecast(t0_ns)
    ctrl = rng.standard_normal((50, 12)) * 10.0 ** rng.integers(-9, 3, (50, 12))
    ctrl[0, :3] = (-1e-9, 0.0, -0.0)  # rounds to -0.0, stays 0.0, stays -0.0
    return Forecast(t0_ns, 2.5, 3, fc.knots, ctrl, ctrl[0], Setpoint((1, 2.5, -3.0), 0), "m")


def test_direct_json_builders_write_what_json_dumps_writes_for_the_dicts():
    rng = np.random.default_rng(2)
    for k in range(40):
        x = rng.standard_normal(12) * 10.0 ** rng.integers(-8, 6, 12)
        P = np.diag(rng.uniform(0, 2, 12))
        nis = math.nan if k % 3 == 0 else float(rng.uniform(0, 9))
        est = Estimate(
            k * 1000, x, P, nis=nis, nis_dim=k % 7, measurement="Att\\itude", accepted=k % 2
        )
        assert ch.estimate_json(est) == _compact(ch.estimate_message(est))
        fc = _odd_forecast(rng, k * 1000)
        assert ch.bounds_json(fc) == _compact(ch.bounds_message(fc))
        # control points are rounded to 1e-7: written with fixed decimals, the same numbers
        assert _same_json_values(json.loads(ch.forecast_json(fc)), ch.forecast_message(fc))
        err = _error(k * 1000)
        if k % 2:
            err = ForecastError(k, ERROR_HORIZONS_S, *(rng.uniform(0, 1, (5, 4)) for _ in range(4)),
                                setpoint_changed=True, setpoint_stale=bool(k % 4 == 1))  # fmt: skip
        assert ch.error_json(err) == _compact(ch.error_message(err))
    # a non-finite state in an estimate is null, as in the dict
    bad = Estimate(1, np.full(12, math.inf), np.eye(12))
    assert json.loads(ch.estimate_json(bad))["x"] is None
    assert ch.estimate_json(bad) == _compact(ch.estimate_message(bad))
    # NaN control points are a bug, refused as before
    broken = _forecast(0)
    broken.control_points[3, 4] = math.nan
    with pytest.raises(ValueError):
        ch.forecast_json(broken)


def test_the_sink_output_holds_the_values_of_the_dict_builders(tmp_path):
    """Every twin and viewer message the sink writes reads back as its dict builder's value."""
    from twin.adapters.mcap import foxglove_schemas as fox

    rng = np.random.default_rng(3)
    path = tmp_path / "out.mcap"
    estimates = [_estimate(1_000_000 + k) for k in range(3)]
    forecasts = [_odd_forecast(rng, 2_000_000 + k) for k in range(3)]
    with McapTwinSink(path) as sink:
        for e in estimates:
            sink.estimate(e, 7)
        for f in forecasts:
            sink.forecast(f, 8)
    rows, _, _ = read_mcap(path)
    got = {}
    for _, c, _, obj in rows:
        got.setdefault(c.topic, []).append(obj)
    for e, pose, tf, msg in zip(estimates, got[POSE_TOPIC], got["/viewer/tf"],
                                got[ch.ESTIMATE_TOPIC], strict=True):  # fmt: skip
        x = np.asarray(e.x, dtype=float)
        assert _same_json_values(pose, json.loads(_compact(fox.pose_in_frame(e.t_ns, x))))
        assert _same_json_values(tf, json.loads(_compact(fox.frame_transform(e.t_ns, x))))
        assert _same_json_values(msg, json.loads(_compact(ch.estimate_message(e))))
    for f, fc_msg, path_msg, scene in zip(forecasts, got[ch.FORECAST_TOPIC], got[PATH_TOPIC],
                                          got[SCENE_TOPIC], strict=True):  # fmt: skip
        states = sink._path(f)
        assert _same_json_values(fc_msg, ch.forecast_message(f))
        assert _same_json_values(path_msg, fox.poses_in_frame(f.t0_ns, states))
        assert _same_json_values(scene, fox.forecast_scene(f.t0_ns, states[:, :3], f.horizon_s))
