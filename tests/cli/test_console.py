"""The console sink's text: the numbers a person reads must be the summary's."""

from __future__ import annotations

import io

from twin.cli._console import ConsoleSink, status_line, summary_table


def _summary(status: str = "complete") -> dict:
    return {
        "status": status,
        "source": "f.tlog (tlog)",
        "autopilot_span_s": 10.0,
        "wall_s": 0.5,
        "x_realtime": 20.0,
        "items_per_s": 4000.0,
        "inputs": {"messages": 2400, "by_type": {"ATTITUDE": 500, "HEARTBEAT": 10}, "bad_crc": 3},
        "estimates": 700,
        "estimator": {"Attitude.rejected": 2, "LocalPositionNed.rejected": 5, "X.reinitialised": 1},
        "forecasts": 100,
        "errors": 75,
        "model_id": "m1",
        "latency": {"n": 100, "p50_us": 1500.0, "p99_us": 3200.0},
        "processing": {"n": 100, "p50_us": 900.0, "p99_us": 2000.0},
        "error_summary": {
            "steady": {
                "count": 40,
                "twin_vs_truth": {"position": [0.01, 0.02, 0.03, 0.04, 0.05]},
                "cv_vs_truth": {"position": [0.1, 0.2, 0.3, 0.4, 0.5]},
            }
        },
    }


def test_the_summary_table_says_the_counts():
    text = summary_table(_summary())
    assert "2,400 messages of 2 types" in text and "bad CRC 3" in text
    assert "rejected by the gate 7" in text and "restarted from a measurement 1" in text
    assert "ATTITUDE 50.0" in text  # 500 messages over 10 s
    assert "p99 3.20 ms" in text
    assert "no setpoint change (40 forecasts)" in text
    assert "0.0500" in text and "0.5000" in text


def test_the_status_line_and_a_failed_run_print_nothing_extra():
    assert "msgs 2,400" in status_line({**_summary("running")}, None)
    out = io.StringIO()
    ConsoleSink(out).finish(_summary("error"))  # the error is the CLI's one line
    assert out.getvalue() == ""
    ConsoleSink(out, quiet=True).finish(_summary())
    assert out.getvalue() == ""
    ConsoleSink(out).finish(_summary())
    assert "twin: f.tlog (tlog)" in out.getvalue()


def test_the_summary_names_the_vehicles_and_what_was_not_fused():
    s = _summary()
    s["inputs"].update(
        vehicles=2,
        followed_sysid=2,
        other_components=321,
        by_component={"1:1": 1000, "2:1": 900, "255:190": 12},
        vehicle_types={"1:1": 13, "2:1": 2},
        sessions=2,
    )
    s["forecaster"] = {"targets": 40, "issued": 100, "fallback": 7, "disarmed": 3, "waypoint": 5}
    text = summary_table(s)
    line = next(x for x in text.splitlines() if x.strip().startswith("vehicles"))
    assert line.index("2:1 quadrotor, 900 messages (twin, primary)") < line.index("1:1 hexarotor")
    assert "321 messages of other components" in line
    assert "joined sessions 2" in text
    setpoints = next(x for x in text.splitlines() if x.strip().startswith("setpoints"))
    assert "40 read" in setpoints and "operator 90" in setpoints and "waypoint 5" in setpoints
    assert "vehicles" not in summary_table(_summary())  # one vehicle, nothing else: no line


def test_the_summary_shows_each_vehicles_twin():
    s = _summary()
    s["inputs"].update(
        vehicles=2,
        by_component={"1:1": 1000, "2:1": 900},
        vehicle_types={"1:1": 13, "2:1": 2},
    )
    steady = {"count": 9, "twin_vs_truth": {"position": [0.1, 0.25]}}
    steady["cv_vs_truth"] = {"position": [0.2, 0.75]}
    s["vehicles"] = [
        {"sysid": 1, "primary": True, "status": "open", "mav_type": 13, "messages": 1000,
         "estimates": 700, "forecasts": 100, "errors": 75, "error_summary": {}},
        {"sysid": 2, "primary": False, "status": "closed", "mav_type": 2, "messages": 900,
         "estimates": 600, "forecasts": 90, "errors": 80, "error_summary": {"steady": steady}},
    ]  # fmt: skip
    lines = summary_table(s).splitlines()
    vehicles = next(x for x in lines if x.strip().startswith("vehicles "))
    assert "1:1 hexarotor, 1,000 messages (twin, primary)" in vehicles
    assert "2:1 quadrotor, 900 messages (twin)" in vehicles
    one = next(x for x in lines if x.strip().startswith("vehicle 1 "))
    two = next(x for x in lines if x.strip().startswith("vehicle 2 "))
    assert "hexarotor (primary" in one and "700 estimates" in one
    assert "[closed: went silent]" in two and "90 forecasts" in two and "80 realised" in two
    assert "setpoint held twin 0.250 m vs cv 0.750 m (vs truth)" in two
