"""MAVLink over UDP, out: frames to a ground station, paced like the real link.

``UdpSender("127.0.0.1:14550")`` sends through pymavlink's ``udpout:`` connection (a ground
station listens with ``udpin:0.0.0.0:14550``, which QGroundControl and MAVProxy do by default).
``Pacer`` holds each frame back until its arrival time, scaled by ``speed``.
"""

from __future__ import annotations

import ipaddress
import math
import socket
import time
from collections.abc import Callable
from typing import Any, Self

from twin.adapters._resource import Resource
from twin.adapters.mavlink import _pymavlink
from twin.errors import ConfigError, DataError

DEFAULT_TARGET = "127.0.0.1:14550"
_PREFIX = "udpout:"


def parse_target(target: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (or ``"udpout:HOST:PORT"``) → ``(host, port)``, with a clear error."""
    text = target.removeprefix(_PREFIX)
    host, sep, port_text = text.rpartition(":")
    hint = f"give HOST:PORT, e.g. {DEFAULT_TARGET}"
    if not sep or not host or not port_text:
        raise ConfigError(f"bad UDP target {target!r}: {hint}")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            f"bad UDP target {target!r}: port {port_text!r} is not a number; {hint}"
        ) from None
    if not 1 <= port <= 65535:
        raise ConfigError(f"bad UDP target {target!r}: port must be in 1..65535; {hint}")
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        try:
            socket.gethostbyname(host)
        except OSError:
            raise ConfigError(
                f"bad UDP target {target!r}: cannot resolve host {host!r} (IPv4 only); {hint}"
            ) from None
    return host, port


class UdpSender(Resource):
    """Sends MAVLink frames to ``target`` ("HOST:PORT") over UDP; a context manager.

    Like any UDP sender it does not know whether anyone listens: frames to a closed port are
    lost, as on a real link.
    """

    def __init__(self, target: str = DEFAULT_TARGET) -> None:
        self.host, self.port = parse_target(target)
        self.target = f"{self.host}:{self.port}"
        self.frames = 0
        self.bytes_sent = 0
        self._conn: Any = None

    def open(self) -> Self:
        """Opens the socket; ``with UdpSender(...)`` calls this."""
        if self._conn is None:
            try:
                self._conn = _pymavlink.mavutil.mavlink_connection(f"{_PREFIX}{self.target}")
            except OSError as exc:
                raise DataError(f"cannot open UDP socket to {self.target}: {exc}") from exc
        return self

    def send(self, frame: bytes) -> None:
        """Sends one frame (one datagram)."""
        if self._conn is None:
            raise DataError(f"UDP sender to {self.target} is not open; use `with UdpSender(...)`")
        self._conn.write(frame)
        self.frames += 1
        self.bytes_sent += len(frame)

    def close(self) -> None:
        """Closes the socket (safe to call twice)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()


class Pacer:
    """Waits until each event's time, scaled by ``speed``, relative to the first event.

    ``speed`` 1.0 is real time, 10.0 ten times faster; 0 or infinity means no waiting at all.
    A wait sleeps in slices of at most ``MAX_SLEEP_S`` and ends early once ``should_stop()``
    is true, so a slow replay still stops promptly on Ctrl-C. ``clock``/``sleep`` are
    injectable for tests (defaults: ``time.monotonic``, ``time.sleep``).
    """

    MAX_SLEEP_S = 0.1

    def __init__(
        self,
        speed: float = 1.0,
        *,
        should_stop: Callable[[], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if math.isnan(speed) or speed < 0:
            raise ConfigError(f"speed must be >= 0 (0 or inf: as fast as possible), got {speed}")
        self.unpaced = speed == 0 or math.isinf(speed)
        self.speed = speed
        self._should_stop = should_stop
        self._clock = clock
        self._sleep = sleep
        self._t0_ns: int | None = None
        self._wall0 = 0.0

    def wait_until(self, t_ns: int) -> None:
        """Blocks until the wall-clock moment of event time ``t_ns`` (ns, any epoch)."""
        if self.unpaced:
            return
        if self._t0_ns is None:
            self._t0_ns, self._wall0 = t_ns, self._clock()
            return
        due = self._wall0 + (t_ns - self._t0_ns) * 1e-9 / self.speed
        while (delay := due - self._clock()) > 0:
            if self._should_stop is not None and self._should_stop():
                return
            self._sleep(min(delay, self.MAX_SLEEP_S))
