"""Errors from the worker processes keep their kind: the writer's ``ConfigError`` is raised as
a ``ConfigError`` in the parent (it was a ``DataError``), a bug as an ``InternalError`` whose
traceback is in the file it names, and the child prints nothing."""

from __future__ import annotations

import functools
import os
import signal
from pathlib import Path

import pytest

from twin.adapters.mcap.twin_sink import McapTwinSink
from twin.adapters.sim_output import write_tlog
from twin.adapters.workers._failure import TEST_HOOK
from twin.adapters.workers.process_sink import ProcessSink
from twin.adapters.workers.process_source import ProcessSource
from twin.errors import ConfigError, DataError, InternalError
from twin.simulator import default_mission, fly


def test_a_config_error_in_the_writer_keeps_its_type(tmp_path, capfd):
    make = functools.partial(McapTwinSink, tmp_path / "out.mcap", compression="bogus")
    with pytest.raises(ConfigError, match="unknown MCAP compression 'bogus'"):
        ProcessSink(make).open()
    assert capfd.readouterr().err == ""


def test_a_bug_in_the_reader_is_an_internal_error(tmp_path, capfd, monkeypatch):
    log = tmp_path / "x.tlog"
    write_tlog(fly(default_mission(seed=0, duration_s=1.0), seed=0), log)
    monkeypatch.setenv(TEST_HOOK, "reader")  # the workers' test hook: a genuine KeyError
    with pytest.raises(InternalError) as caught, ProcessSource(log) as source:
        list(source)
    error = caught.value
    assert error.kind == "KeyError" and error.where.startswith("the reader process at ")
    saved = Path(error.traceback_file)
    try:
        assert "Traceback (most recent call last)" in saved.read_text()
    finally:
        saved.unlink()
    assert "Traceback" not in capfd.readouterr().err


def test_a_reader_killed_by_a_signal_says_so(tmp_path, capfd):
    """A real SIGKILL (what the out-of-memory killer sends) to the reader process mid-read: a
    data error naming the signal, not a bare "stopped unexpectedly"."""
    log = tmp_path / "x.tlog"
    write_tlog(fly(default_mission(seed=0, duration_s=20.0), seed=0), log)
    killed = "the reader process was killed by SIGKILL"
    with pytest.raises(DataError, match=killed), ProcessSource(log) as source:
        for k, _ in enumerate(source):
            if k == 10:
                os.kill(source._process.pid, signal.SIGKILL)
    assert "Traceback" not in capfd.readouterr().err


def test_a_writer_killed_by_a_signal_says_so(tmp_path):
    make = functools.partial(McapTwinSink, tmp_path / "out.mcap")
    killed = "the output writer process was killed by SIGKILL"
    with pytest.raises(DataError, match=killed), ProcessSink(make) as sink:
        os.kill(sink._process.pid, signal.SIGKILL)
        sink._process.join(timeout=10)
