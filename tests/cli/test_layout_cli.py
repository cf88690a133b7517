"""``twin layout``: the shipped Foxglove layout parses, uses only panel types Foxglove knows,
and every topic, message field and frame it names is in a real replay's output (one vehicle,
and two)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
from _run import run_twin
from mcap.reader import make_reader

from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.tlog import TlogWriter
from twin.adapters.mcap.foxglove_layout import default_layout, layout_topics
from twin.adapters.sim_output import write_mcap
from twin.simulator import default_mission, fly

#: The built-in panel types of Foxglove's app (the ``type`` of each entry of its panel catalog,
#: ``packages/studio-base/src/panels/index.ts``; the same ids in Lichtblick, its open fork).
FOXGLOVE_PANEL_TYPES = frozenset(
    {
        "3D", "DiagnosticStatusPanel", "DiagnosticSummary", "ImageViewPanel", "Image",
        "Indicator", "Gauge", "Teleop", "map", "Parameters", "Plot", "Publish", "RawMessages",
        "RosOut", "StateTransitions", "Table", "TopicGraph", "SourceInfo",
        "GlobalVariableSliderPanel", "NodePlayground", "Tab",
    }
)  # fmt: skip


def _strict(text: str) -> Any:
    def refuse(token: str) -> None:
        raise ValueError(f"{token} is not JSON")

    return json.loads(text, parse_constant=refuse)


def _layout(tmp_path: Path, capsys, *argv: str) -> tuple[dict[str, Any], str, str]:
    path = tmp_path / "twin.json"
    code, out, err = run_twin(["layout", *argv, "-o", str(path)], capsys)
    assert code == 0, err
    return _strict(path.read_text()), out, err


def _replay(log: Path, capsys) -> Path:
    out = log.with_suffix(".out.mcap")
    code, _, err = run_twin(["replay", str(log), "-o", str(out)], capsys)
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def flight():
    return fly(default_mission(seed=0, duration_s=6.0), seed=0)


def _read(path: Path) -> tuple[dict[str, dict[str, Any]], set[str]]:
    """(topic -> its last message, every frame the transforms name)."""
    last: dict[str, dict[str, Any]] = {}
    frames: set[str] = set()
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            obj = json.loads(message.data)
            last[channel.topic] = obj
            if schema.name == "foxglove.FrameTransform":
                frames.update((obj["parent_frame_id"], obj["child_frame_id"]))
    return last, frames


def _panels(node: Any) -> list[str]:
    """The panel ids of a layout tree (a panel id, or a split with ``first`` and ``second``)."""
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def test_the_layout_parses_and_uses_only_panels_foxglove_knows(tmp_path, capsys):
    layout, out, _ = _layout(tmp_path, capsys)
    assert layout == default_layout()
    assert "Import from file" in out
    assert {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"} <= set(layout)
    placed = _panels(layout["layout"])
    for panel_id, config in layout["configById"].items():
        if panel_id.startswith("Tab!"):
            for tab in config["tabs"]:
                placed += _panels(tab["layout"])
    assert sorted(placed) == sorted(layout["configById"])  # every panel placed once, configured
    kinds = {p.split("!", 1)[0] for p in placed}
    assert kinds <= FOXGLOVE_PANEL_TYPES, kinds - FOXGLOVE_PANEL_TYPES
    assert {"3D", "Plot", "map"} <= kinds
    assert layout_topics(layout) >= {"/viewer/location", "/viewer/forecast/geojson"}  # the map


def _field(message: dict[str, Any], path: str) -> Any:
    value: Any = message
    for key in path.split("."):
        value = value[key]
    return value


def test_every_topic_field_and_frame_of_the_layout_is_in_a_replay(tmp_path, capsys, flight):
    write_mcap(flight, tmp_path / "f.mcap")
    out = _replay(tmp_path / "f.mcap", capsys)
    layout, _, err = _layout(tmp_path, capsys, str(out))
    assert err == "" and layout == default_layout()  # one vehicle, every topic there
    last, frames = _read(out)
    assert layout_topics(layout) <= set(last), layout_topics(layout) - set(last)
    for panel_id, config in layout["configById"].items():
        for series in config.get("paths", []) if panel_id.startswith("Plot!") else []:
            topic, _, path = series["value"].partition(".")
            assert isinstance(_field(last[topic], path), float), series["value"]
    view = layout["configById"]["3D!twin"]
    assert view["followTf"] in frames and view["layers"]["grid"]["frameId"] in frames


def _tlog(path: Path, flights) -> Path:
    """The flights' delivered messages in one tlog, in arrival order, each vehicle encoded
    with its own system id."""
    rows = []
    for f in flights:
        enc = MavlinkEncoder(f.sysid, 1)
        rows += [(e.arrival_ns, f.sysid, enc, e.msg) for e in f.emissions if not e.dropped]
    rows.sort(key=lambda r: r[:2])
    with TlogWriter(path) as log:
        for t, _, enc, msg in rows:
            log.write(enc.pack(msg).get_msgbuf(), t)
    return path


def test_a_layout_for_two_vehicles_shows_both(tmp_path, capsys, flight):
    other = dataclasses.replace(fly(default_mission(seed=3, duration_s=6.0), seed=3), sysid=2)
    out = _replay(_tlog(tmp_path / "two.tlog", [flight, other]), capsys)
    layout, stdout, err = _layout(tmp_path, capsys, str(out))
    assert "with vehicles 2" in stdout
    last, frames = _read(out)
    topics = layout_topics(layout)
    assert {"/viewer/2/pose", "/viewer/2/forecast/path", "/twin/2/forecast/error"} <= topics
    assert {"/viewer/2/location", "/viewer/2/forecast/geojson"} <= topics  # on the map too
    # a tlog of a flight has no truth channel: the one topic not there, and said so
    assert topics - set(last) == {"/truth/state"} and "/truth/state" in err
    assert {"world", "base_link", "world_2", "base_link_2"} <= frames
    paths = layout["configById"]["3D!twin"]["topics"]
    assert (
        paths["/viewer/2/forecast/path"]["gradient"] != paths["/viewer/forecast/path"]["gradient"]
    )


def test_vehicles_can_be_named_and_bad_ids_are_one_line(tmp_path, capsys):
    layout, stdout, _ = _layout(tmp_path, capsys, "--vehicle", "7", "--vehicle", "3")
    assert "with vehicles 3, 7" in stdout
    assert {"/viewer/3/pose", "/viewer/7/forecast/scene"} <= layout_topics(layout)
    code, _, err = run_twin(["layout", "--vehicle", "256", "-o", str(tmp_path / "x.json")], capsys)
    assert code == 2 and "0..255" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_twin(
        ["layout", str(tmp_path / "no.mcap"), "-o", str(tmp_path / "x")], capsys
    )
    assert code == 1 and "does not exist" in err
