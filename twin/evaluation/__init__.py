"""Evaluation: the paper's offline evaluation, its report and figures."""
