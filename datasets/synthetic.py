"""Synthetic trajectory datasets: simulated closed-loop trajectories and their B-spline labels.

A dataset holds N initial conditions x0 (N, 12), the trajectories of the reference closed loop
sampled every ``step_s`` on [0, T] (N, K, 12), and the least-squares control points of each
trajectory on the clamped uniform cubic basis (N, l, 12). States follow ``twin.state`` (local NED
frame, ZYX Euler angles, FRD body rates, SI units); x0's yaw is wrapped to (-pi, pi], while yaw
along a trajectory is continuous (not wrapped), so that the spline fit stays smooth.

Files are one uncompressed ``.npz`` (``save``/``load``) holding the arrays and a JSON metadata
string; ``load`` reads it with ``allow_pickle=False`` and validates it.

Generation integrates with the batched RK4 of ``twin.vehicle.integrate`` in chunks, over a process
pool
(one BLAS thread per worker); results do not depend on the number of workers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import zipfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from twin import __version__
from twin.errors import ConfigError, DataError
from twin.operator.bspline import BSplineBasis, SplineFitter
from twin.state import PAPER_BOX, STATE_DIM, STATE_NAMES
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.dynamics import DEFAULT_PRESET, get_dynamics
from twin.vehicle.integrate import rk4
from twin.vehicle.presets import (
    REFERENCE_CONTROLLER,
    REFERENCE_VEHICLE,
    ControllerDesign,
    VehicleParams,
)

from .sampling import (
    PAPER_ROTATIONS,
    augment_rotations,
    check_rotations,
    sample_initial_conditions,
)

#: The file format this module writes and reads.
FORMAT_VERSION = "twin-dataset/1"

#: Arrays every dataset file holds.
ARRAY_KEYS: tuple[str, ...] = (
    "x0",
    "times_s",
    "trajectories",
    "control_points",
    "knots",
    "degree",
    "metadata",
)

#: Largest chunk of initial conditions one worker integrates at once (RK4 is fastest near here).
MAX_CHUNK = 2000

Progress = Callable[[int, int], None]  # (trajectories done, total)


@dataclass(frozen=True, eq=False)
class TrajectoryDataset:
    """Initial conditions, sampled trajectories and their B-spline control points.

    - ``x0`` (N, 12) float64: initial conditions (state units, local NED frame).
    - ``times_s`` (K,) float64: sample times (s) from 0 to the horizon T.
    - ``trajectories`` (N, K, 12) float32: the closed loop's states at ``times_s``.
    - ``control_points`` (N, l, 12) float64: least-squares cubic B-spline control points.
    - ``knots`` (l + degree + 1,) float64 (s) and ``degree``: the B-spline basis.
    - ``metadata``: JSON-compatible description (vehicle, controller, integrator, counts, ...).
    """

    x0: np.ndarray
    times_s: np.ndarray
    trajectories: np.ndarray
    control_points: np.ndarray
    knots: np.ndarray
    degree: int
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        problem = _shape_problem(
            self.x0, self.times_s, self.trajectories, self.control_points, self.knots, self.degree
        )
        if problem:
            raise DataError(f"inconsistent dataset: {problem}")

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    @property
    def basis(self) -> BSplineBasis:
        """The B-spline basis of the control points."""
        return BSplineBasis(self.knots, self.degree)

    @property
    def fitter(self) -> SplineFitter:
        """The least-squares fitter at ``times_s`` (``fitter.reconstruct(control_points)``)."""
        return SplineFitter(self.basis, self.times_s)


def _shape_problem(
    x0: np.ndarray,
    times_s: np.ndarray,
    trajectories: np.ndarray,
    control_points: np.ndarray,
    knots: np.ndarray,
    degree: int,
) -> str | None:
    """What is wrong with the shapes of a dataset's arrays, or None."""
    arrays = {"x0": x0, "times_s": times_s, "trajectories": trajectories}
    arrays |= {"control_points": control_points, "knots": knots}
    for name, a in arrays.items():
        if not isinstance(a, np.ndarray) or a.dtype.kind != "f":
            return f"{name} must be a floating-point array"
    if int(degree) != degree or degree < 0:
        return f"degree must be a non-negative integer, got {degree}"
    if x0.ndim != 2 or x0.shape[1] != STATE_DIM:
        return f"x0 has shape {x0.shape}, expected (N, {STATE_DIM})"
    n, k = x0.shape[0], times_s.shape[0] if times_s.ndim == 1 else -1
    if times_s.ndim != 1:
        return f"times_s has shape {times_s.shape}, expected (K,)"
    if trajectories.shape != (n, k, STATE_DIM):
        return f"trajectories has shape {trajectories.shape}, expected {(n, k, STATE_DIM)}"
    if knots.ndim != 1 or knots.size < 2 * (int(degree) + 1):
        return f"knots has shape {knots.shape}, expected (l + degree + 1,)"
    n_ctrl = knots.size - int(degree) - 1
    if control_points.shape != (n, n_ctrl, STATE_DIM):
        return f"control_points has shape {control_points.shape}, expected {(n, n_ctrl, 12)}"
    return None


