"""What every source shares: ``SourceOptions``, the decode-and-sequence pipeline, the bases.

A source reads MAVLink messages, decodes them (``mavlink_decode``), puts them through a
``Sequencer`` and yields ``Received`` items in arrival order, counting everything in ``stats``
(``SourceStats``). Every message read is yielded unless the sequencer drops it (duplicate, out
of order, stale; ``keep_dropped=True`` yields those too, with ``record=None``): messages without
a decoder, or whose fields are unusable, come with ``record=None`` and their raw message, for
passthrough. A ``ClockReset`` item (``raw=None``) goes before the first message of a new epoch.

Sources are single-pass iterables and ``Resource`` s (``with open_source(...) as src:``);
``live`` tells a link from a file, ``size_hint`` estimates the item count for progress bars.
``describe`` names the input; ``problems`` lists what a reader had to skip or could not read.
``SourceBase`` is the base of every source, ``FileSource`` of those reading one file.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any, Final

from twin.adapters._resource import Resource
from twin.adapters.mavlink._pymavlink import MAVLinkMessage
from twin.adapters.mavlink.decode import MavlinkDecoder
from twin.errors import ConfigError, DataError
from twin.messages import TruthState
from twin.stream.sequencer import DEFAULT_RESET_THRESHOLD_NS, DEFAULT_STALE_GRACE_NS, Sequencer
from twin.stream.source import SESSION_KEY, Received, SourceStats, StreamKey
from twin.stream.vehicles import VehicleSelector

TRUTH_KEY: Final = StreamKey(0, 0, "TRUTH")
#: Arrival times (a log's receive times) jumping back by more than this start a new session:
#: tlogs joined from several recordings (a live link's clock never jumps back this far).
SESSION_JUMP_NS: Final = 10_000_000_000

VALID_FORMS: Final = (
    "a .tlog or .mcap file, an ArduPilot DataFlash log (.bin, or .log as text), "
    "or a MAVLink link: udp:PORT (= udpin:0.0.0.0:PORT), "
    "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT"
    "; or a PX4 ULog .ulg file"
)


@dataclasses.dataclass(frozen=True, slots=True)
class SourceOptions:
    """Options every source accepts (``open_source(spec, **options)``).

    ``reset_threshold_ns`` / ``stale_grace_ns``: the ``Sequencer``'s settings.
    ``keep_dropped``: also yield what the sequencer drops (duplicates, out of order, stale), with
    ``record=None`` and the raw message, for lossless copying. ``truth``: merge the simulator's
    ``<stem>.truth.npz`` beside a tlog. ``idle_timeout_s``: a live link ends after this long
    without data (None: never). ``poll_s``: how often a live link checks ``stop()``.
    ``heartbeat_s``: ``udpout:`` announces itself with a ground-station HEARTBEAT this often
    (0: never), so that the far end learns where to send. ``connect_timeout_s``: ``tcp:``.
    ``sysid``: the vehicle to follow (None: the first one whose HEARTBEAT says it flies; see
    ``twin.stream.vehicles``); other components' messages are passed through, not used.
    """

    reset_threshold_ns: int = DEFAULT_RESET_THRESHOLD_NS
    stale_grace_ns: int = DEFAULT_STALE_GRACE_NS
    keep_dropped: bool = False
    truth: bool = True
    idle_timeout_s: float | None = None
    poll_s: float = 0.2
    heartbeat_s: float = 1.0
    connect_timeout_s: float = 5.0
    sysid: int | None = None

    def __post_init__(self) -> None:
        for name in ("poll_s", "connect_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number of seconds, got {value!r}")
        if self.idle_timeout_s is not None and not self.idle_timeout_s > 0:
            raise ConfigError(f"idle_timeout_s must be > 0 or None, got {self.idle_timeout_s!r}")
        if not self.heartbeat_s >= 0:
            raise ConfigError(f"heartbeat_s must be >= 0 (0: none), got {self.heartbeat_s!r}")
        if self.sysid is not None and not (
            isinstance(self.sysid, int)
            and not isinstance(self.sysid, bool)
            and 1 <= self.sysid <= 255
        ):
            raise ConfigError(f"sysid must be a MAVLink system id in 1..255, got {self.sysid!r}")

    @classmethod
    def from_kwargs(cls, options: Mapping[str, Any]) -> SourceOptions:
        """The options from keyword arguments; an unknown name is a ConfigError listing all."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise ConfigError(
                f"unknown source option(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}"
            )
        return cls(**options)


