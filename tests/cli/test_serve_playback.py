"""``twin replay --serve``: the Foxglove app's playback controls, driven by a real WebSocket
client (``live_client``) against the real CLI in its own process: pause stops the messages,
play resumes them at the asked speed, a seek forward skips ahead, the end is announced, and the
output MCAP still has every message a plain replay writes; and the protobuf viewer channels
(``--viewer-encoding protobuf``) served with their FileDescriptorSet, decodable by a client."""

from __future__ import annotations

import base64
import time
from collections import Counter

import pytest
from _run import run_twin
from test_listen_cli import read_output

pytest.importorskip("foxglove", reason="the viewer extra: pip install 'twin[viewer]'")
pytest.importorskip("websockets", reason="the test extra")

from test_serve import Twin, mcap_messages

from twin.adapters.mcap.live_client import FoxgloveClient

ESTIMATE = "/twin/estimate"


def _receive_for(client: FoxgloveClient, seconds: float) -> list:
    got, deadline = [], time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        message = client.receive(left)
        if message is not None:
            got.append(message)
    return got


def _state(client: FoxgloveClient, request_id: str, timeout_s: float = 5.0):
    """The playback state answering ``request_id`` (messages on the way are dropped)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for state in client.playback_states:
            if state.request_id == request_id:
                return state
        client.receive(0.05)
    raise AssertionError(f"no playback state answered {request_id}")


def test_pause_play_speed_and_seek_from_the_app_and_the_mcap_keeps_everything(tmp_path, capsys):
    log = tmp_path / "f.tlog"
    code, _, err = run_twin(["simulate", "-o", str(log), "--duration", "8"], capsys)
    assert code == 0, err
    plain, served = tmp_path / "plain.mcap", tmp_path / "served.mcap"
    code, _, err = run_twin(["replay", str(log), "-o", str(plain), "--quiet"], capsys)
    assert code == 0, err
    first_ns = min(t for t, _ in mcap_messages(plain, ESTIMATE))
    twin = Twin(["replay", str(log), "-o", str(served), "--serve", "127.0.0.1:0"])
    try:
        with FoxgloveClient(twin.url()) as app:
            app.subscribe(ESTIMATE)
            assert app.receive(10.0) is not None
            info = app.server_info
            assert info is not None and {"playbackControl", "time"} <= set(info["capabilities"])
            start = info["dataStartTime"]["sec"] * 10**9 + info["dataStartTime"]["nsec"]
            end = info["dataEndTime"]["sec"] * 10**9 + info["dataEndTime"]["nsec"]
            assert start <= first_ns < end and 7e9 < end - start < 9e9  # the log's span

            assert _receive_for(app, 0.5) and app.server_time_ns is not None  # time told
            # pause: the state says so, and after the messages on the way, nothing comes
            paused = _state(app, app.playback("pause"))
            assert paused.status == "paused"
            last = _receive_for(app, 0.3)
            held_at = app.server_time_ns
            if last:  # the server's time is the replay's: that of its last messages
                assert abs(held_at - last[-1].log_time_ns) < 250_000_000
            assert _receive_for(app, 1.0) == []
            assert app.server_time_ns == held_at is not None

            # play at 4x: messages again, log time running about 4x the wall time
            playing = _state(app, app.playback("play", speed=4.0))
            assert (playing.status, playing.speed) == ("playing", 4.0)
            t_wall = time.monotonic()
            got = _receive_for(app, 0.75)
            wall = time.monotonic() - t_wall
            assert len(got) > 20
            rate = (got[-1].log_time_ns - got[0].log_time_ns) / 1e9 / wall
            assert 2.5 < rate < 5.0, rate

            # seek 2 s ahead at 1x: the replay runs there at once, then paces again
            target = got[-1].log_time_ns + 2_000_000_000
            sought = _state(app, app.playback("play", speed=1.0, seek_ns=target))
            assert sought.did_seek and sought.current_time_ns == target
            ahead = _receive_for(app, 0.4)
            assert ahead and ahead[-1].log_time_ns >= target - 50_000_000

            # the rest at 1x, then the end is announced
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not any(
                s.status == "ended" for s in app.playback_states
            ):
                app.receive(0.2)
            assert any(s.status == "ended" for s in app.playback_states)
        assert twin.wait() == 0, "".join(twin.lines)
    finally:
        twin.kill()
    plain_topics, _ = read_output(plain)
    served_topics, summary = read_output(served)
    assert served_topics == plain_topics  # paused, sped up, sought: every message written
    assert Counter(served_topics)[ESTIMATE] > 200 and summary["forecasts"] > 50


def _message_class(name: str, file_descriptor_set: bytes):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def test_served_protobuf_viewer_channels_decode_with_the_advertised_schema(tmp_path, capsys):
    pytest.importorskip("google.protobuf", reason="the test extra: protobuf")
    log, out = tmp_path / "f.tlog", tmp_path / "served.mcap"
    code, _, err = run_twin(["simulate", "-o", str(log), "--duration", "3"], capsys)
    assert code == 0, err
    argv = ["replay", str(log), "-o", str(out), "--serve", "127.0.0.1:0"]
    twin = Twin([*argv, "--viewer-encoding", "protobuf", "--speed", "2"])
    topics = ("/viewer/pose", "/viewer/location")
    try:
        got = {}
        with FoxgloveClient(twin.url()) as app:
            app.subscribe(*topics)
            deadline = time.monotonic() + 10
            while len(got) < len(topics) and time.monotonic() < deadline:
                if (m := app.receive(1.0)) is not None:
                    got.setdefault(m.topic, m)
            channels = {t: app.channels[t] for t in topics}
        assert twin.wait() == 0, "".join(twin.lines)
    finally:
        twin.kill()
    assert set(got) == set(topics)
    decoded = {}
    for topic, message in got.items():
        channel = channels[topic]
        assert (channel["encoding"], channel["schemaEncoding"]) == ("protobuf", "protobuf")
        cls = _message_class(channel["schemaName"], base64.b64decode(channel["schema"]))
        decoded[topic] = cls.FromString(message.payload)
        assert dict(mcap_messages(out, topic))[message.log_time_ns] == message.payload
    assert decoded["/viewer/pose"].frame_id == "world"
    assert decoded["/viewer/pose"].timestamp.seconds > 0
    assert 47.0 < decoded["/viewer/location"].latitude < 48.0  # the simulator's home, Zurich
    assert 8.0 < decoded["/viewer/location"].longitude < 9.0
