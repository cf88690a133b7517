"""Live MAVLink links as sources: UDP (``udpin:`` / ``udpout:``) and TCP (``tcp:`` / ``tcpin:``).

Plain sockets polled with ``select``, so ``stop()``, ``idle_timeout_s`` and Ctrl-C end the
iteration promptly; ``arrival_ns`` is the wall clock at ``recv``. The bytes go through a
``StreamFramer`` (re-sync on garbage, counted). A busy port, a refused connection or a bad
address is one clear ``DataError`` / ``ConfigError``.
"""

from __future__ import annotations

import errno
import select
import socket
import threading
import time
from collections.abc import Iterator
from typing import Final, Self

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.framing import StreamFramer
from twin.adapters.source_base import VALID_FORMS, SourceBase, SourceOptions
from twin.errors import ConfigError, DataError
from twin.stream.source import Received


def parse_address(spec: str, text: str, default_host: str | None) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT`` where a default host exists) → (host, port)."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    if not host:
        if default_host is None:
            raise ConfigError(f"bad link {spec!r}: give HOST:PORT; valid forms: {VALID_FORMS}")
        host = default_host
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            f"bad link {spec!r}: port {port_text!r} is not a number; valid forms: {VALID_FORMS}"
        ) from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"bad link {spec!r}: port must be in 0..65535")
    return host, port


def _socket_error(spec: str, port: int, exc: OSError) -> DataError:
    if exc.errno == errno.EADDRINUSE:
        return DataError(
            f"{spec}: port {port} is in use by another program (a ground station, MAVProxy, "
            "another twin?); stop it or listen on another port"
        )
    if exc.errno == errno.EACCES:
        return DataError(f"{spec}: permission denied for port {port}; use a port above 1023")
    if exc.errno == errno.ECONNREFUSED:
        return DataError(f"{spec}: connection refused; is the vehicle or simulator running?")
    return DataError(f"{spec}: {exc.strerror or exc}")


class LiveSource(SourceBase):
    """A socket source: ``stop()`` (from any thread), ``idle_timeout_s`` or Ctrl-C end it."""

    live = True

    def __init__(self, spec: str, options: SourceOptions) -> None:
        super().__init__(spec, options)
        self.spec = spec
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._framer = StreamFramer(self.stats)

    def stop(self) -> None:
        """Ends the iteration at the next poll (within ``poll_s``); safe from other threads."""
        self._stop.set()

    @property
    def address(self) -> tuple[str, int]:
        """The local (host, port) the socket is bound to (useful with port 0)."""
        if self._sock is None:
            raise DataError(f"{self.spec} is not open")
        host, port = self._sock.getsockname()[:2]
        return host, port

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _wait_readable(self, sock: socket.socket, idle_since: float) -> bool | None:
        """True when ``sock`` has data; None when the iteration must end (stop, idle)."""
        while not self._stop.is_set():
            timeout = self.options.poll_s
            if self.options.idle_timeout_s is not None:
                left = idle_since + self.options.idle_timeout_s - time.monotonic()
                if left <= 0:
                    return None
                timeout = min(timeout, left)
            readable, _, _ = select.select([sock], [], [], timeout)
            if readable:
                return True
            self._tick()
        return None

    def _tick(self) -> None:
        """Called at every poll without data (udpout: the heartbeat)."""

    def _emit(self, data: bytes, *, datagram: bool) -> Iterator[Received]:
        arrival_ns = time.time_ns()
        for msg in self._framer.feed(data, datagram=datagram):
            yield from self._pipeline.mavlink(msg, arrival_ns)


