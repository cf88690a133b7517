"""Write a simulated flight out: as a tlog (+ truth file), as MCAP, or live over UDP.

Every emission is packed by one ``MavlinkEncoder``; a dropped emission consumes its sequence
number without a frame, so the gaps a receiver sees are the simulated losses. Each function
returns an ``OutputSummary`` and stops early, leaving a valid file, when ``should_stop()`` turns
true (the CLI sets it on Ctrl-C) or when the loop is interrupted by an exception.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from twin.adapters.jsonable import jsonable
from twin.adapters.mavlink._pymavlink import MAVLinkMessage
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.tlog import TlogWriter
from twin.adapters.mavlink.udp import DEFAULT_TARGET, Pacer, UdpSender
from twin.adapters.mcap.mavlink_channels import TRUTH_TOPIC, McapMavlinkWriter

if TYPE_CHECKING:
    from twin.simulator import Emission, SimulatedFlight

Progress = Callable[[int], None]  # called with the number of emissions just processed
ShouldStop = Callable[[], bool]
_PROGRESS_EVERY = 256
METADATA_NAME = "twin.simulate"


@dataclasses.dataclass(frozen=True)
class OutputSummary:
    """What one output run wrote or sent."""

    destination: str  # file path or UDP target
    format: str  # "tlog" | "mcap" | "udp"
    messages: dict[str, int]  # delivered messages by MAVLink name
    dropped: int  # emissions lost on the simulated link (seq numbers skipped)
    bytes: int  # bytes written or sent
    seconds: float  # wall time spent writing or sending
    flight_s: float  # flight time covered (first to last emission's arrival), s
    truth: str | None  # where the true state went (a file, or the MCAP topic)
    interrupted: bool = False

    @property
    def total(self) -> int:
        """Delivered messages of all types."""
        return sum(self.messages.values())


def truth_path(path: str | Path) -> Path:
    """The truth file written beside a tlog: ``<stem>.truth.npz``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.truth.npz")


def flight_metadata(flight: SimulatedFlight) -> dict[str, Any]:
    """The flight's metadata plus its link identity, as JSON-ready values."""
    return {
        **jsonable(flight.metadata),
        "sysid": flight.sysid,
        "compid": flight.compid,
        "boot_unix_ns": flight.boot_unix_ns,
    }


def write_truth_npz(flight: SimulatedFlight, path: str | Path) -> Path:
    """Saves the true trajectory beside a log; loads with ``np.load`` (no pickle).

    Arrays: ``t_ns`` (K,) int64 boot ns, ``x`` (K, 12) true state (our order, NED/FRD),
    ``setpoint_t_ns`` (S,) and ``setpoints`` (S, 4) = x, y, z (m, local NED), yaw (rad), active from
    that time on, ``disturbance_t_ns`` (D,) and ``disturbances`` (D, n), ``boot_unix_ns``, and
    ``metadata`` (JSON text).
    """
    path = Path(path)
    setpoints = [(*sp.pos_ned_m, sp.yaw_rad) for _, sp in flight.setpoints]
    dist_t = np.array([t for t, _ in flight.disturbances], dtype=np.int64)
    dist = [np.asarray(d, dtype=float) for _, d in flight.disturbances]
    np.savez_compressed(
        path,
        t_ns=np.asarray(flight.truth_t_ns, dtype=np.int64),
        x=np.asarray(flight.truth_x, dtype=float),
        setpoint_t_ns=np.array([t for t, _ in flight.setpoints], dtype=np.int64),
        setpoints=np.array(setpoints, dtype=float).reshape(-1, 4),
        disturbance_t_ns=dist_t,
        disturbances=np.stack(dist) if dist else np.zeros((0, 0)),
        boot_unix_ns=np.int64(flight.boot_unix_ns),
        metadata=np.array(json.dumps(flight_metadata(flight))),
    )
    return path


def _flight_span_s(emissions: tuple[Emission, ...]) -> float:
    if not emissions:
        return 0.0
    return (emissions[-1].arrival_ns - emissions[0].arrival_ns) * 1e-9


def _emit(
    emissions: Iterable[Emission],
    encoder: MavlinkEncoder,
    sink: Callable[[MAVLinkMessage, int], None],
    progress: Progress | None,
    should_stop: ShouldStop | None,
    as_received: bool = False,
) -> tuple[Counter[str], int, bool]:
    """Packs each emission and hands it to ``sink(message, arrival_ns)``; dropped ones skip a
    seq number. ``as_received``: hand over the decoded frame (wire precision) instead of the
    packed message. Returns (delivered counts by name, dropped, interrupted)."""
    pack = encoder.pack_as_received if as_received else encoder.pack
    counts: Counter[str] = Counter()
    dropped = pending = 0
    interrupted = False
    try:
        for emission in emissions:
            if should_stop is not None and should_stop():
                interrupted = True
                break
            if emission.dropped:
                encoder.skip()
                dropped += 1
            else:
                message = pack(emission.msg)
                sink(message, emission.arrival_ns)
                counts[message.get_type()] += 1
            pending += 1
            if progress is not None and pending == _PROGRESS_EVERY:
                progress(pending)
                pending = 0
    finally:
        if progress is not None and pending:
            progress(pending)
    return counts, dropped, interrupted


