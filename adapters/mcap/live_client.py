"""A minimal Foxglove WebSocket client for the tests and the benchmark of ``twin listen
--serve``: it reads ``serverInfo`` and ``advertise``, subscribes to topics and decodes
``messageData`` frames. It offers both names of the protocol (foxglove-sdk 0.30 serves
``foxglove.sdk.v1``, older servers ``foxglove.websocket.v1``; the frames are the same). It
also sends playback control requests (``playback``) and keeps the server's time and playback
states. Needs the ``websockets`` package (the ``test`` extra).
"""

from __future__ import annotations

import contextlib
import json
import re
import struct
import time
from dataclasses import dataclass
from typing import Any, Self

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_MESSAGE_DATA = 1  # binary opcode: subscription id (u32), log time (u64), payload
_HEAD = struct.Struct("<BIQ")
_TIME = 2  # binary opcode: the server's time (u64 ns)
_PLAYBACK_STATE = 5  # status (u8), time (u64), speed (f32), did seek (u8), request id
_STATE_HEAD = struct.Struct("<BBQfBI")
#: client binary opcode 3: command (u8: 0 play, 1 pause), speed (f32), had seek (u8), seek
#: time (u64 ns), request id (u32 length, UTF-8)
_PLAYBACK_REQUEST = struct.Struct("<BBfBQI")
PLAYBACK_STATUSES = ("playing", "paused", "buffering", "ended")
_UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")
RETRY_S = 0.02


@dataclass(frozen=True)
class PlaybackState:
    """A ``playbackState`` frame: status (``PLAYBACK_STATUSES``), time (ns), speed, whether a
    seek made it, the request it answers (None: a change of the server's own)."""

    status: str
    current_time_ns: int
    speed: float
    did_seek: bool
    request_id: str | None


@dataclass(frozen=True)
class Received:
    """One ``messageData`` frame: its topic, log time (ns), payload and the client's receive
    wall time (``time.time_ns()``)."""

    topic: str
    log_time_ns: int
    payload: bytes
    received_ns: int

    def json(self) -> Any:
        return json.loads(self.payload)


class FoxgloveClient:
    """Connects to ``url`` (``ws://HOST:PORT``); a context manager."""

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        from websockets.sync.client import connect

        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(
            connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=timeout_s)  # type: ignore[arg-type]
        )
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self._topics: dict[int, str] = {}  # subscription id -> topic
        self._channel_ids: dict[int, int] = {}  # subscription id -> channel id
        self._pending: list[str] = []  # topics to subscribe once advertised
        self.statuses: list[dict[str, Any]] = []  # the server's status messages
        self.server_time_ns: int | None = None  # the latest ``time`` frame's
        self.playback_states: list[PlaybackState] = []  # every ``playbackState`` frame
        self._requests = 0

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stack.close()

    def subscribe(self, *topics: str) -> None:
        """Subscribes to ``topics`` now, or as soon as the server advertises them."""
        self._pending += topics
        self._subscribe_advertised()

    def playback(self, command: str, speed: float = 1.0, seek_ns: int | None = None) -> str:
        """Sends a playback control request (``command`` play or pause, at ``speed``, seeking
        to ``seek_ns`` if given); returns its request id (the state answering it carries it)."""
        if command not in ("play", "pause"):
            raise ValueError(f"a playback command is play or pause, got {command!r}")
        self._requests += 1
        request_id = f"twin-{self._requests}".encode()
        head = _PLAYBACK_REQUEST.pack(
            3, command == "pause", speed, seek_ns is not None, seek_ns or 0, len(request_id)
        )
        self._ws.send(head + request_id)
        return request_id.decode()

    def _subscribe_advertised(self) -> None:
        ready = [t for t in self._pending if t in self.channels]
        if not ready:
            return
        subs = []
        for topic in ready:
            sub_id = len(self._topics) + 1
            self._topics[sub_id] = topic
            self._channel_ids[sub_id] = self.channels[topic]["id"]
            subs.append({"id": sub_id, "channelId": self._channel_ids[sub_id]})
            self._pending.remove(topic)
        self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _retry(self, status: str) -> None:
        """foxglove-sdk 0.30 can advertise a new channel a moment before it accepts
        subscriptions to it ("Unknown channel ID: N"): subscribe again, a little later."""
        m = _UNKNOWN_CHANNEL.search(status)
        if m is None:
            return
        channel_id = int(m.group(1))
        subs = [{"id": i, "channelId": c} for i, c in self._channel_ids.items() if c == channel_id]
        if subs:
            time.sleep(RETRY_S)
            self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def receive(self, timeout_s: float) -> Received | None:
        """The next message of a subscribed topic, or None when none came within
        ``timeout_s`` or the server closed; control messages on the way are handled."""
        from websockets.exceptions import ConnectionClosed

        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self._ws.recv(timeout=left)
            except (TimeoutError, ConnectionClosed):  # (the server has stopped)
                return None
            if isinstance(frame, bytes):
                now = time.time_ns()
                if frame[0] == _MESSAGE_DATA:
                    _, sub_id, log_time = _HEAD.unpack_from(frame)
                    return Received(self._topics[sub_id], log_time, frame[_HEAD.size :], now)
                if frame[0] == _TIME:
                    (self.server_time_ns,) = struct.unpack_from("<Q", frame, 1)
                elif frame[0] == _PLAYBACK_STATE:
                    _, status, t, speed, seek, n = _STATE_HEAD.unpack_from(frame)
                    rid = frame[_STATE_HEAD.size : _STATE_HEAD.size + n].decode() or None
                    state = PlaybackState(PLAYBACK_STATUSES[status], t, speed, bool(seek), rid)
                    self.playback_states.append(state)
                continue
            message = json.loads(frame)
            op = message.get("op")
            if op == "serverInfo":
                self.server_info = message
            elif op == "advertise":
                for channel in message["channels"]:
                    self.channels[channel["topic"]] = channel
                self._subscribe_advertised()
            elif op == "status":
                self.statuses.append(message)
                self._retry(message.get("message", ""))
            elif op == "unadvertise":
                gone = set(message["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        return None
