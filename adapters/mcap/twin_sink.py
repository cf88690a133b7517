"""The MCAP sink: inputs passed through, and the twin's channels and viewer channels
(docs/architecture.md §5).

Passthrough keeps the input's MAVLink messages on ``/mavlink/<sys>/<comp>/<MSG>`` and truth on
``/truth/state``, so the output is a superset of the input. The twin writes ``/twin/estimate``,
``/twin/forecast``, ``/twin/forecast/bounds``, ``/twin/forecast/error`` and ``/twin/stats``;
viewers get Foxglove schemas in an ENU ``world`` frame. With several vehicles, the primary one
(the run's first) keeps these topics, so a single-vehicle output reads as before; every other
vehicle's twin writes the same channels with its system id after the first part
(``/twin/2/estimate``, ``/viewer/2/pose``: ``twin_channels.vehicle_topic``), in its own frames
(``world_2``, ``base_link_2``: its filter's local frame) and colour. Where a vehicle's filter
has a geodetic origin, the map channels ``/viewer/location`` and ``/viewer/forecast/geojson``
hold it and its forecast path in lat/lon. The final ``twin``
metadata record holds the model id, the configuration and the summary. Used as a context
manager, the file is a valid MCAP however the run ends.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Self

import numpy as np

from twin.adapters._resource import Resource
from twin.adapters.jsonable import jsonable
from twin.adapters.mcap import foxglove_schemas as fox
from twin.adapters.mcap import twin_channels as ch
from twin.adapters.mcap.mavlink_channels import McapMavlinkWriter
from twin.messages import TruthState
from twin.operator.bspline import BSplineBasis
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast, ForecastError
from twin.stream.sink import Sink
from twin.stream.source import Received

POSE_TOPIC = "/viewer/pose"
TF_TOPIC = "/viewer/tf"
PATH_TOPIC = "/viewer/forecast/path"
SCENE_TOPIC = "/viewer/forecast/scene"
LOG_TOPIC = "/viewer/log"
#: The map's channels, written where the vehicle's filter has a geodetic origin.
LOCATION_TOPIC = "/viewer/location"
GEOJSON_TOPIC = "/viewer/forecast/geojson"

#: Samples per forecast path for the viewers (every 0.1 s over 2.5 s).
PATH_SAMPLES = 26
#: Autopilot time between two ``/viewer/location`` fixes (ns): 10 Hz is plenty for a map.
LOCATION_PERIOD_NS = 100_000_000

_POSE_SCHEMA = fox.SCHEMAS["foxglove.PoseInFrame"]
_TF_SCHEMA = fox.SCHEMAS["foxglove.FrameTransform"]
_PATH_SCHEMA = fox.SCHEMAS["foxglove.PosesInFrame"]
_SCENE_SCHEMA = fox.SCHEMAS["foxglove.SceneUpdate"]


class McapTwinSink(Sink, Resource):
    """Writes a twin run to ``path``. ``metadata`` goes into the final ``twin`` record with the
    summary; ``passthrough=False`` leaves the input messages out; ``viewer=False`` leaves the
    Foxglove channels out; ``chunk_size`` (bytes) bounds the work of one chunk flush, which
    matters for live latency; ``tee``: see ``McapMavlinkWriter`` (``twin listen --serve``);
    ``sync_interval_s``: see ``McapMavlinkWriter`` (a live recording, synced as it goes);
    ``viewer_encoding``: ``json`` (jsonschema) or ``protobuf`` (the same messages as Foxglove
    protobuf, ``foxglove_protobuf``: needs foxglove-sdk). Once the pipeline tells a vehicle's
    geodetic origin (``geodetic_origin``), its position goes on the map channels too:
    ``/viewer/location`` (``foxglove.LocationFix``, with an estimate every 0.1 s) and
    ``/viewer/forecast/geojson`` (``foxglove.GeoJSON``, the path of each forecast)."""

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        *,
        passthrough: bool = True,
        viewer: bool = True,
        viewer_encoding: str = "json",
        compression: str = "auto",
        chunk_size: int = 1 << 20,
        tee: Callable[[Any], Any] | None = None,
        sync_interval_s: float | None = None,
    ) -> None:
        self.path = Path(path)
        self.metadata = dict(metadata or {})
        self.passthrough = passthrough
        self.viewer = viewer
        if viewer_encoding not in ("json", "protobuf"):
            raise ValueError(f"viewer_encoding is json or protobuf, got {viewer_encoding!r}")
        self._proto = None
        if viewer and viewer_encoding == "protobuf":
            from twin.adapters.mcap.foxglove_protobuf import ProtobufEncoder

            self._proto = ProtobufEncoder()  # without the SDK: a ConfigError, here
        self._origin: tuple[float, float, float] | None = None  # of this vehicle's frame
        self._last_fix_ns = -LOCATION_PERIOD_NS  # autopilot time of its last LocationFix
        self._writer = McapMavlinkWriter(
            self.path,
            compression=compression,
            chunk_size=chunk_size,
            tee=tee,
            sync_interval_s=sync_interval_s,
        )
        self._designs: dict[bytes, np.ndarray] = {}
        self._summary: dict[str, Any] | None = None
        self._error_schema = ch.error_schema(ERROR_HORIZONS_S)
        self._topics(None)

    def _topics(self, sysid: int | None) -> None:
        """The output topics of the primary vehicle (None) or of vehicle ``sysid``."""

        def topic(name: str) -> str:
            return name if sysid is None else ch.vehicle_topic(name, sysid)

        self.sysid = sysid
        self._style = fox.PRIMARY_STYLE if sysid is None else fox.vehicle_style(sysid)
        self._estimate_topic = topic(ch.ESTIMATE_TOPIC)
        self._forecast_topic = topic(ch.FORECAST_TOPIC)
        self._bounds_topic = topic(ch.BOUNDS_TOPIC)
        self._error_topic = topic(ch.ERROR_TOPIC)
        self._pose_topic = topic(POSE_TOPIC)
        self._tf_topic = topic(TF_TOPIC)
        self._path_topic = topic(PATH_TOPIC)
        self._scene_topic = topic(SCENE_TOPIC)
        self._location_topic = topic(LOCATION_TOPIC)
        self._geojson_topic = topic(GEOJSON_TOPIC)

    def vehicle(self, sysid: int, primary: bool) -> Sink:
        """Itself for the primary vehicle; for another, a view writing to the same file on that
        vehicle's topics (``twin_channels.vehicle_topic``)."""
        if primary:
            return self
        view = copy.copy(self)  # the same writer; its own topics
        view._topics(sysid)
        view._origin, view._last_fix_ns = None, -LOCATION_PERIOD_NS  # (told per vehicle)
        return view

    @property
    def counts(self) -> Mapping[str, int]:
        """Messages written per topic."""
        return self._writer.counts

    def open(self) -> Self:
        self._writer.open()
        return self

    def close(self) -> None:
        """Writes the ``twin`` metadata record (with the summary, if the run produced one) and
        finishes the file; safe to call twice."""
        try:
            if self._writer._writer is not None:
                record = {**self.metadata, "summary": self._summary or {"status": "unfinished"}}
                self._writer.add_metadata("twin", jsonable(record))
        finally:
            self._writer.close()

    # -- inputs -------------------------------------------------------------------------------

    def received(self, item: Received) -> None:
        if not self.passthrough:
            return
        record = item.record
        if type(record) is TruthState or isinstance(record, TruthState):
            self._writer.write_truth(record.t_ns, record.x, item.arrival_ns)
        elif item.raw is not None:
            self._writer.write(item.raw, item.arrival_ns)

    def passthrough_message(self, msg: Any, log_ns: int) -> None:
        """``received`` for a pymavlink message received at ``log_ns``."""
        if self.passthrough:
            self._writer.write(msg, log_ns)

    def passthrough_encoded(
        self, sysid: int, compid: int, msgname: str, seq: int, data: bytes, log_ns: int, t_ns: int
    ) -> None:
        """``received`` for a message of the dialect as the JSON it was read with (see
        ``McapMavlinkWriter.write_encoded``)."""
        if self.passthrough:
            self._writer.write_encoded(sysid, compid, msgname, seq, data, log_ns, t_ns)

    def passthrough_truth(self, t_ns: int, x: Any, log_ns: int) -> None:
        """``received`` for a true state x (12,) at boot time ``t_ns``, received at ``log_ns``."""
        if self.passthrough:
            self._writer.write_truth(t_ns, x, log_ns)

    # -- outputs ------------------------------------------------------------------------------

    def estimate(self, est: Estimate, log_ns: int) -> None:
        w = self._writer
        w.write_json_bytes(
            self._estimate_topic, ch.ESTIMATE_SCHEMA, ch.estimate_json(est), log_ns, est.t_ns
        )
        if self.viewer and math.isfinite(sum(est.x[0:3])):  # attitude-only: no pose to show
            t, x, style = est.t_ns, est.x, self._style
            if self._proto is None:
                pose, transform = fox.pose_and_transform_json(t, x, style)
                w.write_json_bytes(self._pose_topic, _POSE_SCHEMA, pose, log_ns, t)
                w.write_json_bytes(self._tf_topic, _TF_SCHEMA, transform, log_ns, t)
            else:
                pose_d, tf_d = fox.pose_in_frame(t, x, style), fox.frame_transform(t, x, style)
                self._write_viewer(self._pose_topic, "foxglove.PoseInFrame", pose_d, log_ns, t)
                self._write_viewer(self._tf_topic, "foxglove.FrameTransform", tf_d, log_ns, t)
            if self._origin is not None and not 0 <= t - self._last_fix_ns < LOCATION_PERIOD_NS:
                self._last_fix_ns = t
                fix = fox.location_fix(t, x, self._origin, est.sigma, style)
                self._write_viewer(self._location_topic, "foxglove.LocationFix", fix, log_ns, t)

    def _write_viewer(
        self, topic: str, name: str, message: dict[str, Any], log_ns: int, t_ns: int
    ) -> None:
        """A viewer message (a ``foxglove_schemas`` dict of schema ``name``), in the run's
        viewer encoding."""
        proto = self._proto
        if proto is None:
            self._writer.write_json(topic, fox.SCHEMAS[name], message, log_ns, t_ns)
        else:
            data = proto.encode(name, message)
            self._writer.write_protobuf(topic, name, proto.schema(name), data, log_ns, t_ns)

    def geodetic_origin(self, origin: tuple[float, float, float], t_ns: int, log_ns: int) -> None:
        """From now on, this vehicle on the map channels, through ``origin``."""
        lat, lon, alt = (float(v) for v in origin)
        self._origin = (lat, lon, alt)

    def _path(self, fc: Forecast) -> np.ndarray:
        knots = np.asarray(fc.knots, dtype=float)
        key = knots.tobytes() + bytes([fc.degree])
        design = self._designs.get(key)
        if design is None:
            basis = BSplineBasis(knots, fc.degree)
            design = basis.design_matrix(np.linspace(*basis.domain, PATH_SAMPLES))
            self._designs[key] = design
        return design @ np.asarray(fc.control_points, dtype=float)

    def forecast(self, fc: Forecast, log_ns: int) -> None:
        w, t0 = self._writer, fc.t0_ns
        w.write_json_bytes(
            self._forecast_topic, ch.FORECAST_SCHEMA, ch.forecast_json(fc), log_ns, t0
        )
        w.write_json_bytes(self._bounds_topic, ch.BOUNDS_SCHEMA, ch.bounds_json(fc), log_ns, t0)
        if not self.viewer:
            return
        states, style = self._path(fc), self._style
        if self._proto is None:
            path, scene = fox.forecast_viewer_json(t0, states, fc.horizon_s, style)
            w.write_json_bytes(self._path_topic, _PATH_SCHEMA, path, log_ns, t0)
            w.write_json_bytes(self._scene_topic, _SCENE_SCHEMA, scene, log_ns, t0)
        else:
            path_d = fox.poses_in_frame(t0, states, style)
            scene_d = fox.forecast_scene(t0, states[:, 0:3], fc.horizon_s, style)
            self._write_viewer(self._path_topic, "foxglove.PosesInFrame", path_d, log_ns, t0)
            self._write_viewer(self._scene_topic, "foxglove.SceneUpdate", scene_d, log_ns, t0)
        if self._origin is not None and np.isfinite(states[:, 0:3]).all():
            geo = fox.forecast_geojson(t0, states[:, 0:3], self._origin, style)
            self._write_viewer(self._geojson_topic, "foxglove.GeoJSON", geo, log_ns, t0)

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        self._writer.write_json_bytes(
            self._error_topic, self._error_schema, ch.error_json(err), log_ns, err.t0_ns
        )

    def frame_origin(
        self, origin_ned_m: tuple[float, float, float], t_ns: int, log_ns: int
    ) -> None:
        """``world`` -> this vehicle's ``world_<sysid>`` on its ``tf`` topic, so a viewer shows
        every vehicle in the primary's frame."""
        if not self.viewer or self.sysid is None:
            return
        n, e, d = origin_ned_m
        enu = np.array([e, n, -d])
        link = fox.frame_link(t_ns, fox.WORLD_FRAME, self._style.world_frame, enu)
        self._write_viewer(self._tf_topic, "foxglove.FrameTransform", link, log_ns, t_ns)

    def note(self, t_ns: int, log_ns: int, level: str, text: str) -> None:
        if self.viewer:
            message = fox.log_message(t_ns, level, text)
            self._write_viewer(LOG_TOPIC, "foxglove.Log", message, log_ns, t_ns)

    def stats(self, snapshot: dict[str, Any], log_ns: int) -> None:
        self._writer.write_json_bytes(
            ch.STATS_TOPIC, ch.STATS_SCHEMA, ch.stats_json(snapshot), log_ns
        )

    def finish(self, summary: dict[str, Any]) -> None:
        self._summary = summary
