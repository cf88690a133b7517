"""Synthetic datasets: generation, labels, process-pool determinism, files."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from twin.datasets.synthetic import (
    FORMAT_VERSION,
    TrajectoryDataset,
    generate,
    load,
    read_metadata,
    save,
)
from twin.errors import DataError
from twin.frames import rotate_about_z
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.integrate import solve_reference

ROT = (np.pi / 4, -np.pi / 2)  # smooth rotations (no yaw error near +-pi), for tight checks


@pytest.fixture(scope="module")
def small() -> TrajectoryDataset:
    return generate(12, rotations=ROT, seed=5, workers=1)


def test_shapes_dtypes_and_metadata(small: TrajectoryDataset) -> None:
    ds = small
    assert len(ds) == 36
    assert ds.x0.shape == (36, 12) and ds.x0.dtype == np.float64
    assert ds.times_s.shape == (251,) and ds.times_s[-1] == 2.5
    assert ds.trajectories.shape == (36, 251, 12) and ds.trajectories.dtype == np.float32
    assert ds.control_points.shape == (36, 50, 12) and ds.control_points.dtype == np.float64
    assert ds.knots.shape == (54,) and ds.degree == 3
    m = ds.metadata
    assert m["format"] == FORMAT_VERSION
    assert m["counts"] == {"base": 12, "rotations": 2, "total": 36}
    assert m["rotation_angles_rad"] == list(ROT)
    assert m["seed"] == 5 and m["preset"] == "rigid-body" and m["substeps"] == 4
    assert m["dt_s"] == pytest.approx(0.0025) and m["knots"] == ds.knots.tolist()
    json.dumps(m, allow_nan=False)


def test_control_points_reproduce_trajectories(small: TrajectoryDataset) -> None:
    ds = small
    rebuilt = ds.fitter.reconstruct(ds.control_points)
    assert np.mean((rebuilt - ds.trajectories) ** 2) < 1e-8
    assert ds.metadata["fit_mse"] < 1e-8
    np.testing.assert_array_equal(ds.control_points[:, 0], ds.x0)  # pinned: s(0) = x0
    np.testing.assert_allclose(ds.trajectories[:, 0], ds.x0, rtol=1e-6, atol=1e-6)


def test_unpinned_fit_is_plain_least_squares() -> None:
    ds = generate(4, rotations=(), workers=1, pin_initial=False)
    assert ds.metadata["pin_initial"] is False
    np.testing.assert_allclose(ds.control_points[:, 0], ds.x0, atol=1e-3)
    y = ds.fitter.fit(ds.trajectories.astype(np.float64))
    np.testing.assert_allclose(ds.control_points, y, atol=1e-5)
    assert ds.metadata["fit_mse"] < 1e-8


def test_trajectories_match_a_reference_solver(small: TrajectoryDataset) -> None:
    loop = ClosedLoop.reference()
    for i in (0, 13, 30):
        ref = solve_reference(loop.rhs_cf, small.x0[i], small.times_s, "DOP853", 1e-10, 1e-10)
        # stored as float32: half a float32 ulp (<= 2^-24 |x|) of rounding, plus RK4's own error
        # at dt 2.5 ms (<= 5e-8 over 1000 ICs: tests/vehicle/test_integrate.py, slow)
        np.testing.assert_allclose(small.trajectories[i], ref, rtol=2.0**-24, atol=1e-7)


def test_rotated_initial_conditions_are_simulated(small: TrajectoryDataset) -> None:
    ds, n = small, 12
    for k, angle in enumerate(ROT, start=1):
        rows = slice(k * n, (k + 1) * n)
        np.testing.assert_allclose(ds.x0[rows], rotate_about_z(ds.x0[:n], angle), atol=1e-12)
        rotated_base = rotate_about_z(ds.trajectories[:n].astype(float), angle)
        # rotation about z is not a symmetry of the closed loop: the trajectories differ
        gap = np.abs(ds.trajectories[rows] - rotated_base).max(axis=(1, 2))
        assert np.all(gap > 1e-2)


def test_workers_do_not_change_the_result() -> None:
    one = generate(10, rotations=ROT, seed=2, workers=1)
    two = generate(10, rotations=ROT, seed=2, workers=2)
    for name in ("x0", "times_s", "trajectories", "knots"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name), err_msg=name)
    # the least-squares fit is one matmul per chunk: BLAS may round the last bit differently
    # for another chunk shape, so the control points agree to rounding, not bit for bit
    np.testing.assert_allclose(one.control_points, two.control_points, rtol=0, atol=1e-13)
    fits = ("fit_mse", "fit_mse_median", "fit_mse_max")
    assert {k: v for k, v in one.metadata.items() if k not in fits} == {
        k: v for k, v in two.metadata.items() if k not in fits
    }
    for k in fits:
        assert one.metadata[k] == pytest.approx(two.metadata[k], rel=1e-9)


def test_progress_callback_reaches_total() -> None:
    calls: list[tuple[int, int]] = []
    generate(3, rotations=(), workers=1, progress=lambda d, t: calls.append((d, t)))
    assert calls and calls[-1] == (3, 3)


def test_round_trip_is_exact(small: TrajectoryDataset, tmp_path: Path) -> None:
    path = save(small, tmp_path / "set.npz")
    assert path == tmp_path / "set.npz" and list(tmp_path.iterdir()) == [path]
    back = load(path)
    for name in ("x0", "times_s", "trajectories", "control_points", "knots"):
        a, b = getattr(small, name), getattr(back, name)
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert back.degree == small.degree
    assert back.metadata == small.metadata
    assert read_metadata(path) == small.metadata


def test_path_is_kept_as_given(small: TrajectoryDataset, tmp_path: Path) -> None:
    path = save(small, tmp_path / "set.data")
    assert path.exists() and not (tmp_path / "set.data.npz").exists()
    assert len(load(path)) == 36


def _one_line(exc: pytest.ExceptionInfo[DataError]) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DataError) as exc:
        load(tmp_path / "nope.npz")
    assert "no such file" in _one_line(exc)


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "junk.npz"
    path.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(DataError) as exc:
        load(path)
    assert "not a twin dataset" in _one_line(exc)


def test_truncated_file(small: TrajectoryDataset, tmp_path: Path) -> None:
    path = save(small, tmp_path / "set.npz")
    data = path.read_bytes()
    for cut in (100, len(data) // 2, len(data) - 10):
        path.write_bytes(data[:cut])
        with pytest.raises(DataError) as exc:
            load(path)
        _one_line(exc)


def test_corrupted_member(small: TrajectoryDataset, tmp_path: Path) -> None:
    path = save(small, tmp_path / "set.npz")
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("trajectories.npy")
    mid = info.header_offset + 200 + info.file_size // 2  # inside the array's bytes
    data[mid] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError) as exc:
        load(path)
    _one_line(exc)


def test_missing_keys(small: TrajectoryDataset, tmp_path: Path) -> None:
    path = tmp_path / "partial.npz"
    np.savez(path, x0=small.x0, knots=small.knots)
    with pytest.raises(DataError) as exc:
        load(path)
    msg = _one_line(exc)
    assert "missing" in msg and "control_points" in msg and "trajectories" in msg


def _rewrite(small: TrajectoryDataset, path: Path, **changes: object) -> Path:
    arrays = {
        "x0": small.x0,
        "times_s": small.times_s,
        "trajectories": small.trajectories,
        "control_points": small.control_points,
        "knots": small.knots,
        "degree": np.array(3),
        "metadata": np.array(json.dumps(small.metadata)),
    }
    arrays.update(changes)  # type: ignore[arg-type]
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


def test_wrong_shapes_version_and_metadata(small: TrajectoryDataset, tmp_path: Path) -> None:
    meta2 = {**small.metadata, "format": "twin-dataset/99"}
    cases = {
        "shape": {"control_points": small.control_points[:, :40]},
        "count": {"x0": small.x0[:5]},
        "version": {"metadata": np.array(json.dumps(meta2))},
        "json": {"metadata": np.array("{not json")},
        "nan": {"x0": np.where(np.eye(36, 12) > 0, np.nan, small.x0)},
        "object": {"metadata": np.array([{"a": 1}], dtype=object)},
    }
    expected = {
        "shape": "control_points",
        "count": "expected (5, 251, 12)",
        "version": "twin-dataset/99",
        "json": "JSON",
        "nan": "non-finite",
        "object": "damaged",
    }
    for name, change in cases.items():
        path = _rewrite(small, tmp_path / f"{name}.npz", **change)
        with pytest.raises(DataError) as exc:
            load(path)
        assert expected[name] in _one_line(exc), name


def test_a_plain_npy_file_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "a.npz"
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(DataError) as exc:
        load(path)
    assert "single .npy" in _one_line(exc)
