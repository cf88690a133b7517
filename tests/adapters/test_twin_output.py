"""A twin output read back: the arrays equal what the pipeline handed the sink."""

from __future__ import annotations

import numpy as np
import pytest

from twin.adapters.mcap.twin_output import position_rmse, read_twin_output, run_figure
from twin.adapters.mcap.twin_sink import McapTwinSink
from twin.errors import DataError
from twin.simulator import default_mission, fly
from twin.simulator.source import FlightSource
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.sink import FanOut, Sink


class Keep(Sink):
    def __init__(self) -> None:
        self.estimates, self.forecasts, self.errors = [], [], []

    def estimate(self, est, log_ns):
        self.estimates.append(est)

    def forecast(self, fc, log_ns):
        self.forecasts.append(fc)

    def forecast_error(self, err, log_ns):
        self.errors.append(err)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("out") / "out.mcap"
    keep = Keep()
    flight = fly(default_mission(seed=2, duration_s=8.0), seed=2)
    with McapTwinSink(path, {"model_id": "x"}) as sink:
        summary = assemble(TwinConfig(), FanOut([sink, keep])).run(FlightSource(flight))
    return path, keep, summary, flight


def test_the_arrays_are_what_was_written(run):
    path, keep, summary, flight = run
    out = read_twin_output(path)
    assert out.estimate_t_ns.tolist() == [e.t_ns for e in keep.estimates]
    assert np.allclose(out.estimate_x, [e.x for e in keep.estimates])
    assert np.allclose(out.estimate_sigma, [e.sigma for e in keep.estimates])
    assert out.forecast_t0_ns.tolist() == [f.t0_ns for f in keep.forecasts]
    assert np.allclose(out.forecast_ctrl, [f.control_points for f in keep.forecasts], atol=1e-7)
    assert np.allclose(out.forecast_knots, keep.forecasts[0].knots)
    assert len(out.truth_t_ns) == len(flight.truth_t_ns)
    assert len(out.errors) == len(keep.errors) == summary["errors"]
    assert out.summary["status"] == "complete"


def test_rmse_from_the_json_matches_the_records(run):
    path, keep, _, _ = run
    out = read_twin_output(path)
    horizons, rmse = position_rmse(out.errors, "vs_truth")
    steady = [e for e in keep.errors if not (e.setpoint_changed or e.setpoint_stale)]
    expected = np.sqrt(np.mean([e.vs_truth[:, 0] ** 2 for e in steady], axis=0))
    assert horizons.tolist() == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert np.allclose(rmse, expected)
    assert run_figure(out) is not None


def test_unreadable_outputs_are_one_line(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        read_twin_output(tmp_path / "nope.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all")
    with pytest.raises(DataError, match="not a readable twin output"):
        read_twin_output(bad)
