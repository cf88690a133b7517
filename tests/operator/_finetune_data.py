"""Shared inputs of the fine-tuning tests."""

from __future__ import annotations

import numpy as np
import torch


def near_hover_windows(op, n: int, seed: int, bias: float) -> tuple[np.ndarray, np.ndarray]:
    """Inputs near hover (n, 12) and labels (n, l, 12): the base model's own forecast, shifted
    by ``bias`` m in north."""
    rng = np.random.default_rng(seed)
    x0 = rng.normal(0.0, 0.3, (n, 12)).astype(np.float32)
    with torch.no_grad():
        ctrl = op(torch.as_tensor(x0)).numpy().copy()
    ctrl[:, 1:, 0] += bias
    return x0, ctrl
