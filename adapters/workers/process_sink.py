"""A sink in a worker process: the twin computes while another core writes its output.

Turning a replay's outputs into MCAP (JSON for every passthrough message, estimate, forecast
and viewer message, and compression) costs about as much CPU as the filter and the forecaster
together. ``ProcessSink`` runs the sink that ``factory()`` makes (e.g. a ``McapTwinSink``) in a
child process: each call is queued as a small tuple, batches go over a pipe (pickled), and the
child makes the same calls, in the same order, on its sink. A passthrough MAVLink message
travels packed (``mavlink_packed``: its header and field values; the child rebuilds it
without decoding it again), or, when it was read as JSON (MAVLink in MCAP), as those bytes.
With ``passthrough_from=`` (a pipe from a ``ProcessSource``'s child) the passthrough comes
straight from the reader and ``received`` does nothing.

The child runs at a lower priority (``WRITER_NICENESS``). It ignores SIGINT and SIGTERM: the
parent decides when the run ends, and the child finishes its sink (a valid MCAP) when the
parent closes it, or when the parent goes away.
An error in the child (a full disk, say) is raised in the parent as a one-line DataError at
the next batch or at close, keeping its type (``_failure``); a bug in the child as an
``InternalError`` naming it, with no traceback printed by the child.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from multiprocessing.connection import Connection, wait
from typing import Any, Self

from twin.adapters._resource import Resource
from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.packed import SOURCE_JSON_ATTR, PackedMessage, pack_parts, unpack_parts
from twin.adapters.mcap.mavlink_channels import publish_time_ns
from twin.adapters.workers import _failure, _worker
from twin.errors import DataError
from twin.messages import TruthState
from twin.stream.outputs import Estimate, Forecast, ForecastError
from twin.stream.sink import Sink
from twin.stream.source import Received, StreamKey

#: Calls per batch: large enough that pickling and the pipe cost little per call, small
#: enough that the child starts writing early (and a batch stays well under 1 MB).
BATCH = 256

#: How much lower the writer's scheduling priority is (``os.nice``). The writer is the stage
#: with slack: it is buffered (a full pipe holds the others back), and on two cores it would
#: otherwise take its share from the reader, whose work is the longest chain of a replay.
#: Measured on a 10-minute flight: MCAP input 50x -> 56x real time, tlog unchanged.
WRITER_NICENESS = 5

# call codes (the first element of each queued tuple)
_TRUTH, _MESSAGE, _ENCODED, _ESTIMATE, _FORECAST, _ERROR, _NOTE, _STATS, _FINISH = range(9)
#: an output of a vehicle that is not the primary: (_VEHICLE, sysid, code, value, log_ns)
_VEHICLE = 9
_ORIGIN = 10  # (a vehicle's code: its frame's origin, with (origin_ned_m, t_ns) as the value)
_GEODETIC = 11  # a vehicle's geodetic origin, with (origin, t_ns) as the value: (_GEODETIC,
# sysid or None for the primary, (origin, t_ns), log_ns)

_NO_KEY = StreamKey(0, 0, "")  # (the child does not see stream keys)
#: The child's name in an internal error, and what is said when it stops without a word.
_PROCESS = "the writer process"
_STOPPED = "the output writer process stopped early"


class ProcessSink(Sink, Resource):
    """Runs ``factory()`` (a ``Sink``, and a ``Resource`` if it has files to close) in a child
    process; a context manager: leaving it finishes the child's sink and waits for it.

    ``counts`` after ``close``: the child sink's ``counts`` (messages per topic), if it has any.
    """

    def __init__(
        self,
        factory: Callable[[], Sink],
        *,
        batch: int = BATCH,
        passthrough_from: Connection | None = None,
        niceness: int = WRITER_NICENESS,
    ) -> None:
        self.factory = factory
        self.batch = batch
        self.niceness = niceness
        #: the reading end of a pipe on which a worker source sends the passthrough itself
        #: (``ProcessSource(passthrough_to=...)``); then ``received`` leaves it to that pipe
        self.passthrough_from = passthrough_from
        self.counts: dict[str, int] = {}
        self._calls: list[tuple[Any, ...]] = []
        self._failed = False  # the child failed (its error was raised once)
        self._process: Any = None
        self._send: Connection | None = None
        self._reply: Connection | None = None

    # -- life cycle ---------------------------------------------------------------------------

    def open(self) -> Self:
        if self._process is not None:
            return self
        calls_r, calls_w = _worker.pipe()
        reply_r, reply_w = _worker.pipe()
        direct = self.passthrough_from
        self._process = _worker.start(
            _serve,
            (self.factory, calls_r, reply_w, direct, self.niceness),
            name="twin-sink",
            parent_ends=(calls_w, reply_r),
            child_ends=(calls_r, reply_w) + ((direct,) if direct is not None else ()),
        )
        self._send, self._reply = calls_w, reply_r
        self._wait_ready()
        return self

    def close(self) -> None:
        """Sends what is queued, finishes the child's sink and waits for the child; raises
        DataError if the child failed. Safe to call twice."""
        process, send, reply = self._process, self._send, self._reply
        if process is None:
            return
        self._process = self._send = self._reply = None
        error: Any = None
        try:
            try:
                if self._calls:
                    send.send(self._calls)
                send.send(None)  # the end: the child closes its sink and replies
            except (BrokenPipeError, OSError):
                pass  # the child is gone: its reply (or its absence) says why
            self._calls = []
            _worker.release(send)
            error = self._final_reply(reply, process)
        finally:
            _worker.release(send, reply)
            _worker.stop(process)
        if error is not None:
            self._failed = True
            raise _failure.to_exception(error, _STOPPED)

    def _wait_ready(self) -> None:
        assert self._reply is not None
        try:
            kind, value = self._reply.recv()
        except EOFError:
            kind, value = "error", "the output writer process stopped before it started"
        if kind == "error":
            self._fail(value)

    def _final_reply(self, reply: Connection, process: Any = None) -> Any:
        """None when the child finished the file, else its ``_failure.failure`` (or a line);
        ``process``: the child, when ``self`` no longer holds it (closing)."""
        try:
            kind, value = reply.recv()
        except EOFError:  # it ended without a word: say how (a signal, an exit code)
            gone = _worker.why_gone(process or self._process, "output writer")
            return f"{gone} before it finished the file"
        if kind == "error":
            return value
        self.counts = dict(value)
        return None

    def _abandon(self) -> None:
        process, self._process = self._process, None
        _worker.release(self._send, self._reply)
        self._send = self._reply = None
        if process is not None:
            _worker.stop(process)

    def _queue(self, call: tuple[Any, ...]) -> None:
        calls = self._calls
        calls.append(call)
        if len(calls) >= self.batch:
            self._flush()

    def _flush(self) -> None:
        send = self._send
        if send is None:
            if self._failed:  # the error is on its way up: the pipeline's last calls go nowhere
                self._calls = []
                return
            raise DataError("the output writer is not open; use `with ProcessSink(...) as sink:`")
        calls, self._calls = self._calls, []
        reply = self._reply
        if reply is not None and reply.poll():  # the child said something early: an error
            self._fail(self._final_reply(reply))
        try:
            send.send(calls)
        except (BrokenPipeError, OSError):
            self._fail(self._final_reply(reply) if reply is not None else None)

    def _fail(self, error: Any) -> None:
        """The child failed: tear down and raise its error (once; later calls are dropped):
        its ``_failure.failure``, a line, or None (it stopped without a word)."""
        self._failed = True
        self._calls = []
        self._abandon()
        raise _failure.to_exception(error, _STOPPED)

    # -- the sink's calls ---------------------------------------------------------------------

    def received(self, item: Received) -> None:
        if self.passthrough_from is not None:
            return  # the source sends the passthrough on its own pipe
        call = passthrough_call(item.record, item.raw, item.arrival_ns)
        if call is not None:
            self._queue(call)

    def vehicle(self, sysid: int, primary: bool) -> Sink:
        """Itself for the primary vehicle; for another, a view whose calls the child makes on
        its sink's ``vehicle(sysid, False)``."""
        return self if primary else _VehicleCalls(self, sysid)

    def estimate(self, est: Estimate, log_ns: int) -> None:
        self._queue((_ESTIMATE, _worker.pack_estimate(est), log_ns))

    def forecast(self, fc: Forecast, log_ns: int) -> None:
        self._queue((_FORECAST, fc, log_ns))

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        self._queue((_ERROR, err, log_ns))

    def geodetic_origin(self, origin: tuple[float, float, float], t_ns: int, log_ns: int) -> None:
        self._queue((_GEODETIC, None, (origin, t_ns), log_ns))

    def note(self, t_ns: int, log_ns: int, level: str, text: str) -> None:
        self._queue((_NOTE, t_ns, log_ns, level, text))

    def stats(self, snapshot: dict[str, Any], log_ns: int) -> None:
        self._queue((_STATS, snapshot, log_ns))

    def finish(self, summary: dict[str, Any]) -> None:
        self._queue((_FINISH, summary))
        self._flush()


