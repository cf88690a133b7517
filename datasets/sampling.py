"""Initial conditions for synthetic datasets: seeded uniform sampling and rotation augmentation.

States follow ``twin.state`` (12 components, local NED frame, ZYX Euler angles, FRD body rates).
The paper samples initial conditions uniformly in a box (``twin.state.PAPER_BOX``: position
+-2 m, velocity +-2 m/s, angles +-pi/4 rad, rates +-5 rad/s) and augments each with copies rotated
about the z axis by ``PAPER_ROTATIONS``. A rotated initial condition is a new initial condition to
simulate: rotation about z with a fixed setpoint is not a symmetry of the closed loop
(docs/architecture.md §4),
so trajectories must never be made by rotating other trajectories.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Sequence

import numpy as np

from twin.errors import ConfigError
from twin.frames import rotate_about_z
from twin.state import PAPER_BOX, STATE_DIM

#: The paper's rotations of each training initial condition about z (rad).
PAPER_ROTATIONS: tuple[float, ...] = (
    math.pi,
    -math.pi / 2,
    -math.pi / 4,
    -math.pi / 6,
    math.pi / 4,
    math.pi / 3,
    math.pi / 2,
)

#: Named rotation sets accepted by ``parse_rotations``.
ROTATION_SETS: dict[str, tuple[float, ...]] = {"paper": PAPER_ROTATIONS, "none": ()}


def sample_initial_conditions(
    n: int, seed: int | np.random.Generator = 0, box: np.ndarray = PAPER_BOX
) -> np.ndarray:
    """``n`` initial conditions (n, 12), uniform in ``[-box, box]`` componentwise (state units).

    ``seed`` is an integer seed or a ``numpy.random.Generator``; the same seed gives the same
    initial conditions.
    """
    if int(n) != n or n < 1:
        raise ConfigError(f"the number of initial conditions must be a positive integer, got {n}")
    bound = np.asarray(box, dtype=float)
    if bound.shape != (STATE_DIM,) or not np.all(np.isfinite(bound)) or np.any(bound < 0):
        raise ConfigError(f"the box must be {STATE_DIM} finite non-negative half-widths")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    return rng.uniform(-bound, bound, size=(int(n), STATE_DIM))


def augment_rotations(x0: np.ndarray, angles: Sequence[float]) -> np.ndarray:
    """Base initial conditions (N, 12) and their copies rotated about z -> (N (1 + R), 12).

    Rotation-major layout: row ``k N + i`` is base condition ``i`` rotated by ``angles[k - 1]``
    (rad, about +z of the NED frame; ``k = 0`` is the unrotated block). Position, velocity and yaw
    rotate (``twin.frames.rotate_about_z``, yaw wrapped to (-pi, pi]); the rest is unchanged.
    """
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != STATE_DIM:
        raise ConfigError(f"initial conditions must be (N, {STATE_DIM}), got shape {x0.shape}")
    blocks = [x0] + [rotate_about_z(x0, float(a)) for a in check_rotations(angles)]
    return np.concatenate(blocks, axis=0)


def check_rotations(angles: Sequence[float]) -> tuple[float, ...]:
    """Validate rotation angles (rad): finite, none equivalent to 0 or to another mod 2 pi."""
    out = tuple(float(a) for a in angles)
    seen: list[float] = [0.0]
    for a in out:
        if not math.isfinite(a):
            raise ConfigError(f"rotation angles must be finite, got {a}")
        for b in seen:
            if abs(math.remainder(a - b, 2.0 * math.pi)) < 1e-12:
                what = "no rotation (0 mod 2 pi)" if b == 0.0 else f"the same as {b:.6g}"
                raise ConfigError(
                    f"rotation {a:.6g} rad is {what}; it would duplicate initial conditions"
                )
        seen.append(a)
    return out


_BINOPS = {ast.Add: float.__add__, ast.Sub: float.__sub__, ast.Mult: float.__mul__}
_NAMES = {"pi": math.pi}


def _evaluate(node: ast.AST) -> float:
    """Evaluate a small arithmetic expression tree: numbers, ``pi``, + - * / and unary signs."""
    if isinstance(node, ast.Constant) and type(node.value) in (int, float):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _evaluate(node.operand)
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.BinOp):
        left, right = _evaluate(node.left), _evaluate(node.right)
        if isinstance(node.op, ast.Div):
            if right == 0.0:
                raise ConfigError("division by zero")
            return left / right
        for op, fn in _BINOPS.items():
            if isinstance(node.op, op):
                return fn(left, right)
    raise ConfigError("only numbers, pi, + - * / and parentheses are allowed")


def parse_angle(text: str) -> float:
    """An angle in radians from text: a number (``0.785``) or an expression (``-3*pi/4``)."""
    source = text.strip()
    if not source:
        raise ConfigError("empty angle")
    try:
        tree = ast.parse(source, mode="eval")
    except SyntaxError:
        raise ConfigError(f"cannot read angle {text!r}: write e.g. 0.5, pi/4 or -3*pi/4") from None
    try:
        value = _evaluate(tree.body)
    except ConfigError as exc:
        raise ConfigError(f"cannot read angle {text!r}: {exc}") from None
    if not math.isfinite(value):
        raise ConfigError(f"angle {text!r} is not finite")
    return value


def parse_rotations(text: str) -> tuple[float, ...]:
    """Rotation angles (rad) from ``paper``, ``none`` or a comma list (``pi/4,-pi/2,1.0``)."""
    key = text.strip().lower()
    if key in ROTATION_SETS:
        return ROTATION_SETS[key]
    if not key:
        raise ConfigError("no rotations given: use 'paper', 'none' or a comma list like pi/4,pi/2")
    try:
        angles = tuple(parse_angle(part) for part in text.split(","))
    except ConfigError as exc:
        raise ConfigError(f"{exc} (or use 'paper' or 'none')") from None
    return check_rotations(angles)
