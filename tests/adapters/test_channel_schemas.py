"""The output channels' JSON schemas can fail: required fields, closed objects, and the viewer
channels held against Foxglove's official schemas (``@foxglove/schemas``, see
``_foxglove_official``), on hand-built messages and on every message of a real replay."""

from __future__ import annotations

import contextlib
import copy
import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _foxglove_official import PACKAGE, VERSION, UnavailableError, official_schemas
from mcap.reader import make_reader

from twin.adapters.mcap import foxglove_schemas as fox
from twin.adapters.mcap import twin_channels as ch
from twin.adapters.mcap.mavlink_channels import truth_schema, unknown_schema
from twin.frames import Setpoint
from twin.operator.bspline import BSplineBasis
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast, ForecastError

jsonschema = pytest.importorskip("jsonschema", reason="install the test extra: `jsonschema`")

#: The viewer channels the sink writes, by schema name.
VIEWER_SCHEMAS = (
    "foxglove.PoseInFrame",
    "foxglove.FrameTransform",
    "foxglove.PosesInFrame",
    "foxglove.SceneUpdate",
    "foxglove.Log",
    "foxglove.LocationFix",
    "foxglove.GeoJSON",
)


@pytest.fixture(scope="module")
def official() -> dict[str, dict[str, Any]]:
    try:
        return official_schemas()
    except UnavailableError as exc:
        pytest.skip(f"Foxglove's official schemas ({PACKAGE}@{VERSION}) are unavailable: {exc}")


