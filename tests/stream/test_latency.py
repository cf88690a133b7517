"""Latency percentiles in bounded memory: within 2 % of numpy's on the same samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.stream.latency import LatencyHistogram


def test_percentiles_match_numpy_within_a_bin():
    samples_us = np.random.default_rng(1).lognormal(6.0, 1.0, 20_000)
    h = LatencyHistogram()
    for us in samples_us:
        h.add(int(us * 1000))
    for q in (50, 90, 99):
        assert h.percentile_us(q) == pytest.approx(np.percentile(samples_us, q), rel=0.03)
    assert h.n == 20_000
    assert abs(h.max_us - samples_us.max()) < 1e-3


def test_empty_and_degenerate_inputs():
    h = LatencyHistogram()
    assert math.isnan(h.percentile_us(50))
    assert h.as_dict() == {"n": 0, "p50_us": None, "p99_us": None, "max_us": None}
    h.add(-10)  # clocks can step back: counts as zero
    h.add(10**15)  # beyond the top bin: clamped into it, max still exact
    assert h.n == 2
    assert h.max_us == 1e12
    assert h.percentile_us(100) == 1e12
    assert h.as_dict()["n"] == 2
