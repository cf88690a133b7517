"""``twin replay`` end to end: simulated .mcap and .tlog logs, the real ArduPilot log, bad input.

Inputs are built in tmp_path with the real simulator (one 10 s flight, flown once per module) and
the real writers; outputs are read back with mcap's own readers, CRCs validated, every message
parsed as strict JSON (no NaN tokens).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from _run import rewrite_mcap, run_twin
from mcap.reader import NonSeekingReader, make_reader

from twin.adapters.sim_output import write_mcap, write_tlog
from twin.cli import EXIT_INTERRUPTED, main
from twin.messages import LocalPositionNed
from twin.operator.model_file import (
    DEFAULT_MODEL,
    LEGACY_FORMAT,
    load_model,
    read_model,
    read_model_file,
    save_checkpoint,
    write_model,
)
from twin.simulator import default_mission, fly
from twin.stream.config import TwinConfig, load_config

REAL_LOG = (
    Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ardupilot-sitl-vtol.tlog"
)
needs_real_log = pytest.mark.skipif(
    not REAL_LOG.is_file(),
    reason=f"the real ArduPilot log is not here ({REAL_LOG}); see ../shared/data/README.md",
)

TWIN_TOPICS = (
    "/twin/estimate",
    "/twin/forecast",
    "/twin/forecast/error",
    "/twin/forecast/bounds",
    "/twin/stats",
)
VIEWER_TOPICS = ("/viewer/pose", "/viewer/tf", "/viewer/forecast/path", "/viewer/forecast/scene")
TRUTH_TOPIC = "/truth/state"


# -- helpers ----------------------------------------------------------------------------------


def strict_json(text: str | bytes) -> Any:
    """``json.loads`` that refuses NaN / Infinity tokens (not JSON, though Python writes them)."""

    def refuse(token: str) -> None:
        raise ValueError(f"non-JSON constant {token} in the output")

    return json.loads(text, parse_constant=refuse)


@dataclasses.dataclass
class Output:
    topics: Counter[str]
    metadata: dict[str, dict[str, str]]
    summary: dict[str, Any]  # the final ``twin`` record's summary
    schemas: dict[str, str]  # topic -> schema name


def read_output(path: Path) -> Output:
    """A twin output read back as a viewer would: both of mcap's readers, CRCs validated, every
    message and the ``twin`` record's JSON parsed strictly."""
    topics: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] += 1
            schemas[channel.topic] = schema.name if schema is not None else ""
            strict_json(message.data)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary is not None and summary.statistics.message_count == sum(topics.values())
    with path.open("rb") as f:
        streamed = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert streamed == sum(topics.values())
    record = metadata["twin"]
    strict_json(record["config"])
    return Output(topics, metadata, strict_json(record["summary"]), schemas)


def visible_lines(text: str) -> list[str]:
    """The non-blank lines a terminal shows: a progress bar that cleared itself with ``\\r``
    (tqdm, leave=False) leaves nothing."""
    lines = (line.rsplit("\r", 1)[-1] for line in text.split("\n"))
    return [line for line in lines if line.strip()]


def one_line(text: str) -> str:
    lines = visible_lines(text)
    assert len(lines) == 1, lines
    return lines[0]


def run_quietly(argv: list[str]) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``twin ARGV`` (for module-scoped fixtures: no capsys)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def no_output_or_valid(path: Path) -> None:
    """Bad input leaves no output, or a valid MCAP whose summary says the run failed."""
    if path.exists():
        assert read_output(path).summary["status"] == "error"


# -- inputs -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def flight():
    """The 10 s default mission (seed 0), flown once for the module (read only)."""
    return fly(default_mission(seed=0, duration_s=10.0), seed=0)


