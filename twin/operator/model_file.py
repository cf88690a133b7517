"""Model files: weights, architecture, normalisation, knots, vehicle preset, training recipe and
metrics, in a form numpy reads without torch.

Format ``twin-model/2`` (written by ``save_model``; suffix ``.twin`` by convention): a zip
archive, members stored uncompressed, holding

- ``meta.json``: UTF-8 JSON: ``format``, ``twin_version``, ``state_dim``, the fields of
  ``ModelInfo`` and ``arrays`` (the weight names, in order);
- ``<name>.npy`` for each weight (the operator's ``state_dict``: network parameters and the
  buffers ``in_mean``, ``in_std``, ``out_scale``, ``design``, ``gram``), in numpy's own ``.npy``
  format, float32 as trained.

A model with an expert (``combine_models``; see ``BSplineOperator.with_expert``) holds the
expert's weights beside the operator's, named ``expert.<name>``, and its box as the weight
``expert_box`` (12,); ``meta.json`` describes it under ``expert`` (its id, recipe and figures).

It is an ``.npz`` with one extra member: ``np.load(path)["net.lift.weight"]`` reads a weight,
``unzip -p path meta.json`` the metadata. Reading never runs code from the file (no pickle).

The older format ``twin-model/1`` (a ``torch.save`` of plain tensors and the same metadata as a
JSON string) is still read, through torch, with a ``LegacyModelWarning`` that says how to
convert it (``twin model convert OLD -o NEW``). Training checkpoints keep that torch form
(``save_checkpoint``): they hold optimiser and RNG state that only torch resumes.

This module imports torch only when a torch operator is built or saved, or an old file read.
"""

from __future__ import annotations

import io
import json
import os
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from twin import __version__
from twin.errors import DataError, TwinWarning

if TYPE_CHECKING:
    from twin.operator.spline_operator import BSplineOperator

FORMAT = "twin-model/2"
LEGACY_FORMAT = "twin-model/1"
STATE_DIM = 12
META_MEMBER = "meta.json"
#: The suffix ``twin train``, ``twin finetune`` and ``twin model convert`` suggest.
SUFFIX = ".twin"


class LegacyModelWarning(TwinWarning):
    """A model file in the old torch format was read; the message says how to convert it."""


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
    #: with an expert (its weights ``expert.*``, its box ``expert_box``): its ``model_id``,
    #: ``recipe``, ``metrics`` and ``domain`` (in words); None without
    expert: dict[str, Any] | None = None

    @property
    def has_expert(self) -> bool:
        return self.expert is not None


@dataclass(frozen=True, eq=False)
class ModelFile:
    """A model file as read: metadata (``meta``, parsed), ``info`` and the weights as numpy
    arrays by ``state_dict`` name; ``legacy``: it was in the old torch format."""

    path: Path
    meta: dict[str, Any]
    info: ModelInfo
    weights: dict[str, np.ndarray]
    legacy: bool = False


# -- writing ----------------------------------------------------------------------------------


def _meta(info: ModelInfo, fmt: str) -> dict[str, Any]:
    return {"format": fmt, "twin_version": __version__, "state_dim": STATE_DIM, **info.__dict__}


