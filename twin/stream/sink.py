"""Where the twin's outputs go: the ``Sink`` interface and a fan-out over several sinks.

A sink gets every input item (for passthrough), the estimates, forecasts and realised errors,
log lines, periodic statistics and, once, the final summary. A run has one twin per vehicle;
each twin's outputs go to the sink's ``vehicle(sysid, primary)`` view. ``log_ns`` is the
arrival time of the input item that produced the output (so outputs line up with inputs in a
viewer); record times (``t_ns``, ``t0_ns``) are on the autopilot clock. Every method has a
do-nothing default, so a sink implements only what it writes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from twin.stream.outputs import Estimate, Forecast, ForecastError
from twin.stream.source import Received


class Sink:
    """Base class of every sink; each method may be overridden, none must be."""

    def received(self, item: Received) -> None:
        """An input item, as read (before any filtering)."""

    def vehicle(self, sysid: int, primary: bool) -> Sink:
        """The sink for the outputs (``estimate``, ``forecast``, ``forecast_error``) of the twin
        of vehicle ``sysid``; ``primary``: the run's first vehicle, whose outputs keep the
        single-vehicle layout. Asked once per twin. The base returns itself: a sink that does
        not tell vehicles apart gets every vehicle's outputs."""
        return self

    def estimate(self, est: Estimate, log_ns: int) -> None:
        """A filter estimate (possibly rate-limited by the pipeline)."""

    def forecast(self, fc: Forecast, log_ns: int) -> None:
        """A forecast, just issued."""

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        """A forecast's realised error, once its horizon has passed."""

    def frame_origin(
        self, origin_ned_m: tuple[float, float, float], t_ns: int, log_ns: int
    ) -> None:
        """Where this vehicle's local frame's origin lies in the primary vehicle's local frame
        (NED, m), at autopilot time ``t_ns``: called on a vehicle's view (not the primary's),
        once per statistics period while both frames have a geodetic origin."""

    def geodetic_origin(self, origin: tuple[float, float, float], t_ns: int, log_ns: int) -> None:
        """The geodetic origin (lat deg, lon deg, alt m MSL) of this vehicle's local frame, at
        autopilot time ``t_ns``: called on each vehicle's view when its filter first knows one
        and whenever it changes (checked once per statistics period)."""

    def note(self, t_ns: int, log_ns: int, level: str, text: str) -> None:
        """A log line (``level`` in debug, info, warning, error)."""

    def stats(self, snapshot: dict[str, Any], log_ns: int) -> None:
        """Running statistics (JSON-ready)."""

    def finish(self, summary: dict[str, Any]) -> None:
        """The final summary (JSON-ready); called once, also after an error or Ctrl-C."""


class FanOut(Sink):
    """Calls every sink in order; one call writes to the file, the viewer and the console."""

    def __init__(self, sinks: Sequence[Sink]) -> None:
        self.sinks = tuple(sinks)

    def received(self, item: Received) -> None:
        for s in self.sinks:
            s.received(item)

    def vehicle(self, sysid: int, primary: bool) -> Sink:
        views = [s.vehicle(sysid, primary) for s in self.sinks]
        if all(v is s for v, s in zip(views, self.sinks, strict=True)):
            return self
        return FanOut(views)

    def estimate(self, est: Estimate, log_ns: int) -> None:
        for s in self.sinks:
            s.estimate(est, log_ns)

    def forecast(self, fc: Forecast, log_ns: int) -> None:
        for s in self.sinks:
            s.forecast(fc, log_ns)

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        for s in self.sinks:
            s.forecast_error(err, log_ns)

    def frame_origin(
        self, origin_ned_m: tuple[float, float, float], t_ns: int, log_ns: int
    ) -> None:
        for s in self.sinks:
            s.frame_origin(origin_ned_m, t_ns, log_ns)

    def geodetic_origin(self, origin: tuple[float, float, float], t_ns: int, log_ns: int) -> None:
        for s in self.sinks:
            s.geodetic_origin(origin, t_ns, log_ns)

    def note(self, t_ns: int, log_ns: int, level: str, text: str) -> None:
        for s in self.sinks:
            s.note(t_ns, log_ns, level, text)

    def stats(self, snapshot: dict[str, Any], log_ns: int) -> None:
        for s in self.sinks:
            s.stats(snapshot, log_ns)

    def finish(self, summary: dict[str, Any]) -> None:
        for s in self.sinks:
            s.finish(summary)