# --------------------------------------------------------------------------------------------
# generation


@dataclass(frozen=True)
class _Spec:
    """Everything a worker needs to simulate and fit a chunk (hashable, picklable)."""

    vehicle: VehicleParams
    design: ControllerDesign
    preset: str
    gain: tuple[tuple[float, ...], ...]
    n_ctrl: int
    horizon_s: float
    n_samples: int
    substeps: int
    pin_initial: bool


@lru_cache(maxsize=4)
def _parts(spec: _Spec) -> tuple[ClosedLoop, SplineFitter]:
    """The closed loop and the fitter of a specification."""
    loop = ClosedLoop(spec.vehicle, spec.preset, np.array(spec.gain), spec.design)
    times = np.linspace(0.0, spec.horizon_s, spec.n_samples)
    fitter = SplineFitter(BSplineBasis.clamped(spec.n_ctrl, 3, spec.horizon_s), times)
    return loop, fitter


def _fit(spec: _Spec, y: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Least-squares control points (n, l, 12) of samples y (n, K, 12).

    Pinned (the default): ``c_0 = x0`` (a clamped spline starts at its first control point, so
    the fitted trajectory starts exactly at x0) and ``C_rest = pinv(B[:, 1:]) (Y - B[:, 0] x0)``;
    otherwise the plain ``C = pinv(B) Y``.
    """
    _, fitter = _parts(spec)
    return fitter.fit(y, initial=x0 if spec.pin_initial else None)


def _simulate_chunk(
    spec: _Spec, x0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Integrate and fit one chunk: x0 (n, 12) -> (trajectories (n, K, 12) float32,
    control points (n, l, 12) float64, fit MSE per trajectory (n,), max abs fit error)."""
    loop, fitter = _parts(spec)
    y = rk4(loop.rhs_cf, x0, fitter.times_s, substeps=spec.substeps)  # (n, K, 12) float64
    ctrl = _fit(spec, y, x0)
    resid = fitter.reconstruct(ctrl)
    resid -= y
    mse = np.einsum("ijk,ijk->i", resid, resid) / (resid.shape[1] * resid.shape[2])
    max_abs = float(np.abs(resid).max()) if resid.size else 0.0
    return y.astype(np.float32), ctrl, mse, max_abs


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _init_worker() -> None:
    """Worker initializer: one BLAS/OpenMP thread (threadpoolctl where it is installed)."""
    for var in _THREAD_VARS:
        os.environ[var] = "1"
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # the environment variables, set before spawning, already apply
        return
    threadpool_limits(1)


@contextlib.contextmanager
def _single_thread_env() -> Iterator[None]:
    """Set the BLAS thread variables to 1 while worker processes are spawned, then restore."""
    saved = {var: os.environ.get(var) for var in _THREAD_VARS}
    os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def _chunks(total: int, workers: int) -> list[slice]:
    """Split ``total`` rows into chunks: about four per worker, at most ``MAX_CHUNK`` rows."""
    size = min(MAX_CHUNK, max(1, math.ceil(total / (4 * workers))))
    return [slice(i, min(i + size, total)) for i in range(0, total, size)]


def _progress_reporter(
    progress: bool | Progress, total: int
) -> tuple[Progress, Callable[[], None]]:
    """(update(done, total), close()) for a tqdm bar, a callback or nothing."""
    if callable(progress):
        return progress, lambda: None
    if not progress:
        return (lambda done, total: None), lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, unit="traj", desc="simulating", dynamic_ncols=True)

    def update(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    return update, bar.close


def simulate(
    x0: np.ndarray,
    *,
    preset: str = DEFAULT_PRESET,
    vehicle: VehicleParams = REFERENCE_VEHICLE,
    design: ControllerDesign = REFERENCE_CONTROLLER,
    n_ctrl: int = 50,
    horizon_s: float = 2.5,
    step_s: float = 0.01,
    substeps: int = 4,
    pin_initial: bool = True,
    workers: int = 2,
    progress: bool | Progress = False,
    metadata: dict[str, Any] | None = None,
) -> TrajectoryDataset:
    """Simulate the reference closed loop from given initial conditions x0 (N, 12) and fit labels.

    Each trajectory is sampled every ``step_s`` s on [0, ``horizon_s``] (251 samples by default)
    by RK4 with ``substeps`` steps per sample (dt = 2.5 ms by default), and fitted by least
    squares with ``n_ctrl`` cubic clamped-uniform control points, the first pinned to x0 unless
    ``pin_initial`` is False (then ``SplineFitter.fit``). ``workers`` > 1 uses a process
    pool of spawned processes (so a calling script needs the ``if __name__ == "__main__":``
    guard); the result is the same for any number of workers. ``progress`` is True for a tqdm bar
    (stderr) or a callback ``(done, total)``. ``metadata`` entries are added to the record.
    """
    x0 = np.array(x0, dtype=np.float64, order="C")
    if x0.ndim != 2 or x0.shape[1] != STATE_DIM or x0.shape[0] < 1:
        raise ConfigError(f"initial conditions must be (N >= 1, {STATE_DIM}), got {x0.shape}")
    if not np.all(np.isfinite(x0)):
        raise ConfigError("initial conditions must be finite")
    if int(workers) != workers or workers < 1:
        raise ConfigError(f"workers must be a positive integer, got {workers}")
    if int(substeps) != substeps or substeps < 1:
        raise ConfigError(f"substeps must be a positive integer, got {substeps}")
    if not (math.isfinite(step_s) and step_s > 0 and math.isfinite(horizon_s) and horizon_s > 0):
        raise ConfigError("the horizon and the sampling step must be positive seconds")
    n_samples = round(horizon_s / step_s) + 1
    if abs((n_samples - 1) * step_s - horizon_s) > 1e-9 * horizon_s:
        raise ConfigError(f"the horizon {horizon_s} s is not a whole number of {step_s} s steps")
    get_dynamics(preset)  # unknown preset: fail before the LQR solve

    loop = ClosedLoop.reference(preset, vehicle, design)
    spec = _Spec(
        vehicle, design, preset, tuple(map(tuple, loop.gain.tolist())),
        int(n_ctrl), float(horizon_s), int(n_samples), int(substeps), bool(pin_initial),
    )  # fmt: skip
    _, fitter = _parts(spec)
    total = x0.shape[0]
    trajectories = np.empty((total, n_samples, STATE_DIM), dtype=np.float32)
    control_points = np.empty((total, int(n_ctrl), STATE_DIM), dtype=np.float64)
    fit_mse = np.empty(total)
    max_abs, done = 0.0, 0
    update, close = _progress_reporter(progress, total)
    chunks = _chunks(total, int(workers))
    n_workers = min(int(workers), len(chunks))

    def place(sl: slice, result: tuple[np.ndarray, np.ndarray, np.ndarray, float]) -> None:
        nonlocal max_abs, done
        trajectories[sl], control_points[sl], fit_mse[sl] = result[:3]
        max_abs = max(max_abs, result[3])
        done += sl.stop - sl.start
        update(done, total)

    try:
        if n_workers == 1:
            for sl in chunks:
                place(sl, _simulate_chunk(spec, x0[sl]))
        else:
            import multiprocessing

            # spawn: a fresh interpreter per worker (no fork of a threaded parent), started
            # while the BLAS thread variables are 1 so each worker computes on one thread
            ctx = multiprocessing.get_context("spawn")
            pool = ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_init_worker)
            try:
                with _single_thread_env():  # workers are spawned by the first submits
                    futures = {pool.submit(_simulate_chunk, spec, x0[sl]): sl for sl in chunks}
                for fut in as_completed(futures):
                    place(futures[fut], fut.result())
            except BrokenProcessPool:
                raise ConfigError(
                    "worker processes could not start: call this from a script file under "
                    "`if __name__ == '__main__':` (workers are spawned), or use workers=1"
                ) from None
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        close()

    meta: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "twin_version": __version__,
        "preset": preset,
        "vehicle": dataclasses.asdict(vehicle),
        "controller": {**dataclasses.asdict(design), "gain": loop.gain.tolist()},
        "state_names": list(STATE_NAMES),
        "integrator": "rk4",
        "substeps": int(substeps),
        "pin_initial": bool(pin_initial),
        "dt_s": float(step_s) / int(substeps),
        "horizon_s": float(horizon_s),
        "step_s": float(step_s),
        "n_samples": int(n_samples),
        "n_ctrl": int(n_ctrl),
        "degree": fitter.basis.degree,
        "knots": fitter.basis.knots.tolist(),
        "trajectory_dtype": "float32",
        "yaw": "x0 wrapped to (-pi, pi]; continuous (unwrapped) along each trajectory",
        "seed": None,
        "counts": {"base": total, "rotations": 0, "total": total},
        "rotation_angles_rad": [],
        "fit_mse": float(fit_mse.mean()),
        "fit_mse_median": float(np.median(fit_mse)),
        "fit_mse_max": float(fit_mse.max()),
        "fit_mse_above_1e-8": int(np.count_nonzero(fit_mse > 1e-8)),
        "fit_max_abs_error": max_abs,
        "fit": "least squares, first control point pinned to x0"
        if pin_initial
        else "least squares (pinv of the design matrix)",
        "fit_note": "fit errors of the control points vs the float64 samples; MSE over the "
        "samples and 12 components, per trajectory, then averaged",
    }
    meta.update(metadata or {})
    meta = json.loads(json.dumps(meta, allow_nan=False))  # JSON-native: round trips exactly
    return TrajectoryDataset(
        x0=x0,
        times_s=fitter.times_s.copy(),
        trajectories=trajectories,
        control_points=control_points,
        knots=np.array(fitter.basis.knots),
        degree=fitter.basis.degree,
        metadata=meta,
    )


