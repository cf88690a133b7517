"""Per-stream ordering of telemetry: duplicates, reordering, clock resets, MAVLink seq gaps.

A ``Sequencer`` sees every message a source reads, in arrival order, and decides for each one
whether it goes on (``Verdict.keep``) and whether a ``ClockReset`` marker must go out before it.
Ordering is judged per stream (one ``StreamKey``: system, component, message name): streams of
one vehicle are not in time order with each other (a GPS stream lags the attitude stream by
~100 ms in real logs) and that is normal. Within a stream, for a message at autopilot time
``t_ns`` after one at ``last``:

- ``t_ns == last`` and the same record (NaN equal to NaN): a duplicate (a message logged or
  routed twice): dropped;
- ``last - threshold < t_ns < last``: out of order: dropped (the stream already moved on);
- ``t_ns <= last - threshold``: the autopilot clock jumped backwards (a reboot, a log spliced
  from two runs): a ``ClockReset(t_ns, last)`` goes out before the message, which is kept.

A log joined from several recordings (arrival times jumping backwards: ``new_session``) starts
every stream afresh, behind one ``ClockReset``: sessions are never mixed.

A clock belongs to a component ``(sysid, compid)``. When one of its streams resets, the others
are still on the old epoch until their own first new-epoch message arrives: until then their
old-epoch messages (``t_ns`` more than ``threshold`` ahead of the newest new-epoch time) are
dropped as ``stale``, and their own jump back does not raise a second ``ClockReset``. A stream
that has not jumped back within ``stale_grace_ns`` of arrival time is released and judged on its
own again.

MAVLink sequence numbers (8 bits, one counter per sending component) are followed for every
frame, with or without a record: a jump of ``k + 1`` means ``k`` frames lost (``seq_gaps``), as
pymavlink's ``mavutil`` counts them. A repeated seq (a frame seen twice) is no loss.

Pure logic: no I/O, no clocks of its own; the counts go into the ``SourceStats`` it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Final

from twin.errors import ConfigError
from twin.messages import ClockReset, StreamRecord
from twin.stream.source import SourceStats, StreamKey

DEFAULT_RESET_THRESHOLD_NS: Final = 500_000_000  # 0.5 s
DEFAULT_STALE_GRACE_NS: Final = 5_000_000_000  # 5 s of arrival time
SEQ_MODULUS: Final = 256

KEEP: Final = "keep"
DUPLICATE: Final = "duplicate"
OUT_OF_ORDER: Final = "out_of_order"
STALE: Final = "stale"
UNORDERED: Final = "unordered"  # kept without judging: the message has no time of its own


@dataclass(frozen=True, slots=True)
class Verdict:
    """What to do with one message: ``keep`` it or not (``reason``: ``keep`` / ``unordered`` when
    kept, ``duplicate`` / ``out_of_order`` / ``stale`` when dropped), and the ``ClockReset`` to
    emit before it, if any."""

    keep: bool
    reason: str = KEEP
    reset: ClockReset | None = None


def _same_value(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def same_record(a: StreamRecord | None, b: StreamRecord | None) -> bool:
    """Whether two records are equal, NaN equal to NaN (a record's "unknown" fields are NaN,
    and NaN != NaN would make every record with an unknown field unique)."""
    if a is None or b is None or not is_dataclass(a):
        return a is b or a == b
    if type(a) is not type(b):
        return False
    return all(_same_value(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))


_KEEP: Final = Verdict(True)
_UNORDERED: Final = Verdict(True, reason=UNORDERED)


@dataclass(slots=True)
class _PendingReset:
    """The streams of one component still on the old epoch after a reset."""

    streams: set[StreamKey]
    newest_t_ns: int  # the newest autopilot time seen on the new epoch
    until_arrival_ns: int  # after this arrival time the remaining streams are released


@dataclass(slots=True)
class _Last:
    t_ns: int
    record: StreamRecord | None


@dataclass
class Sequencer:
    """Decides, per message in arrival order, keep / drop / clock reset; counts into ``stats``.

    ``reset_threshold_ns``: a backward step of a stream's time larger than this is a clock
    reset, a smaller one is reordering. ``stale_grace_ns``: how long (arrival time) the other
    streams of a reset component may stay on the old epoch before they are judged on their own.
    """

    stats: SourceStats
    reset_threshold_ns: int = DEFAULT_RESET_THRESHOLD_NS
    stale_grace_ns: int = DEFAULT_STALE_GRACE_NS
    _last: dict[StreamKey, _Last] = field(default_factory=dict, init=False, repr=False)
    _seq: dict[tuple[int, int], int] = field(default_factory=dict, init=False, repr=False)
    _pending: dict[tuple[int, int], _PendingReset] = field(
        default_factory=dict, init=False, repr=False
    )

    def __post_init__(self) -> None:
        if self.reset_threshold_ns <= 0:
            raise ConfigError(
                f"reset_threshold_ns must be > 0 (default {DEFAULT_RESET_THRESHOLD_NS}), "
                f"got {self.reset_threshold_ns}"
            )
        if self.stale_grace_ns < 0:
            raise ConfigError(f"stale_grace_ns must be >= 0, got {self.stale_grace_ns}")

    def admit(
        self,
        key: StreamKey,
        t_ns: int | None,
        seq: int,
        record: StreamRecord | None,
        arrival_ns: int = 0,
    ) -> Verdict:
        """Judges one message. ``t_ns``: its autopilot time, or None when it carries none of its
        own (it is then kept unjudged; only its seq counts); ``seq``: MAVLink seq, or -1;
        ``arrival_ns``: when it arrived (any clock that moves forward; for the grace period)."""
        component = (key.sysid, key.compid)
        if seq >= 0:  # a jump of k + 1 is k frames lost; a repeated seq is no loss
            previous = self._seq.get(component)
            self._seq[component] = seq
            if previous is not None and seq != previous:
                self.stats.seq_gaps += (seq - previous - 1) % SEQ_MODULUS
        if t_ns is None:
            return _UNORDERED
        pending = self._pending.get(component) if self._pending else None
        if pending is not None and arrival_ns > pending.until_arrival_ns:
            del self._pending[component]
            pending = None
        if pending is not None and key in pending.streams:
            return self._judge_pending(key, t_ns, record, pending)

        last = self._last.get(key)
        if last is not None and t_ns <= last.t_ns:
            if t_ns == last.t_ns and same_record(record, last.record):
                self.stats.duplicated += 1
                return Verdict(False, DUPLICATE)
            if t_ns < last.t_ns:
                if last.t_ns - t_ns < self.reset_threshold_ns:
                    self.stats.out_of_order += 1
                    return Verdict(False, OUT_OF_ORDER)
                return self._reset(key, t_ns, record, last.t_ns, arrival_ns)
        if last is None:
            self._last[key] = _Last(t_ns, record)
        else:  # updated in place: one dict look-up per message
            last.t_ns, last.record = t_ns, record
        if pending is not None:
            pending.newest_t_ns = max(pending.newest_t_ns, t_ns)
        return _KEEP

    def new_session(self, t_ns: int | None) -> ClockReset | None:
        """A new recording session begins (a log made of several joined: its arrival times
        jump backwards): every stream starts afresh, sequence numbers too. Returns the
        ``ClockReset`` to emit before the session's first message (``t_ns``: that message's
        time, or 0 when it has none), None when nothing was seen before; counts ``sessions``
        and ``clock_resets``."""
        self.stats.sessions += 1
        newest = max((last.t_ns for last in self._last.values()), default=None)
        self._last.clear()
        self._seq.clear()
        self._pending.clear()
        if newest is None:
            return None
        self.stats.clock_resets += 1
        return ClockReset(0 if t_ns is None else int(t_ns), newest)

    # -- internals ----------------------------------------------------------------------------

    def _keep(
        self,
        key: StreamKey,
        t_ns: int,
        record: StreamRecord | None,
        pending: _PendingReset | None,
    ) -> Verdict:
        self._last[key] = _Last(t_ns, record)
        if pending is not None:
            pending.newest_t_ns = max(pending.newest_t_ns, t_ns)
        return _KEEP

    def _judge_pending(
        self, key: StreamKey, t_ns: int, record: StreamRecord | None, pending: _PendingReset
    ) -> Verdict:
        if t_ns > pending.newest_t_ns + self.reset_threshold_ns:
            self.stats.stale += 1
            return Verdict(False, STALE)
        pending.streams.discard(key)  # this stream is on the new epoch now
        if not pending.streams:
            del self._pending[(key.sysid, key.compid)]
        return self._keep(key, t_ns, record, pending)

    def _reset(
        self,
        key: StreamKey,
        t_ns: int,
        record: StreamRecord | None,
        previous_t_ns: int,
        arrival_ns: int,
    ) -> Verdict:
        self.stats.clock_resets += 1
        component = (key.sysid, key.compid)
        old_epoch = {
            other
            for other, last in self._last.items()
            if other != key
            and (other.sysid, other.compid) == component
            and last.t_ns > t_ns + self.reset_threshold_ns
        }
        if old_epoch:
            self._pending[component] = _PendingReset(
                old_epoch, t_ns, arrival_ns + self.stale_grace_ns
            )
        else:
            self._pending.pop(component, None)
        self._last[key] = _Last(t_ns, record)
        return Verdict(True, KEEP, ClockReset(t_ns=t_ns, previous_t_ns=previous_t_ns))
