"""The hybrid B-spline operator: x0 (N, 12) -> control points (N, l, 12) -> trajectory via B(t).

``x_hat(t) = B(t) M(x0)``: a network M maps the initial state to the control points of one cubic
B-spline per state component on fixed knots, so a whole trajectory is one forward pass. The
input is normalised by stored mean/std; the network emits the control points after the first,
as offsets from x0 scaled per component by stored scales; the first control point is pinned to
x0, so (clamped knots) the forecast starts exactly at the initial state.

An operator may carry an expert (``with_expert``): a second operator of the same basis, trained
on a box of initial states (the paper's training box), that answers for the inputs inside that
box while this one answers for the rest. Its weights are in the same ``state_dict`` (names
``expert.*``), so training or fine-tuning the pair trains each on its own inputs.

torch is imported here; import this module only where a model is built or run.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from twin.errors import ConfigError
from twin.operator.bspline import BSplineBasis, SplineFitter


class BSplineOperator(nn.Module):
    """Network + normalisation + basis. ``forward(x0 (N, 12)) -> control points (N, l, 12)``."""

    def __init__(
        self,
        net: nn.Module,
        knots: np.ndarray,
        degree: int,
        in_mean: np.ndarray,
        in_std: np.ndarray,
        out_scale: np.ndarray,
        n_samples: int = 251,
    ) -> None:
        super().__init__()
        self.net = net
        self.basis = BSplineBasis(np.asarray(knots, dtype=float), degree)
        if np.any(np.asarray(in_std) <= 0) or np.any(np.asarray(out_scale) <= 0):
            raise ConfigError("normalisation scales must be positive")
        self.register_buffer("in_mean", torch.as_tensor(in_mean, dtype=torch.float32))
        self.register_buffer("in_std", torch.as_tensor(in_std, dtype=torch.float32))
        self.register_buffer("out_scale", torch.as_tensor(out_scale, dtype=torch.float32))
        fitter = SplineFitter(self.basis, np.linspace(*self.basis.domain, n_samples))
        self.register_buffer("design", torch.as_tensor(fitter.design, dtype=torch.float32))
        gram = fitter.design.T @ fitter.design / n_samples
        self.register_buffer("gram", torch.as_tensor(gram, dtype=torch.float32))
        self.expert: BSplineOperator | None = None

    def with_expert(self, expert: BSplineOperator, box: np.ndarray) -> BSplineOperator:
        """This operator, answering through ``expert`` for every x0 with ``|x0| <= box`` in
        each component (box (12,), state units, the operator's input frame). The expert needs
        this operator's basis and samples; returns self."""
        if expert.expert is not None:
            raise ConfigError("an expert cannot carry an expert of its own")
        same = expert.n_ctrl == self.n_ctrl and torch.equal(expert.design, self.design)
        if not same:
            raise ConfigError("the expert's basis or samples differ from the operator's")
        box, dim = np.asarray(box, dtype=float), int(self.in_mean.shape[0])
        if box.shape != (dim,) or not np.all(box > 0):
            raise ConfigError(f"an expert's box needs {dim} positive half-widths")
        self.expert = expert
        # float64, as in the model file: the edge where the numpy path puts it
        self.register_buffer("expert_box", torch.as_tensor(box, dtype=torch.float64))
        return self

    def inside_expert(self, x0: torch.Tensor) -> torch.Tensor:
        """(N,) bool: which initial states x0 (N, 12) the expert answers for (all False
        without one)."""
        if self.expert is None:
            return torch.zeros(x0.shape[0], dtype=torch.bool, device=x0.device)
        return (x0.abs() <= self.expert_box).all(dim=1)

    @property
    def n_ctrl(self) -> int:
        return self.basis.n_ctrl

    def forward(self, x0: torch.Tensor) -> torch.Tensor:
        """Control points (N, l, 12) in raw state units for initial states x0 (N, 12): x0, then
        x0 + ``offsets(x0)``."""
        rest = x0[:, None, :] + self.offsets(x0)
        return torch.cat([x0[:, None, :], rest], dim=1)

    def offsets(self, x0: torch.Tensor) -> torch.Tensor:
        """The scaled network outputs D (N, l - 1, 12) for x0 (N, 12): the control points
        after the first are x0 + D; with an expert, its D for the x0 inside its box."""
        if self.expert is None:
            return self._own_offsets(x0)
        inside = self.inside_expert(x0)
        n_inside = int(inside.sum())
        if n_inside == 0:
            return self._own_offsets(x0)
        if n_inside == x0.shape[0]:
            return self.expert.offsets(x0)
        out = x0.new_empty(x0.shape[0], self.n_ctrl - 1, x0.shape[1])
        out[inside] = self.expert.offsets(x0[inside])
        out[~inside] = self._own_offsets(x0[~inside])
        return out

    def _own_offsets(self, x0: torch.Tensor) -> torch.Tensor:
        """This operator's own D (N, l - 1, 12), without the expert."""
        return self.net((x0 - self.in_mean) / self.in_std) * self.out_scale

    def trajectory(self, x0: torch.Tensor) -> torch.Tensor:
        """The sampled forecast (N, M, 12) on the model's sample grid (251 x 0.01 s)."""
        return torch.matmul(self.design, self(x0))

    def trajectory_mse(self, ctrl_pred: torch.Tensor, ctrl_true: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the sampled trajectories of two control-point sets (N, l, 12).

        Equals ``mean((B C_pred - B C_true)^2)`` over N, the samples and 12 components, computed
        through the Gram matrix ``B'B / M`` (l x l) instead of the samples.
        """
        d = ctrl_pred - ctrl_true
        return torch.einsum("nik,ij,njk->", d, self.gram, d) / (d.shape[0] * d.shape[2])


def normalisation(x0: np.ndarray, ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Input mean and std (12,) of x0 (N, 12); output scale (12,): std of ctrl[:, 1:] - x0."""
    in_mean = x0.mean(axis=0)
    in_std = np.maximum(x0.std(axis=0), 1e-6)
    out_scale = np.maximum((ctrl[:, 1:] - x0[:, None, :]).std(axis=(0, 1)), 1e-6)
    return in_mean, in_std, out_scale
