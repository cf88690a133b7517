"""The worker processes of replay: the reader+estimator source and the writer sink."""
