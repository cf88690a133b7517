"""The physics baseline: a closed loop rolled out from the same estimate toward the same
setpoint as each forecast.

What a user with a model of the vehicle gets without any learning: the forecast's own input
(``twin.stream.forecaster.operator_input``: the estimate relative to the setpoint, in the frame
moving with the reference when it moves) is integrated through a closed loop, and the result is
mapped back to the local NED frame exactly as the forecaster maps the operator's output
(``from_setpoint_frame`` plus the reference's own motion, ``reference_motion``).

Two closed loops:

- ``reference`` (default): the reference vehicle under the paper's LQR
  (``twin.vehicle.closed_loop.ClosedLoop.reference``) on the model's dynamics preset, the very
  system the shipped operator imitates, integrated by RK4 (10 ms steps);
- ``linear``: a linear closed loop ``edot = A e`` (12 x 12), e.g. one identified from a
  vehicle's logs, rolled out exactly with the matrix exponential.

A rollout that leaves the state space (non-finite, or beyond ``MAX_ERROR_M`` of the setpoint:
a linear controller driven far outside its design point can flip the vehicle) is replaced by
the hold position and counted (``diverged``), so one absurd rollout cannot dominate a score.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from twin.frames import ORIGIN, from_setpoint_frame
from twin.state import STATE_DIM
from twin.stream.forecaster import operator_input, reference_motion
from twin.stream.outputs import Forecast

#: A rollout: setpoint-relative initial states (N, 12) and times (K,) s -> states (N, K, 12).
Rollout = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: A rolled-out position error beyond this (m) is a diverged rollout.
MAX_ERROR_M = 1e3
#: RK4 step of the nonlinear rollout (s): within 1e-6 m of an adaptive DOP853 solution
RK4_STEP_S = 0.01


@dataclass
class PhysicsBaseline:
    """A closed-loop rollout baseline: ``name`` says which closed loop; ``rollout`` integrates
    it; ``diverged`` counts rollouts replaced by the hold position."""

    name: str
    rollout: Rollout
    diverged: int = field(default=0)

    @classmethod
    def reference(cls, preset: str | None = None) -> PhysicsBaseline:
        """The reference vehicle under the paper's LQR on dynamics ``preset`` (default: the
        default preset), integrated by RK4."""
        from twin.vehicle.closed_loop import ClosedLoop
        from twin.vehicle.dynamics import DEFAULT_PRESET
        from twin.vehicle.integrate import rk4

        loop = ClosedLoop.reference(preset or DEFAULT_PRESET)

        def rollout(e0: np.ndarray, times_s: np.ndarray) -> np.ndarray:
            t = np.concatenate([[0.0], times_s])
            substeps = max(1, round(float(np.max(np.diff(t))) / RK4_STEP_S))
            with np.errstate(all="ignore"):
                return rk4(lambda s: loop.rhs_cf(s, ORIGIN), e0, t, substeps)[:, 1:]

        return cls(f"reference LQR closed loop ({loop.preset})", rollout)

    @classmethod
    def linear(cls, a: np.ndarray, name: str = "linear closed loop") -> PhysicsBaseline:
        """The linear closed loop ``edot = a e`` (a: (12, 12), 1/s), rolled out exactly."""
        from scipy.linalg import expm

        a = np.asarray(a, dtype=float)
        if a.shape != (STATE_DIM, STATE_DIM) or not np.all(np.isfinite(a)):
            raise ValueError(f"a closed-loop matrix must be finite 12 x 12, got {a.shape}")

        def rollout(e0: np.ndarray, times_s: np.ndarray) -> np.ndarray:
            phi = np.stack([expm(a * float(t)) for t in times_s])  # (K, 12, 12)
            return np.einsum("kij,nj->nki", phi, e0)

        return cls(name, rollout)

    @classmethod
    def for_model(cls, model_path: str | None) -> PhysicsBaseline:
        """The closed loop a model file stands for: the linear closed loop identified for a
        fine-tuned vehicle (``recipe.finetune.identified.a``) where it has one, else the
        reference closed loop on its dynamics preset. ``None``: the shipped model's."""
        from twin.operator.model_file import read_model_file, resolve_model

        meta = read_model_file(resolve_model(model_path))["meta"]
        identified = meta.get("recipe", {}).get("finetune", {}).get("identified")
        if identified and identified.get("a") is not None:
            return cls.linear(np.array(identified["a"]), "identified linear closed loop")
        return cls.reference(meta.get("preset"))

    def positions(self, forecasts: Sequence[Forecast], times_s: np.ndarray) -> np.ndarray:
        """Positions (N, K, 3) m, local NED, of the closed loop rolled out from each
        forecast's ``x0`` toward its ``setpoint``, at ``times_s`` (K,) s after its t0."""
        times_s = np.asarray(times_s, dtype=float)
        n = len(forecasts)
        if n == 0:
            return np.zeros((0, times_s.size, 3))
        e0 = np.array([operator_input(fc.x0, fc.setpoint) for fc in forecasts])  # (N, 12)
        rel = self.rollout(e0, times_s)  # (N, K, 12)
        bad = ~np.all(np.isfinite(rel), axis=(1, 2)) | (
            np.max(
                np.abs(rel[..., 0:3]), axis=(1, 2), initial=0.0, where=np.isfinite(rel[..., 0:3])
            )
            > MAX_ERROR_M
        )
        out = np.empty((n, times_s.size, 3))
        for i, fc in enumerate(forecasts):
            x0 = np.asarray(fc.x0, dtype=float)
            if bad[i]:
                out[i] = x0[0:3]
                continue
            states = from_setpoint_frame(rel[i], fc.setpoint)
            if fc.setpoint.moving:
                states = states + reference_motion(fc.setpoint, times_s)
            out[i] = states[:, 0:3]
        self.diverged += int(bad.sum())
        return out


__all__ = ["MAX_ERROR_M", "PhysicsBaseline", "Rollout"]
