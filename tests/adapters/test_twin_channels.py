"""The twin channels' direct JSON writers: the bytes ``json.dumps`` writes for the dicts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from twin.adapters.jsonable import jsonable
from twin.adapters.mcap import twin_channels as ch
from twin.frames import Setpoint
from twin.operator.bspline import BSplineBasis
from twin.stream.outputs import ERROR_HORIZONS_S, Estimate, Forecast, ForecastError


def _compact(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def test_sigma_is_the_estimates_sigma_to_the_bit():
    rng = np.random.default_rng(1)
    for k in range(50):
        P = rng.standard_normal((12, 12)) * 10.0 ** rng.integers(-9, 3, (12, 12))
        diagonal = np.diagonal(P).copy()
        diagonal[k % 12] = [-0.0, 0.0, math.nan, math.inf, -1e-300][k % 5]
        np.fill_diagonal(P, diagonal)
        est = Estimate(0, np.zeros(12), P)
        assert np.array(ch._sigma(P)).tobytes() == est.sigma.tobytes()


def _forecast(rng: np.random.Generator, setpoint: Setpoint, n: int = 20) -> Forecast:
    basis = BSplineBasis.clamped(n, 3, 2.5)
    ctrl = rng.standard_normal((n, 12)) * 10.0 ** rng.integers(-9, 3, (n, 12))
    return Forecast(7, 2.5, 3, basis.knots, ctrl, ctrl[0], setpoint, "m")


@pytest.mark.parametrize(
    "setpoint",
    [
        Setpoint((1.0, 2.0, -3.0), 0.5),
        Setpoint((1, 2.5, -3), 0),  # integers stay integers
        Setpoint((np.float64(1.5), -0.0, 3.0), np.float64(0.1)),  # numpy scalars
    ],
)
def test_forecast_setpoint_and_bounds_are_the_dicts_json(setpoint):
    rng = np.random.default_rng(2)
    fc = _forecast(rng, setpoint)
    assert json.loads(ch.forecast_json(fc))["setpoint"] == ch.forecast_message(fc)["setpoint"]
    text = ch.forecast_json(fc).decode()
    assert _compact(ch.forecast_message(fc)["setpoint"]).decode() in text
    assert ch.bounds_json(fc) == _compact(ch.bounds_message(fc))
    fc.control_points[3, 4] = math.inf  # an infinite bound is null
    assert ch.bounds_json(fc) == _compact(ch.bounds_message(fc))
    assert json.loads(ch.bounds_json(fc))["upper"]["vy"] is None


def _error(rng, horizons, present, shape=None, nan=False) -> ForecastError:
    rows = (len(horizons), 4) if shape is None else shape
    blocks = [rng.uniform(0, 1, rows) if there else None for there in present]
    if nan and blocks[0] is not None and blocks[0].size:
        blocks[0][0, -1] = math.nan
    vs_e, vs_t, cv_e, cv_t = blocks
    return ForecastError(3, horizons, vs_e, cv_e, vs_t, cv_t, True, False)


@pytest.mark.parametrize("horizons", [ERROR_HORIZONS_S, (0.5, 1.0), (1.0,), ()])
def test_error_json_is_the_dicts_json_for_any_blocks_present(horizons):
    rng = np.random.default_rng(3)
    for k in range(16):
        present = tuple(bool(k >> b & 1) for b in range(4))
        err = _error(rng, horizons, present, nan=k % 3 == 0)
        assert ch.error_json(err) == _compact(ch.error_message(err)), present


def test_error_json_of_odd_horizons_and_shapes_is_what_the_dict_path_does():
    rng = np.random.default_rng(4)
    shared_key = _error(rng, (0.5, 0.51), (True, True, False, False))  # both "t0_5"
    assert ch.error_json(shared_key) == _compact(ch.error_message(shared_key))
    longer = _error(rng, (0.5, 1.0), (True, False, True, False), shape=(3, 4))
    assert ch.error_json(longer) == _compact(ch.error_message(longer))  # the dict's 2 rows
    narrower = _error(rng, (0.5, 1.0), (True, False, False, False), shape=(2, 3))
    with pytest.raises(IndexError):  # as the dict path fails
        ch.error_json(narrower)


@pytest.mark.parametrize(
    "snapshot",
    [
        {"status": "running", "inputs": {"messages": 1, "by_type": {"A": 2}}, "x": 0.5},
        {"a": [1, 2.5, (3, -0.0)], "b": None, "c": True, "d": 'é"\\'},
        {"x": math.nan, "y": [math.inf]},  # non-finite: null
        {"x": np.float64(1.5), "y": {"z": [np.int64(3)]}, "w": np.arange(3)},  # numpy values
        {1: "int key", "t": {True: 1}},  # keys jsonable turns into str()
    ],
)
def test_stats_json_is_dumps_of_jsonable(snapshot):
    assert ch.stats_json(snapshot) == _compact(jsonable(snapshot))