class _VehicleCalls(Sink):
    """The outputs of a vehicle's twin other than the primary's, queued with its system id."""

    def __init__(self, parent: ProcessSink, sysid: int) -> None:
        self._queue = parent._queue
        self.sysid = sysid

    def estimate(self, est: Estimate, log_ns: int) -> None:
        self._queue((_VEHICLE, self.sysid, _ESTIMATE, _worker.pack_estimate(est), log_ns))

    def forecast(self, fc: Forecast, log_ns: int) -> None:
        self._queue((_VEHICLE, self.sysid, _FORECAST, fc, log_ns))

    def forecast_error(self, err: ForecastError, log_ns: int) -> None:
        self._queue((_VEHICLE, self.sysid, _ERROR, err, log_ns))

    def frame_origin(
        self, origin_ned_m: tuple[float, float, float], t_ns: int, log_ns: int
    ) -> None:
        self._queue((_VEHICLE, self.sysid, _ORIGIN, (origin_ned_m, t_ns), log_ns))

    def geodetic_origin(self, origin: tuple[float, float, float], t_ns: int, log_ns: int) -> None:
        self._queue((_GEODETIC, self.sysid, (origin, t_ns), log_ns))


def passthrough_call(record: Any, raw: Any, arrival_ns: int) -> tuple[Any, ...] | None:
    """What a received item's passthrough sends to the writer: a true state, or a MAVLink
    message packed (``mavlink_packed``); None when there is nothing to pass through."""
    if type(record) is TruthState or (raw is None and isinstance(record, TruthState)):
        return (_TRUTH, arrival_ns, record.t_ns, record.x)
    if raw is None:
        return None
    if type(raw) is PackedMessage:
        return (_MESSAGE, arrival_ns, raw.parts)
    data = getattr(raw, SOURCE_JSON_ATTR, None)
    if data is not None and not isinstance(raw, mavlink.MAVLink_unknown):  # read as JSON: as is
        h = raw._header
        t_ns = publish_time_ns(raw, arrival_ns)
        return (_ENCODED, arrival_ns, h.srcSystem, h.srcComponent, raw._type, h.seq, data, t_ns)
    return (_MESSAGE, arrival_ns, pack_parts(raw))


