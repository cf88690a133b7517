"""The viewer messages as Foxglove protobuf (``twin replay/listen --viewer-encoding protobuf``).

The same messages as ``foxglove_schemas`` builds (its dicts, value for value), encoded with
foxglove-sdk's typed messages (``foxglove.messages``, ``pip install 'twin[viewer]'``), which
Rerun's MCAP importer and PlotJuggler decode as well as Foxglove. Only the bytes and the schema
(a serialised ``FileDescriptorSet``, schema encoding ``protobuf``) come from the SDK; the
twin's own MCAP writer writes them, message encoding ``protobuf``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from twin.errors import ConfigError

INSTALL_HINT = "pip install 'twin[viewer]'"
SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
#: ``--viewer-encoding`` choices.
ENCODINGS = ("json", "protobuf")


def require_messages() -> Any:
    """The SDK's ``foxglove.messages`` module, or a one-line ConfigError naming the extra."""
    try:
        import foxglove.messages as messages
    except ImportError:
        hint = f"--viewer-encoding protobuf needs foxglove-sdk: {INSTALL_HINT}"
        raise ConfigError(hint) from None
    return messages


class ProtobufEncoder:
    """Encodes the viewer messages' dicts (``foxglove_schemas``'s layout, by schema name) as
    Foxglove protobuf; ``schema(name)`` is the ``FileDescriptorSet`` bytes of that type."""

    def __init__(self) -> None:
        m = self._m = require_messages()
        self._line_types = (m.LinePrimitiveLineType.LineStrip, m.LinePrimitiveLineType.LineLoop,
                            m.LinePrimitiveLineType.LineList)  # fmt: skip
        self._levels = (m.LogLevel.Unknown, m.LogLevel.Debug, m.LogLevel.Info, m.LogLevel.Warning,
                        m.LogLevel.Error, m.LogLevel.Fatal)  # fmt: skip
        self._deletions = (m.SceneEntityDeletionType.MatchingId, m.SceneEntityDeletionType.All)
        kinds = m.LocationFixPositionCovarianceType
        self._covariances = (kinds.Unknown, kinds.Approximated, kinds.DiagonalKnown, kinds.Known)
        self._builders: dict[str, tuple[Any, Callable[[Mapping[str, Any]], Any]]] = {
            "foxglove.PoseInFrame": (m.PoseInFrame, self._pose_in_frame),
            "foxglove.FrameTransform": (m.FrameTransform, self._frame_transform),
            "foxglove.PosesInFrame": (m.PosesInFrame, self._poses_in_frame),
            "foxglove.SceneUpdate": (m.SceneUpdate, self._scene_update),
            "foxglove.Log": (m.Log, self._log),
            "foxglove.LocationFix": (m.LocationFix, self._location_fix),
            "foxglove.GeoJSON": (m.GeoJson, self._geojson),
        }
        self._schemas: dict[str, bytes] = {}

    @property
    def names(self) -> tuple[str, ...]:
        """The schema names it encodes."""
        return tuple(self._builders)

    def schema(self, name: str) -> bytes:
        """The serialised ``FileDescriptorSet`` of message type ``name`` (``foxglove.Log``)."""
        data = self._schemas.get(name)
        if data is None:
            schema = self._builders[name][0].get_schema()
            if schema.name != name or schema.encoding != SCHEMA_ENCODING:
                raise ValueError(f"foxglove-sdk's {name} schema is {schema.name} {schema.encoding}")
            data = self._schemas[name] = bytes(schema.data)
        return data

    def encode(self, name: str, message: Mapping[str, Any]) -> bytes:
        """The protobuf bytes of ``message``, a dict of schema ``name``."""
        return self._builders[name][1](message).encode()

    # -- the types, from their dicts ----------------------------------------------------------

    def _time(self, t: Mapping[str, int]) -> Any:
        return self._m.Timestamp(int(t["sec"]), int(t["nsec"]))

    def _duration(self, t: Mapping[str, int]) -> Any:
        return self._m.Duration(int(t["sec"]), int(t["nsec"]))

    def _vec(self, v: Mapping[str, float]) -> Any:
        return self._m.Vector3(x=v["x"], y=v["y"], z=v["z"])

    def _point(self, v: Mapping[str, float]) -> Any:
        return self._m.Point3(x=v["x"], y=v["y"], z=v["z"])

    def _quat(self, q: Mapping[str, float]) -> Any:
        return self._m.Quaternion(x=q["x"], y=q["y"], z=q["z"], w=q["w"])

    def _color(self, c: Mapping[str, float]) -> Any:
        return self._m.Color(r=c["r"], g=c["g"], b=c["b"], a=c["a"])

    def _pose(self, p: Mapping[str, Any]) -> Any:
        position, orientation = self._vec(p["position"]), self._quat(p["orientation"])
        return self._m.Pose(position=position, orientation=orientation)

    def _pose_in_frame(self, d: Mapping[str, Any]) -> Any:
        return self._m.PoseInFrame(
            timestamp=self._time(d["timestamp"]), frame_id=d["frame_id"], pose=self._pose(d["pose"])
        )

    def _frame_transform(self, d: Mapping[str, Any]) -> Any:
        return self._m.FrameTransform(
            timestamp=self._time(d["timestamp"]),
            parent_frame_id=d["parent_frame_id"],
            child_frame_id=d["child_frame_id"],
            translation=self._vec(d["translation"]),
            rotation=self._quat(d["rotation"]),
        )

    def _poses_in_frame(self, d: Mapping[str, Any]) -> Any:
        return self._m.PosesInFrame(
            timestamp=self._time(d["timestamp"]),
            frame_id=d["frame_id"],
            poses=[self._pose(p) for p in d["poses"]],
        )

    def _line(self, d: Mapping[str, Any]) -> Any:
        return self._m.LinePrimitive(
            type=self._line_types[d["type"]],
            pose=self._pose(d["pose"]),
            thickness=d["thickness"],
            scale_invariant=d["scale_invariant"],
            points=[self._point(p) for p in d["points"]],
            color=self._color(d["color"]),
            colors=[self._color(c) for c in d["colors"]],
            indices=list(d["indices"]),
        )

    def _entity(self, d: Mapping[str, Any]) -> Any:
        unused = ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")
        if any(d[k] for k in unused):
            raise ValueError(f"a scene entity with {[k for k in unused if d[k]]}: not encoded")
        m = self._m
        return m.SceneEntity(
            timestamp=self._time(d["timestamp"]),
            frame_id=d["frame_id"],
            id=d["id"],
            lifetime=self._duration(d["lifetime"]),
            frame_locked=d["frame_locked"],
            metadata=[m.KeyValuePair(key=kv["key"], value=kv["value"]) for kv in d["metadata"]],
            lines=[self._line(line) for line in d["lines"]],
        )

    def _scene_update(self, d: Mapping[str, Any]) -> Any:
        m = self._m
        deletions = [
            m.SceneEntityDeletion(
                timestamp=self._time(x["timestamp"]), type=self._deletions[x["type"]], id=x["id"]
            )
            for x in d["deletions"]
        ]
        return m.SceneUpdate(deletions=deletions, entities=[self._entity(e) for e in d["entities"]])

    def _log(self, d: Mapping[str, Any]) -> Any:
        return self._m.Log(
            timestamp=self._time(d["timestamp"]),
            level=self._levels[d["level"]],
            message=d["message"],
            name=d["name"],
            file=d["file"],
            line=d["line"],
        )

    def _location_fix(self, d: Mapping[str, Any]) -> Any:
        return self._m.LocationFix(
            timestamp=self._time(d["timestamp"]),
            frame_id=d["frame_id"],
            latitude=d["latitude"],
            longitude=d["longitude"],
            altitude=d["altitude"],
            position_covariance=list(d["position_covariance"]),
            position_covariance_type=self._covariances[d["position_covariance_type"]],
        )

    def _geojson(self, d: Mapping[str, Any]) -> Any:
        return self._m.GeoJson(geojson=d["geojson"])
