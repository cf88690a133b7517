"""Model files: one versioned format holding weights, architecture, normalisation, knots, vehicle
preset, training recipe and metrics (``torch.save`` of plain tensors and a JSON string, read back
with ``weights_only=True``, so loading never runs code from the file).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from twin import __version__
from twin.errors import DataError
from twin.operator.architectures import build
from twin.operator.spline_operator import BSplineOperator

FORMAT = "twin-model/1"
STATE_DIM = 12


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """What a model file says about its model (JSON-serialisable)."""

    architecture: str
    options: dict[str, int]
    n_ctrl: int
    degree: int
    knots: list[float]
    n_samples: int
    preset: str
    recipe: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    model_id: str = ""


def save_model(
    path: str | os.PathLike[str],
    operator: BSplineOperator,
    info: ModelInfo,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``operator`` and ``info`` to ``path`` (atomically: a temporary file, then rename).

    ``extra`` (plain data and tensors) is stored beside, e.g. a checkpoint's training state.
    """
    path = Path(path)
    meta = {
        "format": FORMAT,
        "twin_version": __version__,
        "state_dim": STATE_DIM,
        **info.__dict__,
    }
    payload = {
        "meta": json.dumps(meta, allow_nan=False),
        "state_dict": {k: v.detach().cpu().clone() for k, v in operator.state_dict().items()},
        **(extra or {}),
    }
    tmp = path.with_name(path.name + ".part")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def _fail(path: Path, what: str) -> DataError:
    return DataError(f"{path} is not a usable twin model: {what}")


def read_model_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The raw payload of a model file with its metadata parsed and validated (key ``meta``).

    Raises DataError with one line for anything that is not a readable twin model.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(
            f"model file {path} does not exist"
            if not path.exists()
            else f"{path} is a directory, not a model file"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _fail(path, f"unreadable or truncated ({reason[:120]})") from None
    except Exception as exc:  # torch's unpickler refuses anything but plain data
        raise _fail(
            path, f"not a model file (not a torch file of plain data: {type(exc).__name__})"
        ) from None
    if not isinstance(payload, dict) or "meta" not in payload or "state_dict" not in payload:
        raise _fail(path, "not a model file (no metadata); train one with `twin train`")
    try:
        meta = json.loads(payload["meta"])
    except (TypeError, ValueError):
        raise _fail(path, "its metadata is not valid JSON") from None
    if meta.get("format") != FORMAT:
        raise _fail(path, f"format {meta.get('format')!r}, this twin reads {FORMAT!r}")
    if meta.get("state_dim") != STATE_DIM:
        raise _fail(path, f"state size {meta.get('state_dim')}, this twin uses {STATE_DIM}")
    payload["meta"] = meta
    return payload


def load_model(
    path: str | os.PathLike[str], expect_n_ctrl: int | None = None
) -> tuple[BSplineOperator, ModelInfo]:
    """Load a model file into an operator in eval mode; mismatches raise DataError (one line)."""
    path = Path(path)
    payload = read_model_file(path)
    meta, state = payload["meta"], payload["state_dict"]
    fields = ModelInfo.__dataclass_fields__
    try:
        info = ModelInfo(**{k: meta[k] for k in fields if k in meta})
    except TypeError as exc:
        raise _fail(path, f"incomplete metadata ({exc})") from None
    if expect_n_ctrl is not None and info.n_ctrl != expect_n_ctrl:
        raise _fail(path, f"it has {info.n_ctrl} control points, {expect_n_ctrl} are needed")
    net = build(info.architecture, info.n_ctrl - 1, info.n_ctrl, **info.options)
    dummy = np.ones(STATE_DIM)
    op = BSplineOperator(
        net, np.array(info.knots), info.degree, dummy * 0, dummy, dummy, info.n_samples
    )
    try:
        op.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise _fail(path, f"weights do not match its architecture ({first[:120]})") from None
    if not all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point()):
        raise _fail(path, "its weights contain NaN or infinite values")
    op.eval()
    return op, info


#: The shipped default model (package data), used when a command is given no --model.
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "default.pt"


def resolve_model(path: str | os.PathLike[str] | None) -> Path:
    """The model file to use: ``path`` if given, else the shipped default."""
    if path is not None:
        return Path(path)
    if not DEFAULT_MODEL.is_file():
        raise DataError(
            "the shipped default model is missing from this install; "
            "pass --model FILE or rebuild it with `make model`"
        )
    return DEFAULT_MODEL
