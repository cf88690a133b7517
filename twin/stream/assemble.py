"""Assemble the default streaming twin from a configuration: KF, forecaster, error tracker."""

from __future__ import annotations

import os

from twin.stream.config import TwinConfig
from twin.stream.error_tracker import ErrorTracker
from twin.stream.estimator import KalmanEstimator
from twin.stream.forecaster import load_forecaster
from twin.stream.pipeline import EstimatorLike, Pipeline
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
    forecaster = load_forecaster(None if model_path is None else str(model_path), config.forecaster)
    return Pipeline(
        KalmanEstimator(config.estimator) if estimator is None else estimator,
        forecaster,
        ErrorTracker(),
        sink,
        config.pipeline,
    )