@pytest.fixture(scope="module")
def logs(flight, tmp_path_factory) -> dict[str, Path]:
    """The flight as ``f.mcap`` and ``f.tlog`` (with ``f.truth.npz`` beside it)."""
    folder = tmp_path_factory.mktemp("logs")
    write_mcap(flight, folder / "f.mcap")
    write_tlog(flight, folder / "f.tlog")
    return {"mcap": folder / "f.mcap", "tlog": folder / "f.tlog"}


@dataclasses.dataclass
class Replay:
    code: int
    stdout: str
    stderr: str
    output: Output
    summary_json: dict[str, Any]


def _replay(log: Path, folder: Path, *extra: str) -> Replay:
    out, js = folder / "out.mcap", folder / "summary.json"
    code, stdout, stderr = run_quietly(
        ["replay", str(log), "-o", str(out), "--summary-json", str(js), *extra]
    )
    assert code == 0, stderr
    return Replay(code, stdout, stderr, read_output(out), strict_json(js.read_text()))


@pytest.fixture(scope="module")
def mcap_replay(logs, tmp_path_factory) -> Replay:
    return _replay(logs["mcap"], tmp_path_factory.mktemp("replay-mcap"))


@pytest.fixture(scope="module")
def tlog_replay(logs, tmp_path_factory) -> Replay:
    return _replay(logs["tlog"], tmp_path_factory.mktemp("replay-tlog"))


@pytest.fixture(params=["mcap", "tlog"])
def replay(request) -> Replay:
    """The default replay of the simulated flight, from each log format."""
    return request.getfixturevalue(f"{request.param}_replay")


# -- a simulated flight -----------------------------------------------------------------------


def test_exit_0_and_a_complete_summary_record(replay):
    assert replay.code == 0
    assert "Traceback" not in replay.stderr
    record = replay.output.metadata["twin"]
    assert record["model"] == "shipped default"
    assert record["model_id"] == replay.output.summary["model_id"]
    assert strict_json(record["config"]) == TwinConfig().to_dict()
    assert replay.output.summary["status"] == "complete"


def test_every_channel_is_written(replay, flight):
    topics, summary = replay.output.topics, replay.output.summary
    for topic in (*TWIN_TOPICS, *VIEWER_TOPICS, TRUTH_TOPIC):
        assert topics[topic] > 0, topic
    assert topics["/twin/forecast"] == summary["forecasts"] > 0
    for topic in ("/twin/forecast/bounds", "/viewer/forecast/path", "/viewer/forecast/scene"):
        assert topics[topic] == summary["forecasts"], topic
    assert topics["/twin/forecast/error"] == summary["errors"] > 0
    assert topics["/twin/estimate"] == topics["/viewer/pose"] == summary["estimates_written"]
    assert topics[TRUTH_TOPIC] == len(flight.truth_t_ns)


def test_every_input_message_is_passed_through(replay, flight):
    """The output is a superset of the input: every MAVLink message read, including those the
    sequencer kept out of the filter (out of order), on its own /mavlink/... channel."""
    summary = replay.output.summary
    passed = {
        t.rsplit("/", 1)[1]: n for t, n in replay.output.topics.items() if t.startswith("/mavlink/")
    }
    assert summary["inputs"]["out_of_order"] > 0  # the flight's latency jitter reorders some
    assert passed == summary["inputs"]["by_type"]
    assert sum(passed.values()) == flight.counts()["delivered"] == summary["inputs"]["messages"]
    assert all(t.startswith("/mavlink/1/1/") for t in replay.output.topics if "mavlink" in t)


def test_about_10_forecasts_per_second_of_flight(replay):
    summary = replay.output.summary
    span = summary["autopilot_span_s"]
    assert 9.5 < span < 10.5
    assert abs(summary["forecasts"] - 10 * span) <= 3


def test_summary_json_is_the_summary_record(replay):
    js, summary = replay.summary_json, replay.output.summary
    assert js == summary
    assert js["status"] == "complete" and not js["live"]
    assert js["inputs"]["messages"] == sum(js["inputs"]["by_type"].values())
    assert js["inputs"]["bad_crc"] == js["inputs"]["invalid"] == 0
    assert js["error_summary"]["steady"]["count"] > 0


