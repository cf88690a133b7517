"""``twin.operator.finetune``: early stopping keeps the best epoch, and a run that cannot beat
its base says so and leaves the base's weights."""

from __future__ import annotations

import pytest
import torch
from _finetune_data import near_hover_windows

from twin.errors import ConfigError
from twin.operator.finetune import FinetuneConfig, finetune
from twin.operator.model_file import DEFAULT_MODEL, load_model


def test_it_learns_a_consistent_difference_and_keeps_the_best_epoch():
    op, _ = load_model(DEFAULT_MODEL)
    train, val = near_hover_windows(op, 512, 0, 0.2), near_hover_windows(op, 128, 1, 0.2)
    result = finetune(op, train, val, FinetuneConfig(time_budget_s=20, max_epochs=15))
    assert result.improved and result.val_mse < 0.5 * result.base_val_mse
    best = min(h["val_mse"] for h in result.history)
    assert result.val_mse == best and result.history[result.best_epoch - 1]["val_mse"] == best


def test_a_run_that_cannot_beat_its_base_keeps_the_base():
    op, _ = load_model(DEFAULT_MODEL)
    before = {k: v.clone() for k, v in op.state_dict().items()}
    train, val = (
        near_hover_windows(op, 256, 0, 0.0),
        near_hover_windows(op, 64, 1, 0.0),
    )  # the base is exact
    result = finetune(op, train, val, FinetuneConfig(max_epochs=3, lr=1e-2))
    assert not result.improved and result.best_epoch == 0
    assert all(torch.equal(before[k], v) for k, v in op.state_dict().items())


def test_the_config_is_checked():
    for bad in ({"time_budget_s": 0}, {"lr": -1.0}, {"rehearsal": -1.0}, {"patience": 0}):
        with pytest.raises(ConfigError):
            FinetuneConfig(**bad)


def test_a_resumed_run_ends_where_the_uninterrupted_one_does():
    op, _ = load_model(DEFAULT_MODEL)
    train, val = near_hover_windows(op, 256, 0, 0.2), near_hover_windows(op, 64, 1, 0.2)
    config = FinetuneConfig(max_epochs=4, patience=10, threads=1)
    states: list[dict] = []
    whole = finetune(op, train, val, config, checkpoint=states.append, checkpoint_every_s=0.0)
    assert [s["epoch"] for s in states] == [1, 2, 3, 4, 4] and states[-1]["stopped"]
    weights = {k: v.clone() for k, v in op.state_dict().items()}
    again, _ = load_model(DEFAULT_MODEL)  # a fresh process would load the base, then resume
    resumed = finetune(again, train, val, config, resume=states[1])  # after epoch 2
    assert resumed.epochs == whole.epochs and resumed.val_mse == whole.val_mse
    assert [h["val_mse"] for h in resumed.history] == [h["val_mse"] for h in whole.history]
    assert all(torch.equal(weights[k], v) for k, v in again.state_dict().items())
    done, _ = load_model(DEFAULT_MODEL)
    finished = finetune(done, train, val, config, resume=states[-1])  # nothing left to do
    assert finished.val_mse == whole.val_mse and finished.stopped == whole.stopped
