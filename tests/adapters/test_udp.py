"""UDP out on 127.0.0.1, received and decoded by a real pymavlink ``udpin:`` connection."""

from __future__ import annotations

import socket
import threading
import time
from collections import Counter

import pytest

from twin.adapters.mavlink._pymavlink import mavutil
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.udp import Pacer, UdpSender, parse_target
from twin.adapters.sim_output import stream_udp
from twin.errors import ConfigError
from twin.messages import LocalPositionNed


class Receiver:
    """A pymavlink ground station on an ephemeral 127.0.0.1 port, receiving in a thread."""

    def __init__(self, expect: int | None = None) -> None:
        self.expect = expect
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0")
        # room for a burst: an unpaced sender can outrun the parser
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.port = self.conn.port.getsockname()[1]
        self.messages = []
        self.sender_done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        idle_since = None
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None:
                self.messages.append(msg)
                idle_since = None
                if self.expect is not None and len(self.messages) >= self.expect:
                    return
            elif self.sender_done.is_set():
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > 0.5:
                    return

    def __enter__(self) -> Receiver:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.sender_done.set()
        self._thread.join()
        self.conn.close()


def test_fast_stream_is_decoded_by_a_pymavlink_receiver(make_flight):
    flight = make_flight(cycles=40, drop_every=5)
    with Receiver(expect=len(list(flight.delivered()))) as rx:
        summary = stream_udp(flight, f"127.0.0.1:{rx.port}", speed=1e6)
        rx.sender_done.set()
    delivered = list(flight.delivered())
    assert summary.format == "udp" and summary.total == len(delivered)
    assert sum(m.get_type() == "BAD_DATA" for m in rx.messages) == 0
    assert rx.conn.mav.total_receive_errors == 0
    expected = Counter(MavlinkEncoder().to_mavlink(e.msg).get_type() for e in delivered)
    assert Counter(m.get_type() for m in rx.messages) == expected
    # loopback keeps order: the receiver's seq gaps are exactly the dropped emissions
    assert [m.get_seq() for m in rx.messages] == [
        i % 256 for i, e in enumerate(flight.emissions) if not e.dropped
    ]
    assert summary.bytes == sum(len(m.get_msgbuf()) for m in rx.messages)


def test_real_time_pacing_follows_arrival_times(make_flight):
    flight = make_flight(cycles=11, drop_every=1000)  # arrivals span 0.2 s
    span_s = (flight.emissions[-1].arrival_ns - flight.emissions[0].arrival_ns) * 1e-9
    with Receiver(expect=len(flight.emissions)) as rx:
        start = time.perf_counter()
        stream_udp(flight, f"127.0.0.1:{rx.port}", speed=2.0)
        elapsed = time.perf_counter() - start
        rx.sender_done.set()
    assert elapsed >= span_s / 2.0 - 0.01
    assert elapsed < span_s / 2.0 + 1.0  # generous: a loaded machine sleeps long
    assert len(rx.messages) == len(flight.emissions)


def test_pacer_waits_by_scaled_event_time():
    now = [100.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    pacer = Pacer(speed=4.0, clock=lambda: now[0], sleep=sleep)
    pacer.wait_until(10_000_000_000)  # first event: no wait
    pacer.wait_until(12_000_000_000)  # 2 s later at 4x: 0.5 s
    now[0] += 1.0  # the caller was slow: no wait needed
    pacer.wait_until(13_000_000_000)
    assert sum(slept) == pytest.approx(0.5) and max(slept) <= Pacer.MAX_SLEEP_S
    # long waits sleep in slices and end early on a stop request
    slow = Pacer(0.01, should_stop=lambda: len(slept) > 3, clock=lambda: now[0], sleep=sleep)
    slept.clear()
    slow.wait_until(0)
    slow.wait_until(1_000_000_000)  # 100 s at 0.01x
    assert slept == [pytest.approx(Pacer.MAX_SLEEP_S)] * 4
    for unpaced in (0.0, float("inf")):
        fast = Pacer(unpaced, clock=lambda: 0.0, sleep=lambda dt: pytest.fail("slept"))
        fast.wait_until(0)
        fast.wait_until(10**12)
    with pytest.raises(ConfigError, match="speed must be >= 0"):
        Pacer(-1.0)


@pytest.mark.parametrize(
    "target", ["localhost", "127.0.0.1:", ":14550", "127.0.0.1:port", "127.0.0.1:70000"]
)
def test_bad_targets_say_what_to_give(target):
    with pytest.raises(ConfigError, match=r"bad UDP target .*give HOST:PORT"):
        UdpSender(target)


def test_target_forms():
    assert parse_target("127.0.0.1:14550") == ("127.0.0.1", 14550)
    assert parse_target("udpout:127.0.0.1:14551") == ("127.0.0.1", 14551)
    assert parse_target("localhost:14550") == ("localhost", 14550)


def test_sending_to_a_port_nobody_listens_on_is_not_an_error():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    frame = MavlinkEncoder().frame(LocalPositionNed(0, (0, 0, 0), (0, 0, 0)))
    with UdpSender(f"127.0.0.1:{port}") as udp:
        udp.send(frame)
        udp.send(frame)
    assert udp.frames == 2 and udp.bytes_sent == 2 * len(frame)
