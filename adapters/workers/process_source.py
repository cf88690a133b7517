"""A source read in a worker process: one core decodes the log while another runs the filter.

Reading a log (framing, CRCs, decoding into records, sequencing) costs about a third of a
replay's CPU. ``ProcessSource(spec, **options)`` opens ``open_source(spec, **options)`` in a
child process and yields the same ``Received`` items, in the same order: the child sends them
in batches over a pipe, each with its raw message packed (``mavlink_packed.PackedMessage``:
sinks write it as they would the message; ``message()`` rebuilds it), and with the source's
``stats`` as of that batch. ``problems`` are complete once the items are.

Two options move more work beside the reader. ``estimator=``: the child also runs the
pipeline's estimator over the records the pipeline would give it (``pipeline.steps_estimator``),
one filter state per vehicle (system id) as the pipeline has one twin per vehicle, and sends
each answer with its item; ``estimates()`` is the estimator to give the pipeline
(``RemoteEstimator``). ``passthrough_to=``: the child sends each item's passthrough straight to
a ``ProcessSink`` (``passthrough_from=``) on that pipe, so it never crosses the main process.

Errors keep their type: a file that is not a log raises the same one-line ``DataError`` (or
``ConfigError``) as ``open_source`` would, at ``open`` or while iterating; a bug in the
child raises an ``InternalError`` naming it (``_failure``), the child printing no traceback.
The child ignores SIGINT and SIGTERM and stops when the parent closes the source or goes away.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any, Self

from twin.adapters._resource import Resource
from twin.adapters.mavlink.packed import PackedMessage, pack_parts
from twin.adapters.workers import _failure, _worker
from twin.adapters.workers._worker import pack_estimate, unpack_estimate
from twin.errors import ConfigError
from twin.messages import ClockReset, GlobalPositionTarget
from twin.stream.source import SESSION_KEY, Received, SourceStats, StreamKey

#: Items per batch (see ``process_sink.BATCH``).
BATCH = 256

#: What the parent says of the child when it is gone without a word (killed, crashed).
_GONE = "the reader process stopped unexpectedly"
#: The child's name in an internal error.
_PROCESS = "the reader process"


class ProcessSource(Resource):
    """``open_source(spec, **options)`` run in a child process (see the module's doc); a
    single-pass iterable of ``Received`` and a context manager, like the source it wraps.
    For files only: a live link's latency is best measured where its packets arrive."""

    live = False

    def __init__(
        self,
        spec: Any,
        *,
        batch: int = BATCH,
        estimator: Any = None,
        passthrough_to: Connection | None = None,
        **options: Any,
    ) -> None:
        self.spec = spec
        self.options = options
        self.batch = batch
        #: the writing end of a pipe to a ``ProcessSink(passthrough_from=...)``: the child sends
        #: each item's passthrough there itself, and the items it yields carry no raw message
        self.passthrough_to = passthrough_to
        #: ``estimates()`` gives the pipeline's estimator when one runs in the child
        self.estimator = estimator
        self._remote: RemoteEstimator | None = None
        self.describe = str(spec)
        self.stats = SourceStats()
        self.problems: list[str] = []
        self.size_hint: int | None = None
        self._process: Any = None
        self._conn: Connection | None = None
        self._stop: Connection | None = None
        self._items: Iterator[Received] | None = None

    def open(self) -> Self:
        if self._process is not None:
            return self
        conn, child_conn = _worker.pipe()
        stop_r, stop_w = _worker.pipe()
        direct = self.passthrough_to
        self._process = _worker.start(
            _serve,
            (self.spec, self.options, self.batch, self.estimator, child_conn, stop_r, direct),
            name="twin-source",
            parent_ends=(conn, stop_w),
            child_ends=(child_conn, stop_r) + ((direct,) if direct is not None else ()),
        )
        self._conn, self._stop = conn, stop_w
        reply = self._recv()
        if reply[0] in ("error", "bug"):
            self.close()
            raise _failure.to_exception(reply, _GONE)
        _, self.describe, live, self.size_hint = reply
        if live:
            self.close()
            raise ConfigError(f"{self.describe} is a live link: read it in-process (open_source)")
        return self

    def close(self) -> None:
        """Stops the child (if still reading) and waits for it; safe to call twice."""
        process, conn, stop = self._process, self._conn, self._stop
        self._process = self._conn = self._stop = None
        if process is None:
            return
        _worker.release(stop, conn)  # the child sees the stop pipe close (or a broken pipe)
        _worker.stop(process)

    def estimates(self) -> RemoteEstimator:
        """The estimator to give the pipeline when ``estimator`` runs in the child: its
        ``step`` returns the estimate the child made for that record (see the module doc)."""
        if self.estimator is None:
            raise ConfigError("this ProcessSource runs no estimator (give estimator=...)")
        if self._remote is None:
            self._remote = RemoteEstimator(self.estimator)
        return self._remote

    def __iter__(self) -> Iterator[Received]:
        if self._items is None:
            self.open()
            self._items = self._generate()
        return self._items

    def _recv(self) -> tuple[Any, ...]:
        assert self._conn is not None
        try:
            return self._conn.recv()
        except EOFError:  # the child ended without a word: say how (a signal, an exit code)
            return ("error", "DataError", _worker.why_gone(self._process, "reader"))

    def _generate(self) -> Iterator[Received]:
        keys: dict[tuple[int, int, str], StreamKey] = {}
        remote = self.estimates() if self.estimator is not None else None
        while True:
            reply = self._recv()
            kind = reply[0]
            if kind in ("error", "bug"):
                raise _failure.to_exception(reply, _GONE)
            if kind == "end":
                _, self.stats, self.problems, counts = reply
                if remote is not None and counts is not None:
                    remote.latest_counts, remote.latest_origins = counts
                return
            _, self.stats, batch, counts = reply
            if remote is not None and counts is not None:
                remote.latest_counts, remote.latest_origins = counts
            for arrival_ns, k, record, parts, seq, estimated in batch:
                key = keys.get(k)
                if key is None:
                    key = keys[k] = StreamKey(*k)
                raw = None if parts is None else PackedMessage(parts)
                if remote is not None and estimated is not None:
                    est = estimated[0]
                    remote.expect(record, None if est is None else unpack_estimate(est), k[0])
                yield Received(arrival_ns, key, record, raw, seq)


class RemoteEstimator:
    """The pipeline's estimator when the estimator runs beside the reader: ``step(state,
    record)`` returns the estimate the child made for exactly that record (the one the source
    just yielded; anything else is a bug, raised as RuntimeError), and as the state the system
    id of the vehicle whose filter made it; ``counts(state)`` are that vehicle's filter's
    counts in the child, as of the latest batch (exact at the end)."""

    def __init__(self, estimator: Any) -> None:
        self.config = getattr(estimator, "config", None)
        self._initial_counts: dict[str, Any] = estimator.counts(estimator.init())
        #: system id -> its filter's counts, and the geodetic origin of its local frame
        self.latest_counts: dict[int, dict[str, Any]] = {}
        self.latest_origins: dict[int, tuple[float, float, float] | None] = {}
        self._record: Any = None
        self._estimate: Any = None
        self._sysid: int | None = None

    def expect(self, record: Any, estimate: Any, sysid: int) -> None:
        """The next ``step`` is for ``record`` of vehicle ``sysid``; its answer is ``estimate``
        (or None)."""
        self._record, self._estimate, self._sysid = record, estimate, sysid

    def init(self) -> None:
        return None

    def step(self, state: int | None, record: Any) -> tuple[int | None, Any]:
        if type(record) is ClockReset:  # no estimate; a session's goes to every vehicle
            return state, None
        if record is not self._record:
            raise RuntimeError("the pipeline stepped a record the reader did not estimate")
        estimate, sysid = self._estimate, self._sysid
        self._record = self._estimate = None
        return sysid, estimate

    def counts(self, state: int | None) -> dict[str, Any]:
        if state is None:
            return self._initial_counts
        return self.latest_counts.get(state, self._initial_counts)

    def origin(self, state: int | None) -> tuple[float, float, float] | None:
        """The origin of that vehicle's filter's local frame in the child, as of the latest
        batch (None before it has one)."""
        return None if state is None else self.latest_origins.get(state)


# -- the child ------------------------------------------------------------------------------


def _serve(
    spec: Any,
    options: dict[str, Any],
    batch_size: int,
    estimator: Any,
    conn: Connection,
    stop: Connection,
    direct: Connection | None,
) -> None:
    from twin.adapters.sources import open_source

    with contextlib.suppress(BrokenPipeError, OSError):  # the parent is gone: nobody to tell
        try:
            source = open_source(spec, **options)
        except Exception as exc:  # said to the parent, keeping its kind (a bug is one)
            conn.send(_failure.failure(exc, _PROCESS))
            return
        try:
            with source:
                conn.send(("ready", source.describe, source.live, source.size_hint))
                _failure.test_hook("reader")
                counts = _send_items(source, batch_size, estimator, conn, stop, direct)
                conn.send(("end", source.stats, list(source.problems), counts))
        except (BrokenPipeError, ConnectionResetError):
            return  # the parent is gone (or closed the source early): nobody to tell
        except Exception as exc:  # said to the parent, keeping its kind (a bug is one)
            conn.send(_failure.failure(exc, _PROCESS))


def _send_items(
    source: Any,
    batch_size: int,
    estimator: Any,
    conn: Connection,
    stop: Connection,
    direct: Connection | None = None,
) -> tuple[dict[int, dict[str, Any]], dict[int, Any]] | None:
    """Sends the items in batches (with the estimators' answers when there is one, and their
    passthrough to ``direct`` instead of with them when given); returns each vehicle's
    filter's final counts and origin (None without an estimator)."""
    from twin.adapters.workers.process_sink import passthrough_call
    from twin.stream.pipeline import steps_estimator

    states: dict[int, Any] = {}  # one filter per vehicle (system id), as the pipeline has
    init = None if estimator is None else estimator.init
    step = None if estimator is None else estimator.step
    batch: list[tuple[Any, ...]] = []
    passed: list[tuple[Any, ...]] = []

    origin = getattr(estimator, "origin", None)

    def counts() -> tuple[dict[int, dict[str, Any]], dict[int, Any]] | None:
        """Each vehicle's filter's counts and its local frame's origin."""
        if estimator is None:
            return None
        return (
            {sysid: estimator.counts(state) for sysid, state in states.items()},
            {sysid: origin(state) if origin else None for sysid, state in states.items()},
        )

    for item in source:
        raw = item.raw
        key = item.key
        record = item.record
        estimated = None
        if step is not None and record is not None and steps_estimator(type(record)):
            if key == SESSION_KEY:  # a new recording session restarts every vehicle's filter
                for sysid, state in states.items():
                    states[sysid], _ = step(state, record)
                estimated = (None,)
            else:
                state = states.get(key.sysid)
                if state is None and type(record) is ClockReset:
                    estimated = (None,)  # no filter yet: nothing to restart (nor in the parent)
                else:
                    if state is None:
                        state = states[key.sysid] = init()
                    states[key.sysid], est = step(state, record)
                    estimated = (None if est is None else pack_estimate(est),)
        elif type(record) is GlobalPositionTarget and estimator is not None:
            # into the local frame of the vehicle's filter here (the parent has no frame of its
            # own); one that cannot be mapped yet goes on as it is, and the parent counts it
            record = estimator.localise_target(states.get(key.sysid), record) or record
        if direct is not None:
            call = passthrough_call(record, raw, item.arrival_ns)
            if call is not None:
                passed.append(call)
            parts = None
        else:
            parts = None if raw is None else pack_parts(raw)
        batch.append(
            (item.arrival_ns, (key.sysid, key.compid, key.name), record, parts, item.seq, estimated)
        )
        if len(batch) >= batch_size:
            if stop.poll():  # the parent closed the source
                return None
            if passed:
                direct = _send_direct(direct, passed)
                passed = []
            conn.send(("items", source.stats, batch, counts()))
            batch = []
    final = counts()
    if passed:
        direct = _send_direct(direct, passed)
    if direct is not None:
        _send_direct(direct, None)  # the end marker: the writer has everything
    if batch:
        conn.send(("items", source.stats, batch, final))
    return final


def _send_direct(direct: Connection | None, calls: list[tuple[Any, ...]] | None) -> Any:
    """Sends passthrough calls to the writer; the pipe (None once the writer has gone: the
    items still go to the parent, which will hear the writer's error)."""
    if direct is None:
        return None
    try:
        direct.send(calls)
    except (BrokenPipeError, OSError):
        return None
    return direct


__all__ = ["BATCH", "ProcessSource", "RemoteEstimator"]
