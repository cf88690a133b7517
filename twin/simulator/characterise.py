"""Closed-loop step responses of the simulator's vehicles (how far each is from the reference).

``step_response(vehicle, step_m=2.0)`` hovers 10 m up, jumps a held setpoint ``step_m`` north at
t = 1 s and measures on the truth (no sensors): the 2 % settling time (the last time the position
error leaves a band of 2 % of the step), the overshoot along the step (% of the step), the peak
speed and tilt. ``python -m twin.simulator.characterise`` prints a table of every vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.frames import Setpoint
from twin.simulator.mission import Mission
from twin.simulator.truth import simulate_truth, simulate_truth_ticks
from twin.vehicle.closed_loop import ClosedLoop
from twin.vehicle.fleet import VEHICLES, ForeignVehicle, get_vehicle


@dataclass(frozen=True)
class StepResponse:
    """One step: times in s from the step, overshoot in % of the step."""

    vehicle: str
    step_m: float
    settling_s: float  # within 2 % of the step for good
    rise_s: float  # 10 % -> 90 %
    overshoot_pct: float
    peak_speed_mps: float
    peak_tilt_deg: float


def step_response(
    vehicle: str | ClosedLoop | ForeignVehicle,
    step_m: float = 2.0,
    duration_s: float = 21.0,
    rate_hz: int = 100,
    band: float = 0.02,
) -> StepResponse:
    """Fly a ``step_m`` held step north from a hover and measure it."""
    name = vehicle if isinstance(vehicle, str) else getattr(vehicle, "name", "custom")
    v = get_vehicle(vehicle) if isinstance(vehicle, str) else vehicle
    sp0 = Setpoint((0.0, 0.0, -10.0), 0.0)
    sp1 = Setpoint((step_m, 0.0, -10.0), 0.0)
    x0 = np.zeros(12)
    x0[2] = -10.0
    t_step = 1.0
    mission = Mission(duration_s, x0, ((0.0, sp0), (t_step, sp1)), name="step")
    if isinstance(v, ClosedLoop):
        truth = simulate_truth(mission, v, rate_hz)
    else:
        truth = simulate_truth_ticks(mission, v, rate_hz)
    k0 = round(t_step * rate_hz)
    t = (np.arange(truth.x.shape[0]) - k0) / rate_hz
    x = truth.x[k0:]
    t = t[k0:]
    along = x[:, 0] / step_m
    err = np.linalg.norm(x[:, 0:3] - np.array(sp1.pos_ned_m), axis=1)
    outside = np.nonzero(err > band * step_m)[0]
    settling = float(t[outside[-1] + 1]) if outside.size else 0.0
    if outside.size and outside[-1] + 1 >= t.size:
        settling = float("inf")
    i10 = int(np.argmax(along >= 0.1))
    i90 = int(np.argmax(along >= 0.9))
    tilt = np.degrees(np.arccos(np.clip(np.cos(x[:, 6]) * np.cos(x[:, 7]), -1, 1)))
    return StepResponse(
        vehicle=name,
        step_m=step_m,
        settling_s=settling,
        rise_s=float(t[i90] - t[i10]),
        overshoot_pct=float(max(0.0, along.max() - 1.0) * 100.0),
        peak_speed_mps=float(np.linalg.norm(x[:, 3:6], axis=1).max()),
        peak_tilt_deg=float(tilt.max()),
    )


def main() -> None:
    """Print the table for every registered vehicle."""
    print(f"{'vehicle':<18} {'step':>5} {'settle 2%':>10} {'rise':>6} {'overshoot':>10} "
          f"{'peak v':>7} {'tilt':>6}")  # fmt: skip
    for name in VEHICLES:
        r = step_response(name)
        print(
            f"{r.vehicle:<18} {r.step_m:4.1f}m {r.settling_s:9.2f}s {r.rise_s:5.2f}s "
            f"{r.overshoot_pct:9.1f}% {r.peak_speed_mps:5.2f}m/s {r.peak_tilt_deg:5.1f}°"
        )


if __name__ == "__main__":
    main()