def test_the_console_summary_names_the_error_table(replay):
    printed = replay.stdout + replay.stderr
    summary = replay.output.summary
    assert "— complete" in printed
    assert f"{summary['inputs']['messages']:,} messages" in printed
    assert f"forecasts {summary['forecasts']:,} issued" in printed
    assert "forecast RMSE, no setpoint change" in printed
    for row in ("truth    twin   position", "truth    cv     position", "estimate twin   rates"):
        assert row in printed, row
    assert "wrote " in printed


def _messages_by_topic(path: Path) -> dict[str, list[tuple[int, int, int, bytes]]]:
    out: dict[str, list[tuple[int, int, int, bytes]]] = {}
    with path.open("rb") as f:
        for _, channel, m in make_reader(f, validate_crcs=True).iter_messages():
            out.setdefault(channel.topic, []).append(
                (m.log_time, m.publish_time, m.sequence, m.data)
            )
    return out


@pytest.mark.parametrize("log", ["tlog", "mcap"])
def test_worker_processes_write_what_one_process_writes(tmp_path, capsys, logs, log):
    """The default replay (a reader-and-filter worker, a writer worker) and --single-process
    write the same messages on every channel; only /twin/stats (wall-clock figures, and
    counts a batch ahead) may differ."""
    outs = {}
    for name, extra in (("workers", []), ("single", ["--single-process"])):
        outs[name] = tmp_path / f"{name}.mcap"
        argv = ["replay", str(logs[log]), "-o", str(outs[name]), "--quiet", *extra]
        assert run_twin(argv, capsys)[0] == 0
    workers, single = (_messages_by_topic(outs[k]) for k in ("workers", "single"))
    assert sorted(workers) == sorted(single)
    for topic in single:
        if topic != "/twin/stats":
            assert workers[topic] == single[topic], topic
    final = {k: read_output(p).summary for k, p in outs.items()}
    for key in ("items", "inputs", "estimator", "forecasts", "errors", "tracker", "error_summary"):
        assert final["workers"][key] == final["single"][key], key


@pytest.mark.parametrize(
    ("flag", "gone", "kept"),
    [
        ("--no-viewer", ("/viewer/",), ("/mavlink/", TRUTH_TOPIC)),
        ("--no-passthrough", ("/mavlink/", TRUTH_TOPIC), ("/viewer/",)),
    ],
)
def test_leaving_channels_out(tmp_path, capsys, logs, flag, gone, kept):
    out = tmp_path / "out.mcap"
    code, _, err = run_twin(["replay", str(logs["mcap"]), "-o", str(out), flag, "--quiet"], capsys)
    assert code == 0 and err == ""
    topics = read_output(out).topics
    assert not [t for t in topics if t.startswith(gone)]
    assert all(any(t.startswith(k) for t in topics) for k in kept)
    assert all(topics[t] > 0 for t in TWIN_TOPICS)


def test_rate_5_halves_the_forecasts(tmp_path, capsys, logs, mcap_replay):
    out = tmp_path / "out.mcap"
    argv = ["replay", str(logs["mcap"]), "-o", str(out), "--rate", "5", "--quiet"]
    assert run_twin(argv, capsys)[0] == 0
    output = read_output(out)
    full = mcap_replay.output.summary["forecasts"]
    assert abs(output.summary["forecasts"] - full / 2) <= 2
    assert output.topics["/twin/forecast"] == output.summary["forecasts"]
    assert strict_json(output.metadata["twin"]["config"])["forecaster"]["rate_hz"] == 5.0


