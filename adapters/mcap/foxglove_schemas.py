"""Viewer messages in Foxglove's schemas, JSON-encoded (docs/architecture.md §5).

Schemas written from Foxglove's published message definitions (foxglove.dev/docs, "Schemas"):
``foxglove.PoseInFrame``, ``foxglove.PosesInFrame``, ``foxglove.FrameTransform``,
``foxglove.SceneUpdate`` (one line strip per forecast), ``foxglove.Log`` and, for the map
where the log has a geodetic origin, ``foxglove.LocationFix`` and ``foxglove.GeoJSON``, with
every field required that Foxglove's own JSON schemas (``@foxglove/schemas`` on npm) require;
the tests hold these schemas and the messages written against those, field by field. The same
messages as protobuf: ``foxglove_protobuf``. Everything (but the map's) is in an
ENU frame: a local-NED position (n, e, d) is (e, n, -d) in ENU, and a body-FRD attitude in NED
becomes a body-FLU attitude in ENU.

Each vehicle has a ``VehicleStyle``: the frame its poses are in (its filter's local frame), its
body frame, and the entity id and colour of its forecast line. The primary vehicle's is
``PRIMARY_STYLE`` (``world``, ``base_link``, an orange ``forecast``), every builder's default;
another's is ``vehicle_style(sysid)`` (``world_<sysid>``, ``base_link_<sysid>``,
``forecast_<sysid>``), its ``world_<sysid>`` placed in ``world`` by ``frame_link``.

The ``*_json`` functions write the same messages straight to compact JSON bytes, the form a
sink writes: the pose and transform of an estimate byte for byte as ``json.dumps`` writes the
dicts, the forecast path and scene with the values the dicts hold (already rounded, so written
with fixed decimals: ``1.50000`` for ``1.5``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from twin.geodesy import ned_to_geodetic
from twin.rotations import euler_to_quat

WORLD_FRAME = "world"
BODY_FRAME = "base_link"


@dataclass(frozen=True)
class VehicleStyle:
    """How one vehicle appears in the viewer (hashable: the key of its JSON templates)."""

    world_frame: str  # the frame its poses and paths are in (its filter's local frame, ENU)
    body_frame: str  # child frame of ``world_frame`` for the vehicle body (FLU)
    entity_id: str  # SceneUpdate entity id of its forecast line
    color: tuple[float, float, float, float]  # RGBA 0..1 of its forecast line

    def __post_init__(self) -> None:
        color = tuple(float(c) for c in self.color)
        if len(color) != 4 or not all(0.0 <= c <= 1.0 for c in color):
            raise ValueError(f"color must be RGBA in 0..1, got {self.color!r}")
        object.__setattr__(self, "color", color)
        fields = (self.world_frame, self.body_frame, self.entity_id, color)
        object.__setattr__(self, "_hash", hash(fields))  # once: looked up on every message

    def __hash__(self) -> int:
        return self._hash  # type: ignore[attr-defined]

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # rebuilt through __init__: a string's hash differs between processes
        return type(self), (self.world_frame, self.body_frame, self.entity_id, self.color)


PRIMARY_STYLE = VehicleStyle(WORLD_FRAME, BODY_FRAME, "forecast", (1.0, 0.45, 0.0, 1.0))

#: Forecast colours of the other vehicles: distinct from each other and from the primary's orange.
VEHICLE_PALETTE: tuple[tuple[float, float, float, float], ...] = (
    (0.15, 0.4, 1.0, 1.0),  # blue
    (0.1, 0.8, 0.2, 1.0),  # green
    (0.9, 0.1, 0.9, 1.0),  # magenta
    (0.0, 0.9, 0.9, 1.0),  # cyan
    (1.0, 0.95, 0.1, 1.0),  # yellow
    (0.5, 0.15, 0.75, 1.0),  # purple
    (1.0, 0.6, 0.75, 1.0),  # pink
)


def vehicle_style(sysid: int) -> VehicleStyle:
    """The style of a non-primary vehicle of MAVLink system id ``sysid`` (0..255): frames
    ``world_<sysid>`` / ``base_link_<sysid>``, entity ``forecast_<sysid>``, and the palette
    colour ``sysid`` picks (so a vehicle always gets the same one)."""
    sysid = int(sysid)
    if not 0 <= sysid <= 255:
        raise ValueError(f"a MAVLink system id is 0..255, got {sysid}")
    return VehicleStyle(
        f"{WORLD_FRAME}_{sysid}",
        f"{BODY_FRAME}_{sysid}",
        f"forecast_{sysid}",
        VEHICLE_PALETTE[sysid % len(VEHICLE_PALETTE)],
    )


#: foxglove.Log levels.
LOG_LEVELS: dict[str, int] = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


_NUM = {"type": "number"}


def _obj(properties: dict[str, Any], title: str | None = None) -> dict[str, Any]:
    """An object schema with every property required, as in Foxglove's own schemas (which
    leave them open to other properties: a viewer ignores what it does not know)."""
    out: dict[str, Any] = {"type": "object", "properties": properties, "required": list(properties)}
    if title:
        out = {"title": title, **out}
    return out


def _enum(description: str, values: range) -> dict[str, Any]:
    return {"type": "integer", "enum": list(values), "description": description}


_TIME = _obj(
    {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    }
)
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj({"position": _VEC3, "orientation": _QUAT})
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_LINE = _obj(
    {
        "type": _enum("0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST", range(3)),
        "pose": _POSE,
        "thickness": _NUM,
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _VEC3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    }
)
_EMPTY_LIST = {"type": "array", "items": {"type": "object"}}
_ENTITY = _obj(
    {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _TIME,
        "frame_locked": {"type": "boolean"},
        "metadata": {
            "type": "array",
            "items": _obj({"key": {"type": "string"}, "value": {"type": "string"}}),
        },
        **{
            name: _EMPTY_LIST
            for name in ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")
        },
        "lines": {"type": "array", "items": _LINE},
    }
)

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _obj(
        {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}, "foxglove.PoseInFrame"
    ),
    "foxglove.PosesInFrame": _obj(
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "poses": {"type": "array", "items": _POSE},
        },
        "foxglove.PosesInFrame",
    ),
    "foxglove.FrameTransform": _obj(
        {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
        "foxglove.FrameTransform",
    ),
    "foxglove.SceneUpdate": _obj(
        {
            "deletions": {
                "type": "array",
                "items": _obj(
                    {
                        "timestamp": _TIME,
                        "type": _enum("0 MATCHING_ID, 1 ALL", range(2)),
                        "id": {"type": "string"},
                    }
                ),
            },
            "entities": {"type": "array", "items": _ENTITY},
        },
        "foxglove.SceneUpdate",
    ),
    "foxglove.LocationFix": _obj(
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "latitude": _NUM,
            "longitude": _NUM,
            "altitude": _NUM,
            "position_covariance": {
                "type": "array",
                "items": _NUM,
                "minItems": 9,
                "maxItems": 9,
                "description": "m^2, ENU, row-major",
            },
            "position_covariance_type": _enum(
                "0 UNKNOWN, 1 APPROXIMATED, 2 DIAGONAL_KNOWN, 3 KNOWN", range(4)
            ),
        },
        "foxglove.LocationFix",
    ),
    "foxglove.GeoJSON": _obj(
        {"geojson": {"type": "string", "description": "GeoJSON text (UTF-8)"}},
        "foxglove.GeoJSON",
    ),
    "foxglove.Log": _obj(
        {
            "timestamp": _TIME,
            "level": _enum("0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal", range(6)),
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        "foxglove.Log",
    ),
}


def timestamp(t_ns: int) -> dict[str, int]:
    """A Foxglove time {sec, nsec} from integer ns (clamped at 0)."""
    sec, nsec = divmod(max(int(t_ns), 0), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


_NED_TO_ENU_AXES = np.array([1, 0, 2])


def ned_to_enu(pos_ned: np.ndarray) -> np.ndarray:
    """Positions (..., 3) local NED -> ENU: (e, n, -d)."""
    out = np.asarray(pos_ned, dtype=float).take(_NED_TO_ENU_AXES, axis=-1)  # a copy
    np.negative(out[..., 2], out=out[..., 2])
    return out


#: The Hamilton product's terms, per output component (w, x, y, z): (index of a's
#: component, index of b's, sign), in the order the textbook formula adds them.
_QMUL_TERMS = (
    ((0, 0, 1.0), (1, 1, -1.0), (2, 2, -1.0), (3, 3, -1.0)),
    ((0, 1, 1.0), (1, 0, 1.0), (2, 3, 1.0), (3, 2, -1.0)),
    ((0, 2, 1.0), (1, 3, -1.0), (2, 0, 1.0), (3, 1, 1.0)),
    ((0, 3, 1.0), (1, 2, 1.0), (2, 1, -1.0), (3, 0, 1.0)),
)
_QMUL_INDEX = np.array([[4 * i + j for i, j, _ in terms] for terms in _QMUL_TERMS])
_QMUL_SIGN = np.array([[s for _, _, s in terms] for terms in _QMUL_TERMS])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of w-first quaternions (..., 4).

    ``aw * bw - ax * bx - ay * by - az * bz`` and so on, evaluated left to right as written,
    for all four components at once: the 16 products in one multiply, then the signed terms
    added in order (``p - q`` is ``p + (-q)`` in IEEE arithmetic, so the result is the same to
    the bit)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    shape = np.broadcast_shapes(a.shape, b.shape)
    products = (a[..., :, None] * b[..., None, :]).reshape(*shape[:-1], 16)
    terms = products[..., _QMUL_INDEX] * _QMUL_SIGN  # (..., 4 components, 4 terms)
    return ((terms[..., 0] + terms[..., 1]) + terms[..., 2]) + terms[..., 3]


#: NED -> ENU is a half turn about (1, 1, 0)/sqrt 2; FLU -> FRD a half turn about x (w-first).
_Q_NED_TO_ENU = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
_Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def _product_by(constant: np.ndarray, side: str, order: tuple[int, ...]) -> tuple[Any, Any]:
    """(gather index, coefficients (16, 1)) for ``_qmul(constant, q)`` (``side="left"``) or
    ``_qmul(q, constant)`` (``"right"``), output components in ``order`` (w=0, x, y, z).

    Each term ``(a_i * b_j) * sign`` is ``q_k * (c * sign)`` with the constant's component
    ``c``: the same number to the bit (the product commutes; a sign of +-1 only flips the sign
    bit, of a zero too)."""
    rows = [_QMUL_TERMS[c] for c in order]
    if side == "left":
        index = [j for terms in rows for _, j, _ in terms]
        coef = [constant[i] * s for terms in rows for i, _, s in terms]
    else:
        index = [i for terms in rows for i, _, _ in terms]
        coef = [constant[j] * s for terms in rows for _, j, s in terms]
    return np.array(index), np.array(coef)[:, None]


def _qmul_constant(q: np.ndarray, product: tuple[Any, Any]) -> np.ndarray:
    """``_qmul`` of a quaternion and a constant one (see ``_product_by``), both component
    first: ``q`` (4, n) -> (4, n). The same terms added in the same order, so the same bits,
    from one gather and one multiply."""
    index, coef = product
    terms = (q.take(index, axis=0) * coef).reshape(4, 4, -1)
    return ((terms[:, 0] + terms[:, 1]) + terms[:, 2]) + terms[:, 3]


_BY_NED_TO_ENU = _product_by(_Q_NED_TO_ENU, "left", (0, 1, 2, 3))
_BY_FLU_TO_FRD_XYZW = _product_by(_Q_FLU_TO_FRD, "right", (1, 2, 3, 0))  # x, y, z, w out


def _euler_to_quat_rows(rpy: np.ndarray) -> np.ndarray:
    """``twin.rotations.euler_to_quat`` of a float array (n, 3), component first (4, n), to
    the bit: the sines and cosines of the same views, and every product and sum as it does
    them (``w = cr * cp * cy + sr * sp * sy`` is ``(cr * cp) * cy + (sr * sp) * sy``), with
    the four pair products shared."""
    half = 0.5 * rpy
    cr, sr = np.cos(half[..., 0]), np.sin(half[..., 0])
    cp, sp = np.cos(half[..., 1]), np.sin(half[..., 1])
    cy, sy = np.cos(half[..., 2]), np.sin(half[..., 2])
    crcp, srsp, srcp, crsp = cr * cp, sr * sp, sr * cp, cr * sp
    q = np.empty((4, len(rpy)))
    np.add(crcp * cy, srsp * sy, out=q[0])
    np.subtract(srcp * cy, crsp * sy, out=q[1])
    np.add(crsp * cy, srcp * sy, out=q[2])
    np.subtract(crcp * sy, srsp * cy, out=q[3])
    return q


def enu_orientation(rpy_rad: np.ndarray) -> np.ndarray:
    """ZYX Euler (..., 3) (roll, pitch, yaw) of body FRD in NED -> quaternions (..., 4)
    (x, y, z, w) of body FLU in ENU: ``q_enu_flu = q_ned_to_enu * q_ned_frd * q_flu_to_frd``.

    The bits of ``_qmul(_qmul(_Q_NED_TO_ENU, euler_to_quat(rpy)), _Q_FLU_TO_FRD)`` reordered
    (a test holds them equal), in fewer numpy calls."""
    rpy = np.asarray(rpy_rad, dtype=float)
    if rpy.ndim != 2 or rpy.shape[1] != 3:  # any other shape: the general route
        q = _qmul(_qmul(_Q_NED_TO_ENU, euler_to_quat(rpy)), _Q_FLU_TO_FRD)
        return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
    q = _euler_to_quat_rows(rpy)
    return _qmul_constant(_qmul_constant(q, _BY_NED_TO_ENU), _BY_FLU_TO_FRD_XYZW).T


def _qmul_scalar(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _enu_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """``enu_orientation`` for one attitude, in plain floats: (x, y, z, w)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    q_ned = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    a = math.sqrt(0.5)
    w, x, y, z = _qmul_scalar(_qmul_scalar((0.0, a, a, 0.0), q_ned), (0.0, 1.0, 0.0, 0.0))
    return x, y, z, w


