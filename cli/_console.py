"""The console sink: a live status line while a run goes, a summary table at the end."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from twin.stream.error_tracker import last_horizon_position
from twin.stream.outputs import ERROR_GROUPS, ERROR_HORIZONS_S, ForecastError
from twin.stream.sink import Sink

#: Column units of the error groups.
_UNITS = {"position": "m", "velocity": "m/s", "attitude": "rad", "rates": "rad/s"}


#: MAV_TYPE names of the vehicles the console names (the rest by number).
_MAV_TYPES = {
    1: "fixed wing",
    2: "quadrotor",
    3: "coaxial",
    4: "helicopter",
    13: "hexarotor",
    14: "octorotor",
    15: "tricopter",
    19: "VTOL",
    20: "VTOL",
    21: "VTOL",
    29: "dodecarotor",
}


def _vehicles(inputs: dict, twins: list[dict]) -> str:
    """The vehicles of an input (those with a twin first, the primary one first of all), and
    what else was passed through."""
    twinned = {str(t.get("sysid")): bool(t.get("primary")) for t in twins}
    if not twinned and inputs.get("followed_sysid", -1) != -1:
        twinned = {str(inputs["followed_sysid"]): True}
    counts = inputs.get("by_component", {})

    def order(item: tuple[str, int]) -> tuple[bool, bool]:
        sysid = item[0].split(":")[0]
        return (not twinned.get(sysid, False), sysid not in twinned)

    parts = []
    for comp, mav_type in sorted(inputs.get("vehicle_types", {}).items(), key=order):
        kind = _MAV_TYPES.get(mav_type, f"MAV_TYPE {mav_type}")
        sysid = comp.split(":")[0]
        mark = " (twin, primary)" if twinned.get(sysid) else " (twin)" if sysid in twinned else ""
        parts.append(f"{comp} {kind}, {_n(counts.get(comp, 0))} messages{mark}")
    seen = "; ".join(parts) if parts else "none by HEARTBEAT"
    return (
        f"{seen}; {_n(inputs.get('other_components', 0))} messages of other components (ground "
        "station, gimbal, companion, vehicles not asked for) passed through, not fused"
    )


def _twin_line(twin: dict) -> str:
    """One vehicle's twin in a line: who, what it did, its position error against constant
    velocity at the last horizon."""
    kind = _MAV_TYPES.get(twin.get("mav_type"), "vehicle")  # type: ignore[arg-type]
    head = (
        f"  vehicle {twin.get('sysid')} {kind}"
        + (" (primary: the tables below)" if twin.get("primary") else "")
        + (" [closed: went silent]" if twin.get("status") == "closed" else "")
        + f": {_n(twin.get('messages', 0))} messages, {_n(twin.get('estimates', 0))} estimates, "
        f"{_n(twin.get('forecasts', 0))} forecasts, {_n(twin.get('errors', 0))} realised"
    )
    cells = []
    for subset, title in (("steady", "setpoint held"), ("changed", "changed")):
        found = last_horizon_position(twin.get("error_summary") or {}, subset)
        if found is not None:
            reference, ours, cv = found
            cells.append(f"{title} twin {ours:.3f} m vs cv {cv:.3f} m (vs {reference})")
    if cells:
        head += f"; position RMSE at {ERROR_HORIZONS_S[-1]:g} s: " + ", ".join(cells)
    return head


def _n(value: Any) -> str:
    return f"{value:,}" if isinstance(value, int) else str(value)


class ConsoleSink(Sink):
    """Prints a status line (``live=True``: refreshed in place at most ``refresh_s``) and the
    final summary to ``stream``; ``quiet`` prints nothing."""

    def __init__(
        self,
        stream: TextIO | None = None,
        *,
        live: bool = False,
        quiet: bool = False,
        refresh_s: float = 0.5,
    ) -> None:
        self.stream = stream or sys.stderr
        self.live = live
        self.quiet = quiet
        self.refresh_s = refresh_s
        self._last_print = 0.0
        self._last_error: ForecastError | None = None
        self._printed_status = False

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        self._last_error = err

    def note(self, t_ns: int, log_ns: int, level: str, text: str) -> None:
        if not self.quiet and level in ("warning", "error"):
            self._clear_status()
            print(f"{level}: {text}", file=self.stream, flush=True)

    def stats(self, snapshot: dict[str, Any], log_ns: int) -> None:
        if self.quiet or not self.live or snapshot.get("status") != "running":
            return
        now = time.monotonic()
        if now - self._last_print < self.refresh_s:
            return
        self._last_print = now
        self.stream.write("\r" + status_line(snapshot, self._last_error) + "\x1b[K")
        self.stream.flush()
        self._printed_status = True

    def _clear_status(self) -> None:
        if self._printed_status:
            self.stream.write("\r\x1b[K")
            self._printed_status = False

    def finish(self, summary: dict[str, Any]) -> None:
        if self.quiet or summary.get("status") == "error":  # the error is its own one line
            return
        self._clear_status()
        print(summary_table(summary), file=self.stream, flush=True)


def status_line(snapshot: dict[str, Any], last: ForecastError | None) -> str:
    """One line: input time, messages, estimates, forecasts, last realised error, latency."""
    inputs = snapshot.get("inputs", {})
    parts = [
        f"t {snapshot.get('autopilot_span_s', 0):7.1f} s",
        f"msgs {_n(inputs.get('messages', 0))}",
        f"fc {_n(snapshot.get('forecasts', 0))}",
        f"rejected {_n(_rejections(snapshot))}",
    ]
    if last is not None:
        i = len(last.horizons_s) - 1
        parts.append(f"pos err@{last.horizons_s[i]:g}s {last.vs_estimate[i, 0]:.3f} m")
    p99 = snapshot.get("latency", {}).get("p99_us")
    if p99 is not None:
        parts.append(f"p99 {p99 / 1000:.2f} ms")
    return "  ".join(parts)


def _rejections(summary: dict[str, Any]) -> int:
    """Measurements the chi-square gate rejected, over every type (``<Type>.rejected``)."""
    counts = summary.get("estimator", {})
    return sum(v for k, v in counts.items() if k.endswith(".rejected") and isinstance(v, int))


def _restarts(summary: dict[str, Any]) -> int:
    counts = summary.get("estimator", {})
    return sum(v for k, v in counts.items() if k.endswith(".reinitialised") and isinstance(v, int))


def _rates(inputs: dict[str, Any], span_s: float) -> str:
    by_type = inputs.get("by_type", {})
    if not by_type or span_s <= 0:
        return "-"
    top = sorted(by_type.items(), key=lambda kv: -kv[1])[:8]
    more = len(by_type) - len(top)
    text = ", ".join(f"{k} {v / span_s:.1f}" for k, v in top)
    return text + (f", ... (+{more} types)" if more > 0 else "") + " Hz"


def error_table(errors: dict[str, Any]) -> list[str]:
    """Lines of the RMSE table of an error summary (``ErrorSummary.as_dict()``)."""
    lines = []
    for subset, title in (("steady", "no setpoint change"), ("changed", "setpoint changed")):
        block = errors.get(subset)
        if not block or not block.get("count"):
            continue
        lines.append(f"forecast RMSE, {title} ({_n(block['count'])} forecasts):")
        header = "  vs       method  " + "".join(
            f"{'tau=' + format(t, 'g') + 's':>10}" for t in ERROR_HORIZONS_S
        )
        for reference in ("truth", "estimate"):
            for method in ("twin", "cv"):
                table = block.get(f"{method}_vs_{reference}")
                if not table:
                    continue
                for group in ERROR_GROUPS:
                    row = table.get(group)
                    if row is None:
                        continue
                    if header:
                        lines.append(header)
                        header = ""
                    cells = "".join(
                        f" {v:9.4f}" if isinstance(v, float) else f"{'-':>10}" for v in row
                    )
                    lines.append(f"  {reference:<8} {method:<6} {group:<9}{cells} {_UNITS[group]}")
    return lines


def summary_table(summary: dict[str, Any]) -> str:
    """The final summary as text."""
    inputs = summary.get("inputs", {})
    span = float(summary.get("autopilot_span_s") or 0.0)
    lines = [
        f"twin: {summary.get('source', '?')} — {summary.get('status', '?')}",
        f"  inputs    {_n(inputs.get('messages', 0))} messages of {len(inputs.get('by_type', {}))} "
        f"types; decoded {_n(inputs.get('decoded', 0))}, unknown {_n(inputs.get('unknown', 0))}, "
        f"bad CRC {_n(inputs.get('bad_crc', 0))}, bytes skipped {_n(inputs.get('bad_bytes', 0))}, "
        f"invalid {_n(inputs.get('invalid', 0))}",
        f"  stream    duplicated {_n(inputs.get('duplicated', 0))}, out of order "
        f"{_n(inputs.get('out_of_order', 0))}, clock resets {_n(inputs.get('clock_resets', 0))}, "
        f"stale {_n(inputs.get('stale', 0))}, lost (seq gaps) {_n(inputs.get('seq_gaps', 0))}"
        + (f", joined sessions {_n(inputs['sessions'])}" if inputs.get("sessions") else ""),
        f"  rates     {_rates(inputs, span)}",
    ]
    twins = summary.get("vehicles") or []
    if inputs.get("vehicles", 0) > 1 or inputs.get("other_components") or len(twins) > 1:
        lines.append(f"  vehicles  {_vehicles(inputs, twins)}")
    if len(twins) > 1:
        lines += [_twin_line(t) for t in twins]
    wall = summary.get("wall_s")
    speed = summary.get("x_realtime")
    lines.append(
        f"  time      {span:.1f} s of flight in {wall} s"
        + (f" ({speed:g}x real time, {summary.get('items_per_s')} msg/s)" if speed else "")
    )
    lines.append(
        f"  filter    {_n(summary.get('estimates', 0))} estimates, rejected by the gate "
        f"{_n(_rejections(summary))}, restarted from a measurement {_n(_restarts(summary))}"
    )
    lines.append(
        f"  forecasts {_n(summary.get('forecasts', 0))} issued ({summary.get('model_id', '?')}), "
        f"{_n(summary.get('errors', 0))} realised"
    )
    fc = summary.get("forecaster") or {}
    if fc:
        issued = fc.get("issued", 0)
        fallback, disarmed = fc.get("fallback", 0), fc.get("disarmed", 0)
        lines.append(
            f"  setpoints {_n(fc.get('targets', 0))} read"
            + (
                f" ({_n(summary['targets_unlocalised'])} global ones before an origin)"
                if summary.get("targets_unlocalised")
                else ""
            )
            + f"; forecasts by the operator {_n(issued - fallback - disarmed)}, "
            f"constant-velocity fallback {_n(fallback)}, disarmed (held) {_n(disarmed)}, "
            f"station-keeping {_n(fc.get('station_keeping', 0))}, "
            f"toward a waypoint {_n(fc.get('waypoint', 0))}"
            + (
                f", guarded (gave way to constant velocity or hold) {_n(fc['guarded'])}"
                if "guarded" in fc
                else ""
            )
        )
    lat, proc = summary.get("latency", {}), summary.get("processing", {})
    if lat.get("n"):
        lines.append(
            f"  latency   arrival -> forecast written: p50 {lat['p50_us'] / 1000:.2f} ms, "
            f"p99 {lat['p99_us'] / 1000:.2f} ms"
        )
    elif proc.get("n"):
        lines.append(
            f"  compute   per forecast step: p50 {proc['p50_us']:.0f} us, "
            f"p99 {proc['p99_us']:.0f} us"
        )
    lines += ["  " + line for line in error_table(summary.get("error_summary", {}))]
    return "\n".join(lines)