def generate(
    n: int,
    *,
    rotations: Sequence[float] = PAPER_ROTATIONS,
    seed: int = 0,
    preset: str = DEFAULT_PRESET,
    n_ctrl: int = 50,
    horizon_s: float = 2.5,
    step_s: float = 0.01,
    substeps: int = 4,
    pin_initial: bool = True,
    workers: int = 2,
    progress: bool | Progress = False,
) -> TrajectoryDataset:
    """The paper's synthetic set: ``n`` seeded ICs uniform in ``PAPER_BOX``, plus rotated copies.

    Returns ``n (1 + len(rotations))`` trajectories; rows are rotation-major (row ``k n + i`` is
    base IC ``i`` rotated about z by ``rotations[k - 1]`` rad, k = 0 unrotated). Every rotated IC
    is simulated. Defaults: 50 control points, T = 2.5 s, 0.01 s samples, RK4 at dt = 2.5 ms.
    """
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"the seed must be a non-negative integer, got {seed}")
    angles = check_rotations(rotations)
    get_dynamics(preset)
    base = sample_initial_conditions(n, int(seed), PAPER_BOX)
    x0 = augment_rotations(base, angles)
    extra = {
        "seed": int(seed),
        "sampling": {"distribution": "uniform", "box": PAPER_BOX.tolist()},
        "counts": {"base": int(n), "rotations": len(angles), "total": int(x0.shape[0])},
        "rotation_angles_rad": list(angles),
        "layout": "rotation-major: row k*base + i is base IC i rotated about z by "
        "rotation_angles_rad[k-1] (k = 0 unrotated); rotated ICs are simulated",
    }
    return simulate(
        x0,
        preset=preset,
        n_ctrl=n_ctrl,
        horizon_s=horizon_s,
        step_s=step_s,
        substeps=substeps,
        pin_initial=pin_initial,
        workers=workers,
        progress=progress,
        metadata=extra,
    )