class UdpSource(LiveSource):
    """MAVLink over UDP. ``udpin``: listens on HOST:PORT (``0.0.0.0``: all interfaces).
    ``udpout``: sends a ground-station HEARTBEAT to HOST:PORT every ``heartbeat_s`` and reads
    what comes back."""

    MAX_DATAGRAM: Final = 65535
    RECV_BUFFER_BYTES: Final = 1 << 22

    def __init__(self, spec: str, host: str, port: int, listen: bool, options: SourceOptions):
        super().__init__(spec, options)
        self.host, self.port, self.listen = host, port, listen
        self._next_heartbeat = 0.0
        self._mav = mavlink.MAVLink(
            None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER
        )

    def open(self) -> Self:
        if self._sock is not None:
            return self
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:
            raise _socket_error(self.spec, self.port, exc) from exc
        try:
            sock.bind((self.host, self.port) if self.listen else ("", 0))
            sock.setblocking(False)
            # room for bursts (the kernel caps it at net.core.rmem_max)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.RECV_BUFFER_BYTES)
        except OSError as exc:
            sock.close()
            raise _socket_error(self.spec, self.port, exc) from exc
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        if not self.listen:
            self._tick()
        return self

    def _tick(self) -> None:
        if self.listen or self.options.heartbeat_s == 0 or self._sock is None:
            return
        now = time.monotonic()
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + self.options.heartbeat_s
        beat = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        try:
            self._sock.sendto(beat.pack(self._mav), (self.host, self.port))
        except OSError as exc:
            if len(self.problems) < 20:
                self.problems.append(f"{self.spec}: heartbeat not sent: {exc.strerror or exc}")
        self._mav.seq = (self._mav.seq + 1) % 256

    def _generate(self) -> Iterator[Received]:
        sock = self._sock
        assert sock is not None
        idle_since = time.monotonic()
        while self._wait_readable(sock, idle_since):
            while True:  # drain what is queued
                try:
                    data = sock.recv(self.MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except ConnectionRefusedError:  # udpout: nobody at the far end (ICMP)
                    break
                idle_since = time.monotonic()
                yield from self._emit(data, datagram=True)
            self._tick()


class TcpSource(LiveSource):
    """MAVLink over TCP. ``tcp:HOST:PORT`` connects (to SITL, MAVProxy, a router);
    ``tcpin:HOST:PORT`` listens and serves one connection at a time. The stream ends when the
    peer closes (``tcp:``), or on ``stop()`` / idle timeout."""

    def __init__(self, spec: str, host: str, port: int, listen: bool, options: SourceOptions):
        super().__init__(spec, options)
        self.host, self.port, self.listen = host, port, listen
        self._conn: socket.socket | None = None

    def open(self) -> Self:
        if self._sock is not None:
            return self
        try:
            if self.listen:
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                try:
                    sock.bind((self.host, self.port))
                    sock.listen(1)
                except BaseException:
                    sock.close()
                    raise
            else:
                sock = socket.create_connection(
                    (self.host, self.port), timeout=self.options.connect_timeout_s
                )
            sock.setblocking(False)
        except TimeoutError:
            raise DataError(
                f"{self.spec}: no answer within {self.options.connect_timeout_s:g} s"
            ) from None
        except OSError as exc:
            raise _socket_error(self.spec, self.port, exc) from exc
        self._sock = sock
        return self

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()
        super().close()

    def _generate(self) -> Iterator[Received]:
        assert self._sock is not None
        idle_since = time.monotonic()
        conn = None if self.listen else self._sock
        while True:
            sock = conn if conn is not None else self._sock
            if not self._wait_readable(sock, idle_since):
                break
            if conn is None:  # tcpin: a client is connecting
                conn, _ = self._sock.accept()
                conn.setblocking(False)
                self._conn = conn
                continue
            try:
                data = conn.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                self.problems.append(f"{self.spec}: connection lost: {exc.strerror or exc}")
                data = b""
            if not data:  # the peer closed
                self._framer.finish()
                if not self.listen:
                    break
                conn.close()
                conn = self._conn = None
                continue
            idle_since = time.monotonic()
            yield from self._emit(data, datagram=False)


__all__ = [
    "LiveSource",
    "TcpSource",
    "UdpSource",
    "parse_address",
]