class _Pipeline:
    """Turns (message, arrival) into ``Received`` items: by_type, decoding, sequencing."""

    def __init__(self, stats: SourceStats, options: SourceOptions) -> None:
        self.stats = stats
        self.decoder = MavlinkDecoder(stats)
        self.sequencer = Sequencer(stats, options.reset_threshold_ns, options.stale_grace_ns)
        self.vehicles = VehicleSelector(options.sysid)
        #: stream -> whether it feeds the twin, once the followed vehicle is known
        self._admitted: dict[StreamKey, bool] = {}
        #: stream -> its component as ``"sysid:compid"`` (``SourceStats.by_component``)
        self._components: dict[StreamKey, str] = {}
        self.keep_dropped = options.keep_dropped
        #: one StreamKey per stream, made once: (sysid, compid, name) → key
        self._keys: dict[tuple[int, int, str], StreamKey] = {}
        self._last_arrival_ns: int | None = None

    def mavlink(self, msg: MAVLinkMessage, arrival_ns: int) -> list[Received]:
        """The items of one MAVLink message (pymavlink's, read through its attributes)."""
        name = msg._type  # get_type()
        header = msg._header  # its srcSystem, srcComponent, seq
        self.stats.by_type[name] += 1
        ids = (header.srcSystem, header.srcComponent, name)
        key = self._keys.get(ids)
        if key is None:
            key = self._keys[ids] = StreamKey(*ids)
            self._components[key] = f"{header.srcSystem}:{header.srcComponent}"
        self.stats.by_component[self._components[key]] += 1
        last_arrival = self._last_arrival_ns
        self._last_arrival_ns = arrival_ns
        new_session = last_arrival is not None and arrival_ns < last_arrival - SESSION_JUMP_NS
        if new_session:  # the clocks of the last session say nothing of this one's
            self.decoder.clocks.clear()
        vehicles = self.vehicles
        if name == "HEARTBEAT":  # what the component is: the vehicle, or something else
            vehicles.heartbeat(header.srcSystem, header.srcComponent, msg.type, msg.autopilot)
            self._count_vehicles()
            if (header.srcSystem, header.srcComponent) in vehicles.vehicles:
                self.stats.vehicle_types[self._components[key]] = int(msg.type)
        record, own_time = self.decoder.decode(msg)
        if record is not None:
            admitted = self._admitted.get(key)
            if admitted is None:
                admitted = vehicles.admits(header.srcSystem, header.srcComponent)
                if vehicles.settled(header.srcSystem):  # a system's vehicle never changes
                    self._admitted[key] = admitted
            if not admitted:  # a ground station, a gimbal, a vehicle not asked for: passed through
                record = None
                self.stats.other_components += 1
        t_ns = record.t_ns if record is not None and own_time else None
        if new_session:
            reset = self.sequencer.new_session(t_ns)
            items = self._admit(key, t_ns, header.seq, record, arrival_ns, msg)
            return items if reset is None else [Received(arrival_ns, SESSION_KEY, reset), *items]
        return self._admit(key, t_ns, header.seq, record, arrival_ns, msg)

    def _count_vehicles(self) -> None:
        vehicles, stats = self.vehicles, self.stats
        stats.vehicles = len(vehicles.vehicles)
        primary = vehicles.primary
        stats.followed_sysid = -1 if primary is None else primary

    def onboard(
        self, name: str, record: Any, t_ns: int | None, raw: Any, arrival_ns: int
    ) -> list[Received]:
        """The items of one message of an onboard log (DataFlash, ULog) of type ``name``, with
        its record (or None), its own boot time ``t_ns`` (or None) and its ``OnboardMessage``
        for passthrough. The log is one vehicle: system 1, component 1."""
        self.stats.by_type[name] += 1
        if record is not None:
            self.stats.decoded += 1
        ids = (1, 1, name)
        key = self._keys.get(ids)
        if key is None:
            key = self._keys[ids] = StreamKey(*ids)
        return self._admit(key, t_ns, -1, record, arrival_ns, raw)

    def truth(self, record: TruthState, arrival_ns: int) -> list[Received]:
        """The items of one simulator truth record."""
        return self._admit(TRUTH_KEY, record.t_ns, -1, record, arrival_ns, None)

    def _admit(
        self,
        key: StreamKey,
        t_ns: int | None,
        seq: int,
        record: Any,
        arrival_ns: int,
        raw: Any,
    ) -> list[Received]:
        verdict = self.sequencer.admit(key, t_ns, seq, record, arrival_ns)
        if verdict.keep and verdict.reset is None:  # the usual case
            return [Received(arrival_ns, key, record, raw, seq)]
        out: list[Received] = []
        if verdict.reset is not None:
            out.append(Received(arrival_ns, key, verdict.reset))
        if verdict.keep:
            out.append(Received(arrival_ns, key, record, raw=raw, seq=seq))
        elif self.keep_dropped:
            out.append(Received(arrival_ns, key, None, raw=raw, seq=seq))
        return out


