"""Viewer messages: the NED -> ENU conventions and the schemas they must satisfy."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from twin.adapters.mcap import foxglove_schemas as fox

jsonschema = pytest.importorskip("jsonschema", reason="install the test extra: `jsonschema`")


def test_position_ned_to_enu_swaps_and_flips():
    assert fox.ned_to_enu(np.array([1.0, 2.0, -3.0])).tolist() == [2.0, 1.0, 3.0]
    many = fox.ned_to_enu(np.arange(12.0).reshape(4, 3))
    assert many.shape == (4, 3)
    assert many[1].tolist() == [4.0, 3.0, -5.0]


@pytest.mark.parametrize(
    ("rpy", "forward_enu"),
    [
        ((0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # nose north -> ENU +y
        ((0.0, 0.0, math.pi / 2), (1.0, 0.0, 0.0)),  # nose east -> ENU +x
        ((0.0, 0.3, 0.0), (0.0, math.cos(0.3), math.sin(0.3))),  # nose up: ENU +z grows
    ],
)
def test_orientation_maps_the_nose_direction(rpy, forward_enu):
    q = fox.enu_orientation(np.array(rpy))
    assert np.isclose(np.linalg.norm(q), 1.0)
    nose = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])  # body FLU x = forward
    assert np.allclose(nose, forward_enu, atol=1e-12)


def test_body_left_and_up_in_enu_for_a_level_vehicle():
    up = Rotation.from_quat(fox.enu_orientation(np.zeros(3))).apply([0.0, 0.0, 1.0])
    assert np.allclose(up, [0.0, 0.0, 1.0])  # FLU up is ENU up when level


def test_timestamp_splits_ns():
    assert fox.timestamp(3_000_000_123) == {"sec": 3, "nsec": 123}
    assert fox.timestamp(-5) == {"sec": 0, "nsec": 0}


def _validate(name, message):
    jsonschema.validate(message, fox.SCHEMAS[name])


def test_messages_satisfy_their_schemas():
    x = np.array([1.0, 2.0, -3.0, 0.1, 0.2, 0.3, 0.05, -0.02, 1.0, 0.0, 0.0, 0.1])
    states = np.tile(x, (5, 1))
    _validate("foxglove.PoseInFrame", fox.pose_in_frame(10, x))
    _validate("foxglove.FrameTransform", fox.frame_transform(10, x))
    _validate("foxglove.PosesInFrame", fox.poses_in_frame(10, states))
    scene = fox.forecast_scene(10, states[:, :3], 2.5)
    _validate("foxglove.SceneUpdate", scene)
    assert len(scene["entities"][0]["lines"][0]["points"]) == 5
    assert scene["entities"][0]["lifetime"] == {"sec": 2, "nsec": 500_000_000}
    _validate("foxglove.Log", fox.log_message(10, "warning", "clock reset"))
    assert fox.log_message(10, "warning", "x")["level"] == 3


def test_every_schema_is_titled_by_its_name():
    for name, schema in fox.SCHEMAS.items():
        assert schema["title"] == name
        jsonschema.Draft202012Validator.check_schema(schema)


def test_orientation_equals_the_matrix_route_and_vectorises():
    ned_to_enu = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    flu_to_frd = np.diag([1.0, -1.0, -1.0])
    rpy = np.random.default_rng(3).uniform(-1.5, 1.5, (20, 3))
    many = fox.enu_orientation(rpy)
    assert many.shape == (20, 4)
    for angles, q in zip(rpy, many, strict=True):
        r = Rotation.from_euler("ZYX", angles[::-1]).as_matrix()
        expected = Rotation.from_matrix(ned_to_enu @ r @ flu_to_frd).as_quat()
        assert np.allclose(q, expected) or np.allclose(q, -expected)


def test_single_pose_paths_equal_the_vectorised_conversion():
    rng = np.random.default_rng(4)
    for _ in range(10):
        x = rng.uniform(-2, 2, 12)
        pose = fox.pose_in_frame(0, x)["pose"]
        tf = fox.frame_transform(0, x)
        q = np.array([pose["orientation"][k] for k in "xyzw"])
        assert np.allclose(q, fox.enu_orientation(x[6:9]), atol=1e-12)
        assert [pose["position"][k] for k in "xyz"] == pytest.approx(fox.ned_to_enu(x[:3]))
        assert tf["rotation"] == pose["orientation"]
        assert tf["translation"] == pose["position"]


def _compact(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def test_direct_json_of_pose_and_transform_is_json_dumps_of_the_dicts():
    rng = np.random.default_rng(6)
    for k in range(50):
        x = rng.uniform(-4, 4, 12) * 10.0 ** rng.integers(-6, 4)
        if k == 0:
            x[:] = 0.0
        pose, tf = fox.pose_and_transform_json(k * 123_456_789 - 5, x)
        assert pose == _compact(fox.pose_in_frame(k * 123_456_789 - 5, x))
        assert tf == _compact(fox.frame_transform(k * 123_456_789 - 5, x))
    x[2] = math.nan
    with pytest.raises(ValueError):  # NaN is no JSON: refused, as json.dumps does
        fox.pose_and_transform_json(0, x)


def test_direct_json_of_paths_and_scenes_holds_the_dicts_values():
    rng = np.random.default_rng(8)
    for _ in range(20):
        states = rng.standard_normal((26, 12)) * 10.0 ** rng.integers(-7, 3, (26, 12))
        states[0, :9] = 0.0
        path, scene = fox.forecast_viewer_json(10**9 + 7, states, 2.5)
        assert json.loads(path) == fox.poses_in_frame(10**9 + 7, states)
        assert json.loads(scene) == fox.forecast_scene(10**9 + 7, states[:, :3], 2.5)
        assert path == fox.poses_in_frame_json(10**9 + 7, states)
        assert scene == fox.forecast_scene_json(10**9 + 7, states[:, :3], 2.5)
        for got, want in ((json.loads(path), fox.poses_in_frame(10**9 + 7, states)),):
            signs = [math.copysign(1, p["position"][k]) for p in got["poses"] for k in "xyz"]
            ref = [math.copysign(1, p["position"][k]) for p in want["poses"] for k in "xyz"]
            assert signs == ref  # -0.0 stays -0.0


def test_quaternion_product_is_the_textbook_formula_to_the_bit():
    rng = np.random.default_rng(9)
    a, b = rng.standard_normal((100, 4)), rng.standard_normal((100, 4))
    a[::3, 1] = 0.0
    b[::4, 2] = -0.0
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    expected = np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )
    assert fox._qmul(a, b).tobytes() == expected.tobytes()
    assert fox._qmul(a[0], b).shape == (100, 4)


def _enu_orientation_by_products(rpy: np.ndarray) -> np.ndarray:
    """The definition: ``q_ned_to_enu * q_ned_frd * q_flu_to_frd``, reordered to x, y, z, w."""
    from twin.rotations import euler_to_quat

    q = fox._qmul(fox._qmul(fox._Q_NED_TO_ENU, euler_to_quat(rpy)), fox._Q_FLU_TO_FRD)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def test_orientation_is_the_product_of_the_quaternions_to_the_bit():
    from twin.rotations import euler_to_quat

    rng = np.random.default_rng(10)
    pool = np.array([0.0, -0.0, math.pi, -math.pi, math.pi / 2, 1e-300, -5e-324, 1e10])
    for n in (1, 2, 26, 100):
        rpy = rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-9, 3, (n, 3))
        odd = rng.random((n, 3)) < 0.3
        rpy[odd] = rng.choice(pool, odd.sum())
        rpy[0] = (0.0, -0.0, 0.0)  # level: the quaternion has signed zeros
        got = fox.enu_orientation(rpy)
        assert np.ascontiguousarray(got).tobytes() == _enu_orientation_by_products(rpy).tobytes()
        rows = np.ascontiguousarray(fox._euler_to_quat_rows(rpy).T)
        assert rows.tobytes() == euler_to_quat(rpy).tobytes()
    for shape in ((3,), (2, 5, 3)):  # other shapes: the general route, the same numbers
        rpy = rng.standard_normal(shape)
        assert fox.enu_orientation(rpy).tobytes() == _enu_orientation_by_products(rpy).tobytes()


def test_direct_json_of_short_and_odd_paths():
    rng = np.random.default_rng(11)
    for k in (1, 2, 3):
        states = rng.standard_normal((k, 12))
        states[:, 6:9] = 0.0  # level: -0.000000 and 0.000000 where the products give them
        path, scene = fox.forecast_viewer_json(5, states, 0.5)
        assert path == fox.poses_in_frame_json(5, states)
        assert scene == fox.forecast_scene_json(5, states[:, :3], 0.5)
        assert json.loads(path) == fox.poses_in_frame(5, states)
    empty = np.zeros((0, 12))
    path, scene = fox.forecast_viewer_json(5, empty, 0.5)
    assert json.loads(path)["poses"] == [] and path == fox.poses_in_frame_json(5, empty)
    assert json.loads(scene)["entities"][0]["lines"][0]["points"] == []
    states = rng.standard_normal((4, 12))
    states[2, 7] = math.nan
    with pytest.raises(ValueError):  # NaN is no JSON: refused, as json.dumps does
        fox.forecast_viewer_json(5, states, 0.5)


def test_pose_and_transform_of_a_list_is_that_of_the_array():
    x = np.random.default_rng(12).standard_normal(12)
    assert fox.pose_and_transform_json(3, list(x)) == fox.pose_and_transform_json(3, x)
    assert fox.pose_and_transform_json(3, x)[0] == _compact(fox.pose_in_frame(3, x))


#: What the viewer messages of a level state at (n, e, d) = (1, 2, -3) were before styles: the
#: default style must keep writing these bytes.
_LEVEL_POSE = (
    b'{"timestamp":{"sec":1,"nsec":500000000},"frame_id":"world","pose":{"position":'
    b'{"x":2.0,"y":1.0,"z":3.0},"orientation":{"x":0.0,"y":0.0,"z":-0.7071067811865476,'
    b'"w":-0.7071067811865476}}}'
)
_LEVEL_TRANSFORM = (
    b'{"timestamp":{"sec":1,"nsec":500000000},"parent_frame_id":"world","child_frame_id":'
    b'"base_link","translation":{"x":2.0,"y":1.0,"z":3.0},"rotation":{"x":0.0,"y":0.0,'
    b'"z":-0.7071067811865476,"w":-0.7071067811865476}}'
)
_LEVEL_PATH = (
    b'{"timestamp":{"sec":1,"nsec":500000000},"frame_id":"world","poses":[{"position":'
    b'{"x":2.00000,"y":1.00000,"z":3.00000},"orientation":{"x":0.000000,"y":0.000000,'
    b'"z":-0.707107,"w":-0.707107}},{"position":{"x":2.25000,"y":1.25000,"z":2.75000},'
    b'"orientation":{"x":0.000000,"y":0.000000,"z":-0.707107,"w":-0.707107}}]}'
)
_LEVEL_SCENE = (
    b'{"deletions":[],"entities":[{"timestamp":{"sec":1,"nsec":500000000},"frame_id":"world",'
    b'"id":"forecast","lifetime":{"sec":2,"nsec":500000000},"frame_locked":false,'
    b'"metadata":[],"arrows":[],"cubes":[],"spheres":[],"cylinders":[],"triangles":[],'
    b'"texts":[],"models":[],"lines":[{"type":0,"pose":{"position":{"x":0.0,"y":0.0,"z":0.0},'
    b'"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}},"thickness":0.05,'
    b'"scale_invariant":false,"points":[{"x":2.00000,"y":1.00000,"z":3.00000},'
    b'{"x":2.25000,"y":1.25000,"z":2.75000}],"color":{"r":1.0,"g":0.45,"b":0.0,"a":1.0},'
    b'"colors":[],"indices":[]}]}]}'
)


def _level_states() -> np.ndarray:
    states = np.zeros((2, 12))
    states[:, 0:3] = [1.0, 2.0, -3.0]
    states[1, 0:3] += 0.25
    return states


def test_the_default_style_writes_todays_bytes():
    today = fox.VehicleStyle("world", "base_link", "forecast", (1.0, 0.45, 0.0, 1.0))
    assert today == fox.PRIMARY_STYLE
    states, t = _level_states(), 1_500_000_000
    assert fox.pose_and_transform_json(t, states[0]) == (_LEVEL_POSE, _LEVEL_TRANSFORM)
    assert fox.forecast_viewer_json(t, states, 2.5) == (_LEVEL_PATH, _LEVEL_SCENE)
    assert fox.poses_in_frame_json(t, states) == _LEVEL_PATH
    assert fox.forecast_scene_json(t, states[:, :3], 2.5) == _LEVEL_SCENE
    style = fox.PRIMARY_STYLE  # named explicitly: the same bytes and dicts
    assert fox.pose_and_transform_json(t, states[0], style) == (_LEVEL_POSE, _LEVEL_TRANSFORM)
    assert fox.forecast_viewer_json(t, states, 2.5, style) == (_LEVEL_PATH, _LEVEL_SCENE)
    assert _compact(fox.pose_in_frame(t, states[0], style)) == _LEVEL_POSE
    assert _compact(fox.frame_transform(t, states[0], style)) == _LEVEL_TRANSFORM
    assert json.loads(_LEVEL_PATH) == fox.poses_in_frame(t, states, style)
    assert json.loads(_LEVEL_SCENE) == fox.forecast_scene(t, states[:, :3], 2.5, style)


def _names_of(style, pose, tf, path, scene) -> None:
    """Every message of a vehicle carries its frames, entity id and colour."""
    assert pose["frame_id"] == style.world_frame
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == (style.world_frame, style.body_frame)
    assert path["frame_id"] == style.world_frame
    (entity,) = scene["entities"]
    assert (entity["frame_id"], entity["id"]) == (style.world_frame, style.entity_id)
    (line,) = entity["lines"]
    assert tuple(line["color"][k] for k in "rgba") == style.color


def test_a_vehicles_style_is_in_every_message_and_its_schema():
    style = fox.vehicle_style(3)
    x = np.array([1.0, 2.0, -3.0, 0.1, 0.2, 0.3, 0.05, -0.02, 1.0, 0.0, 0.0, 0.1])
    states = np.tile(x, (5, 1))
    pose, tf = fox.pose_in_frame(10, x, style), fox.frame_transform(10, x, style)
    path, scene = (
        fox.poses_in_frame(10, states, style),
        fox.forecast_scene(10, x[None, :3], 1, style),
    )
    _names_of(style, pose, tf, path, scene)
    _validate("foxglove.PoseInFrame", pose)
    _validate("foxglove.FrameTransform", tf)
    _validate("foxglove.PosesInFrame", path)
    _validate("foxglove.SceneUpdate", scene)
    pose_b, tf_b = fox.pose_and_transform_json(10, x, style)
    path_b, scene_b = fox.forecast_viewer_json(10, states, 1.0, style)
    messages = [json.loads(b) for b in (pose_b, tf_b, path_b, scene_b)]
    _names_of(style, *messages)
    for name, message in zip(
        ("PoseInFrame", "FrameTransform", "PosesInFrame", "SceneUpdate"), messages, strict=True
    ):
        _validate(f"foxglove.{name}", message)
    primary = (*fox.pose_and_transform_json(10, x), *fox.forecast_viewer_json(10, states, 1.0))
    _names_of(fox.PRIMARY_STYLE, *[json.loads(b) for b in primary])  # untouched by the vehicle's


_ODD_STYLE = fox.VehicleStyle('wörld "a" 100%', "body\\%s", "fc%d", (0, 0.25, 1, 0.5))


@pytest.mark.parametrize("style", [fox.vehicle_style(2), fox.vehicle_style(255), _ODD_STYLE])
def test_direct_json_of_a_styled_vehicle_is_that_of_its_dicts(style):
    rng = np.random.default_rng(13)
    for k in range(20):
        x = rng.uniform(-4, 4, 12) * 10.0 ** rng.integers(-6, 4)
        t = k * 123_456_789 - 5
        pose, tf = fox.pose_and_transform_json(t, x, style)
        assert pose == _compact(fox.pose_in_frame(t, x, style))
        assert tf == _compact(fox.frame_transform(t, x, style))
        states = rng.standard_normal((k, 12)) * 10.0 ** rng.integers(-7, 3, (k, 12))
        path, scene = fox.forecast_viewer_json(t, states, 2.5, style)
        assert json.loads(path) == fox.poses_in_frame(t, states, style)
        assert json.loads(scene) == fox.forecast_scene(t, states[:, :3], 2.5, style)
        assert path == fox.poses_in_frame_json(t, states, style)
        assert scene == fox.forecast_scene_json(t, states[:, :3], 2.5, style)
    x[2] = math.nan
    with pytest.raises(ValueError):  # NaN is no JSON, whatever the style
        fox.pose_and_transform_json(0, x, style)
    with pytest.raises(ValueError):
        fox.forecast_viewer_json(0, np.tile(x, (3, 1)), 1.0, style)


def test_vehicle_styles_are_fixed_per_sysid_and_distinct():
    style = fox.vehicle_style(7)
    assert (style.world_frame, style.body_frame, style.entity_id) == (
        "world_7",
        "base_link_7",
        "forecast_7",
    )
    assert fox.vehicle_style(7) == style and hash(fox.vehicle_style(7)) == hash(style)
    assert fox._templates(fox.vehicle_style(7)) is fox._templates(style)  # built once
    palette = fox.VEHICLE_PALETTE
    assert len(set(palette)) == len(palette) and fox.PRIMARY_STYLE.color not in palette
    colors = [np.array(fox.vehicle_style(i).color[:3]) for i in range(1, len(palette) + 1)]
    orange = np.array(fox.PRIMARY_STYLE.color[:3])
    for i, a in enumerate(colors):  # neighbouring sysids differ; none is near the orange
        assert np.linalg.norm(a - orange) > 0.4
        for b in colors[i + 1 :]:
            assert np.linalg.norm(a - b) > 0.4
    for bad in (-1, 256):
        with pytest.raises(ValueError):
            fox.vehicle_style(bad)
    with pytest.raises(ValueError):
        fox.VehicleStyle("w", "b", "f", (1.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        fox.VehicleStyle("w", "b", "f", (1.5, 0.0, 0.0, 1.0))
    import pickle

    assert pickle.loads(pickle.dumps(style)) == style


def test_many_styles_past_the_template_cache_stay_right():
    x = np.random.default_rng(14).standard_normal(12)
    for sysid in range(100):
        style = fox.vehicle_style(sysid)
        pose, tf = fox.pose_and_transform_json(1, x, style)
        assert pose == _compact(fox.pose_in_frame(1, x, style))
        assert tf == _compact(fox.frame_transform(1, x, style))
    assert len(fox._TEMPLATES) <= 64


def test_frame_link_places_a_frame_without_rotation():
    link = fox.frame_link(2_000_000_001, "world", "world_3", np.array([1.5, -2.0, 0.25]))
    _validate("foxglove.FrameTransform", link)
    assert link == {
        "timestamp": {"sec": 2, "nsec": 1},
        "parent_frame_id": "world",
        "child_frame_id": "world_3",
        "translation": {"x": 1.5, "y": -2.0, "z": 0.25},
        "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }
    assert fox.frame_link(0, "a", "b", [0, 0, 1])["translation"] == {"x": 0.0, "y": 0.0, "z": 1.0}
    json.dumps(link, allow_nan=False)  # plain floats


def test_the_map_messages_go_through_the_origin_and_refuse_nan():
    from twin.geodesy import geodetic_to_ned

    origin = (47.0, 8.0, 400.0)
    x = np.array([10.0, -20.0, -5.0, 0, 0, 0, 0, 0, 0.3, 0, 0, 0])
    sigma = np.array([0.5, 2.0, 3.0] + [0.1] * 9)
    fix = fox.location_fix(3, x, origin, sigma)
    back = geodetic_to_ned(fix["latitude"], fix["longitude"], fix["altitude"], origin)
    assert np.allclose(back, x[:3], atol=1e-6) and fix["altitude"] == 405.0
    cov = np.array(fix["position_covariance"]).reshape(3, 3)
    assert np.array_equal(cov, np.diag([4.0, 0.25, 9.0]))  # ENU: east, north, up
    assert fix["position_covariance_type"] == fox.COVARIANCE_DIAGONAL_KNOWN
    unknown = fox.location_fix(3, x, origin, np.full(12, np.nan))
    assert unknown["position_covariance_type"] == fox.COVARIANCE_UNKNOWN
    assert unknown["position_covariance"] == [0.0] * 9
    path = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, -3.0]])
    feature = json.loads(fox.forecast_geojson(7, path, origin)["geojson"])
    lon, lat, alt = np.array(feature["geometry"]["coordinates"]).T
    assert np.allclose(geodetic_to_ned(lat, lon, alt, origin), path, atol=2e-3)
    assert feature["properties"] == {"name": "forecast", "t0_ns": 7}
    path[1, 0] = math.nan
    with pytest.raises(ValueError):
        fox.forecast_geojson(7, path, origin)
