"""``--viewer-encoding protobuf``: the viewer channels as Foxglove protobuf, decoded here
independently (the ``protobuf`` package, from the FileDescriptorSet in each schema record) and
held equal, message by message, to the JSON of the same run."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from twin.adapters.mcap import foxglove_schemas as fox

pytest.importorskip("foxglove", reason="the viewer extra: pip install 'twin[viewer]'")
pytest.importorskip("google.protobuf", reason="the test extra: protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from twin.adapters.mcap.foxglove_protobuf import ProtobufEncoder

_WRAPPED_TIMES = ("google.protobuf.Timestamp", "google.protobuf.Duration")


def decoder(schema_name: str, schema_data: bytes) -> Any:
    """The protobuf message class of ``schema_name`` from its serialised FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def as_dict(msg: Any) -> Any:
    """A decoded message in the JSON layout: times as {sec, nsec}, enums as their numbers,
    unset message fields as None."""
    if msg.DESCRIPTOR.full_name in _WRAPPED_TIMES:
        return {"sec": msg.seconds, "nsec": msg.nanos}
    out: dict[str, Any] = {}
    for field in msg.DESCRIPTOR.fields:
        value = getattr(msg, field.name)
        is_message = field.message_type is not None
        if field.is_repeated:
            out[field.name] = [as_dict(v) for v in value] if is_message else list(value)
        elif is_message:
            out[field.name] = as_dict(value) if msg.HasField(field.name) else None
        else:
            out[field.name] = value
    return out


def assert_same(json_obj: Any, proto_obj: Any, where: str = "") -> None:
    """Every JSON field has the same value in the protobuf message; the protobuf's other fields
    are unset or empty."""
    if isinstance(json_obj, dict):
        assert isinstance(proto_obj, dict), where
        for key, value in json_obj.items():
            assert key in proto_obj, f"{where}.{key} not in the protobuf"
            assert_same(value, proto_obj[key], f"{where}.{key}")
        for key in set(proto_obj) - set(json_obj):
            assert proto_obj[key] in (None, [], 0, 0.0, ""), f"{where}.{key}: {proto_obj[key]}"
    elif isinstance(json_obj, list):
        assert isinstance(proto_obj, list) and len(proto_obj) == len(json_obj), where
        for i, (a, b) in enumerate(zip(json_obj, proto_obj, strict=True)):
            assert_same(a, b, f"{where}[{i}]")
    else:
        assert json_obj == proto_obj, f"{where}: {json_obj!r} != {proto_obj!r}"


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, Path]:
    """One simulated flight (with GPS, so a geodetic origin) replayed with each encoding."""
    from twin.adapters.sim_output import write_mcap
    from twin.cli import main
    from twin.simulator import default_mission, fly

    folder = tmp_path_factory.mktemp("protobuf")
    write_mcap(fly(default_mission(seed=2, duration_s=6.0), seed=2), folder / "in.mcap")
    out = {}
    for encoding in ("json", "protobuf"):
        out[encoding] = folder / f"{encoding}.mcap"
        argv = ["replay", str(folder / "in.mcap"), "-o", str(out[encoding]), "--quiet"]
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = main([*argv, "--single-process", "--viewer-encoding", encoding])
        assert code == 0, err.getvalue()
    return out


def _by_topic(path: Path) -> dict[str, list[tuple[Any, Any, Any]]]:
    out: dict[str, list[tuple[Any, Any, Any]]] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            out.setdefault(channel.topic, []).append((schema, channel, message))
    return out


