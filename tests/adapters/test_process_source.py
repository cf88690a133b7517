"""A source read in a worker process yields what the source itself yields, errors included."""

from __future__ import annotations

import pytest

from tests.adapters._sources_common import comparable, simulated_flight, write_sim_logs
from twin.adapters.mavlink.packed import as_message
from twin.adapters.sources import open_source
from twin.adapters.workers.process_source import ProcessSource
from twin.errors import ConfigError, DataError
from twin.messages import LocalPositionNed
from twin.stream.estimator import KalmanEstimator
from twin.stream.pipeline import steps_estimator


def _items(source):
    with source:
        items = [
            (
                item.arrival_ns,
                item.key,
                comparable(item.record),
                item.seq,
                None if item.raw is None else as_message(item.raw).to_dict(),
            )
            for item in source
        ]
    return items, source.stats.as_dict(), list(source.problems)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return write_sim_logs(simulated_flight(), tmp_path_factory.mktemp("logs"))


@pytest.mark.parametrize("which", [0, 1], ids=["tlog", "mcap"])
def test_the_same_items_stats_and_problems_as_in_process(logs, which):
    path = logs[which]
    here = _items(open_source(path, keep_dropped=True))
    there = _items(ProcessSource(path, batch=7, keep_dropped=True))  # batches cut anywhere
    assert there == here
    assert len(here[0]) > 1000


def test_a_damaged_log_says_the_same_problems(logs, tmp_path):
    cut = tmp_path / "cut.tlog"
    data = logs[0].read_bytes()
    cut.write_bytes(data[: len(data) // 2 + 5])
    here = _items(open_source(cut))
    there = _items(ProcessSource(cut))
    assert there == here
    assert here[2], "the cut should be reported"


@pytest.mark.parametrize(
    ("name", "content", "error"),
    [
        ("missing.tlog", None, DataError),
        ("empty.tlog", b"", DataError),
        ("noise.tlog", bytes(range(256)) * 8, DataError),
        ("what.txt", b"x", ConfigError),
    ],
)
def test_errors_keep_their_type_and_words(tmp_path, name, content, error):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(error) as here, open_source(path) as source:
        list(source)
    with pytest.raises(error) as there, ProcessSource(path) as source:
        list(source)
    assert str(there.value) == str(here.value)


def test_the_estimator_beside_the_reader_gives_the_pipelines_estimates(logs):
    reference = KalmanEstimator()
    state = reference.init()
    expected = []
    with open_source(logs[0]) as source:
        for item in source:
            if item.record is not None and steps_estimator(type(item.record)):
                state, est = reference.step(state, item.record)
                expected.append(None if est is None else (est.t_ns, est.x.tolist(), repr(est.nis)))
    source = ProcessSource(logs[0], batch=5, estimator=KalmanEstimator())
    remote = source.estimates()
    got = []
    remote_state = remote.init()
    assert remote.counts(remote_state) == reference.counts(reference.init())
    with source:
        for item in source:
            if item.record is not None and steps_estimator(type(item.record)):
                remote_state, est = remote.step(remote_state, item.record)
                got.append(None if est is None else (est.t_ns, est.x.tolist(), repr(est.nis)))
    assert got == expected
    assert remote_state == 1  # the state names the vehicle whose filter it is
    assert remote.counts(remote_state) == reference.counts(state)


def test_stepping_a_record_out_of_turn_is_refused(logs):
    source = ProcessSource(logs[0], estimator=KalmanEstimator())
    remote = source.estimates()
    with source:
        next(iter(source))
        with pytest.raises(RuntimeError, match="did not estimate"):
            remote.step(None, LocalPositionNed(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))


def test_stopping_early_ends_the_worker(logs):
    source = ProcessSource(logs[0], batch=3)
    with source:
        for k, _ in enumerate(source):
            if k == 10:
                break
        process = source._process
    assert process is not None and not process.is_alive()
