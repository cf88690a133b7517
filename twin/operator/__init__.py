"""The B-spline / neural-network operator: the basis, architectures, training, model files and the
numpy fast path."""