def test_protobuf_viewer_channels_decode_to_the_json_values(outputs):
    as_json, as_proto = _by_topic(outputs["json"]), _by_topic(outputs["protobuf"])
    viewer = sorted(t for t in as_json if t.startswith("/viewer/"))
    assert {"/viewer/pose", "/viewer/location", "/viewer/forecast/geojson"} <= set(viewer)
    assert sorted(t for t in as_proto if t.startswith("/viewer/")) == viewer
    checked = 0
    for topic in viewer:
        json_messages, proto_messages = as_json[topic], as_proto[topic]
        assert len(proto_messages) == len(json_messages) > 0, topic
        schema, channel, _ = proto_messages[0]
        assert (schema.encoding, channel.message_encoding) == ("protobuf", "protobuf"), topic
        assert schema.name == json_messages[0][0].name, topic
        cls = decoder(schema.name, schema.data)
        for (_, _, jm), (_, _, pm) in zip(json_messages, proto_messages, strict=True):
            assert pm.log_time == jm.log_time and pm.publish_time == jm.publish_time
            assert_same(json.loads(jm.data), as_dict(cls.FromString(pm.data)), topic)
            checked += 1
    assert checked > 500
    for topic in ("/twin/estimate", "/twin/forecast", "/twin/forecast/error"):  # still JSON
        assert [m.data for *_, m in as_proto[topic]] == [m.data for *_, m in as_json[topic]]


def test_the_map_channels_place_the_vehicle_through_the_origin(outputs):
    """The filter's origin is its first GPS fix: every map position, taken back to the local
    frame through the simulator's home, is the vehicle's pose plus one constant offset (that
    first fix's GPS noise, metres at most)."""
    from twin.geodesy import geodetic_to_ned

    msgs = _by_topic(outputs["json"])
    poses = {m.publish_time: json.loads(m.data) for *_, m in msgs["/viewer/pose"]}
    home = (47.397742, 8.545594, 488.0)  # the simulator's default origin
    offsets = []
    for *_, m in msgs["/viewer/location"]:
        fix = json.loads(m.data)
        ned = geodetic_to_ned(fix["latitude"], fix["longitude"], fix["altitude"], home)
        enu = poses[m.publish_time]["pose"]["position"]  # the pose of the same estimate
        offsets.append(ned - [enu["y"], enu["x"], -enu["z"]])
        assert fix["position_covariance_type"] == fox.COVARIANCE_DIAGONAL_KNOWN
        assert all(fix["position_covariance"][i] > 0 for i in (0, 4, 8))
    offsets = np.array(offsets)
    assert len(offsets) > 30 and np.ptp(offsets, axis=0).max() < 1e-6
    times = [m.publish_time for *_, m in msgs["/viewer/location"]]
    assert min(np.diff(times)) >= 100_000_000  # 10 Hz at most: a map needs no more
    assert 0 < np.linalg.norm(offsets[0]) < 5.0
    paths = {m.publish_time: json.loads(m.data) for *_, m in msgs["/viewer/forecast/path"]}
    for *_, m in msgs["/viewer/forecast/geojson"]:
        feature = json.loads(json.loads(m.data)["geojson"])
        assert feature["geometry"]["type"] == "LineString"
        coords = np.array(feature["geometry"]["coordinates"])  # lon, lat, alt
        ned = geodetic_to_ned(coords[:, 1], coords[:, 0], coords[:, 2], home) - offsets[0]
        path = paths[m.publish_time]["poses"]
        enu = np.array([[p["position"][k] for k in "xyz"] for p in path])
        assert len(coords) == len(path) == 26
        assert np.abs(ned - enu[:, [1, 0, 2]] * [1, 1, -1]).max() < 2e-3  # 1e-8 deg, 1 mm


def test_without_an_origin_there_are_no_map_channels(tmp_path):
    from twin.adapters.mcap.twin_sink import McapTwinSink
    from twin.stream.outputs import Estimate

    x = np.linspace(0.1, 1.2, 12)
    with McapTwinSink(tmp_path / "o.mcap") as sink:
        sink.estimate(Estimate(1_000, x, np.eye(12)), 5)
        other = sink.vehicle(2, primary=False)
        sink.geodetic_origin((10.0, 20.0, 30.0), 1_000, 6)  # the primary only
        sink.estimate(Estimate(2_000, x, np.eye(12)), 7)
        other.estimate(Estimate(2_000, x, np.eye(12)), 7)
    counts = {t: len(v) for t, v in _by_topic(tmp_path / "o.mcap").items()}
    assert counts["/viewer/pose"] == 2 and counts["/viewer/location"] == 1
    assert counts["/viewer/2/pose"] == 1 and "/viewer/2/location" not in counts