# -- the child ------------------------------------------------------------------------------


def _serve(
    factory: Callable[[], Sink],
    calls: Connection,
    reply: Connection,
    direct: Connection | None,
    niceness: int,
) -> None:
    """The child: makes the sink, replays the parent's calls on it, closes it, replies."""
    if niceness > 0:
        with contextlib.suppress(OSError, AttributeError):  # (no os.nice here: as it is)
            os.nice(niceness)
    try:
        sink = factory()
        if isinstance(sink, Resource):
            sink.open()
    except Exception as exc:  # said to the parent, keeping its kind (a bug is one)
        reply.send(("error", _failure.failure(exc, _PROCESS)))
        return
    reply.send(("ready", None))
    error: tuple[Any, ...] | None = None
    try:
        _failure.test_hook("writer")
        _replay_calls(sink, calls, direct)
    except Exception as exc:  # said to the parent, keeping its kind (a bug is one)
        error = _failure.failure(exc, _PROCESS)
    finally:
        try:
            if isinstance(sink, Resource):
                sink.close()
        except Exception as exc:  # the first error is the one to say
            error = error or _failure.failure(exc, _PROCESS)
    counts = getattr(sink, "counts", {})
    with contextlib.suppress(BrokenPipeError, OSError):  # the parent is gone: nobody to tell
        reply.send(("error", error) if error is not None else ("done", dict(counts)))


