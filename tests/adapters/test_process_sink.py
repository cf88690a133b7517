"""A sink in a worker process writes what the sink itself writes, and always a valid MCAP."""

from __future__ import annotations

import functools
import subprocess
import sys
import textwrap
import time

import pytest
from _mcap_read import read_mcap
from _sources_common import REPO, simulated_flight, write_sim_logs

from twin.adapters.mcap.twin_sink import McapTwinSink
from twin.adapters.sources import open_source
from twin.adapters.workers.process_sink import ProcessSink
from twin.adapters.workers.process_source import ProcessSource
from twin.errors import DataError
from twin.stream.assemble import assemble
from twin.stream.config import TwinConfig
from twin.stream.sink import Sink


class _Recorder(Sink):
    """Every call, as (method name, arguments)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def __getattribute__(self, name):
        if name in ("received", "estimate", "forecast", "forecast_error", "note", "stats"):
            return lambda *args: self.calls.append((name, args))
        if name == "finish":
            return lambda summary: self.calls.append((name, (summary,)))
        return super().__getattribute__(name)


@pytest.fixture(scope="module")
def calls(tmp_path_factory):
    """The sink calls of a twin run over a simulated tlog (and one over its MCAP)."""
    tlog, mcap = write_sim_logs(simulated_flight(), tmp_path_factory.mktemp("logs"))
    out = {}
    for name, path in (("tlog", tlog), ("mcap", mcap)):
        recorder = _Recorder()
        with open_source(path, keep_dropped=True) as source:
            assemble(TwinConfig(), recorder).run(source)
        out[name] = recorder.calls
    return out


def _replay(sink, calls):
    with sink:
        for name, args in calls:
            getattr(sink, name)(*args)


@pytest.mark.parametrize("log", ["tlog", "mcap"])
def test_the_file_is_byte_for_byte_the_in_process_one(tmp_path, calls, log):
    here, there = tmp_path / "here.mcap", tmp_path / "there.mcap"
    _replay(McapTwinSink(here, {"model_id": "m"}), calls[log])
    sink = ProcessSink(functools.partial(McapTwinSink, there, {"model_id": "m"}), batch=17)
    _replay(sink, calls[log])
    assert there.read_bytes() == here.read_bytes()
    rows, _, _ = read_mcap(there)
    assert sum(sink.counts.values()) == len(rows) > 1000


def test_packed_messages_from_a_worker_source_are_written_alike(tmp_path):
    tlog, _ = write_sim_logs(simulated_flight(), tmp_path)
    files = {}
    for name, source in (("here", open_source(tlog)), ("there", ProcessSource(tlog))):
        files[name] = tmp_path / f"{name}.mcap"
        with source, McapTwinSink(files[name]) as sink:
            for item in source:
                sink.received(item)
    assert files["there"].read_bytes() == files["here"].read_bytes()


def test_an_output_it_cannot_create_is_one_line_at_open(tmp_path):
    target = tmp_path / "no" / "such" / "dir" / "out.mcap"
    with pytest.raises(DataError) as here:
        McapTwinSink(target).open()
    with pytest.raises(DataError) as there:
        ProcessSink(functools.partial(McapTwinSink, target)).open()
    assert str(there.value) == str(here.value)


class _FailingSink(McapTwinSink):
    def estimate(self, est, log_ns):
        raise DataError("no space left on the device (a test)")


def test_an_error_in_the_worker_is_raised_once_and_the_file_is_closed(tmp_path, calls):
    out = tmp_path / "out.mcap"
    sink = ProcessSink(functools.partial(_FailingSink, out), batch=8)
    with pytest.raises(DataError, match="no space left"):
        _replay(sink, calls["tlog"])
    rows, summary, _ = read_mcap(out)  # valid, with what came before the error
    assert rows and summary is not None


def test_an_interrupted_run_leaves_a_valid_file_with_its_messages(tmp_path, calls):
    out = tmp_path / "out.mcap"
    sink = ProcessSink(functools.partial(McapTwinSink, out), batch=8)
    with pytest.raises(KeyboardInterrupt), sink:
        for name, args in calls["tlog"][:500]:
            getattr(sink, name)(*args)
        raise KeyboardInterrupt
    rows, _, _ = read_mcap(out)
    assert len(rows) == sum(sink.counts.values()) > 0


def test_the_worker_finishes_the_file_when_the_parent_dies(tmp_path):
    out = tmp_path / "out.mcap"
    script = textwrap.dedent(
        f"""
        import functools, os
        from twin.adapters.mcap.twin_sink import McapTwinSink
        from twin.adapters.workers.process_sink import ProcessSink
        sink = ProcessSink(functools.partial(McapTwinSink, {str(out)!r}), batch=4)
        sink.open()
        for k in range(40):
            sink.note(k, k, "info", f"line {{k}}")
        sink._flush()
        os._exit(3)  # no close, no atexit: the worker sees its pipe close
        """
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, timeout=120)
    assert done.returncode == 3
    for _ in range(100):  # the worker may still be finishing the file
        try:
            rows, _, _ = read_mcap(out)
            break
        except Exception:  # not finished yet
            time.sleep(0.1)
    assert [r[3]["message"] for r in rows] == [f"line {k}" for k in range(40)]


def _direct_run(tlog, out, stop_after=None):
    """The twin over ``tlog`` with the reader sending the passthrough straight to the writer;
    ``stop_after``: items after which the run stops (as Ctrl-C would)."""
    import threading

    from twin.adapters.workers._worker import pipe

    direct_r, direct_w = pipe(between_workers=True)
    source = ProcessSource(tlog, passthrough_to=direct_w, keep_dropped=True, batch=16)
    writer = ProcessSink(functools.partial(McapTwinSink, out), passthrough_from=direct_r, batch=16)
    stop = threading.Event()
    seen = [0]

    def on_item(_):
        seen[0] += 1
        if stop_after is not None and seen[0] >= stop_after:
            stop.set()

    with source, writer as sink:
        return assemble(TwinConfig(), sink).run(source, stop=stop, on_item=on_item)


def test_the_passthrough_sent_straight_from_the_reader_is_all_there(tmp_path):
    tlog, _ = write_sim_logs(simulated_flight(), tmp_path)
    here, there = tmp_path / "here.mcap", tmp_path / "there.mcap"
    with open_source(tlog, keep_dropped=True) as source, McapTwinSink(here) as sink:
        assemble(TwinConfig(), sink).run(source)
    _direct_run(tlog, there)

    def by_topic(path):
        rows, _, _ = read_mcap(path)
        out = {}
        for _, channel, message, _ in rows:
            out.setdefault(channel.topic, []).append((message.log_time, message.data))
        return out

    a, b = by_topic(here), by_topic(there)
    assert sorted(a) == sorted(b)
    for topic in a:
        if topic != "/twin/stats":
            assert sorted(b[topic]) == sorted(a[topic]), topic


def test_a_run_stopped_early_ends_with_a_valid_file_and_no_wait(tmp_path):
    tlog, _ = write_sim_logs(simulated_flight(), tmp_path)
    out = tmp_path / "out.mcap"
    start = time.perf_counter()
    summary = _direct_run(tlog, out, stop_after=300)
    assert summary["status"] == "stopped"
    assert time.perf_counter() - start < 20  # no worker waits for a pipe nobody reads
    rows, _, metadata = read_mcap(out)
    assert rows and "twin" in metadata


class _NicenessSink(Sink):
    """Writes the niceness its process runs at into a file when it finishes."""

    def __init__(self, path) -> None:
        self.path = path

    def finish(self, summary) -> None:
        import os

        self.path.write_text(str(os.nice(0)))


def test_the_writer_runs_at_a_lower_priority(tmp_path):
    import os

    from twin.adapters.workers.process_sink import WRITER_NICENESS

    here = os.nice(0)
    with ProcessSink(functools.partial(_NicenessSink, tmp_path / "nice.txt")) as sink:
        sink.finish({"status": "complete"})
    assert int((tmp_path / "nice.txt").read_text()) == min(19, here + WRITER_NICENESS)
    assert os.nice(0) == here  # the parent's priority is untouched