def test_print_config_reads_back_through_config(tmp_path, capsys, logs):
    code, text, err = run_twin(["replay", str(logs["mcap"]), "--print-config"], capsys)
    assert code == 0 and err == ""
    assert {"[estimator]", "[forecaster]", "[pipeline]"} <= set(text.splitlines())
    path = tmp_path / "twin.toml"
    path.write_text(text)
    assert load_config(path).to_dict() == TwinConfig().to_dict()
    argv = ["replay", str(logs["mcap"]), "--config", str(path), "--print-config"]
    assert run_twin(argv, capsys)[1] == text
    # a changed value survives the round trip too, and --rate overrides the file
    path.write_text(text.replace("rate_hz = 10.0", "rate_hz = 4.0"))
    assert load_config(path).forecaster.rate_hz == 4.0
    assert "rate_hz = 4.0" in run_twin([*argv], capsys)[1]
    assert "rate_hz = 2.5" in run_twin([*argv, "--rate", "2.5"], capsys)[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["twin.toml"]  # nothing replayed


@pytest.mark.parametrize(
    ("name", "text", "says"),
    [
        ("unknown-key.toml", "[estimator]\nbogus_key = 1\n", "bogus_key"),
        ("unknown-pipeline-key.toml", "[pipeline]\nbogus_key = 1\n", "bogus_key"),
        ("unknown-section.toml", "[nosuch]\nx = 1\n", "nosuch"),
        ("bad.toml", "[estimator\nx = 1\n", "cannot parse"),
        ("bad.json", '{"estimator": {', "cannot parse"),
        ("bad-value.toml", "[pipeline]\nstats_period_s = -1\n", "stats_period_s"),
    ],
)
def test_a_bad_config_is_one_line(tmp_path, capsys, logs, name, text, says):
    config, out = tmp_path / name, tmp_path / "out.mcap"
    config.write_text(text)
    argv = ["replay", str(logs["mcap"]), "-o", str(out), "--config", str(config)]
    code, stdout, err = run_twin(argv, capsys)
    assert code == 1 and stdout == ""
    line = one_line(err)
    assert line.startswith("twin replay: error:") and says in line
    assert not out.exists()


def test_a_missing_config_is_one_line(tmp_path, capsys, logs):
    out = tmp_path / "out.mcap"
    argv = ["replay", str(logs["mcap"]), "-o", str(out), "--config", str(tmp_path / "no.toml")]
    code, _, err = run_twin(argv, capsys)
    assert code == 1 and "does not exist" in one_line(err)
    assert not out.exists()


# -- the real ArduPilot log -------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_replay(tmp_path_factory) -> Replay:
    if not REAL_LOG.is_file():
        pytest.skip(
            f"the real ArduPilot log is not here ({REAL_LOG}); see ../shared/data/README.md"
        )
    return _replay(REAL_LOG, tmp_path_factory.mktemp("replay-real"))


@needs_real_log
def test_the_real_log_replays_with_its_stats_printed(real_replay):
    assert real_replay.code == 0
    printed = real_replay.stdout + real_replay.stderr
    assert "Traceback" not in printed
    assert "23,894 messages" in printed and "clock resets 1," in printed
    assert "warning: autopilot clock reset" in printed
    js = real_replay.summary_json
    assert js == real_replay.output.summary and js["status"] == "complete"
    assert js["inputs"]["messages"] == 23_894
    assert js["inputs"]["clock_resets"] == 1
    assert js["inputs"]["bad_crc"] == 0
    assert js["forecasts"] > 0 and js["errors"] > 0


@needs_real_log
def test_the_real_log_output_passes_its_unknown_frames_through(real_replay):
    output, inputs = real_replay.output, real_replay.summary_json["inputs"]
    passed = {t.rsplit("/", 1)[1]: n for t, n in output.topics.items() if t.startswith("/mavlink/")}
    assert passed == inputs["by_type"] and sum(passed.values()) == 23_894
    unknown = {t for t in output.topics if t.rsplit("/", 1)[1].startswith("UNKNOWN_")}
    assert unknown  # ArduPilot's own messages, outside the common dialect
    assert {output.schemas[t] for t in unknown} == {"mavlink.UNKNOWN"}
    by_type = inputs["by_type"]
    assert sum(output.topics[t] for t in unknown) == sum(
        n for name, n in by_type.items() if name.startswith("UNKNOWN_")
    )
    for topic in (*TWIN_TOPICS, *VIEWER_TOPICS):
        assert output.topics[topic] > 0, topic
    assert TRUTH_TOPIC not in output.topics  # a real log has no truth


# -- damaged and odd input --------------------------------------------------------------------


def _noise(n: int) -> bytes:
    return random.Random(0).randbytes(n)


def _text_model(tmp: Path) -> list[str]:
    (tmp / "model.pt").write_text("not a model\n")
    return ["--model", str(tmp / "model.pt")]


def _torch_without_metadata(tmp: Path) -> list[str]:
    torch.save({"weights": torch.zeros(3)}, tmp / "model.pt")
    return ["--model", str(tmp / "model.pt")]


def _torch_with_wrong_weights(tmp: Path) -> list[str]:
    meta = dict(read_model_file(DEFAULT_MODEL)["meta"], format=LEGACY_FORMAT)  # an old file
    torch.save({"meta": json.dumps(meta), "state_dict": {"w": torch.zeros(2)}}, tmp / "model.pt")
    return ["--model", str(tmp / "model.pt")]


def _truncated_model(tmp: Path) -> list[str]:
    raw = DEFAULT_MODEL.read_bytes()
    (tmp / "model.twin").write_bytes(raw[: len(raw) // 3])
    return ["--model", str(tmp / "model.twin")]


def _model_with_wrong_shapes(tmp: Path) -> list[str]:
    model = read_model(DEFAULT_MODEL)
    weights = {k: v[..., :-1] if k == "net.out.weight" else v for k, v in model.weights.items()}
    write_model(tmp / "model.twin", model.info, weights)
    return ["--model", str(tmp / "model.twin")]


#: id -> (build the argv after ``replay`` from tmp_path and the good logs, exit code, says)
BAD_INPUT: dict[str, tuple[Callable[[Path, dict[str, Path]], list[str]], int, str]] = {
    "empty-tlog": (lambda tmp, logs: [_touch(tmp / "e.tlog")], 1, "is empty"),
    "empty-mcap": (lambda tmp, logs: [_touch(tmp / "e.mcap")], 1, "is empty"),
    "noise-tlog": (lambda tmp, logs: [_write(tmp / "n.tlog", _noise(5000))], 1, "no MAVLink"),
    "noise-mcap": (lambda tmp, logs: [_write(tmp / "n.mcap", _noise(5000))], 1, "not an MCAP"),
    "missing": (lambda tmp, logs: [str(tmp / "missing.tlog")], 1, "no such file"),
    "directory": (
        lambda tmp, logs: [_mkdir(tmp / "logs")],
        1,
        "holds no logs",
    ),  # a folder: its logs, and it has none
    "directory.tlog": (lambda tmp, logs: [_mkdir(tmp / "d.tlog")], 1, "holds no logs"),
    "unknown-suffix": (lambda tmp, logs: [_write(tmp / "f.csv", b"t,x\n")], 1, "cannot tell"),
    "model-text": (
        lambda tmp, logs: [str(logs["mcap"]), *_text_model(tmp)],
        1,
        "not a usable twin model",
    ),
    "model-no-meta": (
        lambda tmp, logs: [str(logs["mcap"]), *_torch_without_metadata(tmp)],
        1,
        "not a usable twin model",
    ),
    "model-wrong-weights": (
        lambda tmp, logs: [str(logs["mcap"]), *_torch_with_wrong_weights(tmp)],
        1,
        "weights do not match",
    ),
    "model-truncated": (
        lambda tmp, logs: [str(logs["mcap"]), *_truncated_model(tmp)],
        1,
        "not a usable twin model",
    ),
    "model-wrong-shapes": (
        lambda tmp, logs: [str(logs["mcap"]), *_model_with_wrong_shapes(tmp)],
        1,
        "weights do not match",
    ),
    "model-missing": (
        lambda tmp, logs: [str(logs["mcap"]), "--model", str(tmp / "no.pt")],
        1,
        "does not exist",
    ),
    "output-folder-missing": (
        lambda tmp, logs: [str(logs["mcap"]), "-o", str(tmp / "nope" / "out.mcap")],
        1,  # checked once the logs are known (-o names a folder when there are several)
        "does not exist",
    ),
    "summary-json-folder-missing": (
        lambda tmp, logs: [str(logs["mcap"]), "--summary-json", str(tmp / "nope" / "s.json")],
        2,
        "does not exist",
    ),
    "speed-without-realtime": (
        lambda tmp, logs: [str(logs["mcap"]), "--speed", "2"],
        1,
        "use it with --realtime",
    ),
    "rate-zero": (lambda tmp, logs: [str(logs["mcap"]), "--rate", "0"], 2, "must be a positive"),
}


def _touch(path: Path) -> str:
    path.touch()
    return str(path)


def _write(path: Path, data: bytes) -> str:
    path.write_bytes(data)
    return str(path)


def _mkdir(path: Path) -> str:
    path.mkdir()
    return str(path)


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_is_one_line_and_leaves_no_broken_file(tmp_path, capsys, logs, case):
    build, exit_code, says = BAD_INPUT[case]
    inputs = tmp_path / "in"
    inputs.mkdir()
    argv = build(inputs, logs)
    out = tmp_path / "out.mcap"
    if "-o" not in argv:
        argv += ["-o", str(out)]
    code, stdout, err = run_twin(["replay", *argv], capsys)
    assert code == exit_code
    assert "Traceback" not in err and stdout == ""
    line = one_line(err)
    assert line.startswith("twin replay: error:") and says in line, line
    no_output_or_valid(out)
    assert {p.name for p in tmp_path.iterdir()} <= {"in", "out.mcap"}


def test_an_old_model_file_replays_with_a_one_line_note(tmp_path, capsys, logs):
    """A twin-model/1 (torch) file still works, read through torch, and the run says once, in
    one line, how to convert it; the forecasts are those of the converted file."""
    op, info = load_model(DEFAULT_MODEL)
    old = save_checkpoint(tmp_path / "old.pt", op, info, {})  # the twin-model/1 payload
    outs = {}
    for name, model in (("old", old), ("new", DEFAULT_MODEL)):
        out = tmp_path / f"{name}.mcap"
        code, stdout, err = run_twin(
            ["replay", str(logs["mcap"]), "-o", str(out), "--model", str(model)], capsys
        )
        assert code == 0 and stdout == ""
        notes = [line for line in visible_lines(err) if ": note:" in line]
        outs[name] = read_output(out).summary
        if name == "old":
            assert len(notes) == 1, err
            assert notes[0].startswith("twin replay: note:") and "twin model convert" in notes[0]
        else:
            assert notes == [], err
    assert outs["old"]["error_summary"] == outs["new"]["error_summary"]


def _replay_damaged(tmp_path, capsys, log: Path) -> tuple[int, str, dict[str, Any] | None]:
    out, js = tmp_path / "out.mcap", tmp_path / "summary.json"
    argv = ["replay", str(log), "-o", str(out), "--summary-json", str(js)]
    code, _, err = run_twin(argv, capsys)
    assert "Traceback" not in err
    if code != 0:
        return code, err, None
    output = read_output(out)
    summary = strict_json(js.read_text())
    assert summary == output.summary and summary["status"] == "complete"
    return code, err, summary


def test_a_truncated_tlog_resyncs(tmp_path, capsys, logs, mcap_replay):
    data = logs["tlog"].read_bytes()
    log = tmp_path / "cut.tlog"
    log.write_bytes(data[: len(data) * 3 // 5 + 5])  # cut inside a record
    code, err, summary = _replay_damaged(tmp_path, capsys, log)
    assert code == 0, err
    full = mcap_replay.summary_json["inputs"]["messages"]
    assert 0.5 * full < summary["inputs"]["messages"] < 0.7 * full
    assert summary["inputs"]["bad_bytes"] > 0  # the cut-off record, counted
    assert summary["forecasts"] > 0
    assert "warning:" in err and "cut.tlog" in err  # the reader's problem is said


def test_the_output_may_not_overwrite_the_input(tmp_path, capsys, logs):
    for kind in ("mcap", "tlog"):
        log = tmp_path / f"same.{kind}"
        log.write_bytes(logs[kind].read_bytes())
        before = log.read_bytes()
        code, _, err = run_twin(["replay", str(log), "-o", str(log)], capsys)
        assert code == 1
        assert "is the input log" in one_line(err)
        assert log.read_bytes() == before


def test_a_truncated_chunked_mcap_resyncs(tmp_path, capsys, logs, mcap_replay):
    chunked = tmp_path / "chunked.mcap"
    rewrite_mcap(logs["mcap"], chunked, chunk_size=16 * 1024)
    log = tmp_path / "cut.mcap"
    log.write_bytes(chunked.read_bytes()[: chunked.stat().st_size * 3 // 5])
    out, js = tmp_path / "out.mcap", tmp_path / "summary.json"
    argv = ["replay", str(log), "-o", str(out), "--summary-json", str(js), "--quiet"]
    code, _, err = run_twin(argv, capsys)
    # the damage is said and the exit code is 1, the output written whole with what was read
    assert code == 1, err
    line = one_line(err)
    assert line.startswith(f"twin replay: error: {log}: damaged or truncated near byte ")
    assert f"{out} holds the replay" in line and "twin recover" in line
    summary = strict_json(js.read_text())
    assert summary == read_output(out).summary and summary["status"] == "complete"
    full = mcap_replay.summary_json["inputs"]["messages"]
    assert 0.3 * full < summary["inputs"]["messages"] < 0.8 * full
    assert summary["inputs"]["bad_bytes"] > 0
    assert summary["forecasts"] > 0


def test_an_mcap_cut_inside_its_only_chunk_fails_cleanly_or_resyncs(tmp_path, capsys, logs):
    log = tmp_path / "cut.mcap"
    log.write_bytes(logs["mcap"].read_bytes()[: logs["mcap"].stat().st_size // 2])
    code, err, summary = _replay_damaged(tmp_path, capsys, log)
    if code == 0:
        assert summary["inputs"]["bad_bytes"] > 0
    else:
        assert code == 1 and "truncated" in one_line(err)
        no_output_or_valid(tmp_path / "out.mcap")
        assert not (tmp_path / "summary.json").exists()


def test_a_tlog_with_bad_crcs_resyncs(tmp_path, capsys, logs, flight):
    data = bytearray(logs["tlog"].read_bytes())
    records, pos = [], 0
    while pos < len(data):  # (offset, length) of each record: 8-byte time + MAVLink 2 frame
        assert data[pos + 8] == 0xFD and not data[pos + 10] & 1  # unsigned MAVLink 2
        length = 8 + 12 + data[pos + 9]
        records.append((pos, length))
        pos += length
    damaged = records[100:2000:100]
    for offset, length in damaged:
        data[offset + length - 1] ^= 0xFF  # the CRC's high byte
    log = tmp_path / "crc.tlog"
    log.write_bytes(bytes(data))
    code, err, summary = _replay_damaged(tmp_path, capsys, log)
    assert code == 0, err
    assert summary["inputs"]["bad_crc"] == len(damaged)
    assert summary["inputs"]["messages"] == flight.counts()["delivered"] - len(damaged)
    assert f"bad CRC {len(damaged)}," in err


def test_invalid_json_in_an_mcap_is_counted(tmp_path, capsys, logs, flight):
    seen = Counter()

    def spoil(topic: str, data: bytes) -> bytes:
        if not topic.endswith("/LOCAL_POSITION_NED"):
            return data
        seen["all"] += 1
        if seen["all"] % 25:
            return data
        seen["spoilt"] += 1
        return b'{"time_boot_ms": 12, oops'

    log = tmp_path / "spoilt.mcap"
    rewrite_mcap(logs["mcap"], log, edit=spoil)
    code, err, summary = _replay_damaged(tmp_path, capsys, log)
    assert code == 0, err
    assert seen["spoilt"] >= 5
    assert summary["inputs"]["invalid"] == seen["spoilt"]
    assert summary["inputs"]["messages"] == flight.counts()["delivered"]
    assert f"invalid {seen['spoilt']}" in err


@pytest.mark.parametrize("suffix", [".mcap", ".tlog"])
def test_nan_positions_neither_crash_nor_reach_the_json(tmp_path, capsys, flight, suffix):
    """LOCAL_POSITION_NED is NaN (MAVLink's "unknown") for 3 s of the flight."""
    nan3 = (math.nan,) * 3
    t_first = flight.emissions[0].msg.t_ns
    emissions, spoilt = [], 0
    for e in flight.emissions:
        if isinstance(e.msg, LocalPositionNed) and 3e9 <= e.msg.t_ns - t_first <= 6e9:
            e = dataclasses.replace(
                e, msg=dataclasses.replace(e.msg, pos_ned_m=nan3, vel_ned_mps=nan3)
            )
            spoilt += not e.dropped
        emissions.append(e)
    nan_flight = dataclasses.replace(flight, emissions=tuple(emissions))
    log = tmp_path / f"nan{suffix}"
    (write_mcap if suffix == ".mcap" else write_tlog)(nan_flight, log)
    code, err, summary = _replay_damaged(tmp_path, capsys, log)  # strict JSON everywhere
    assert code == 0, err
    assert spoilt > 50
    assert summary["inputs"]["invalid"] == spoilt
    assert summary["forecasts"] > 50 and summary["errors"] > 0


def test_realtime_paces_the_replay_at_the_given_speed(tmp_path):
    from twin.adapters.sim_output import write_mcap
    from twin.simulator import default_mission, fly

    log = tmp_path / "short.mcap"
    write_mcap(fly(default_mission(seed=4, duration_s=2.0), seed=4), log)
    start = time.monotonic()
    fast = _replay(log, tmp_path)
    fast_s = time.monotonic() - start
    start = time.monotonic()
    paced = _replay(log, tmp_path, "--realtime", "--speed", "2")
    paced_s = time.monotonic() - start
    span = paced.summary_json["autopilot_span_s"]
    assert paced_s >= span / 2 * 0.9  # no faster than half the flight time
    assert paced_s > fast_s
    assert paced.summary_json["forecasts"] == fast.summary_json["forecasts"]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_a_worker_replay_with_a_valid_file(tmp_path, logs, signum):
    """Ctrl-C (or SIGTERM) reaches the whole process group: the workers leave the stop to the
    main process, which ends the run with exit 130 and a valid output holding its summary."""
    out = tmp_path / "out.mcap"
    argv = ["replay", str(logs["tlog"]), "-o", str(out), "--realtime", "--quiet"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "twin", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal would make it
        env={**os.environ, "PYTHONWARNINGS": "error"},
    )
    try:
        deadline = time.monotonic() + 60
        while not out.exists() and time.monotonic() < deadline:  # the writer has started
            time.sleep(0.05)
        time.sleep(1.0)
        os.killpg(proc.pid, signum)  # to the group: the main process and both workers
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert "Traceback" not in err
    assert proc.returncode == EXIT_INTERRUPTED, err
    output = read_output(out)
    assert output.summary["status"] == "stopped"
    assert 0 < output.summary["forecasts"] == output.topics["/twin/forecast"]