def _replay_calls(sink: Sink, calls: Connection, direct: Connection | None) -> None:
    """Makes the parent's calls (and the passthrough from ``direct``) on the sink, until the
    parent's end (``None``; then what ``direct`` already holds is written) or until it goes
    away (end of file)."""
    handle = _Calls(sink)
    inputs = [calls] if direct is None else [calls, direct]
    while True:
        for conn in wait(inputs):
            try:
                batch = conn.recv()
            except EOFError:  # the parent (or the reader) went away
                batch = None
            if batch is not None:
                handle(batch)
            elif conn is calls:  # the end: what the reader sent before it is in its pipe
                if direct is not None and direct in inputs:
                    _drain(direct, handle)
                return
            else:
                inputs.remove(conn)  # the reader is done


def _drain(direct: Connection, handle: Callable[[list[tuple[Any, ...]]], None]) -> None:
    """Writes what the reader's pipe holds now, to its end marker or until it is empty."""
    while direct.poll(0):
        try:
            batch = direct.recv()
        except EOFError:
            return
        if batch is None:
            return
        handle(batch)


class _Calls:
    """Makes a batch of queued calls on the sink."""

    def __init__(self, sink: Sink) -> None:
        self.sink = sink
        message = getattr(sink, "passthrough_message", None)
        truth = getattr(sink, "passthrough_truth", None)
        if message is None or truth is None:  # any sink: the items as the parent had them

            def message(msg: Any, log_ns: int) -> None:
                sink.received(Received(log_ns, _NO_KEY, None, raw=msg))

            def truth(t_ns: int, x: Any, log_ns: int) -> None:
                sink.received(Received(log_ns, _NO_KEY, TruthState(t_ns, x)))

        encoded = getattr(sink, "passthrough_encoded", None)
        if encoded is None:  # rebuilt from its JSON, for a sink that takes only messages

            def encoded(
                sysid: int, compid: int, name: str, seq: int, data: bytes, log_ns: int, t_ns: int
            ) -> None:
                from twin.adapters.mcap.source import message_from_json

                msg = message_from_json(name, json.loads(data), sysid, compid, seq)
                setattr(msg, SOURCE_JSON_ATTR, data)
                message(msg, log_ns)

        self.message, self.truth, self.encoded = message, truth, encoded
        self.vehicles: dict[int, Sink] = {}  # sysid -> the sink's view for that vehicle

    def _vehicle(self, sysid: int, code: int, value: Any, log_ns: int) -> None:
        view = self.vehicles.get(sysid)
        if view is None:
            view = self.vehicles[sysid] = self.sink.vehicle(sysid, False)
        if code == _ESTIMATE:
            view.estimate(_worker.unpack_estimate(value), log_ns)
        elif code == _FORECAST:
            view.forecast(value, log_ns)
        elif code == _ORIGIN:
            view.frame_origin(value[0], value[1], log_ns)
        else:
            view.forecast_error(value, log_ns)

    def _geodetic(self, sysid: int | None, value: Any, log_ns: int) -> None:
        view = self.sink if sysid is None else self.vehicles.get(sysid)
        if view is None:
            view = self.vehicles[sysid] = self.sink.vehicle(sysid, False)  # type: ignore[index]
        view.geodetic_origin(value[0], value[1], log_ns)

    def __call__(self, batch: list[tuple[Any, ...]]) -> None:
        sink, message, truth, encoded = self.sink, self.message, self.truth, self.encoded
        estimate, forecast = sink.estimate, sink.forecast
        for call in batch:
            code = call[0]
            if code == _MESSAGE:
                message(unpack_parts(call[2]), call[1])
            elif code == _ENCODED:
                encoded(*call[2:7], call[1], call[7])
            elif code == _TRUTH:
                truth(call[2], call[3], call[1])
            elif code == _ESTIMATE:
                estimate(_worker.unpack_estimate(call[1]), call[2])
            elif code == _FORECAST:
                forecast(call[1], call[2])
            elif code == _ERROR:
                sink.forecast_error(call[1], call[2])
            elif code == _NOTE:
                sink.note(*call[1:])
            elif code == _STATS:
                sink.stats(call[1], call[2])
            elif code == _VEHICLE:
                self._vehicle(*call[1:])
            elif code == _GEODETIC:
                self._geodetic(*call[1:])
            elif code == _FINISH:
                sink.finish(call[1])


__all__ = ["BATCH", "WRITER_NICENESS", "ProcessSink", "passthrough_call"]
