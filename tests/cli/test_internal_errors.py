"""A bug in a worker process is said as one: one ``internal error`` line naming its type and
where, exit code 70, its traceback in the file it names, no traceback of the child's; a data
error read in a worker is the same one-line error as in-process.

The bug is raised through the workers' test hook (``TWIN_TEST_BUG_IN``, see
``adapters/workers/_failure.py``): a genuine KeyError where the reader or the writer works.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from _run import run_twin

from twin.adapters.sim_output import write_mcap
from twin.cli import EXIT_INTERNAL
from twin.simulator import default_mission, fly


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("log") / "f.mcap"
    write_mcap(fly(default_mission(seed=0, duration_s=3.0), seed=0), path)
    return path


def lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.parametrize(("process", "name"), [("reader", "reader"), ("writer", "writer")])
def test_a_bug_in_a_worker_is_an_internal_error(tmp_path, capfd, monkeypatch, log, process, name):
    monkeypatch.setenv("TWIN_TEST_BUG_IN", process)
    out = tmp_path / "out.mcap"
    code, _, err = run_twin(["replay", str(log), "-o", str(out), "--quiet"], capfd)
    assert code == EXIT_INTERNAL == 70
    assert len(lines(err)) == 1, err  # capfd: the children's stderr too; no traceback
    line = lines(err)[0]
    match = re.fullmatch(
        rf"twin replay: internal error: KeyError: (.+) in the {name} process at "
        r"adapters/workers/_failure\.py:\d+ \(test_hook\) — this is a bug; please report it "
        r"with (\S+)",
        line,
    )
    assert match, line
    saved = Path(match.group(2))
    try:
        text = saved.read_text()
        assert "Traceback (most recent call last)" in text and "KeyError" in text
        assert f"in the {name} process" in text
    finally:
        saved.unlink()


@pytest.mark.parametrize("damage", ["noise", "cut"])
def test_a_data_error_in_a_worker_is_the_same_as_in_process(tmp_path, capfd, log, damage):
    bad = tmp_path / "bad.mcap"
    if damage == "noise":
        bad.write_bytes(b"not an mcap at all" * 100)
    else:
        bad.write_bytes(log.read_bytes()[:300])  # the header, and a piece of the first chunk
    said = {}
    for mode in ([], ["--single-process"]):
        argv = ["replay", str(bad), "-o", str(tmp_path / "o.mcap"), "--quiet", *mode]
        code, _, err = run_twin(argv, capfd)
        assert code == 1, err
        assert len(lines(err)) == 1 and "Traceback" not in err, err
        said[bool(mode)] = lines(err)[0]
    assert said[True] == said[False]
    assert said[True].startswith("twin replay: error: ") and "internal" not in said[True]
