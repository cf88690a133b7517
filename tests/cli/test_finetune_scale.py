"""``twin finetune`` at scale: the logs windowed as Ray tasks (``--ray``) give the process pool's
windows, and ``torchrun`` trains on two ranks (DistributedDataParallel, gloo) into a model file
that ``twin replay`` runs. Small simulated flights of the PX4 x500 preset in ``tmp_path``."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _run import assert_model_replays, run_twin

from twin.adapters.sim_output import write_tlog
from twin.datasets.logged import window_counts
from twin.operator.model_file import read_model_file
from twin.simulator import fly
from twin.simulator.mission import make_mission

#: ``python -c`` that runs ``twin ARGS`` as if ray were not installed (``import ray`` fails).
WITHOUT_RAY = "import sys; sys.modules['ray'] = None; from twin.cli import main; sys.exit(main())"


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("x500_scale")
    paths = []
    for seed in (40, 41, 42):
        path = root / f"x500_{seed}.tlog"
        mission = make_mission("held", seed, 30.0)
        write_tlog(fly(mission, sensors="rich", seed=seed, vehicle="px4-x500"), path)
        paths.append(path)
    return paths


def _lines(text: str) -> list[str]:
    return [x for x in text.splitlines() if x.strip()]


def test_without_ray_the_flag_is_one_line_naming_the_extra(tmp_path):
    argv = ["finetune", "a.tlog", "b.tlog", "-o", str(tmp_path / "m.pt"), "--ray", "auto"]
    done = subprocess.run(
        [sys.executable, "-c", WITHOUT_RAY, *argv],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1, done.stderr
    assert _lines(done.stderr) == [
        "twin finetune: error: --ray needs the optional package 'ray': run "
        "`pip install 'twin[ray]'`"
    ]
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.slow
def test_ray_tasks_window_the_logs_as_the_pool_does(tmp_path, capsys, monkeypatch, logs):
    """The same ``_windows_of`` jobs, element for element. Ray runs each task with one BLAS
    thread (OMP_NUM_THREADS=1); the pool's workers are given the same, since the spline fit's
    last bits depend on the thread count."""
    pytest.importorskip("ray")
    from twin.cli.finetune import window_logs

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # inherited by the pool's spawned workers
    pool = window_logs(logs, None, 2)
    capsys.readouterr()
    tasks = window_logs(logs, None, 2, progress=True, ray="local")
    bar = capsys.readouterr().err
    assert "windowing logs: 100%" in bar and "3/3" in bar
    assert len(tasks) == len(pool) > 100 and set(tasks.flight.tolist()) == {0, 1, 2}
    for name in ("x0", "ctrl", "flight"):
        assert np.array_equal(getattr(tasks, name), getattr(pool, name)), name
    assert tasks.counts == pool.counts
    # the command line takes the same path: its model file counts the same windows
    out = tmp_path / "ray.pt"
    argv = ["finetune", *map(str, logs[:2]), "--val", str(logs[2]), "-o", str(out), "--ray"]
    argv += ["local", "--time-budget", "5", "--rehearsal", "0", "--no-report", "--quiet"]
    code, _, err = run_twin(argv, capsys)
    if code == 1:  # a fit this short may not beat its base: then said, and nothing written
        assert "no better than its base" in err and not out.exists()
        return
    assert code == 0, err
    windows = read_model_file(out)["meta"]["recipe"]["finetune"]["windows"]
    assert windows["train"] == window_counts(pool.subset(pool.flight < 2))
    assert windows["val"] == window_counts(pool.subset(pool.flight == 2))


@pytest.mark.slow
def test_torchrun_trains_on_two_ranks_into_a_model_replay_runs(tmp_path, capsys, logs):
    out = tmp_path / "ddp.pt"
    argv = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    argv += ["-m", "twin", "finetune", *map(str, logs[:2]), "--val", str(logs[2]), "-o", str(out)]
    argv += ["--vehicle", "px4-x500", "--time-budget", "8", "--rehearsal", "0.5", "--no-report"]
    done = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:  # a refusal is one line from rank 0, and nothing is written
        assert "no better than its base" in done.stderr, done.stderr[-3000:]
        assert not out.exists()
        return
    err = done.stderr
    assert "on 2 ranks" in err and err.count("validation trajectory MSE: base") == 1
    assert err.count(f"wrote {out}") == 1  # rank 0 alone reports and writes
    assert not Path(str(out) + ".ckpt").exists()
    meta = read_model_file(out)["meta"]
    ft, figures = meta["recipe"]["finetune"], meta["metrics"]["finetune"]
    assert ft["world_size"] == 2 and figures["world_size"] == 2
    # both ranks' windows: rank 0 windowed flights 0 and 2, rank 1 flight 1
    assert ft["windows"]["train"]["flights"] == 2 and ft["windows"]["val"]["windows"] > 50
    assert math.isfinite(figures["val_mse"]) and figures["val_mse"] < figures["base_val_mse"]
    assert_model_replays(logs[2], out, meta["model_id"], tmp_path, capsys)
