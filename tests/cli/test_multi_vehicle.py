"""One twin per vehicle, end to end: a log with two vehicles (real pymavlink encoding, two
system ids) replays into two twins whose figures are those of each flight replayed alone;
ground-station, gimbal and companion messages change nothing; on a live UDP link a vehicle gets
its twin when it appears and has it closed when it goes silent."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _run import run_twin
from mcap.reader import make_reader
from test_listen_cli import free_udp_port, read_output, udp_port_bound

from twin.adapters.mavlink._pymavlink import mavlink
from twin.adapters.mavlink.encode import MavlinkEncoder
from twin.adapters.mavlink.tlog import TlogWriter
from twin.adapters.mcap.twin_output import read_twin_output
from twin.adapters.sim_output import stream_udp
from twin.messages import Attitude, LocalPositionNed
from twin.simulator import default_mission, fly

#: What a vehicle's twin computed (not how fast: latency and compute time are the machine's).
FIGURES = ("estimates", "estimates_written", "estimator", "forecasts", "forecaster", "errors")
FIGURES += ("tracker", "error_summary", "targets_unlocalised", "autopilot_span_s")


def _items(flight) -> list:
    return [(e.arrival_ns, e.msg) for e in flight.emissions if not e.dropped]


def _write(path: Path, streams) -> Path:
    """``streams``: (encoder, [(arrival_ns, record or pymavlink message)]), merged into one
    tlog in arrival order, each encoded by its own (sysid, compid) encoder."""
    rows = [(t, i, enc, msg) for i, (enc, items) in enumerate(streams) for t, msg in items]
    rows.sort(key=lambda r: (r[0], r[1]))
    with TlogWriter(path) as log:
        for t, _, enc, msg in rows:
            log.write(enc.pack(msg).get_msgbuf(), t)
    return path


@pytest.fixture(scope="module")
def flights():
    a = fly(default_mission(0, 14.0), seed=0)
    b = dataclasses.replace(fly(default_mission(3, 14.0), seed=3), sysid=2)
    return a, b


def _replay(path: Path, capsys, *extra: str) -> tuple[dict, Path, str]:
    out, js = path.with_suffix(".twin.mcap"), path.with_suffix(".json")
    argv = ["replay", str(path), "-o", str(out), "--summary-json", str(js), *extra]
    code, _, err = run_twin(argv, capsys)
    assert code == 0, err
    return json.loads(js.read_text()), out, err


def _figures(summary: dict) -> dict:
    return {k: summary[k] for k in FIGURES}


@pytest.mark.parametrize("mode", [[], ["--single-process"]], ids=["workers", "single-process"])
def test_a_two_vehicle_log_gives_each_vehicle_its_own_twin(tmp_path, capsys, flights, mode):
    a, b = flights
    alone_a = _write(tmp_path / "a.tlog", [(MavlinkEncoder(1, 1), _items(a))])
    alone_b = _write(tmp_path / "b.tlog", [(MavlinkEncoder(2, 1), _items(b))])
    both = _write(
        tmp_path / "ab.tlog", [(MavlinkEncoder(1, 1), _items(a)), (MavlinkEncoder(2, 1), _items(b))]
    )
    sum_a, out_a, _ = _replay(alone_a, capsys, *mode)
    sum_b, out_b, _ = _replay(alone_b, capsys, *mode)
    summary, out, err = _replay(both, capsys, *mode)

    one, two = summary["vehicles"]
    assert (one["sysid"], one["primary"], two["sysid"], two["primary"]) == (1, True, 2, False)
    assert one["component"] == "1:1" and two["component"] == "2:1" and two["mav_type"] == 2
    assert one["messages"] + two["messages"] == summary["inputs"]["messages"]
    assert sum_a["forecasts"] > 100 and sum_b["forecasts"] > 100
    # each twin computed exactly what the flight replayed alone gives
    assert _figures(one) == _figures(sum_a) and _figures(two) == _figures(sum_b)
    assert _figures(summary) == _figures(sum_a)  # the top level is the primary's, as before
    # the primary keeps today's topics; the other writes its own, read back by its sysid
    got_a, got_b = read_twin_output(out), read_twin_output(out, sysid=2)
    want_a, want_b = read_twin_output(out_a), read_twin_output(out_b)
    assert np.array_equal(got_a.estimate_x, want_a.estimate_x)
    assert np.array_equal(got_b.estimate_x, want_b.estimate_x) and len(got_b.estimate_x) > 500
    assert np.array_equal(got_b.forecast_ctrl, want_b.forecast_ctrl)
    assert got_b.errors == want_b.errors
    assert np.array_equal(read_twin_output(out, sysid=1).estimate_x, got_a.estimate_x)
    topics, _ = read_output(out)
    for topic in ("/twin/estimate", "/twin/forecast", "/twin/forecast/error", "/viewer/pose"):
        two_topic = topic.replace("/twin/", "/twin/2/").replace("/viewer/", "/viewer/2/")
        assert topics[topic] > 0 and topics[two_topic] > 0, topic
    assert topics["/twin/2/forecast"] == two["forecasts"]
    # each vehicle in its own frames and colour in the 3D view
    frames, colours, links = {}, {}, []
    with out.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(
            topics=[
                "/viewer/tf",
                "/viewer/2/tf",
                "/viewer/forecast/scene",
                "/viewer/2/forecast/scene",
            ]
        ):
            obj = json.loads(message.data)
            if channel.topic.endswith("tf") and obj["child_frame_id"] == "world_2":
                links.append(obj["translation"])  # where vehicle 2's frame lies in world
            elif channel.topic.endswith("tf"):
                frames[channel.topic] = (obj["parent_frame_id"], obj["child_frame_id"])
            else:
                colours[channel.topic] = json.dumps(obj["entities"][0]["lines"][0]["color"])
    assert frames == {
        "/viewer/tf": ("world", "base_link"),
        "/viewer/2/tf": ("world_2", "base_link_2"),
    }
    assert colours["/viewer/forecast/scene"] != colours["/viewer/2/forecast/scene"]
    # both simulated flights start at one home: their filters' origins are metres apart at most
    assert len(links) >= 10 and all(abs(v) < 5.0 for link in links for v in link.values())
    # the console names both twins
    assert "vehicle 1 quadrotor (primary" in err and "vehicle 2 quadrotor:" in err
    assert "2:1 quadrotor" in err and "(twin)" in err


def test_sysid_keeps_one_twin(tmp_path, capsys, flights):
    a, b = flights
    both = _write(
        tmp_path / "ab.tlog", [(MavlinkEncoder(1, 1), _items(a)), (MavlinkEncoder(2, 1), _items(b))]
    )
    alone_b = _write(tmp_path / "b.tlog", [(MavlinkEncoder(2, 1), _items(b))])
    want, _, _ = _replay(alone_b, capsys)
    got, out, _ = _replay(both, capsys, "--sysid", "2")
    assert [v["sysid"] for v in got["vehicles"]] == [2]
    assert _figures(got) == _figures(want)
    topics, _ = read_output(out)
    assert topics["/twin/estimate"] > 0 and not any(t.startswith("/twin/2/") for t in topics)


def test_ground_station_gimbal_and_companion_messages_change_nothing(tmp_path, capsys, flights):
    a, _ = flights
    t0 = a.emissions[0].arrival_ns
    beat = mavlink.MAVLink_heartbeat_message
    gcs = [(t0 + k * 10**9, beat(6, 8, 0, 0, 4, 3)) for k in range(14)]
    gcs += [
        (t0 + k * 10**8 + 7, Attitude(k * 10**8, (0.5, 0.5, 0.5), (0, 0, 0))) for k in range(140)
    ]
    gimbal = [(t0 + k * 10**9 + 3, beat(26, 8, 0, 0, 4, 3)) for k in range(14)]
    gimbal += [
        (t0 + k * 10**8 + 1, Attitude(k * 10**8, (1.0, -1.0, 2.0), (3.0, 3.0, 3.0)))
        for k in range(140)
    ]
    companion = [(t0 + k * 10**9 + 5, beat(18, 8, 0, 0, 4, 3)) for k in range(14)]
    companion += [
        (t0 + k * 10**8 + 2, LocalPositionNed(k * 10**8, (50.0, -40.0, -30.0), (5.0, 5.0, 5.0)))
        for k in range(140)
    ]
    alone = _write(tmp_path / "a.tlog", [(MavlinkEncoder(1, 1), _items(a))])
    noisy = _write(
        tmp_path / "noisy.tlog",
        [
            (MavlinkEncoder(1, 1), _items(a)),
            (MavlinkEncoder(255, 190), gcs),
            (MavlinkEncoder(1, 154), gimbal),
            (MavlinkEncoder(1, 191), companion),
        ],
    )
    want, out_alone, _ = _replay(alone, capsys)
    got, out, err = _replay(noisy, capsys)
    assert len(got["vehicles"]) == 1 and _figures(got) == _figures(want)
    assert got["inputs"]["other_components"] == 3 * 140  # their records, not used
    assert np.array_equal(read_twin_output(out).estimate_x, read_twin_output(out_alone).estimate_x)
    topics, _ = read_output(out)
    assert topics["/mavlink/1/154/ATTITUDE"] == 140  # passed through, not fused
    assert topics["/mavlink/1/191/LOCAL_POSITION_NED"] == 140
    assert topics["/mavlink/255/190/HEARTBEAT"] == 14
    assert "messages of other components" in err


def test_live_a_vehicle_gets_its_twin_when_it_appears_and_is_closed_when_silent(tmp_path, capsys):
    first = fly(default_mission(0, 8.0), seed=0)
    second = dataclasses.replace(fly(default_mission(1, 4.0), seed=1), sysid=2)
    port = free_udp_port()
    config = tmp_path / "twin.toml"
    config.write_text("[pipeline]\nvehicle_timeout_s = 1.5\n")
    out, js = tmp_path / "live.mcap", tmp_path / "live.json"
    sent: dict[int, int] = {}
    failed: list[BaseException] = []

    def send(flight, delay_s: float) -> None:
        try:
            deadline = time.monotonic() + 20
            while not udp_port_bound(port):
                assert time.monotonic() < deadline, "twin listen never bound its port"
                time.sleep(0.02)
            time.sleep(0.2 + delay_s)
            sent[flight.sysid] = stream_udp(flight, f"127.0.0.1:{port}", 1.0).total
        except BaseException as exc:  # reported in the test thread
            failed.append(exc)

    senders = [
        threading.Thread(target=send, args=(first, 0.0), daemon=True),
        threading.Thread(target=send, args=(second, 1.0), daemon=True),  # appears mid-stream
    ]
    for s in senders:
        s.start()
    argv = ["listen", f"udp:{port}", "-o", str(out), "--duration", "9.5"]
    code, _, err = run_twin([*argv, "--config", str(config), "--summary-json", str(js)], capsys)
    for s in senders:
        s.join(timeout=10)
    assert not failed, failed
    assert code == 0, err
    summary = json.loads(js.read_text())
    assert summary["inputs"]["messages"] == sent[1] + sent[2]  # no loss
    one, two = summary["vehicles"]
    assert (one["sysid"], two["sysid"]) == (1, 2)
    # vehicle 2 stopped ~5.2 s in; vehicle 1 went on to ~8.2 s: 2 was closed, 1 was not
    assert two["status"] == "closed" and one["status"] == "open"
    assert two["forecasts"] > 5 and one["forecasts"] > two["forecasts"]
    assert two["errors"] > 0  # its pending forecasts were scored when it was closed
    assert "vehicle 2 silent for" in err and "its twin is closed" in err
    topics, record = read_output(out)
    assert record == summary
    assert topics["/twin/2/forecast"] == two["forecasts"]
    assert topics["/twin/2/forecast/error"] == two["errors"]
    assert topics["/twin/forecast"] == one["forecasts"]


@pytest.mark.parametrize("mode", [[], ["--single-process"]], ids=["workers", "single-process"])
def test_a_new_recording_session_restarts_every_vehicles_twin(tmp_path, capsys, flights, mode):
    a, b = flights
    streams = [(MavlinkEncoder(1, 1), _items(a)), (MavlinkEncoder(2, 1), _items(b))]
    first = _write(tmp_path / "first.tlog", streams)
    joined = tmp_path / "joined.tlog"
    joined.write_bytes(first.read_bytes() * 2)  # the same recording twice: a second session
    summary, _, err = _replay(joined, capsys, *mode)
    assert summary["inputs"]["sessions"] == 1
    one, two = summary["vehicles"]
    for twin in (one, two):
        assert twin["estimator"]["clock_resets"] == 1, twin["sysid"]
    assert "vehicle 2: autopilot clock reset" in err


def test_many_logs_replay_in_parallel_into_a_folder(tmp_path, capsys, flights):
    a, b = flights
    logs = tmp_path / "logs"
    logs.mkdir()
    _write(logs / "a.tlog", [(MavlinkEncoder(1, 1), _items(a))])
    _write(logs / "b.tlog", [(MavlinkEncoder(2, 1), _items(b))])
    (logs / "broken.tlog").write_bytes(b"\x00" * 100)  # no MAVLink in it
    solo = tmp_path / "solo"
    solo.mkdir()
    alone, _, _ = _replay(_write(solo / "a.tlog", [(MavlinkEncoder(1, 1), _items(a))]), capsys)
    out = tmp_path / "replays"
    code, _, err = run_twin(["replay", str(logs), "-o", str(out), "--jobs", "2"], capsys)
    assert code == 1  # one log failed: said, and the others written
    assert "broken.tlog" in err and "FAILED" in err and "Traceback" not in err
    assert "a.tlog" in err and "b.tlog" in err and f"wrote 2 of 3 replays to {out}/" in err
    summary_a = json.loads((out / "a.json").read_text())
    assert _figures(summary_a) == _figures(alone)  # the same replay as alone
    topics, _ = read_output(out / "b.twin.mcap")
    assert topics["/twin/forecast"] > 100
    assert not (out / "broken.json").exists()
    code, _, err = run_twin(["replay", str(logs / "a.tlog"), str(logs / "b.tlog"), "--realtime"],
                            capsys)  # fmt: skip
    assert code == 1 and "--realtime paces one log" in err