def _validator(schema: dict[str, Any]) -> Any:
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def _key_paths(obj: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """Every key of ``obj``'s objects, as a path (the first element of each array stands for
    the others)."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            yield (*prefix, key)
            yield from _key_paths(value, (*prefix, key))
    elif isinstance(obj, list) and obj:
        yield from _key_paths(obj[0], (*prefix, 0))


def _typo(key: str) -> str:
    return key[:-1] if len(key) > 1 else key * 2


def _broken(obj: Any) -> Iterator[tuple[str, tuple, Any]]:
    """(what, its path, a copy of ``obj`` with one field missing or misspelled), for every
    field."""
    for path in _key_paths(obj):
        for how in ("missing", "misspelled"):
            out = copy.deepcopy(obj)
            node = out
            for step in path[:-1]:
                node = node[step]
            value = node.pop(path[-1])
            if how == "misspelled":
                node[_typo(path[-1])] = value
            yield f"{how} {'.'.join(map(str, path))}", path, out


def _assert_every_break_fails(obj: Any, *validators: Any, unless: Any = None) -> int:
    """Each missing or misspelled field of ``obj`` fails every validator (the last ones not
    where ``unless(path)``); returns the count."""
    for v in validators:
        v.validate(obj)
    n = 0
    for what, path, bad in _broken(obj):
        for i, v in enumerate(validators):
            if i and unless is not None and unless(path):
                continue
            assert not v.is_valid(bad), f"{what} passed {v.schema.get('title')}"
        n += 1
    return n


# -- the twin's own channels ------------------------------------------------------------------


def _messages() -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    """schema title -> (schema, a message of it as the builders write it)."""
    x = np.linspace(-1.0, 1.0, 12)
    est = Estimate(1_000, x, np.eye(12) * 0.04, nis=2.5, nis_dim=6, measurement="Attitude")
    basis = BSplineBasis.clamped(50, 3, 2.5)
    ctrl = np.outer(np.linspace(0.0, 1.0, 50), np.arange(1.0, 13.0))
    fc = Forecast(1_000, 2.5, 3, basis.knots, ctrl, ctrl[0], Setpoint((1.0, 2.0, -3.0), 0.5), "m")
    vs = np.full((len(ERROR_HORIZONS_S), 4), 0.25)
    vs[0, 0] = np.nan  # null where unknown
    err = ForecastError(1_000, ERROR_HORIZONS_S, vs, vs * 2, vs, vs * 3, False, False)
    return {
        "twin.Estimate": (ch.ESTIMATE_SCHEMA, json.loads(ch.estimate_json(est))),
        "twin.Forecast": (ch.FORECAST_SCHEMA, json.loads(ch.forecast_json(fc))),
        "twin.ForecastBounds": (ch.BOUNDS_SCHEMA, json.loads(ch.bounds_json(fc))),
        "twin.ForecastError": (ch.error_schema(ERROR_HORIZONS_S), json.loads(ch.error_json(err))),
        "twin.TruthState": (truth_schema(), {"t_ns": 5, **{k: 0.5 for k in ch.STATE_NAMES}}),
        "mavlink.UNKNOWN": (unknown_schema(), {"msgid": 164, "frame": "/QAB"}),
    }


@pytest.mark.parametrize("title", list(_messages()))
def test_a_twin_message_with_a_missing_or_misspelled_field_fails(title):
    schema, message = _messages()[title]
    assert schema["title"] == title
    validator = _validator(schema)
    assert not validator.is_valid({})
    assert _assert_every_break_fails(message, validator) >= 2 * len(message)
    assert not validator.is_valid({**message, "extra": 1})  # closed: nothing else


def test_the_stats_schema_requires_what_every_snapshot_has_and_is_open():
    validator = _validator(ch.STATS_SCHEMA)
    snapshot = {"status": "running", "inputs": {"messages": 3}, "forecasts": 2, "new_count": 1}
    validator.validate(snapshot)
    assert not validator.is_valid({})
    for key in ("status", "inputs"):
        assert not validator.is_valid({k: v for k, v in snapshot.items() if k != key})
    assert not validator.is_valid({**snapshot, "forecasts": "two"})


def test_an_error_block_is_null_or_complete():
    schema, message = _messages()["twin.ForecastError"]
    validator = _validator(schema)
    validator.validate({**message, "vs_truth": None, "cv_vs_truth": None})
    partial = copy.deepcopy(message)
    del partial["vs_truth"]["rates"]
    assert not validator.is_valid(partial)
    partial = copy.deepcopy(message)
    partial["vs_truth"]["rates"]["t3_0"] = 0.1  # a horizon the channel does not have
    assert not validator.is_valid(partial)


# -- the viewer channels against Foxglove's official schemas ----------------------------------


def _no_looser(ours: dict[str, Any], theirs: dict[str, Any], where: str) -> None:
    """``ours`` describes nothing ``theirs`` does not, requires all it requires, with the same
    types and enumerations."""
    if "properties" in ours:
        assert theirs.get("type") == "object" and "properties" in theirs, where
        unknown = set(ours["properties"]) - set(theirs["properties"])
        assert not unknown, f"{where}: not in Foxglove's schema: {sorted(unknown)}"
        missing = set(theirs.get("required", [])) - set(ours.get("required", []))
        assert not missing, f"{where}: Foxglove requires {sorted(missing)}"
        for key, sub in ours["properties"].items():
            _no_looser(sub, theirs["properties"][key], f"{where}.{key}")
    elif "items" in ours:
        assert theirs.get("type") == "array", where
        if "properties" in ours["items"] or "type" in ours["items"]:
            _no_looser(ours["items"], theirs["items"], f"{where}[]")
    elif "enum" in ours:
        assert set(ours["enum"]) == {c["const"] for c in theirs["oneOf"]}, where
    if "type" in ours and "type" in theirs:
        assert ours["type"] == theirs["type"], where


@pytest.mark.parametrize("name", VIEWER_SCHEMAS)
def test_our_viewer_schema_agrees_with_the_official_one(official, name):
    ours = fox.SCHEMAS[name]
    assert ours["title"] == name == official[name]["title"]
    _no_looser(ours, official[name], name)


def _viewer_messages() -> dict[str, list[dict[str, Any]]]:
    x = np.array([1.0, 2.0, -3.0, 0.1, 0.2, 0.3, 0.05, -0.02, 1.0, 0.0, 0.0, 0.1])
    states = np.tile(x, (4, 1))
    out: dict[str, list[dict[str, Any]]] = {name: [] for name in VIEWER_SCHEMAS}
    for style in (fox.PRIMARY_STYLE, fox.vehicle_style(3)):
        pose, tf = fox.pose_and_transform_json(1_500_000_000, x, style)
        path, scene = fox.forecast_viewer_json(1_500_000_000, states, 2.5, style)
        out["foxglove.PoseInFrame"].append(json.loads(pose))
        out["foxglove.FrameTransform"].append(json.loads(tf))
        out["foxglove.PosesInFrame"].append(json.loads(path))
        out["foxglove.SceneUpdate"].append(json.loads(scene))
    out["foxglove.FrameTransform"].append(fox.frame_link(7, "world", "world_3", np.ones(3)))
    out["foxglove.Log"].append(fox.log_message(7, "warning", "autopilot clock reset"))
    origin = (47.397742, 8.545594, 488.0)
    for sigma in (np.full(12, 0.5), None):
        out["foxglove.LocationFix"].append(fox.location_fix(7, x, origin, sigma))
    out["foxglove.GeoJSON"].append(fox.forecast_geojson(7, states[:, 0:3], origin))
    return out


def _in_a_time(path: tuple) -> bool:
    """A time's ``sec`` or ``nsec``: Foxglove's schema requires neither (ours both)."""
    return len(path) >= 2 and path[-2] in ("timestamp", "lifetime")


@pytest.mark.parametrize("name", VIEWER_SCHEMAS)
def test_a_viewer_message_with_a_missing_or_misspelled_field_fails_both_schemas(official, name):
    ours, theirs = _validator(fox.SCHEMAS[name]), _validator(official[name])
    for message in _viewer_messages()[name]:
        n = _assert_every_break_fails(message, ours, theirs, unless=_in_a_time)
        assert n >= 2 * len(message)
    assert not ours.is_valid({}) and not theirs.is_valid({})


# -- every message of a real replay -----------------------------------------------------------


@pytest.fixture(scope="module")
def replay_output(tmp_path_factory) -> Path:
    """``twin replay`` of a 6 s simulated flight (default output: passthrough, truth, twin and
    viewer channels)."""
    from twin.adapters.sim_output import write_mcap
    from twin.cli import main
    from twin.simulator import default_mission, fly

    folder = tmp_path_factory.mktemp("schemas")
    write_mcap(fly(default_mission(seed=1, duration_s=6.0), seed=1), folder / "in.mcap")
    out = folder / "out.mcap"
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(["replay", str(folder / "in.mcap"), "-o", str(out)])
    assert code == 0, err.getvalue()
    return out


def _object_nodes(schema: Any, where: str) -> Iterator[tuple[str, dict[str, Any]]]:
    if isinstance(schema, dict):
        if "properties" in schema:
            yield where, schema
            for key, sub in schema["properties"].items():
                yield from _object_nodes(sub, f"{where}.{key}")
        if "items" in schema:
            yield from _object_nodes(schema["items"], f"{where}[]")


def test_every_message_of_a_replay_validates_and_every_schema_requires(replay_output, official):
    validators: dict[int, Any] = {}
    officials = {name: _validator(official[name]) for name in VIEWER_SCHEMAS}
    checked: dict[str, int] = {}
    with replay_output.open("rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            if schema.id not in validators:
                doc = json.loads(schema.data)
                for where, node in _object_nodes(doc, schema.name):
                    assert node.get("required"), f"{where} lists no required fields"
                validators[schema.id] = _validator(doc)
            obj = json.loads(message.data)
            validators[schema.id].validate(obj)
            if schema.name in officials:
                officials[schema.name].validate(obj)
            checked[schema.name] = checked.get(schema.name, 0) + 1
    viewer = (*VIEWER_SCHEMAS[:4], *VIEWER_SCHEMAS[5:])  # the map's too: the flight has GPS
    for name in (*viewer, "twin.Estimate", "twin.Forecast", "twin.ForecastError"):
        assert checked.get(name, 0) > 0, name
    assert checked["twin.TruthState"] > 0 and any(n.startswith("mavlink.") for n in checked)