def _enu_quat_dict(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """``enu_orientation`` for one attitude, in plain floats (the per-estimate path)."""
    x, y, z, w = _enu_quat(roll, pitch, yaw)
    return {"x": x, "y": y, "z": z, "w": w}


def _vec(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _pose(pos_enu: np.ndarray, q_xyzw: np.ndarray) -> dict[str, Any]:
    q = {"x": float(q_xyzw[0]), "y": float(q_xyzw[1]), "z": float(q_xyzw[2]), "w": float(q_xyzw[3])}
    return {"position": _vec(pos_enu), "orientation": q}


def pose_in_frame(t_ns: int, x: np.ndarray, style: VehicleStyle = PRIMARY_STYLE) -> dict[str, Any]:
    """The vehicle pose of state ``x`` (12,) as a ``foxglove.PoseInFrame`` in
    ``style.world_frame``."""
    n, e, d, roll, pitch, yaw = (float(x[i]) for i in (0, 1, 2, 6, 7, 8))
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": style.world_frame,
        "pose": {
            "position": {"x": e, "y": n, "z": -d},
            "orientation": _enu_quat_dict(roll, pitch, yaw),
        },
    }


def frame_transform(
    t_ns: int, x: np.ndarray, style: VehicleStyle = PRIMARY_STYLE
) -> dict[str, Any]:
    """``style.world_frame`` -> ``style.body_frame`` for state ``x`` (12,), a
    ``foxglove.FrameTransform``."""
    return {
        "timestamp": timestamp(t_ns),
        "parent_frame_id": style.world_frame,
        "child_frame_id": style.body_frame,
        "translation": {"x": float(x[1]), "y": float(x[0]), "z": -float(x[2])},
        "rotation": _enu_quat_dict(float(x[6]), float(x[7]), float(x[8])),
    }


def frame_link(t_ns: int, parent: str, child: str, translation_enu: np.ndarray) -> dict[str, Any]:
    """``parent`` -> ``child`` shifted by ``translation_enu`` (3,) (the child's origin in the
    parent, ENU) with no rotation, a ``foxglove.FrameTransform``: a vehicle's ``world_<sysid>``
    placed in ``world``."""
    return {
        "timestamp": timestamp(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _vec(translation_enu),
        "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


#: ``json.dumps(..., separators=(",", ":"), allow_nan=False)``, one encoder for every call.
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
_VEC3_JSON = '{"x":%r,"y":%r,"z":%r}'
_QUAT_JSON = '{"x":%r,"y":%r,"z":%r,"w":%r}'
_STAMP_JSON = '{"timestamp":{"sec":%d,"nsec":%d},'


def _text(name: str) -> str:
    """A frame or entity name as JSON text inside a %-format."""
    return json.dumps(name).replace("%", "%%")


@dataclass(frozen=True)
class _Templates:
    """A style's %-formats: its names and colour written in, the numbers left to fill."""

    stamped_pose: str  # sec, nsec, position, orientation
    transform: str  # sec, nsec, translation, rotation
    paths_head: str  # sec, nsec
    scene: str  # stamp, lifetime, points


_TEMPLATES: dict[VehicleStyle, _Templates] = {}  # style -> its templates


def _templates(style: VehicleStyle) -> _Templates:
    """The %-formats of ``style``, built once (for up to 64 styles) and kept."""
    found = _TEMPLATES.get(style)
    if found is not None:
        return found
    world, body = _text(style.world_frame), _text(style.body_frame)
    transform = (
        _STAMP_JSON + '"parent_frame_id":' + world
        + ',"child_frame_id":' + body + ',"translation":%s,"rotation":%s}'
    )  # fmt: skip
    found = _Templates(
        stamped_pose=(
            _STAMP_JSON + '"frame_id":' + world + ',"pose":{"position":%s,"orientation":%s}}'
        ),
        transform=transform,
        paths_head='{"timestamp":{"sec":%d,"nsec":%d},"frame_id":' + world + ',"poses":[',
        scene=_scene_template(style),
    )
    if len(_TEMPLATES) < 64:
        _TEMPLATES[style] = found
    return found


def pose_and_transform_json(
    t_ns: int, x: np.ndarray, style: VehicleStyle = PRIMARY_STYLE
) -> tuple[bytes, bytes]:
    """``pose_in_frame(t_ns, x, style)`` and ``frame_transform(t_ns, x, style)`` as compact
    JSON bytes, from one conversion (they hold the same position and attitude, written once)."""
    values = np.asarray(x, dtype=float).tolist()
    n, e, d = values[0:3]
    q = _enu_quat(*values[6:9])
    if not math.isfinite(e + n + d + sum(q)):  # NaN is no JSON: the dict path raises, as before
        return (
            _ENCODE(pose_in_frame(t_ns, x, style)).encode(),
            _ENCODE(frame_transform(t_ns, x, style)).encode(),
        )
    templates = _templates(style)
    stamp = divmod(max(int(t_ns), 0), 1_000_000_000)
    parts = (*stamp, _VEC3_JSON % (e, n, -d), _QUAT_JSON % q)
    return (templates.stamped_pose % parts).encode(), (templates.transform % parts).encode()


def _path_arrays(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ENU positions rounded to 10 µm and quaternions to 1e-6 (what a viewer needs)."""
    pos = np.round(ned_to_enu(states[:, 0:3]), 5)
    quats = np.round(enu_orientation(states[:, 6:9]), 6)
    return pos, quats


_PATH_POSE = (
    '{"position":{"x":%.5f,"y":%.5f,"z":%.5f},"orientation":{"x":%.6f,"y":%.6f,"z":%.6f,"w":%.6f}}'
)
#: a path pose around its position's JSON text (the scene's point, written once for both)
_PATH_POSE_AT = '{"position":%s,"orientation":{"x":%.6f,"y":%.6f,"z":%.6f,"w":%.6f}}'
_TIME_JSON = '{"sec":%d,"nsec":%d}'  # what json.dumps writes for timestamp()'s dict
_REPEATED: dict[tuple[str, int, str], str] = {}  # (format, n, separator) -> the joined copies


def _repeated(fmt: str, n: int, sep: str = ",") -> str:
    """``fmt`` n times joined by ``sep``: one %-format for a whole array of objects."""
    key = (fmt, n, sep)
    text = _REPEATED.get(key)
    if text is None:
        text = sep.join([fmt] * n)
        if len(_REPEATED) < 64:
            _REPEATED[key] = text
    return text


def poses_in_frame_json(
    t_ns: int, states: np.ndarray, style: VehicleStyle = PRIMARY_STYLE
) -> bytes:
    """``poses_in_frame(t_ns, states, style)`` as compact JSON bytes (the same numbers; fixed
    decimals)."""
    pos, quats = _path_arrays(states)
    return _poses_json(t_ns, states, pos, quats, style)


def _poses_json(
    t_ns: int, states: np.ndarray, pos: np.ndarray, quats: np.ndarray, style: VehicleStyle
) -> bytes:
    if not (np.isfinite(pos).all() and np.isfinite(quats).all()):
        return _ENCODE(poses_in_frame(t_ns, states, style)).encode()
    rows = np.concatenate([pos, quats], axis=1).tolist()
    stamp = divmod(max(int(t_ns), 0), 1_000_000_000)
    poses = ",".join([_PATH_POSE % tuple(r) for r in rows])
    return (_templates(style).paths_head % stamp + poses + "]}").encode()


def forecast_viewer_json(
    t_ns: int, states: np.ndarray, lifetime_s: float, style: VehicleStyle = PRIMARY_STYLE
) -> tuple[bytes, bytes]:
    """``poses_in_frame_json(t_ns, states, style)`` and ``forecast_scene_json(t_ns,
    states[:, 0:3], lifetime_s, style)``, sharing the positions' conversion and their JSON text
    (a path pose's position is a scene point), each text written by one %-format."""
    pos, quats = _path_arrays(states)
    xyz, xyzw = pos.ravel().tolist(), quats.ravel().tolist()
    k = len(pos)
    if not (k and math.isfinite(sum(xyz) + sum(xyzw))):  # NaN or nothing: the checked paths
        return (
            _poses_json(t_ns, states, pos, quats, style),
            _scene_json(t_ns, states[:, 0:3], lifetime_s, pos, style),
        )
    templates = _templates(style)
    points = _repeated(_POINT, k, "\n") % tuple(xyz)  # one point per line
    args: list[Any] = [None] * (5 * k)  # per pose: its point's text, then x, y, z, w
    args[0::5] = points.split("\n")
    for i in range(4):
        args[i + 1 :: 5] = xyzw[i::4]
    stamp = divmod(max(int(t_ns), 0), 1_000_000_000)
    path = templates.paths_head % stamp + _repeated(_PATH_POSE_AT, k) % tuple(args) + "]}"
    lifetime = divmod(max(int(lifetime_s * 1e9), 0), 1_000_000_000)
    scene = templates.scene % (
        _TIME_JSON % stamp,
        _TIME_JSON % lifetime,
        "[" + points.replace("\n", ",") + "]",
    )
    return path.encode(), scene.encode()


def poses_in_frame(
    t_ns: int, states: np.ndarray, style: VehicleStyle = PRIMARY_STYLE
) -> dict[str, Any]:
    """A forecast path: states (K, 12) as a ``foxglove.PosesInFrame`` in
    ``style.world_frame``."""
    pos, quats = (a.tolist() for a in _path_arrays(states))  # 10 µm: plenty for a viewer
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": style.world_frame,
        "poses": [_pose(p, q) for p, q in zip(pos, quats, strict=True)],
    }


def _scene(stamp: Any, lifetime: Any, points: Any, style: VehicleStyle) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` of one line strip in ``style``'s frame, id and colour (the
    structure ``forecast_scene`` fills)."""
    r, g, b, a = style.color
    identity = {
        "position": _vec(np.zeros(3)),
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }
    line = {
        "type": 0,
        "pose": identity,
        "thickness": 0.05,
        "scale_invariant": False,
        "points": points,
        "color": {"r": r, "g": g, "b": b, "a": a},
        "colors": [],
        "indices": [],
    }
    entity = {
        "timestamp": stamp,
        "frame_id": style.world_frame,
        "id": style.entity_id,
        "lifetime": lifetime,
        "frame_locked": False,
        "metadata": [],
        **{
            k: []
            for k in ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")
        },
        "lines": [line],
    }
    return {"deletions": [], "entities": [entity]}


def forecast_scene(
    t_ns: int, positions_ned: np.ndarray, lifetime_s: float, style: VehicleStyle = PRIMARY_STYLE
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` with one line strip through ``positions_ned`` (K, 3) in
    ``style.world_frame``, which replaces the previous forecast's (same entity id,
    ``style.entity_id``) and expires after ``lifetime_s``."""
    points = [_vec(p) for p in np.round(ned_to_enu(positions_ned), 5).tolist()]
    return _scene(timestamp(t_ns), timestamp(int(lifetime_s * 1e9)), points, style)


def _scene_template(style: VehicleStyle) -> str:
    """``_scene`` of ``style`` as a %-format of its stamp, lifetime and points (JSON texts)."""
    marks = ("@@stamp@@", "@@lifetime@@", "@@points@@")
    text = _ENCODE(_scene(*marks, style)).replace("%", "%%")
    for m in marks:
        quoted = json.dumps(m)
        if text.count(quoted) != 1:
            raise AssertionError(f"scene template: {m} must appear once")
        text = text.replace(quoted, "%s")
    return text


_POINT = '{"x":%.5f,"y":%.5f,"z":%.5f}'
_templates(PRIMARY_STYLE)  # the default's, built (and its scene template checked) at import


def forecast_scene_json(
    t_ns: int, positions_ned: np.ndarray, lifetime_s: float, style: VehicleStyle = PRIMARY_STYLE
) -> bytes:
    """``forecast_scene(...)`` as compact JSON bytes (the same numbers; fixed decimals)."""
    pos_enu = np.round(ned_to_enu(positions_ned), 5)
    return _scene_json(t_ns, positions_ned, lifetime_s, pos_enu, style)


def _scene_json(
    t_ns: int,
    positions_ned: np.ndarray,
    lifetime_s: float,
    pos_enu: np.ndarray,
    style: VehicleStyle,
) -> bytes:
    if not np.isfinite(pos_enu).all():
        return _ENCODE(forecast_scene(t_ns, positions_ned, lifetime_s, style)).encode()
    points = "[" + ",".join([_POINT % tuple(p) for p in pos_enu.tolist()]) + "]"
    return (
        _templates(style).scene
        % (
            _ENCODE(timestamp(t_ns)),
            _ENCODE(timestamp(int(lifetime_s * 1e9))),
            points,
        )
    ).encode()


#: foxglove.LocationFix covariance types.
COVARIANCE_UNKNOWN, COVARIANCE_DIAGONAL_KNOWN = 0, 2


def location_fix(
    t_ns: int,
    x: np.ndarray,
    origin: tuple[float, float, float],
    sigma: np.ndarray | None = None,
    style: VehicleStyle = PRIMARY_STYLE,
) -> dict[str, Any]:
    """The vehicle of state ``x`` (12,) on a map: a ``foxglove.LocationFix`` (lat, lon deg,
    alt m MSL) through the geodetic ``origin`` (lat deg, lon deg, alt m MSL) of the local NED
    frame, in ``style.body_frame``; ``sigma`` (12,), the estimate's 1-sigma, gives the diagonal
    ENU covariance (m^2), else it is zero and of unknown type."""
    pos = np.asarray(x, dtype=float)[0:3]
    lat, lon, alt = (float(v) for v in ned_to_geodetic(pos, origin))
    covariance = [0.0] * 9
    kind = COVARIANCE_UNKNOWN
    if sigma is not None:
        sn, se, sd = (float(v) for v in np.asarray(sigma, dtype=float)[0:3])
        if math.isfinite(sn + se + sd):
            covariance[0], covariance[4], covariance[8] = se * se, sn * sn, sd * sd
            kind = COVARIANCE_DIAGONAL_KNOWN
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": style.body_frame,
        "latitude": lat,
        "longitude": lon,
        "altitude": alt,
        "position_covariance": covariance,
        "position_covariance_type": kind,
    }


def forecast_geojson(
    t_ns: int,
    positions_ned: np.ndarray,
    origin: tuple[float, float, float],
    style: VehicleStyle = PRIMARY_STYLE,
) -> dict[str, Any]:
    """A forecast path on a map: ``positions_ned`` (K, 3) local NED m as a
    ``foxglove.GeoJSON`` whose text is one GeoJSON Feature, a LineString of [lon deg, lat deg,
    alt m MSL] (1e-8 deg, 1 mm), through the geodetic ``origin`` of the local frame; its
    properties name the vehicle's forecast entity and its time ``t0_ns``."""
    lat, lon, alt = ned_to_geodetic(np.asarray(positions_ned, dtype=float), origin)
    if not (np.isfinite(lat).all() and np.isfinite(lon).all() and np.isfinite(alt).all()):
        raise ValueError("a forecast path with NaN or infinity is no GeoJSON")
    points = zip(lon.tolist(), lat.tolist(), alt.tolist(), strict=True)
    coords = ",".join([_GEO_POINT % p for p in points])
    feature = _GEO_FEATURE % (coords, _ENCODE(style.entity_id), int(t_ns))
    return {"geojson": feature}


_GEO_POINT = "[%.8f,%.8f,%.3f]"  # lon, lat deg (1e-8: ~1 mm), alt m
_GEO_FEATURE = (
    '{"type":"Feature","geometry":{"type":"LineString","coordinates":[%s]},'
    '"properties":{"name":%s,"t0_ns":%d}}'
)


def log_message(t_ns: int, level: str, text: str, name: str = "twin") -> dict[str, Any]:
    """A ``foxglove.Log`` line; ``level`` one of LOG_LEVELS."""
    return {
        "timestamp": timestamp(t_ns),
        "level": LOG_LEVELS[level],
        "message": text,
        "name": name,
        "file": "",
        "line": 0,
    }