# --------------------------------------------------------------------------------------------
# files

_REGENERATE = "regenerate it with `twin dataset generate`"


def save(ds: TrajectoryDataset, path: str | os.PathLike[str]) -> Path:
    """Write ``ds`` to one uncompressed ``.npz`` at ``path`` (exactly; atomically replaced)."""
    path = Path(path)
    text = json.dumps(ds.metadata, allow_nan=False, sort_keys=True)
    arrays = {
        "x0": ds.x0,
        "times_s": ds.times_s,
        "trajectories": ds.trajectories,
        "control_points": ds.control_points,
        "knots": ds.knots,
        "degree": np.array(ds.degree, dtype=np.int64),
        "metadata": np.array(text),  # 0-d unicode array: loads without pickle
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise DataError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


@contextlib.contextmanager
def _open_npz(path: Path) -> Iterator[np.lib.npyio.NpzFile]:
    """Open ``path`` as an npz archive (no pickle), closing the file whatever happens."""
    if not path.exists():
        raise DataError(f"{path}: no such file; create one with `twin dataset generate -o {path}`")
    if path.is_dir():
        raise DataError(f"{path} is a directory, not a dataset file")
    try:
        f = open(path, "rb")  # noqa: SIM115 (closed below; np.load leaks it on a bad zip)
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from None
    with f:
        try:
            npz = np.load(f, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise DataError(
                f"{path} is not a twin dataset (.npz) or is damaged ({exc}); {_REGENERATE}"
            ) from None
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise DataError(f"{path} holds a single .npy array, not a twin dataset; {_REGENERATE}")
        with npz:
            yield npz


def _parse_metadata(path: Path, raw: np.ndarray) -> dict[str, Any]:
    if raw.dtype.kind != "U" or raw.ndim != 0:
        raise DataError(f"{path}: metadata is not a JSON string; {_REGENERATE}")
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: metadata is not valid JSON ({exc.msg}); {_REGENERATE}") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: metadata is not a JSON object; {_REGENERATE}")
    version = meta.get("format")
    if version != FORMAT_VERSION:
        raise DataError(
            f"{path} is format {version!r}, this twin {__version__} reads {FORMAT_VERSION!r}: "
            f"{_REGENERATE} or use a matching twin version"
        )
    return meta


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of a dataset file, without reading its arrays."""
    path = Path(path)
    with _open_npz(path) as npz:
        if "metadata" not in npz.files:
            raise DataError(f"{path} has no metadata: not a twin dataset; {_REGENERATE}")
        try:
            raw = npz["metadata"]
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise DataError(f"{path}: cannot read metadata ({exc}); {_REGENERATE}") from None
    return _parse_metadata(path, raw)


def load(path: str | os.PathLike[str]) -> TrajectoryDataset:
    """Read and validate a dataset written by ``save``; ``DataError`` says what is wrong."""
    path = Path(path)
    with _open_npz(path) as npz:
        missing = [k for k in ARRAY_KEYS if k not in npz.files]
        if missing:
            raise DataError(
                f"{path} is missing {', '.join(missing)}: not a twin dataset or an incomplete "
                f"one; {_REGENERATE}"
            )
        try:
            arrays = {k: npz[k] for k in ARRAY_KEYS}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise DataError(f"{path} is damaged or truncated ({exc}); {_REGENERATE}") from None
    meta = _parse_metadata(path, arrays.pop("metadata"))
    degree = arrays.pop("degree")
    if degree.shape != () or degree.dtype.kind not in "iu":
        raise DataError(f"{path}: degree must be one integer; {_REGENERATE}")
    problem = _shape_problem(degree=int(degree), **arrays)
    if problem is None:
        problem = _metadata_problem(meta, arrays, int(degree))
    if problem is None:
        bad = [k for k, a in arrays.items() if not np.all(np.isfinite(a))]
        problem = f"non-finite values in {', '.join(bad)}" if bad else None
    if problem:
        raise DataError(f"{path}: {problem}; {_REGENERATE}")
    return TrajectoryDataset(
        x0=arrays["x0"].astype(np.float64, copy=False),
        times_s=arrays["times_s"].astype(np.float64, copy=False),
        trajectories=arrays["trajectories"].astype(np.float32, copy=False),
        control_points=arrays["control_points"].astype(np.float64, copy=False),
        knots=arrays["knots"].astype(np.float64, copy=False),
        degree=int(degree),
        metadata=meta,
    )


def _metadata_problem(
    meta: dict[str, Any], arrays: dict[str, np.ndarray], degree: int
) -> str | None:
    """What disagrees between the metadata and the arrays, or None."""
    n = arrays["x0"].shape[0]
    try:
        total = meta["counts"]["total"]
        knots = meta["knots"]
        meta_degree = meta["degree"]
    except (KeyError, TypeError):
        return "metadata lacks counts, knots or degree"
    if total != n:
        return f"metadata counts {total} trajectories but the file holds {n}"
    if meta_degree != degree or not np.array_equal(np.asarray(knots, float), arrays["knots"]):
        return "the knots or degree in the metadata disagree with the arrays"
    return None
