"""Live links: UDP (udpin, udpout) and TCP (tcp, tcpin) on real sockets, 127.0.0.1, ephemeral
ports; garbage, busy ports, refused connections, ``stop()`` and Ctrl-C."""

from __future__ import annotations

import _thread
import random
import socket
import threading
import time

import pytest
from _sources_common import comparable, delivered_counts, simulated_flight, write_sim_logs

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.udp import UdpSender
from twin.adapters.sources import open_source
from twin.errors import DataError


@pytest.fixture(scope="module")
def flight():
    return simulated_flight()


@pytest.fixture(scope="module")
def sim_logs(flight, tmp_path_factory):
    return write_sim_logs(flight, tmp_path_factory.mktemp("sim"))


def _send_frames(target: str, frames: list[bytes]) -> threading.Thread:
    def run() -> None:
        time.sleep(0.05)
        with UdpSender(target) as udp:
            for k, frame in enumerate(frames):
                udp.send(frame)
                if k % 25 == 24:
                    time.sleep(0.002)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _flight_frames(flight) -> list[bytes]:
    enc = MavlinkEncoder(flight.sysid, flight.compid)
    frames = []
    for e in flight.emissions:
        if e.dropped:
            enc.skip()
        else:
            frames.append(enc.frame(e.msg))
    return frames


def test_udp_receives_a_simulated_flight(flight, sim_logs):
    frames = _flight_frames(flight)
    with open_source("udpin:127.0.0.1:0", idle_timeout_s=0.5) as source:
        assert source.live
        sender = _send_frames(f"127.0.0.1:{source.address[1]}", frames)
        before = time.time_ns()
        items = list(source)
        sender.join()
    assert source.stats.messages == len(frames)
    assert dict(source.stats.by_type) == dict(delivered_counts(flight))
    assert source.stats.seq_gaps == sum(e.dropped for e in flight.emissions)
    assert all(before <= i.arrival_ns <= time.time_ns() for i in items)
    with open_source(sim_logs[0], truth=False) as tlog:
        want = [(i.key, comparable(i.record)) for i in tlog]
    assert [(i.key, comparable(i.record)) for i in items] == want


def test_udp_garbage_datagrams_are_counted(flight):
    frames = _flight_frames(flight)[:20]
    noise = bytes(range(1, 60))
    with open_source("udp:0", idle_timeout_s=0.3) as source:
        sender = _send_frames(f"127.0.0.1:{source.address[1]}", [noise, *frames, frames[3][:-4]])
        list(source)
        sender.join()
    assert source.stats.messages == 20
    assert source.stats.bad_bytes == len(noise) + len(frames[3]) - 4


def test_udp_port_in_use_is_one_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        with pytest.raises(DataError, match=f"port {port} is in use") as err:
            open_source(f"udpin:127.0.0.1:{port}")
    assert str(err.value).startswith(f"udpin:127.0.0.1:{port}: ")


def test_stop_ends_a_quiet_link_promptly():
    with open_source("udpin:127.0.0.1:0", poll_s=0.05) as source:
        threading.Timer(0.2, source.stop).start()
        start = time.monotonic()
        assert list(source) == []
    assert time.monotonic() - start < 2.0


def test_ctrl_c_ends_a_quiet_link():
    with open_source("udpin:127.0.0.1:0", poll_s=0.05) as source:
        timer = threading.Timer(0.2, _thread.interrupt_main)
        timer.start()
        start = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            list(source)
        timer.join()
    assert time.monotonic() - start < 2.0


def test_udpout_announces_itself_and_reads_the_replies(flight):
    frames = _flight_frames(flight)[:50]
    got_heartbeat = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        vehicle.bind(("127.0.0.1", 0))
        vehicle.settimeout(3.0)

        def serve() -> None:
            data, addr = vehicle.recvfrom(1024)
            got_heartbeat.append(mavlink.MAVLink(None).parse_char(bytearray(data)))
            for frame in frames:
                vehicle.sendto(frame, addr)

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        with open_source(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", idle_timeout_s=0.5) as s:
            items = list(s)
        thread.join()
    assert got_heartbeat[0].get_type() == "HEARTBEAT"
    assert got_heartbeat[0].type == mavlink.MAV_TYPE_GCS
    assert len(items) == s.stats.messages == 50


def test_tcpin_reassembles_a_stream_cut_anywhere(flight):
    frames = _flight_frames(flight)[:400]
    blob = b"".join(frames)
    rng = random.Random(3)
    with open_source("tcpin:127.0.0.1:0", idle_timeout_s=0.5) as source:
        port = source.address[1]

        def client() -> None:
            with socket.create_connection(("127.0.0.1", port)) as conn:
                pos = 0
                while pos < len(blob):
                    step = rng.randint(1, 300)
                    conn.sendall(blob[pos : pos + step])
                    pos += step
                    time.sleep(0.0005)

        thread = threading.Thread(target=client, daemon=True)
        thread.start()
        items = list(source)
        thread.join()
    assert source.stats.messages == len(items) == 400
    assert source.stats.bad_bytes == source.stats.bad_crc == 0


def test_tcp_client_reads_until_the_server_closes(flight):
    frames = _flight_frames(flight)[:100]
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)

        def serve() -> None:
            conn, _ = server.accept()
            with conn:
                conn.sendall(b"\x00garbage" + b"".join(frames))

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        with open_source(f"tcp:127.0.0.1:{server.getsockname()[1]}") as source:
            items = list(source)
        thread.join()
    assert len(items) == 100
    assert source.stats.bad_bytes == len(b"\x00garbage")


def test_tcp_connection_refused_is_one_clear_error():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # nobody listens here
    with pytest.raises(DataError, match="connection refused"):
        open_source(f"tcp:127.0.0.1:{port}")
