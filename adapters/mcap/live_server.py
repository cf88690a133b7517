"""Live viewing: the output MCAP's channels served over the Foxglove WebSocket protocol.

``LiveServer`` starts a ``foxglove-sdk`` WebSocket server (``pip install 'twin[viewer]'``).
Its ``tee`` wraps the MCAP writer's record layer (``McapFile``): every schema, channel and
message the file gets is written to the file first and then published on the server, the same
bytes with the same log time. So a viewer sees exactly the MCAP's channels (``/twin/...``,
``/viewer/...`` and the passthrough), and the file never depends on a viewer: the SDK queues
each client's messages apart and drops a slow client's oldest, never blocking the writer.
"""

from __future__ import annotations

import sys
from typing import Any, Self

from twin.adapters._resource import Resource
from twin.errors import ConfigError

#: Where ``--serve`` listens without an address: loopback only.
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
INSTALL_HINT = "pip install 'twin[viewer]'"


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``PORT`` -> (host, port); host defaults to loopback."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ConfigError(f"--serve takes HOST:PORT (e.g. 127.0.0.1:8765), got {text!r}")
    return host.strip("[]") or DEFAULT_HOST, port


def require_sdk() -> Any:
    """The ``foxglove`` module, or a one-line ConfigError naming the extra to install."""
    try:
        import foxglove
    except ImportError:
        raise ConfigError(f"--serve needs foxglove-sdk: {INSTALL_HINT}") from None
    return foxglove


class TeedFile:
    """An ``McapFile`` whose records are also published on a Foxglove context; every other
    attribute is the file's own."""

    def __init__(self, file: Any, sdk: Any, context: Any) -> None:
        self._file = file
        self._sdk = sdk
        self._context = context
        self._schemas: dict[int, Any] = {}  # MCAP schema id -> foxglove.Schema
        self._channels: dict[int, Any] = {}  # MCAP channel id -> foxglove.Channel
        self.failures = 0  # publishing errors (the file is written regardless)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id: int = self._file.register_schema(name, encoding, data)
        self._schemas[schema_id] = self._sdk.Schema(name=name, encoding=encoding, data=data)
        return schema_id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict | None = None
    ) -> int:
        channel_id: int = self._file.register_channel(topic, message_encoding, schema_id, metadata)
        try:
            self._channels[channel_id] = self._sdk.Channel(
                topic,
                schema=self._schemas.get(schema_id),
                message_encoding=message_encoding,
                context=self._context,
                metadata={str(k): str(v) for k, v in (metadata or {}).items()},
            )
        except Exception as exc:  # the SDK refused it: the file still has it
            self._warn(f"channel {topic}: {exc}")
        return channel_id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        self._file.add_message(channel_id, log_time, data, publish_time, sequence)
        channel = self._channels.get(channel_id)
        if channel is not None:
            try:
                channel.log(data, log_time=log_time)
            except Exception as exc:
                self._warn(str(exc))

    def _warn(self, text: str) -> None:
        self.failures += 1
        if self.failures == 1:
            print(f"warning: live server: {text}", file=sys.stderr, flush=True)


class LiveServer(Resource):
    """A Foxglove WebSocket server on ``host:port`` (port 0: any free one) for one run's
    channels; a context manager. ``tee`` is what ``McapMavlinkWriter(tee=...)`` takes;
    ``playback`` (a replay's ``PlaybackControl``) adds the app's playback controls."""

    def __init__(
        self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, playback: Any = None
    ) -> None:
        self.host = host
        self.port = port
        self.playback = playback  # a ``live_playback.PlaybackControl``: the app's controls
        self._sdk = require_sdk()  # fails here, before the run starts, without the SDK
        self._context: Any = None
        self._server: Any = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def open(self) -> Self:
        if self._server is None:
            self._context = self._sdk.Context()
            options: dict[str, Any] = {}
            if self.playback is not None:  # (the range implies the playbackControl capability)
                options = {
                    "server_listener": self.playback,
                    "capabilities": [self._sdk.websocket.Capability.Time],
                    "playback_time_range": self.playback.span,
                }
            try:
                self._server = self._sdk.start_server(
                    name="twin", host=self.host, port=self.port, context=self._context, **options
                )
            except Exception as exc:  # the SDK raises its own error for a busy port
                raise ConfigError(f"cannot serve on {self.host}:{self.port}: {exc}") from None
            self.port = self._server.port
            if self.playback is not None:
                self.playback.attach(self._server, self._sdk.websocket)
        return self

    def close(self) -> None:
        """Stops the server; safe to call twice."""
        server, self._server = self._server, None
        if server is not None:
            server.stop()

    def tee(self, file: Any) -> TeedFile:
        """``file`` (an ``McapFile``) with its records also published here."""
        if self._server is None:
            self.open()
        return TeedFile(file, self._sdk, self._context)
