"""``twin.operator.finetune``: early stopping keeps the best epoch, and a run that cannot beat
its base says so and leaves the base's weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from twin.errors import ConfigError
from twin.operator.finetune import FinetuneConfig, finetune
from twin.operator.model_file import DEFAULT_MODEL, load_model


def _windows(op, n: int, seed: int, bias: float):
    """Inputs near hover and labels: the base model's own forecast, shifted by ``bias`` m."""
    rng = np.random.default_rng(seed)
    x0 = rng.normal(0.0, 0.3, (n, 12)).astype(np.float32)
    with torch.no_grad():
        ctrl = op(torch.as_tensor(x0)).numpy().copy()
    ctrl[:, 1:, 0] += bias
    return x0, ctrl


def test_it_learns_a_consistent_difference_and_keeps_the_best_epoch():
    op, _ = load_model(DEFAULT_MODEL)
    train, val = _windows(op, 512, 0, 0.2), _windows(op, 128, 1, 0.2)
    result = finetune(op, train, val, FinetuneConfig(time_budget_s=20, max_epochs=15))
    assert result.improved and result.val_mse < 0.5 * result.base_val_mse
    best = min(h["val_mse"] for h in result.history)
    assert result.val_mse == best and result.history[result.best_epoch - 1]["val_mse"] == best


def test_a_run_that_cannot_beat_its_base_keeps_the_base():
    op, _ = load_model(DEFAULT_MODEL)
    before = {k: v.clone() for k, v in op.state_dict().items()}
    train, val = _windows(op, 256, 0, 0.0), _windows(op, 64, 1, 0.0)  # the base is exact
    result = finetune(op, train, val, FinetuneConfig(max_epochs=3, lr=1e-2))
    assert not result.improved and result.best_epoch == 0
    assert all(torch.equal(before[k], v) for k, v in op.state_dict().items())


def test_the_config_is_checked():
    for bad in ({"time_budget_s": 0}, {"lr": -1.0}, {"rehearsal": -1.0}, {"patience": 0}):
        with pytest.raises(ConfigError):
            FinetuneConfig(**bad)
