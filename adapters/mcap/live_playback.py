"""The Foxglove app's playback controls for a served replay (``twin replay --serve``).

``PlaybackControl`` paces the replay as ``Pacer`` does (``wait_until`` on each item's arrival
time, scaled by the speed) and is the server's ``ServerListener`` for the protocol's playback
control requests (foxglove-sdk's ``playbackControl`` capability, which it declares together
with the log's time range): **pause** holds the replay (nothing is read, so nothing is lost:
the output MCAP gets every message once playback resumes), **play** resumes it, a new **speed**
applies from the current message on, and a **seek forward** runs the replay unpaced up to that
time (every message between still processed and written) and paces it again from there. A
seek backward cannot be honoured by a one-pass twin (the file is written in time order): the
reply keeps the current time. The server is told the replay's time (``broadcast_time``, at
most every ``TIME_PERIOD_S``) and each change of state, and ``Ended`` at the end.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from twin.errors import ConfigError

#: Shortest wall time between two time broadcasts (s).
TIME_PERIOD_S = 0.05
#: Longest single sleep while waiting (s): a pause, a new speed or a stop is seen this soon.
MAX_SLEEP_S = 0.05


def log_time_span(source: Any) -> tuple[int, int]:
    """(first, last) arrival time (ns) of an open source's items, read through once: the range
    the server declares (the Foxglove app's timeline)."""
    first = last = None
    for item in source:
        t = item.arrival_ns
        first = t if first is None else min(first, t)
        last = t if last is None else max(last, t)
    if first is None or last is None:
        raise ConfigError("the log has no messages to replay")
    return int(first), int(last)


class PlaybackControl:
    """Paces a replay at ``speed`` (> 0) over the time range ``span`` (ns) and answers the
    app's playback requests; ``should_stop`` ends a wait early (Ctrl-C). ``attach(server)``
    once the server runs (its broadcasts go there)."""

    def __init__(
        self,
        speed: float,
        span: tuple[int, int],
        should_stop: Callable[[], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"a served replay's speed must be > 0, got {speed}")
        self.span = (int(span[0]), int(span[1]))
        self._should_stop = should_stop or (lambda: False)
        self._clock = clock
        self._lock = threading.Condition()
        self._speed = float(speed)
        self._paused = False
        self._seek_to: int | None = None
        self._current = self.span[0]
        self._base: tuple[int, float] | None = None  # (item time, wall time) paced from
        self._server: Any = None
        self._sdk: Any = None
        self._last_time_sent = -math.inf
        #: what the app asked, in order: (command, speed, seek ns or None)
        self.requests: list[tuple[str, float, int | None]] = []

    # -- the server's side --------------------------------------------------------------------

    def attach(self, server: Any, websocket: Any) -> None:
        """Broadcasts go to ``server`` (a running ``WebSocketServer``); ``websocket`` is the
        SDK's ``foxglove.websocket`` module."""
        self._server, self._sdk = server, websocket

    def on_playback_control_request(self, request: Any) -> Any:
        """The SDK's listener hook: applies ``request`` and answers with the new state."""
        ws = self._sdk
        with self._lock:
            command = "pause" if request.playback_command == ws.PlaybackCommand.Pause else "play"
            speed = float(request.playback_speed)
            seek = request.seek_time
            self.requests.append((command, speed, seek))
            if math.isfinite(speed) and speed > 0:
                self._speed = speed
            self._paused = command == "pause"
            did_seek = False
            if seek is not None and int(seek) > self._current:
                self._seek_to = min(int(seek), self.span[1])
                did_seek = True
            self._base = None  # paced afresh from the item waiting now
            self._lock.notify_all()
            current = self._seek_to if did_seek and self._seek_to is not None else self._current
            return self._state(current, did_seek, request.request_id)

    def _state(self, current: int, did_seek: bool, request_id: str | None) -> Any:
        ws = self._sdk
        status = ws.PlaybackStatus.Paused if self._paused else ws.PlaybackStatus.Playing
        return ws.PlaybackState(
            status=status,
            current_time=int(current),
            playback_speed=self._speed,
            did_seek=did_seek,
            request_id=request_id,
        )

    def ended(self) -> None:
        """Tells the app that the replay has reached the end of the log."""
        if self._server is None:
            return
        ws = self._sdk
        with self._lock:
            state = ws.PlaybackState(
                status=ws.PlaybackStatus.Ended,
                current_time=int(self._current),
                playback_speed=self._speed,
                did_seek=False,
                request_id=None,
            )
        self._server.broadcast_playback_state(state)

    # -- the replay's side --------------------------------------------------------------------

    def wait_until(self, t_ns: int) -> None:
        """Blocks until the item at ``t_ns`` is due: not while paused, at the current speed,
        at once while a seek runs forward to a later time."""
        t_ns = int(t_ns)
        with self._lock:
            self._current = t_ns
            if self._seek_to is not None:
                if t_ns < self._seek_to:
                    return  # fast-forward
                self._seek_to = None
                self._base = None
            while True:
                if self._should_stop():
                    return
                now = self._clock()
                if self._paused:
                    self._base = None
                    self._lock.wait(MAX_SLEEP_S)
                    continue
                if self._base is None:
                    self._base = (t_ns, now)
                t0, wall0 = self._base
                delay = wall0 + (t_ns - t0) * 1e-9 / self._speed - now
                if delay <= 0:
                    break
                self._lock.wait(min(delay, MAX_SLEEP_S))
        self._send_time(t_ns)

    def _send_time(self, t_ns: int) -> None:
        if self._server is None:
            return
        now = self._clock()
        if now - self._last_time_sent >= TIME_PERIOD_S:
            self._last_time_sent = now
            self._server.broadcast_time(t_ns)