def test_every_viewer_type_round_trips_through_the_decoder():
    encoder = ProtobufEncoder()
    x = np.array([1.0, 2.0, -3.0, 0.1, 0.2, 0.3, 0.05, -0.02, 1.0, 0.0, 0.0, 0.1])
    states = np.tile(x, (4, 1))
    origin = (47.0, 8.0, 400.0)
    style = fox.vehicle_style(3)
    messages = {
        "foxglove.PoseInFrame": fox.pose_in_frame(1_500_000_001, x, style),
        "foxglove.FrameTransform": fox.frame_link(7, "world", "world_3", np.ones(3)),
        "foxglove.PosesInFrame": fox.poses_in_frame(7, states),
        "foxglove.SceneUpdate": fox.forecast_scene(7, states[:, :3], 2.5, style),
        "foxglove.Log": fox.log_message(7, "warning", "autopilot clock reset"),
        "foxglove.LocationFix": fox.location_fix(7, x, origin, np.full(12, 0.3)),
        "foxglove.GeoJSON": fox.forecast_geojson(7, states[:, :3], origin),
    }
    assert set(messages) == set(encoder.names)
    for name, message in messages.items():
        cls = decoder(name, encoder.schema(name))
        assert_same(message, as_dict(cls.FromString(encoder.encode(name, message))), name)
    with pytest.raises(AssertionError):  # the comparison can fail
        bad = {**messages["foxglove.Log"], "level": 4}
        decoded = decoder("foxglove.Log", encoder.schema("foxglove.Log")).FromString(
            encoder.encode("foxglove.Log", messages["foxglove.Log"])
        )
        assert_same(bad, as_dict(decoded))


def test_without_the_sdk_protobuf_is_one_line_naming_the_extra(tmp_path):
    code = (
        "import sys; sys.modules['foxglove'] = None; from twin.cli import main; "
        f"sys.exit(main(['replay', 'x.tlog', '-o', {str(tmp_path / 'x.mcap')!r}, "
        "'--viewer-encoding', 'protobuf']))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1
    assert len(lines) == 1 and "pip install 'twin[viewer]'" in lines[0], proc.stderr
    assert "--viewer-encoding protobuf" in lines[0]


REAL_LOG = (
    Path(__file__).resolve().parents[2].parent / "shared/data/arducopter-4.1-takeoff-hover.bin"
)


@pytest.mark.skipif(not REAL_LOG.is_file(), reason=f"{REAL_LOG} is absent (../shared/data)")
def test_on_a_real_log_the_map_agrees_with_the_autopilots_own_position(tmp_path):
    """A real ArduCopter DataFlash log, protobuf viewer channels: each LocationFix, decoded,
    lies within centimetres of the autopilot EKF's own lat/lon/alt (its POS messages, passed
    through) at the nearest time."""
    from twin.cli import main

    out = tmp_path / "out.mcap"
    argv = ["replay", str(REAL_LOG), "-o", str(out), "--quiet", "--viewer-encoding", "protobuf"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(argv) == 0
    msgs = _by_topic(out)
    pos = np.array([
        (m.log_time, d["Lat"], d["Lng"], d["Alt"])
        for *_, m in msgs["/dataflash/POS"]
        for d in (json.loads(m.data),)
    ])  # fmt: skip
    schema = msgs["/viewer/location"][0][0]
    cls = decoder(schema.name, schema.data)
    fixes = [(m.log_time, cls.FromString(m.data)) for *_, m in msgs["/viewer/location"]]
    assert len(fixes) > 50
    for log_time, fix in fixes:
        lat, lon, alt = pos[min(np.searchsorted(pos[:, 0], log_time), len(pos) - 1), 1:]
        north = (fix.latitude - lat) * 111_000.0
        east = (fix.longitude - lon) * 111_000.0 * np.cos(np.radians(lat))
        assert np.hypot(north, east) < 0.5 and abs(fix.altitude - alt) < 1.0
    assert len(msgs["/viewer/forecast/geojson"]) > 50
