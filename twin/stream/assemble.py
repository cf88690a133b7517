"""Assemble the default streaming twin from a configuration: KF, forecaster (guarded with
``[forecaster] guard = true``), error tracker."""

from __future__ import annotations

import os

from twin.stream.config import TwinConfig
from twin.stream.error_tracker import ErrorTracker
from twin.stream.estimator import KalmanEstimator
from twin.stream.forecaster import load_forecaster
from twin.stream.guard import GuardedForecaster
from twin.stream.pipeline import EstimatorLike, ForecasterLike, Pipeline
from twin.stream.sink import Sink


def assemble(
    config: TwinConfig,
    sink: Sink,
    model_path: str | os.PathLike[str] | None = None,
    estimator: EstimatorLike | None = None,
) -> Pipeline:
    """A ``Pipeline`` of the Kalman filter, the forecaster on ``model_path`` (the shipped model
    when None) and the error tracker, writing to ``sink``. ``estimator``: instead of the
    configured Kalman filter (one running beside a worker's reader, say). A bad model file
    raises DataError here, before any input is read."""
    forecaster: ForecasterLike = load_forecaster(
        None if model_path is None else str(model_path), config.forecaster
    )
    fc = config.forecaster
    if fc.guard:
        forecaster = GuardedForecaster(
            forecaster,  # type: ignore[arg-type]
            fc.guard_window,
            fc.guard_margin,
            min_count=max(1, min(fc.guard_window // 2, 30)),
        )
    return Pipeline(
        KalmanEstimator(config.estimator) if estimator is None else estimator,
        forecaster,
        ErrorTracker(),
        sink,
        config.pipeline,
    )
