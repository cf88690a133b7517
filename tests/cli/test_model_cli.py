"""``twin model convert``: an old torch model file to twin-model/2, checked, in one line."""

from __future__ import annotations

import numpy as np
from _run import run_twin

from twin.operator.model_file import (
    DEFAULT_MODEL,
    FORMAT,
    LEGACY_FORMAT,
    load_model,
    read_model,
    save_checkpoint,
)


def _old(tmp_path):
    op, info = load_model(DEFAULT_MODEL)
    return save_checkpoint(tmp_path / "old.pt", op, info, {})  # the twin-model/1 payload


def test_convert_writes_the_numpy_format_and_checks_the_forecasts(tmp_path, capsys):
    old = _old(tmp_path)
    code, out, err = run_twin(
        ["model", "convert", str(old), "-o", str(tmp_path / "x.twin")], capsys
    )
    assert code == 0 and err == ""
    assert out.count("\n") == 1 and "numpy forecasts equal torch's to" in out, out
    new = read_model(tmp_path / "x.twin")
    assert new.meta["format"] == FORMAT and new.meta["converted_from"]["format"] == LEGACY_FORMAT
    for name, value in read_model(DEFAULT_MODEL).weights.items():
        np.testing.assert_array_equal(new.weights[name], value)


def test_convert_writes_beside_by_default(tmp_path, capsys):
    old = _old(tmp_path)
    code, _, _ = run_twin(["model", "convert", str(old)], capsys)
    assert code == 0 and not read_model(tmp_path / "old.twin").legacy


def test_bad_input_is_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 100)
    cases = {
        str(junk): "not a usable twin model",
        str(tmp_path / "none.pt"): "does not exist",
    }
    for path, says in cases.items():
        code, out, err = run_twin(
            ["model", "convert", path, "-o", str(tmp_path / "o.twin")], capsys
        )
        assert code == 1 and out == ""
        assert err.count("\n") == 1 and err.startswith("twin model: error:") and says in err, err
    old = _old(tmp_path)
    code, _, err = run_twin(["model", "convert", str(old), "-o", str(old)], capsys)
    assert code == 1 and "is the input model" in err
    code, _, err = run_twin(["model"], capsys)
    assert code == 2 and err.count("\n") == 1
