"""Latency percentiles over a long run in bounded memory: a log-spaced histogram in microseconds.

Bins are 2 % wide from 1 µs to 100 s, so a percentile is exact to 2 %; exact minimum and maximum
are kept too.
"""

from __future__ import annotations

import math

import numpy as np

_LO_US = 1.0
_HI_US = 1e8
_GROWTH = 1.02
_NBINS = math.ceil(math.log(_HI_US / _LO_US) / math.log(_GROWTH)) + 2


class LatencyHistogram:
    """Accumulates latencies (ns) and answers percentiles (µs)."""

    def __init__(self) -> None:
        self.counts = np.zeros(_NBINS, dtype=np.int64)
        self.n = 0
        self.max_us = 0.0
        self.min_us = math.inf

    @classmethod
    def merged(cls, histograms: list[LatencyHistogram]) -> LatencyHistogram:
        """One histogram of every latency in ``histograms`` (exactly as if added to one)."""
        out = cls()
        for h in histograms:
            out.counts += h.counts
            out.n += h.n
            out.max_us = max(out.max_us, h.max_us)
            out.min_us = min(out.min_us, h.min_us)
        return out

    def add(self, latency_ns: int) -> None:
        """Records one latency in ns (negative values, a clock quirk, count as 0)."""
        us = max(latency_ns, 0) / 1000.0
        if us < _LO_US:
            i = 0
        else:
            i = min(int(math.log(us / _LO_US) / math.log(_GROWTH)) + 1, _NBINS - 1)
        self.counts[i] += 1
        self.n += 1
        self.max_us = max(self.max_us, us)
        self.min_us = min(self.min_us, us)

    def percentile_us(self, q: float) -> float:
        """The q-th percentile (0..100) in µs (upper bin edge, capped at the max); NaN if none."""
        if self.n == 0:
            return math.nan
        rank = q / 100.0 * self.n
        i = int(np.searchsorted(np.cumsum(self.counts), max(rank, 1), side="left"))
        if i >= _NBINS - 1:  # the overflow bin: only the maximum is known
            return float(self.max_us)
        return float(min(_LO_US * _GROWTH**i, self.max_us))

    def as_dict(self) -> dict[str, float | int | None]:
        """``n``, ``p50_us``, ``p99_us``, ``max_us`` (None when empty)."""
        if self.n == 0:
            return {"n": 0, "p50_us": None, "p99_us": None, "max_us": None}
        return {
            "n": self.n,
            "p50_us": round(self.percentile_us(50), 1),
            "p99_us": round(self.percentile_us(99), 1),
            "max_us": round(self.max_us, 1),
        }
