"""``twin.operator.distributed`` and data-parallel ``finetune``: two gloo ranks (spawned
processes) end with the same weights, those of the single-process run up to rounding; a resumed
2-rank run ends where the uninterrupted one does; an error on one rank is said once, by rank 0."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from _finetune_data import near_hover_windows

from twin.errors import ConfigError, DataError, TwinError
from twin.operator.distributed import World, agree, from_main, joined, world_from_env
from twin.operator.finetune import FinetuneConfig, finetune
from twin.operator.model_file import DEFAULT_MODEL, load_model

CONFIG = FinetuneConfig(max_epochs=4, patience=10, rehearsal=0.5)


def test_the_world_is_read_from_torchruns_variables():
    assert world_from_env({}) is None  # not under torchrun: the single-process path
    env = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"}
    world = world_from_env(env)
    assert world == World(3, 4, 1, 2) and not world.is_main
    assert world.per_rank(2) == 1 and world.per_rank(5) == 2 and world.per_rank(1) == 1
    for bad in ({"RANK": "4", "WORLD_SIZE": "4"}, {"RANK": "x", "WORLD_SIZE": "2"}):
        with pytest.raises(ConfigError):
            world_from_env(bad)


def _data():
    """300 training rows and 100 rehearsal rows an epoch: 400, even, so no row is left out."""
    op, _ = load_model(DEFAULT_MODEL)
    return (
        near_hover_windows(op, 300, 0, 0.2),
        near_hover_windows(op, 64, 1, 0.2),
        near_hover_windows(op, 200, 2, 0.0),
    )


def _rank(rank: int, size: int, port: int, out: str) -> None:
    """One rank (a spawned process): fine-tunes, resumes after epoch 2, then tries the
    collectives with an error."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    train, val, rehearsal = _data()
    op, _ = load_model(DEFAULT_MODEL)
    seen: dict[str, object] = {}
    states: list[dict] = []  # rank 0's checkpoints
    with joined(World(rank, size, rank, size)) as world:
        result = finetune(
            op, train, val, CONFIG, rehearsal, checkpoint=states.append, checkpoint_every_s=0.0,
            world=world,
        )  # fmt: skip
        again, _ = load_model(DEFAULT_MODEL)
        after_2 = from_main(world, lambda: states[1])  # as the CLI sends rank 0's checkpoint
        resumed = finetune(again, train, val, CONFIG, rehearsal, resume=after_2, world=world)
        seen["resumed"] = [h["val_mse"] for h in resumed.history] == [
            h["val_mse"] for h in result.history
        ] and all(torch.equal(v, again.state_dict()[k]) for k, v in op.state_dict().items())
        seen["checkpoints"] = [s["epoch"] for s in states]
        assert agree(world, lambda: rank) == rank
        assert from_main(world, lambda: "rank 0's") == "rank 0's"

        def fails_on_one() -> None:
            if rank == size - 1:
                raise DataError("a log this rank cannot read")

        try:
            agree(world, fails_on_one)
        except TwinError as exc:
            seen["error"] = str(exc)
        except SystemExit as exc:
            seen["exit"] = exc.code
    torch.save({"result": result, "weights": op.state_dict(), **seen}, f"{out}/{rank}.pt")


@pytest.mark.slow
def test_two_ranks_agree_with_each_other_and_with_one_process(tmp_path: Path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.spawn(_rank, args=(2, port, str(tmp_path)), nprocs=2)
    r0, r1 = (torch.load(tmp_path / f"{r}.pt", weights_only=False) for r in (0, 1))
    assert r0["result"].history == r1["result"].history and r0["result"].world_size == 2
    assert all(torch.equal(r0["weights"][k], v) for k, v in r1["weights"].items())
    assert r0["error"] == "rank 1: a log this rank cannot read" and r1["exit"] == 0
    assert r0["checkpoints"] == [1, 2, 3, 4, 4] and r1["checkpoints"] == []  # rank 0 writes
    assert r0["resumed"] and r1["resumed"]
    train, val, rehearsal = _data()
    op, _ = load_model(DEFAULT_MODEL)
    single = finetune(op, train, val, CONFIG, rehearsal)
    # the same rows in the same global batches: the same fit, up to float32 rounding
    ddp_val = [h["val_mse"] for h in r0["result"].history]
    assert np.allclose(ddp_val, [h["val_mse"] for h in single.history], rtol=1e-4)
    for k, v in op.state_dict().items():
        assert torch.allclose(r0["weights"][k], v, atol=1e-5), k
