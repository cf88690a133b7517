"""Viewer messages: the NED -> ENU conventions and the schemas they must satisfy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from twin.adapters import foxglove_schemas as fox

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
