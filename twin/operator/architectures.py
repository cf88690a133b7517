"""Network architectures of the operator, in a registry: 12-D normalised state -> control points.

Each builder takes ``n_out_points`` (control points the network emits, l - 1 when the first is
pinned to x0) and keyword options, and returns an ``nn.Module`` mapping (N, 12) -> (N, n_out, 12).

- ``fcnn``: the paper's FCNN, 12 linear layers 12 -> 120, ten 120 -> 120, 120 -> 600
  (219,360 parameters at l = 50; it always emits 50 x 12 values and the first point is dropped
  when pinned, so the count matches the paper).
- ``gru``: the paper's recurrent shape, a GRU(12 -> 120) run l times on the state and a
  120 -> 120 -> 120 -> 12 head applied at every step, one control point per step
  (78,732 parameters).
- ``resmlp``: ours, residual MLP blocks (width 256 by default) with SiLU.

torch is imported here; import this module only where a model is built or run.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from twin.errors import ConfigError

STATE = 12


class FCNN(nn.Module):
    """The paper's fully connected network: ``depth`` linear layers of ``width``."""

    def __init__(self, n_out_points: int, n_ctrl: int = 50, width: int = 120, depth: int = 12):
        super().__init__()
        if depth < 2:
            raise ConfigError("fcnn needs depth >= 2")
        dims = [STATE] + [width] * (depth - 1) + [n_ctrl * STATE]
        layers: list[nn.Module] = []
        for i in range(depth):
            layers.append(nn.Linear(dims[i], dims[i + 1]))
            if i < depth - 1:
                layers.append(nn.SiLU())
        self.net = nn.Sequential(*layers)
        self.n_out_points = n_out_points
        self.n_ctrl = n_ctrl

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.net(z).view(z.shape[0], self.n_ctrl, STATE)
        return out[:, self.n_ctrl - self.n_out_points :]


class GRUDecoder(nn.Module):
    """The paper's recurrent operator: a GRU fed the state at each of l steps, a point each."""

    def __init__(self, n_out_points: int, n_ctrl: int = 50, hidden: int = 120, head: int = 120):
        super().__init__()
        self.gru = nn.GRU(STATE, hidden, batch_first=True)
        self.head = nn.Sequential(
            nn.Linear(hidden, head), nn.SiLU(), nn.Linear(head, head), nn.SiLU(),
            nn.Linear(head, STATE),
        )  # fmt: skip
        self.n_out_points = n_out_points
        self.n_ctrl = n_ctrl

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        seq = z[:, None, :].expand(z.shape[0], self.n_ctrl, STATE)
        h, _ = self.gru(seq)
        return self.head(h)[:, self.n_ctrl - self.n_out_points :]


class ResidualBlock(nn.Module):
    """x + W2 silu(W1 silu(x))."""

    def __init__(self, width: int):
        super().__init__()
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(nn.functional.silu(self.fc1(nn.functional.silu(x))))


class ResMLP(nn.Module):
    """Ours: a lifting layer, ``blocks`` residual blocks of ``width``, a linear read-out."""

    def __init__(self, n_out_points: int, n_ctrl: int = 50, width: int = 256, blocks: int = 4):
        super().__init__()
        self.lift = nn.Linear(STATE, width)
        self.blocks = nn.Sequential(*[ResidualBlock(width) for _ in range(blocks)])
        self.out = nn.Linear(width, n_out_points * STATE)
        self.n_out_points = n_out_points

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = nn.functional.silu(self.blocks(self.lift(z)))
        return self.out(h).view(z.shape[0], self.n_out_points, STATE)


Builder = Callable[..., nn.Module]

#: Architectures by name.
ARCHITECTURES: dict[str, Builder] = {"fcnn": FCNN, "gru": GRUDecoder, "resmlp": ResMLP}
DEFAULT_ARCHITECTURE = "resmlp"


def build(name: str, n_out_points: int, n_ctrl: int, **options: int) -> nn.Module:
    """Build the architecture registered as ``name``; options are its keyword arguments."""
    try:
        builder = ARCHITECTURES[name]
    except KeyError:
        choices = ", ".join(sorted(ARCHITECTURES))
        raise ConfigError(f"unknown architecture {name!r}; choose one of: {choices}") from None
    try:
        return builder(n_out_points, n_ctrl=n_ctrl, **options)
    except TypeError as exc:
        raise ConfigError(f"bad options for architecture {name!r}: {exc}") from None


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