class SourceBase(Resource):
    """What every source shares: stats, problems, single-pass iteration, the pipeline."""

    #: True for live links (arrival is the wall clock; latency is meaningful).
    live: bool = False

    def __init__(self, describe: str, options: SourceOptions) -> None:
        self.describe = describe
        self.options = options
        self.stats = SourceStats()
        self.problems: list[str] = []
        self._pipeline = _Pipeline(self.stats, options)
        self._items: Iterator[Received] | None = None

    @property
    def size_hint(self) -> int | None:
        """About how many items the source will yield (for progress bars), or None."""
        return None

    def __iter__(self) -> Iterator[Received]:
        if self._items is None:
            self.open()
            self._items = self._generate()
        return self._items

    def _generate(self) -> Iterator[Received]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.describe}>"


def check_file(path: Path, what: str) -> None:
    """A readable, non-empty regular file, or one clear DataError."""
    if not path.exists():
        raise DataError(f"{path}: no such file; give {VALID_FORMS}")
    if path.is_dir():
        raise DataError(f"{path} is a directory; give {VALID_FORMS}")
    if not path.is_file():
        raise DataError(f"{path} is not a regular file; give {VALID_FORMS}")
    if path.stat().st_size == 0:
        raise DataError(f"{path} is empty: no {what} in it")


class FileSource(SourceBase):
    """A source reading one file; ``size_bytes`` and ``position`` give progress."""

    def __init__(self, path: str | Path, options: SourceOptions, kind: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path} ({kind})", options)
        self.size_bytes = 0
        self._file: IO[bytes] | None = None

    @property
    def position(self) -> int:
        """Bytes of the file read so far."""
        raise NotImplementedError

    def _open_file(self, what: str) -> IO[bytes]:
        check_file(self.path, what)
        try:
            file = self.path.open("rb")
        except OSError as exc:
            raise DataError(f"cannot read {self.path}: {exc.strerror}") from exc
        self.size_bytes = self.path.stat().st_size
        return file

    def close(self) -> None:
        file, self._file = self._file, None
        if file is not None:
            file.close()


__all__ = [
    "TRUTH_KEY",
    "VALID_FORMS",
    "FileSource",
    "SourceBase",
    "SourceOptions",
    "check_file",
]