def write_model(
    path: str | os.PathLike[str],
    info: ModelInfo,
    weights: Mapping[str, np.ndarray],
    converted_from: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``info`` and ``weights`` (numpy, by ``state_dict`` name) as ``twin-model/2``,
    atomically (a temporary file, then rename); ``converted_from``: the source file's name and
    format, recorded in the metadata by ``convert_model``."""
    path = Path(path)
    meta = {**_meta(info, FORMAT), "arrays": list(weights)}
    if converted_from is not None:
        meta["converted_from"] = dict(converted_from)
    tmp = path.with_name(path.name + ".part")
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
            zf.writestr(META_MEMBER, json.dumps(meta, allow_nan=False))
            for name, value in weights.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(value), allow_pickle=False)
                zf.writestr(name + ".npy", buf.getvalue())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def operator_weights(operator: BSplineOperator) -> dict[str, np.ndarray]:
    """A torch operator's ``state_dict`` as numpy arrays (copies, dtypes kept)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in operator.state_dict().items()}


def save_model(path: str | os.PathLike[str], operator: BSplineOperator, info: ModelInfo) -> Path:
    """Write ``operator`` and ``info`` to ``path`` as ``twin-model/2`` (atomically)."""
    return write_model(path, info, operator_weights(operator))


def save_checkpoint(
    path: str | os.PathLike[str],
    operator: BSplineOperator,
    info: ModelInfo,
    extra: Mapping[str, Any],
) -> Path:
    """A resumable training checkpoint: the ``twin-model/1`` torch payload plus ``extra``
    (plain data and tensors: optimiser, RNG), atomically. Read back with ``read_checkpoint``."""
    import torch

    path = Path(path)
    payload = {
        "meta": json.dumps(_meta(info, LEGACY_FORMAT), allow_nan=False),
        "state_dict": {k: v.detach().cpu().clone() for k, v in operator.state_dict().items()},
        **extra,
    }
    tmp = path.with_name(path.name + ".part")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


# -- reading ----------------------------------------------------------------------------------


def _fail(path: Path, what: str) -> DataError:
    return DataError(f"{path} is not a usable twin model: {what}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:120]


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise DataError(
            f"model file {path} does not exist"
            if not path.exists()
            else f"{path} is a directory, not a model file"
        )


def _check_meta(path: Path, meta: Any, fmt: str) -> dict[str, Any]:
    """The parsed metadata, validated: a dict of format ``fmt`` and our state size."""
    if not isinstance(meta, dict):
        raise _fail(path, "its metadata is not a JSON object")
    if meta.get("format") != fmt:
        raise _fail(
            path,
            f"format {meta.get('format')!r} in a {'torch' if fmt == LEGACY_FORMAT else 'zip'} "
            f"file; this twin reads {FORMAT!r} (and old {LEGACY_FORMAT!r} torch files)",
        )
    if meta.get("state_dim") != STATE_DIM:
        raise _fail(path, f"state size {meta.get('state_dim')}, this twin uses {STATE_DIM}")
    return meta


def _info(path: Path, meta: dict[str, Any]) -> ModelInfo:
    fields = ModelInfo.__dataclass_fields__
    try:
        return ModelInfo(**{k: meta[k] for k in fields if k in meta})
    except TypeError as exc:
        raise _fail(path, f"incomplete metadata ({exc})") from None


def _check_weights(path: Path, weights: Mapping[str, np.ndarray]) -> None:
    for name, value in weights.items():
        if value.dtype.kind != "f":
            raise _fail(path, f"weight {name!r} is {value.dtype}, not floating point")
        if not np.all(np.isfinite(value)):
            raise _fail(path, "its weights contain NaN or infinite values")


def _read_v2(path: Path, zf: zipfile.ZipFile) -> ModelFile:
    """A ``twin-model/2`` archive: meta.json and the .npy members it lists."""
    try:
        meta = json.loads(zf.read(META_MEMBER).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise _fail(path, "its metadata is not valid JSON") from None
    meta = _check_meta(path, meta, FORMAT)
    names = meta.get("arrays")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _fail(path, "its metadata does not list its weights")
    weights: dict[str, np.ndarray] = {}
    for name in names:
        try:
            with zf.open(name + ".npy") as f:
                weights[name] = np.lib.format.read_array(f, allow_pickle=False)
        except KeyError:
            raise _fail(path, f"weight {name!r} is missing") from None
    _check_weights(path, weights)
    info = _info(path, meta)
    if info.has_expert != (EXPERT_BOX in weights):
        what = "no expert weights" if info.has_expert else "expert weights it does not describe"
        raise _fail(path, f"its metadata and weights disagree ({what})")
    return ModelFile(path, meta, info, weights)


def _read_legacy(path: Path) -> ModelFile:
    """A ``twin-model/1`` torch file, read through torch (weights only, no code)."""
    payload = _torch_payload(path)
    weights = {k: v.detach().cpu().numpy() for k, v in payload["state_dict"].items()}
    _check_weights(path, weights)
    meta = payload["meta"]
    return ModelFile(path, meta, _info(path, meta), weights, legacy=True)


def _torch_payload(path: Path) -> dict[str, Any]:
    """The raw torch payload of a ``twin-model/1`` file (a model or a checkpoint), metadata
    parsed and validated."""
    import torch

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise _fail(path, f"unreadable or truncated ({_first_line(exc)})") from None
    except Exception as exc:  # torch's unpickler refuses anything but plain data
        raise _fail(
            path, f"not a model file (not a torch file of plain data: {type(exc).__name__})"
        ) from None
    if not isinstance(payload, dict) or "meta" not in payload or "state_dict" not in payload:
        raise _fail(path, "not a model file (no metadata); train one with `twin train`")
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise _fail(path, "its weights are not a table of tensors")
    try:
        meta = json.loads(payload["meta"])
    except (TypeError, ValueError):
        raise _fail(path, "its metadata is not valid JSON") from None
    payload["meta"] = _check_meta(path, meta, LEGACY_FORMAT)
    return payload


def converted_name(path: Path) -> Path:
    """Where ``twin model convert`` suggests writing ``path``: beside it, suffix ``.twin``."""
    if path.suffix == SUFFIX:
        return path.with_name(path.stem + "-2" + SUFFIX)
    return path.with_suffix(SUFFIX)


def read_model(path: str | os.PathLike[str]) -> ModelFile:
    """Read a model file of either format; DataError (one line) for anything that is not a
    readable twin model. An old torch file is read through torch (``legacy``); whoever builds
    a model from it calls ``warn_if_legacy`` once it works."""
    path = Path(path)
    _check_file(path)
    try:
        with zipfile.ZipFile(path) as zf:
            members = set(zf.namelist())
            if META_MEMBER in members:
                return _read_v2(path, zf)
            legacy = any(m.endswith("/data.pkl") for m in members)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, zlib.error) as exc:
        raise _fail(path, f"unreadable or truncated ({_first_line(exc)})") from None
    if not legacy:
        raise _fail(path, "not a model file (an archive without meta.json)")
    return _read_legacy(path)


def warn_if_legacy(model: ModelFile) -> None:
    """A ``LegacyModelWarning`` (one line, with the command that converts it) for a model
    read from the old torch format."""
    if model.legacy:
        path = model.path
        warnings.warn(
            LegacyModelWarning(
                f"{path} is an old torch model file ({LEGACY_FORMAT}); convert it to load "
                f"without torch: twin model convert {path} -o {converted_name(path)}"
            ),
            stacklevel=3,
        )


def read_model_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A model file's metadata (key ``meta``, parsed and validated) and weights (``weights``,
    numpy), either format; see ``read_model``."""
    model = read_model(path)
    return {"meta": model.meta, "weights": model.weights}


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's torch payload (``meta`` parsed, ``state_dict`` tensors, and what
    ``save_checkpoint`` was given beside). Imports torch."""
    path = Path(path)
    _check_file(path)
    if not zipfile.is_zipfile(path):
        raise _fail(path, "unreadable or truncated (not a zip archive)")
    return _torch_payload(path)


def load_model(
    path: str | os.PathLike[str], expect_n_ctrl: int | None = None
) -> tuple[BSplineOperator, ModelInfo]:
    """Load a model file into a torch operator in eval mode; mismatches raise DataError (one
    line). Imports torch."""
    model = read_model(path)
    op = to_torch_operator(model, expect_n_ctrl)
    warn_if_legacy(model)
    return op, model.info


def to_torch_operator(model: ModelFile, expect_n_ctrl: int | None = None) -> BSplineOperator:
    """A model file's weights in a torch operator (eval mode); DataError (one line) when they
    do not fit its architecture or ``expect_n_ctrl``. Imports torch."""
    import torch

    from twin.operator.architectures import build
    from twin.operator.spline_operator import BSplineOperator

    info, path = model.info, model.path
    if expect_n_ctrl is not None and info.n_ctrl != expect_n_ctrl:
        raise _fail(path, f"it has {info.n_ctrl} control points, {expect_n_ctrl} are needed")

    def blank() -> BSplineOperator:
        net = build(info.architecture, info.n_ctrl - 1, info.n_ctrl, **info.options)
        ones = np.ones(STATE_DIM)
        return BSplineOperator(
            net, np.array(info.knots), info.degree, 0 * ones, ones, ones, info.n_samples
        )

    op = blank()
    box = model.weights.get(EXPERT_BOX)
    if box is not None:
        if box.shape != (STATE_DIM,) or not np.all(box > 0):
            raise _fail(path, f"its expert's box is not {STATE_DIM} positive half-widths")
        op.with_expert(blank(), box)
    state = {k: torch.from_numpy(np.array(v)) for k, v in model.weights.items()}
    try:
        op.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise _fail(path, f"weights do not match its architecture ({_first_line(exc)})") from None
    op.eval()
    return op


def convert_model(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> ModelFile:
    """Rewrite the model file ``src`` (either format) as ``twin-model/2`` at ``dst``; the
    weights are copied exactly and read back to check. Returns the file written, as read."""
    src, dst = Path(src), Path(dst)
    model = read_model(src)
    if dst.exists() and os.path.samefile(src, dst):
        raise DataError(f"the output {dst} is the input model; give another -o FILE")
    source = {"file": src.name, "format": model.meta.get("format")}
    write_model(dst, model.info, model.weights, source)
    written = read_model(dst)
    same = written.weights.keys() == model.weights.keys() and all(
        np.array_equal(written.weights[k], v) and written.weights[k].dtype == v.dtype
        for k, v in model.weights.items()
    )
    if not same:  # a write that does not read back is a bug, not the user's data
        raise RuntimeError(f"{dst} does not read back the weights of {src}")
    return written


#: The weight that holds an expert's box (12,), and the prefix of its weights' names.
EXPERT_BOX = "expert_box"
EXPERT_PREFIX = "expert."


def expert_weights(weights: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """An expert's own weights (names without ``expert.``) from a model's; None without."""
    if EXPERT_BOX not in weights:
        return None
    n = len(EXPERT_PREFIX)
    return {k[n:]: v for k, v in weights.items() if k.startswith(EXPERT_PREFIX)}


def without_expert(model: ModelFile) -> ModelFile:
    """The model as its general network alone (the expert's weights and description left
    out); the model itself when it has no expert."""
    if not model.info.has_expert:
        return model
    weights = {
        k: v
        for k, v in model.weights.items()
        if k != EXPERT_BOX and not k.startswith(EXPERT_PREFIX)
    }
    info = ModelInfo(**{**model.info.__dict__, "expert": None})
    return ModelFile(model.path, {**model.meta, "expert": None}, info, weights, model.legacy)


#: What must agree between an operator and its expert.
_SHARED = ("architecture", "options", "n_ctrl", "degree", "knots", "n_samples", "preset")


def combine_models(
    general: ModelFile,
    expert: ModelFile,
    box: np.ndarray,
    output: str | os.PathLike[str],
    *,
    model_id: str,
    domain: str,
    command: str = "",
) -> ModelFile:
    """Write ``general`` with ``expert`` answering for the initial states inside ``box``
    (12,) half-widths, state units) to ``output`` (``twin-model/2``); ``domain`` names the box
    in words, ``command`` is recorded. DataError (one line) when they do not share an
    architecture and basis, or either already has an expert. Returns the file as read."""
    for m in (general, expert):
        if m.info.has_expert:
            raise DataError(f"{m.path} already has an expert; combine two plain models")
    differ = [k for k in _SHARED if getattr(general.info, k) != getattr(expert.info, k)]
    if differ:
        raise DataError(
            f"{expert.path} cannot be the expert of {general.path}: their {', '.join(differ)} "
            "differ (an expert is trained from the model with --init, on the same spline)"
        )
    box = np.asarray(box, dtype=np.float64)
    if box.shape != (STATE_DIM,) or not np.all(np.isfinite(box) & (box > 0)):
        raise DataError(f"an expert's box needs {STATE_DIM} positive finite half-widths")
    weights = {
        **general.weights,
        **{EXPERT_PREFIX + k: v for k, v in expert.weights.items()},
        EXPERT_BOX: box,
    }
    strip = {k: v for k, v in expert.info.metrics.items() if k != "history"}
    recipe = {**general.info.recipe, "combine": command} if command else general.info.recipe
    info = ModelInfo(
        **{
            **general.info.__dict__,
            "recipe": recipe,
            "model_id": model_id,
            "expert": {
                "model_id": expert.info.model_id,
                "domain": domain,
                "recipe": expert.info.recipe,
                "metrics": strip,
            },
        }
    )
    out = Path(output)
    if out.exists() and any(os.path.samefile(out, m.path) for m in (general, expert)):
        raise DataError(f"the output {output} is one of the inputs; give another -o FILE")
    write_model(output, info, weights)
    return read_model(output)


#: The shipped default model (package data), used when a command is given no --model.
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / ("default" + SUFFIX)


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
