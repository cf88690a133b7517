"""``twin finetune`` end to end on simulated flights of a foreign vehicle (PX4 x500 preset),
written as real tlogs in ``tmp_path``: windows, a fit that beats its base on the held-out
flight, a model file that says where it came from and that ``twin replay`` runs."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from _run import assert_model_replays, run_twin

from twin.adapters.sim_output import write_tlog
from twin.datasets.logged import windows_from_recording
from twin.evaluation.log_evaluation import record_run
from twin.evaluation.physics_baseline import PhysicsBaseline
from twin.operator.model_file import DEFAULT_MODEL, load_model, read_model_file
from twin.simulator import fly
from twin.simulator.mission import make_mission
from twin.simulator.source import FlightSource
from twin.vehicle.closed_loop import ClosedLoop


def _flight(seed: int, duration_s: float = 45.0):
    return fly(
        make_mission("held", seed, duration_s), sensors="rich", seed=seed, vehicle="px4-x500"
    )


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("x500")
    paths = []
    for seed in (30, 31, 32):
        path = root / f"x500_{seed}.tlog"
        write_tlog(_flight(seed), path)
        paths.append(path)
    return paths


def test_windows_are_the_operators_inputs_and_the_estimates_that_followed():
    op, info = load_model(DEFAULT_MODEL)
    recording = record_run(FlightSource(_flight(33, 30.0)))
    windows = windows_from_recording(recording, op.basis, info.n_samples, flight=7)
    c = windows.counts
    assert c["windows"] == len(windows) > 50 and c["changed"] > 0  # the held mission steps
    made = c["windows"] + c["not_operator"] + c["changed"] + c["gap"] + c["moving_skipped"]
    assert made == len(recording.forecasts) and c["moving"] == 0  # held setpoints only
    everything = windows_from_recording(recording, op.basis, info.n_samples, moving=True)
    assert everything.counts["moving"] == c["moving_skipped"]
    assert len(everything) >= len(windows)
    assert set(windows.flight.tolist()) == {7}
    assert np.array_equal(windows.ctrl[:, 0], windows.x0)  # the label starts at the input
    # the label is the estimates in the setpoint frame: its end is near the setpoint's origin
    # for a held setpoint reached within the horizon, never absurdly far
    end = op.basis.design_matrix(np.array([op.basis.domain[1]])) @ windows.ctrl[:, :, 0:3]
    assert np.isfinite(end).all() and np.abs(end).max() < 20.0


def test_finetune_fits_a_foreign_vehicle_and_records_its_origin(tmp_path, capsys, logs):
    out = tmp_path / "x500.pt"
    argv = ["finetune", *map(str, logs[:2]), "--val", str(logs[2]), "-o", str(out)]
    argv += ["--vehicle", "px4-x500", "--time-budget", "25", "--rehearsal", "0.5", "--quiet"]
    code, stdout, err = run_twin(argv, capsys)
    assert code == 0, err
    assert "validation trajectory MSE: base" in err and f"wrote {out}" in err
    # the report (on stdout): the validation flight with both models beside the baselines
    assert f"{logs[2].name}: position RMSE (m) vs truth, setpoint held" in stdout
    assert not (tmp_path / "x500.pt.ckpt").exists()  # written: nothing left to resume
    assert "tuned/base" in stdout and (tmp_path / "x500.pt.png").stat().st_size > 10_000
    meta = read_model_file(out)["meta"]
    ft = meta["recipe"]["finetune"]
    assert ft["vehicle"] == "px4-x500" and ft["base_model"] == load_model(DEFAULT_MODEL)[1].model_id
    assert [x["name"] for x in ft["train_logs"]] == [p.name for p in logs[:2]]
    assert ft["val_logs"][0]["sha256"] == hashlib.sha256(logs[2].read_bytes()).hexdigest()
    assert ft["windows"]["train"]["flights"] == 2 and ft["windows"]["val"]["windows"] > 50
    figures = meta["metrics"]["finetune"]
    assert figures["improved"] and figures["val_mse"] < figures["base_val_mse"]
    assert meta["model_id"].endswith("+px4-x500")
    assert ft["route"] == "graybox" and ft["labels"] == "smoothed"
    # the vehicle's closed loop, identified from the training windows, is the physics baseline
    a = np.array(ft["identified"]["a"])
    assert a.shape == (12, 12) and np.max(np.linalg.eigvals(a).real) < 0
    assert PhysicsBaseline.for_model(str(out)).name == "identified linear closed loop"
    assert "physics" in stdout
    # the fitted twin runs
    assert_model_replays(logs[2], out, meta["model_id"], tmp_path, capsys)


def test_the_rehearsal_route_still_identifies_the_loop(tmp_path, capsys, logs):
    out = tmp_path / "g.pt"
    argv = ["finetune", *map(str, logs[:2]), "--val", str(logs[2]), "-o", str(out), "--quiet"]
    argv += ["--route", "rehearsal", "--time-budget", "60", "--rehearsal", "0.5", "--no-report"]
    code, _, err = run_twin([*argv, "--max-epochs", "3"], capsys)
    assert code == 0, err
    assert "of 3, max_epochs)" in err or "early_stop)" in err
    ft = read_model_file(out)["meta"]["recipe"]["finetune"]
    assert ft["route"] == "rehearsal" and ft["rehearsal_rows"] > 0 and ft["max_epochs"] == 3
    # the identified loop is not the reference one: the x500 settles faster
    prior = ClosedLoop.reference().linearised()
    assert np.abs(np.array(ft["identified"]["a"]) - prior).max() > 0.1


def test_bad_requests_are_one_line(tmp_path, capsys, logs):
    code, _, err = run_twin(["finetune", str(logs[0]), "-o", str(tmp_path / "m.pt")], capsys)
    assert code == 1 and "cannot be split by flight" in err and "Traceback" not in err
    code, _, err = run_twin(
        ["finetune", str(logs[0]), "--val", str(logs[0]), "-o", str(tmp_path / "m.pt")], capsys
    )
    assert code == 1 and "every log is a validation flight" in err
    code, _, err = run_twin(["finetune", str(tmp_path), "-o", str(tmp_path / "m.pt")], capsys)
    assert code == 1 and "holds no logs" in err
    torn = tmp_path / "t.pt"
    Path(str(torn) + ".ckpt").write_bytes(b"PK\x03\x04 not a checkpoint")
    code, _, err = run_twin(
        ["finetune", *map(str, logs[:2]), "-o", str(torn), "--resume", "--quiet"], capsys
    )
    assert code == 1 and "not a readable fine-tuning checkpoint" in err
    assert len([x for x in err.splitlines() if x.strip()]) == 1 and not torn.exists()
    missing = tmp_path / "gone.tlog"
    code, _, err = run_twin(
        ["finetune", str(logs[0]), "--val", str(missing), "-o", str(tmp_path / "m.pt"), "--quiet"],
        capsys,
    )
    assert code == 1 and "gone.tlog" in err and "Traceback" not in err
    assert len([x for x in err.splitlines() if x.strip()]) == 1
    assert not (tmp_path / "m.pt").exists() and not (tmp_path / "m.pt.png").exists()


def test_a_moving_reference_window_is_the_motion_relative_to_the_reference():
    """A vehicle flying exactly along a moving reference gives a window of zeros in the moving
    frame: the reference's motion is all taken out (``reference_motion``)."""
    from twin.datasets.logged import reference_motion
    from twin.frames import Setpoint, to_setpoint_frame_cf

    sp = Setpoint((1.0, 2.0, -3.0), 0.3, (2.0, -1.0, 0.5), (0.0, 0.0, 0.0))
    times = np.linspace(0.0, 2.5, 251)
    on_track = np.zeros((len(times), 12))
    on_track[:, 0:3] = np.asarray(sp.pos_ned_m) + times[:, None] * np.asarray(sp.vel_ned_mps)
    on_track[:, 3:6] = sp.vel_ned_mps
    on_track[:, 8] = sp.yaw_rad
    rel = to_setpoint_frame_cf((on_track - reference_motion(sp, times)).T, sp, wrap_yaw=False)
    assert np.allclose(rel, 0.0, atol=1e-12)