def write_tlog(
    flight: SimulatedFlight,
    path: str | Path,
    *,
    progress: Progress | None = None,
    should_stop: ShouldStop | None = None,
) -> OutputSummary:
    """Writes the delivered emissions to a tlog at ``path`` and the truth to
    ``<stem>.truth.npz`` beside it."""
    start = time.perf_counter()
    encoder = MavlinkEncoder(flight.sysid, flight.compid)
    with TlogWriter(path) as log:
        counts, dropped, interrupted = _emit(
            flight.emissions,
            encoder,
            lambda m, t: log.write(m.get_msgbuf(), t),
            progress,
            should_stop,
        )
    truth = write_truth_npz(flight, truth_path(path))
    return OutputSummary(
        destination=str(path),
        format="tlog",
        messages=dict(counts),
        dropped=dropped,
        bytes=log.bytes_written,
        seconds=time.perf_counter() - start,
        flight_s=_flight_span_s(flight.emissions),
        truth=str(truth),
        interrupted=interrupted,
    )


def write_mcap(
    flight: SimulatedFlight,
    path: str | Path,
    *,
    progress: Progress | None = None,
    should_stop: ShouldStop | None = None,
    compression: str = "auto",
) -> OutputSummary:
    """Writes the delivered emissions as MAVLink-in-MCAP, with the values a receiver decodes
    (so a tlog of the same flight converts to the same messages); the truth on ``/truth/state``
    (every sample, log time = boot time mapped to Unix time, in time order with the rest); and
    metadata records ``twin.simulate`` (at the start) and ``twin.simulate.summary`` (at the end).
    """
    start = time.perf_counter()
    encoder = MavlinkEncoder(flight.sysid, flight.compid)
    truth_t = np.asarray(flight.truth_t_ns, dtype=np.int64)
    truth_x = np.asarray(flight.truth_x, dtype=float)
    truth_log = truth_t + np.int64(flight.boot_unix_ns)
    next_truth = 0

    with McapMavlinkWriter(
        path, flight_metadata(flight), metadata_name=METADATA_NAME, compression=compression
    ) as out:

        def write_truth_until(log_time_ns: int) -> None:
            nonlocal next_truth
            while next_truth < len(truth_t) and truth_log[next_truth] <= log_time_ns:
                k = next_truth
                out.write_truth(int(truth_t[k]), truth_x[k], int(truth_log[k]))
                next_truth += 1

        def sink(message: MAVLinkMessage, arrival_ns: int) -> None:
            write_truth_until(arrival_ns)
            out.write(message, arrival_ns)

        dropped: int | None = None  # stays None if the loop dies
        interrupted = True
        try:
            counts, dropped, interrupted = _emit(
                flight.emissions, encoder, sink, progress, should_stop, as_received=True
            )
            if not interrupted:
                write_truth_until(np.iinfo(np.int64).max)
        finally:
            written = {t.rsplit("/", 1)[1]: n for t, n in out.counts.items() if t != TRUTH_TOPIC}
            out.add_metadata(
                f"{METADATA_NAME}.summary",
                {
                    "messages": written,
                    "dropped": dropped,
                    "truth_samples": next_truth,
                    "complete": not interrupted,
                },
            )
    return OutputSummary(
        destination=str(path),
        format="mcap",
        messages=dict(counts),
        dropped=dropped or 0,
        bytes=Path(path).stat().st_size,
        seconds=time.perf_counter() - start,
        flight_s=_flight_span_s(flight.emissions),
        truth=TRUTH_TOPIC,
        interrupted=interrupted,
    )


def stream_udp(
    flight: SimulatedFlight,
    target: str = DEFAULT_TARGET,
    speed: float = 1.0,
    *,
    progress: Progress | None = None,
    should_stop: ShouldStop | None = None,
) -> OutputSummary:
    """Sends the delivered emissions to ``target`` ("HOST:PORT") over UDP, each at its arrival
    time scaled by ``speed`` (1.0 real time; 0 or inf as fast as possible). No truth is sent."""
    pacer = Pacer(speed, should_stop=should_stop)
    encoder = MavlinkEncoder(flight.sysid, flight.compid)
    start = time.perf_counter()
    with UdpSender(target) as udp:

        def sink(message: MAVLinkMessage, arrival_ns: int) -> None:
            pacer.wait_until(arrival_ns)
            udp.send(bytes(message.get_msgbuf()))

        counts, dropped, interrupted = _emit(flight.emissions, encoder, sink, progress, should_stop)
    return OutputSummary(
        destination=udp.target,
        format="udp",
        messages=dict(counts),
        dropped=dropped,
        bytes=udp.bytes_sent,
        seconds=time.perf_counter() - start,
        flight_s=_flight_span_s(flight.emissions),
        truth=None,
        interrupted=interrupted,
    )


#: output format → writer, for the file outputs; chosen by the path's suffix.
FILE_WRITERS: dict[str, Callable[..., OutputSummary]] = {
    ".tlog": write_tlog,
    ".mcap": write_mcap,
}
