"""The streaming twin: the Source contract, sequencer, estimator, forecaster, error tracker,
outputs, pipeline, sinks and configuration."""
