"""The Foxglove layout shipped with the package (``twin/layouts/foxglove.json``), for ``twin
layout``.

It is a layout as Foxglove (and Lichtblick) export and import it: ``configById`` (panel id
``<type>!<name>`` -> its settings), ``layout`` (the split tree of panel ids) and the global
parts. It opens a 3D view in the ENU ``world`` frame following ``base_link``, with the vehicle
pose, the forecast path and its line strip; plots of the forecast position error at each
horizon against the estimate and against the truth (``/twin/forecast/error``), the estimate
against the truth, and a tab with the twin's log, its run statistics and a map of the vehicle
and its forecast path (``/viewer/location``, ``/viewer/forecast/geojson``: outputs of logs with a
geodetic origin).

``layout_for(vehicles)`` adds other vehicles of the run (``/viewer/<sysid>/...``, frames
``world_<sysid>``, each in its own colour) to the 3D view and their last-horizon error to the
error plot; ``layout_topics`` lists every topic a layout references.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader

from twin.adapters.mcap import foxglove_schemas as fox
from twin.adapters.mcap import twin_channels as ch
from twin.adapters.mcap.twin_sink import (
    GEOJSON_TOPIC,
    LOCATION_TOPIC,
    PATH_TOPIC,
    POSE_TOPIC,
    SCENE_TOPIC,
)
from twin.errors import DataError
from twin.stream.outputs import ERROR_HORIZONS_S

#: The 3D panel, the plot of the forecast error and the map in the shipped layout.
THREE_D_PANEL = "3D!twin"
ERROR_PANEL = "Plot!twin-error"
MAP_PANEL = "map!twin-map"
_VEHICLE_TOPIC = re.compile(r"^/twin/(\d+)/estimate$")


def default_layout() -> dict[str, Any]:
    """The shipped layout (a fresh copy)."""
    text = resources.files("twin").joinpath("layouts", "foxglove.json").read_text("utf-8")
    return json.loads(text)


def _hex(color: tuple[float, float, float, float]) -> str:
    return "#" + "".join(f"{round(c * 255):02x}" for c in color)


def layout_for(vehicles: Iterable[int] = ()) -> dict[str, Any]:
    """The shipped layout with the viewer topics of the other vehicles ``vehicles`` (system
    ids) in its 3D view, and their forecast error at the last horizon in its error plot."""
    layout = default_layout()
    configs = layout["configById"]
    topics = configs[THREE_D_PANEL]["topics"]
    paths = configs[ERROR_PANEL]["paths"]
    map_colors = configs[MAP_PANEL]["topicColors"]
    primary_path = topics[PATH_TOPIC]
    last_key = f"{ch.ERROR_TOPIC}.vs_estimate.position.{ch.horizon_key(ERROR_HORIZONS_S[-1])}"
    last_error = next(p for p in paths if p["value"] == last_key)
    for sysid in sorted(set(vehicles)):
        color = _hex(fox.vehicle_style(sysid).color)
        topics[ch.vehicle_topic(POSE_TOPIC, sysid)] = dict(topics[POSE_TOPIC])
        topics[ch.vehicle_topic(PATH_TOPIC, sysid)] = {**primary_path, "gradient": [color, color]}
        topics[ch.vehicle_topic(SCENE_TOPIC, sysid)] = dict(topics[SCENE_TOPIC])
        for topic in (LOCATION_TOPIC, GEOJSON_TOPIC):
            map_colors[ch.vehicle_topic(topic, sysid)] = color[:7]
        error = ch.vehicle_topic(ch.ERROR_TOPIC, sysid)
        paths.append(
            {
                **last_error,
                "value": error + last_key[len(ch.ERROR_TOPIC) :],
                "label": f"vehicle {sysid}: {last_error['label']}",
            }
        )
    return layout


def layout_topics(layout: dict[str, Any]) -> set[str]:
    """Every topic the layout's panels reference: the 3D view's topic settings, the plots'
    message paths (``/topic.field...``: the topic is what comes before the first dot), the
    raw-message panels' topic, the map's coloured and followed topics."""
    found: set[str] = set()
    for panel, config in layout["configById"].items():
        kind = panel.split("!", 1)[0]
        if kind == "3D":
            found.update(config.get("topics", {}))
        elif kind == "Plot":
            found.update(p["value"].split(".", 1)[0] for p in config.get("paths", []))
        elif kind == "RawMessages" and config.get("topicPath"):
            found.add(config["topicPath"].split(".", 1)[0])
        elif kind == "map":
            found.update(config.get("topicColors", {}))
            if config.get("followTopic"):
                found.add(config["followTopic"])
    return found


def output_topics(path: str | Path) -> set[str]:
    """The topics of an MCAP file (from its summary)."""
    try:
        with Path(path).open("rb") as f:
            summary = make_reader(f).get_summary()
    except FileNotFoundError:
        raise DataError(f"{path} does not exist") from None
    except (McapError, OSError, ValueError) as exc:
        raise DataError(f"{path} is not a readable MCAP file ({exc})") from None
    if summary is None:
        raise DataError(f"{path} has no MCAP summary (an unfinished file?)")
    return {c.topic for c in summary.channels.values()}


def other_vehicles(topics: Iterable[str]) -> list[int]:
    """The system ids of the vehicles other than the primary in a twin output's topics."""
    return sorted({int(m.group(1)) for t in topics if (m := _VEHICLE_TOPIC.match(t))})
